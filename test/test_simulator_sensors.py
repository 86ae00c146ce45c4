"""Sensor models and the geometry of simulated scans: beam elevations, ring ids, firing times."""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.simulator.sensors import SENSORS, get_sensor
from pointdifformer_ros.simulator.simulate import SimConfig, Simulator


def test_hdl64_matches_kitti_velodyne():
    s = SENSORS["hdl64"]
    assert s.rings == 64 and s.rate_hz == 10.0 and s.columns == 2048
    assert s.elevations_deg[0] == pytest.approx(-24.9) and s.elevations_deg[-1] == pytest.approx(2.0)
    spacing = np.diff(s.elevations_deg)
    # Two laser blocks as on the real sensor: ~1/2 deg apart below -8.5 deg, ~1/3 deg above.
    assert np.allclose(spacing[:31], spacing[0]) and spacing[0] == pytest.approx(0.517, abs=0.01)
    assert np.allclose(spacing[32:], 10.33 / 31, atol=1e-3)


@pytest.mark.parametrize("name,rings,low,high", [("alpha128", 128, -25.0, 15.0), ("os1-64", 64, -22.5, 22.5),
                                                 ("vlp16", 16, -15.0, 15.0)])
def test_other_sensor_fields_of_view(name, rings, low, high):
    s = SENSORS[name]
    assert s.rings == rings
    assert s.elevations_deg[0] == pytest.approx(low) and s.elevations_deg[-1] == pytest.approx(high)
    assert np.all(np.diff(s.elevations_deg) > 0)


def test_alpha128_is_densest_at_the_horizon():
    spacing = np.diff(SENSORS["alpha128"].elevations_deg)
    mid = SENSORS["alpha128"].elevations_deg[:-1]
    assert spacing[np.abs(mid) < 2].max() < 0.12 < spacing[mid < -10].min()


def test_firing_times_and_azimuths():
    s = get_sensor("vlp16", columns=360)
    t = s.column_times()
    assert np.all(np.diff(t) > 0) and t[0] == pytest.approx(-0.05) and t[-1] < 0.05
    az = s.column_azimuths()
    # Clockwise from the back; facing forward (+x) at the stamp, t = 0.
    assert az[np.argmin(np.abs(t))] == pytest.approx(0.0) and az[0] == pytest.approx(np.pi)
    assert np.all(np.diff(az) < 0)
    dirs = s.ray_directions()
    assert dirs.shape == (360, 16, 3) and np.allclose(np.linalg.norm(dirs, axis=-1), 1.0)


def test_body_mask_blocks_low_beams_ahead_and_behind_only():
    s = SENSORS["hdl64"]
    mask = s.body_mask()
    az = np.degrees(s.column_azimuths())
    ahead, behind, side = np.abs(az) < 10, np.abs(az) > 170, np.abs(np.abs(az) - 90) < 10
    assert mask[ahead, 0].all() and mask[behind, 0].all() and not mask[side, 0].any()
    assert not mask[:, 20:].any()  # beams above ~-14 deg clear the car


def test_columns_and_unknown_sensor():
    assert get_sensor("hdl64", columns=1024).columns == 1024
    with pytest.raises(UserError, match="unknown sensor"):
        get_sensor("hdl32")
    with pytest.raises(UserError, match="columns"):
        get_sensor("vlp16", columns=4)


@pytest.fixture(scope="module")
def vlp16_scan():
    sim = Simulator(SimConfig(sensor="vlp16", columns=360, frames=2, seed=5, distortion=False, traffic=False))
    return sim, sim.scan(1)


def test_points_lie_on_their_beams(vlp16_scan):
    """Every point's direction is exactly its ring's elevation and its column's azimuth (noise is along the beam)."""
    sim, scan = vlp16_scan
    r = np.linalg.norm(scan.points, axis=1)
    elev = np.degrees(np.arcsin(scan.points[:, 2] / r))
    assert np.allclose(elev, sim.sensor.elevations_deg[scan.ring], atol=1e-3)
    az = np.arctan2(scan.points[:, 1], scan.points[:, 0])
    expect = sim.sensor.column_azimuths()[scan.column]
    assert np.allclose(np.angle(np.exp(1j * (az - expect))), 0.0, atol=1e-4)
    assert scan.ring.dtype == np.uint16 and set(np.unique(scan.ring)) <= set(range(16))
    assert len(np.unique(scan.ring)) >= 12  # the upper beams partly see the sky
    assert r.min() >= sim.sensor.min_range and r.max() <= sim.sensor.max_range + 0.2


def test_time_is_monotonic_within_the_sweep(vlp16_scan):
    sim, scan = vlp16_scan
    assert np.all(np.diff(scan.time) >= 0)
    half = 0.5 * sim.sensor.period
    assert scan.time.min() >= -half - 1e-6 and scan.time.max() < half
    assert np.all(np.diff(scan.column) >= 0)
    # Within a firing (one column) points go up the rings.
    same = np.diff(scan.column) == 0
    assert np.all(np.diff(scan.ring.astype(int))[same] > 0)


def _angles(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = dirs.reshape(-1, 3)
    return np.degrees(np.arctan2(d[:, 1], d[:, 0])), np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))


@pytest.mark.parametrize("name,fov,rate", [("avia", (-35.2, 35.2, -38.6, 38.6), 240_000),
                                           ("mid360", (-180.0, 180.0, -7.0, 52.0), 200_000)])
def test_solid_state_field_of_view_and_point_rate(name, fov, rate):
    s = SENSORS[name]
    assert s.rate_hz == 10.0 and not s.repeats
    assert s.columns * s.rings * s.rate_hz == rate  # rays fired per second
    dirs = s.ray_directions(3)
    assert dirs.shape == (s.columns, s.rings, 3) and np.allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    az, el = _angles(dirs)
    assert az.min() >= fov[0] - 1e-6 and az.max() <= fov[1] + 1e-6
    assert el.min() >= fov[2] - 1e-6 and el.max() <= fov[3] + 1e-6
    # the pattern spans its field of view in one scan
    assert az.max() - az.min() > 0.9 * (fov[1] - fov[0]) and el.max() - el.min() > 0.9 * (fov[3] - fov[2])


@pytest.mark.parametrize("name", ["avia", "mid360"])
def test_solid_state_pattern_does_not_repeat_but_is_deterministic(name):
    s = SENSORS[name]
    assert np.array_equal(s.ray_directions(5), s.ray_directions(5))

    def cells(frame: int) -> set:
        az, el = _angles(s.ray_directions(frame))
        return set(zip(np.floor(az).astype(int), np.floor(el).astype(int)))

    one = cells(0)
    ten = set().union(*(cells(f) for f in range(10)))
    assert len(ten) > 1.15 * len(one)  # coverage grows with integration time: new directions each scan
    assert not np.allclose(s.ray_directions(0), s.ray_directions(1), atol=1e-3)
    spin = SENSORS["vlp16"]
    assert spin.repeats and np.array_equal(spin.ray_directions(0), spin.ray_directions(7))


@pytest.mark.parametrize("name", ["avia", "mid360"])
def test_solid_state_scan_points_lie_on_their_frame_rays(name):
    sim = Simulator(SimConfig(sensor=name, frames=3, seed=2, distortion=False, traffic=False))
    scans = [sim.scan(i) for i in (1, 2)]
    for i, scan in zip((1, 2), scans):
        dirs = sim.sensor.ray_directions(i)[scan.column, scan.ring]
        unit = scan.points / np.linalg.norm(scan.points, axis=1, keepdims=True)
        assert np.allclose(unit, dirs, atol=1e-4)
        half = 0.5 * sim.sensor.period
        assert np.all(np.diff(scan.time) >= 0) and scan.time.min() >= -half and scan.time.max() < half
        assert len(scan.points) > 3000
    assert np.array_equal(sim.scan(1).points, scans[0].points)  # same frame, same scan

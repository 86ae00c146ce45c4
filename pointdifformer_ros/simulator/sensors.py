"""LiDAR models: beam directions, firing times and the per-unit imperfections of real sensors.

Conventions (all sensors):
- Sensor frame REP-103: x forward, y left, z up.
- ``ring`` 0 is the lowest beam (laser); ring ids increase with elevation (velodyne_pointcloud convention).
- A scan has ``columns`` firings, evenly spaced over the period T = 1 / rate_hz; each fires every
  ring at once. The scan stamp is the mid-scan instant: per-point ``time`` lies in [-T/2, T/2).
- Spinning sensors (``pattern`` "spin"): the head spins clockwise seen from above and a sweep starts
  and ends facing backwards, so the beam faces forward (+x) exactly half-way through, as in KITTI.
  Every sweep repeats the same directions.
- Solid-state sensors with non-repetitive patterns (Livox-like): ``pattern`` "rosette" (two
  counter-rotating prisms, a forward-looking rosette, Avia-like) or "mid360" (360 deg azimuth with a
  fast vertical zig-zag, Mid-360-like). The lasers sit ``elevations_deg`` apart in elevation and
  trace the pattern together; its phase is the absolute time ``frame * T + time`` at incommensurate
  frequencies, so each frame covers new directions and the same frame index gives the same rays.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pointdifformer_ros.errors import UserError


@dataclass(frozen=True, eq=False)
class SensorModel:
    """Geometry and radiometry of one LiDAR.

    elevations_deg: (rings,) ascending beam elevations (pattern sensors: each laser's elevation offset
        within the pattern). columns: firings per scan (azimuth steps of a spinning sensor).
    pattern: "spin", "rosette" or "mid360" (see the module docstring). fov_deg: the pattern's
        (azimuth min, azimuth max, elevation min, elevation max); spinning sensors: unused.
    pattern_hz: the pattern's two frequencies (rosette: the prisms'; mid360: azimuth turns and vertical
        zig-zags per second).
    detect_range_m: range at which a 10 %-reflective target at normal incidence is detected with
        probability 1 - 1/e; weaker returns (dark, grazing, far) drop out smoothly.
    body: the ego vehicle below the sensor as a box (x_min, x_max, half_width, z_top, z_bottom) in the
        sensor frame; beams that hit it return nothing (KITTI shows no ego-car points).
    intensity_falloff_m: reported intensity ~ exp(-(r / falloff)^1.5), as KITTI reflectance fades with range.
    ring_dropout / ring_gain: per-beam fixed dropout probability and intensity gain (unit-to-unit
        variation of real lasers), drawn once per model from ``unit_seed``.
    """

    name: str
    elevations_deg: np.ndarray
    columns: int
    rate_hz: float = 10.0
    min_range: float = 1.0
    max_range: float = 120.0
    range_noise: float = 0.02
    mount_height: float = 1.73
    detect_range_m: float = 45.0
    base_dropout: float = 0.01
    weak_ring_fraction: float = 0.1
    unit_seed: int = 0
    body: tuple[float, float, float, float, float] | None = (-2.5, 2.0, 0.95, -0.35, -1.4)
    intensity_gain: float = 1.6
    intensity_falloff_m: float = 38.0
    pattern: str = "spin"
    fov_deg: tuple[float, float, float, float] = (-180.0, 180.0, -90.0, 90.0)
    pattern_hz: tuple[float, float] = (0.0, 0.0)
    ring_dropout: np.ndarray = field(init=False, repr=False)
    ring_gain: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        elev = np.asarray(self.elevations_deg, dtype=np.float64)
        if elev.ndim != 1 or len(elev) < 1 or np.any(np.diff(elev) <= 0):
            raise ValueError(f"{self.name}: elevations must be strictly ascending")
        if self.columns < 8:
            raise UserError(f"{self.name}: azimuth columns must be >= 8, got {self.columns}")
        if self.pattern not in PATTERNS:
            raise ValueError(f"{self.name}: pattern must be one of {PATTERNS}, got {self.pattern!r}")
        rng = np.random.default_rng([self.unit_seed, len(elev)])
        dropout = np.full(len(elev), self.base_dropout)
        weak = rng.random(len(elev)) < self.weak_ring_fraction
        dropout[weak] += rng.uniform(0.03, 0.15, weak.sum())
        object.__setattr__(self, "elevations_deg", elev)
        object.__setattr__(self, "ring_dropout", dropout)
        object.__setattr__(self, "ring_gain", rng.uniform(0.85, 1.15, len(elev)))

    @property
    def rings(self) -> int:
        return len(self.elevations_deg)

    @property
    def repeats(self) -> bool:
        """True when every scan fires the same directions (spinning sensors)."""
        return self.pattern == "spin"

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def with_columns(self, columns: int) -> "SensorModel":
        """The same sensor with another azimuth resolution."""
        return replace(self, columns=int(columns))

    def column_times(self) -> np.ndarray:
        """(columns,) firing time of each column relative to the stamp (mid-sweep), ascending."""
        return (np.arange(self.columns) / self.columns - 0.5) * self.period

    def column_azimuths(self) -> np.ndarray:
        """(columns,) azimuth [rad] of each column: pi at the sweep start, 0 at the stamp, clockwise."""
        return np.pi - 2.0 * np.pi * np.arange(self.columns) / self.columns

    def body_mask(self, frame: int = 0) -> np.ndarray:
        """(columns, rings) True for beams that hit the ego vehicle (slab test against ``body``)."""
        dirs = self.ray_directions(frame)
        if self.body is None:
            return np.zeros(dirs.shape[:2], bool)
        x0, x1, half, z_top, z_bot = self.body
        lo, hi = np.array([x0, -half, z_bot]), np.array([x1, half, z_top])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = lo / dirs, hi / dirs
        t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
        return (t_near <= t_far) & (t_far > 0)

    def ray_directions(self, frame: int = 0) -> np.ndarray:
        """(columns, rings, 3) unit beam directions in the sensor frame for scan ``frame``.

        Spinning sensors ignore ``frame``; pattern sensors trace it at absolute time frame * T + t.
        """
        if self.pattern == "spin":
            az = self.column_azimuths()[:, None]
            el = np.deg2rad(self.elevations_deg)[None, :]
        else:
            az, el = self._pattern_angles(frame * self.period + self.column_times())
        return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)

    def _pattern_angles(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth, elevation) [rad], each (columns, rings), of a pattern sensor at absolute times ``t``."""
        az_lo, az_hi, el_lo, el_hi = np.deg2rad(self.fov_deg)
        off = np.deg2rad(self.elevations_deg)[None, :]
        f1, f2 = self.pattern_hz
        t = t[:, None]
        if self.pattern == "rosette":
            # two counter-rotating prisms: the deflection is the mean of two opposite unit phasors, |p| <= 1
            phase1, phase2 = 2 * np.pi * f1 * t, -2 * np.pi * f2 * t
            u = 0.5 * (np.cos(phase1) + np.cos(phase2))
            v = 0.5 * (np.sin(phase1) + np.sin(phase2))
            az = 0.5 * (az_lo + az_hi) + 0.5 * (az_hi - az_lo) * u
            el_half = 0.5 * (el_hi - el_lo) - np.abs(off).max()
            return np.broadcast_arrays(az, 0.5 * (el_lo + el_hi) + el_half * v + off)
        # mid360: the head turns at f1, the lasers zig-zag (triangle wave) between the elevation limits at f2
        az = np.angle(np.exp(1j * (az_lo + (az_hi - az_lo) * np.mod(f1 * t, 1.0))))
        tri = 2.0 * np.abs(np.mod(f2 * t, 1.0) - 0.5)
        lo, hi = el_lo - off.min(), el_hi - off.max()
        return np.broadcast_arrays(az, lo + (hi - lo) * tri + off)


PATTERNS = ("spin", "rosette", "mid360")


def _hdl64_elevations() -> np.ndarray:
    # Two laser blocks as on the real HDL-64E: upper 32 beams ~1/3 deg apart, lower 32 ~1/2 deg apart.
    upper = np.linspace(-8.33, 2.0, 32)
    lower = np.linspace(-24.9, -8.87, 32)
    return np.concatenate([lower, upper])


def _alpha128_elevations() -> np.ndarray:
    # Velodyne Alpha Prime (VLS-128): +15 to -25 deg, 0.11 deg spacing around the horizon.
    low = np.linspace(-25.0, -5.33, 34, endpoint=True)
    mid = np.linspace(-5.11, 2.81, 73)
    high = np.linspace(3.4, 15.0, 21)
    return np.concatenate([low, mid, high])


SENSORS: dict[str, SensorModel] = {
    # KITTI's HDL-64E on its roof rack: the body box is fitted to where the real scans lose their
    # lowest lasers (ahead within ~20 deg, behind within ~30 deg).
    "hdl64": SensorModel("hdl64", _hdl64_elevations(), columns=2048, max_range=120.0, mount_height=1.73,
                         detect_range_m=40.0, unit_seed=64, body=(-2.4, 2.0, 0.9, -0.8, -1.6)),
    "alpha128": SensorModel("alpha128", _alpha128_elevations(), columns=1800, max_range=200.0, mount_height=2.1,
                            body=(-2.6, 2.1, 0.98, -0.55, -1.8),
                            detect_range_m=80.0, base_dropout=0.005, weak_ring_fraction=0.05, unit_seed=128),
    "os1-64": SensorModel("os1-64", np.linspace(-22.5, 22.5, 64), columns=1024, min_range=0.5, max_range=120.0,
                          mount_height=1.8, detect_range_m=40.0, base_dropout=0.005, weak_ring_fraction=0.03,
                          unit_seed=1),
    "vlp16": SensorModel("vlp16", np.linspace(-15.0, 15.0, 16), columns=1800, min_range=0.5, max_range=100.0,
                         mount_height=1.7, detect_range_m=35.0, base_dropout=0.005, weak_ring_fraction=0.0,
                         range_noise=0.03, unit_seed=16),
    # Livox Avia-like: 70.4 x 77.2 deg forward rosette, 6 lasers, 40 kHz firings (240k points/s), 10 Hz.
    "avia": SensorModel("avia", np.linspace(-2.5, 2.5, 6), columns=4000, pattern="rosette",
                        fov_deg=(-35.2, 35.2, -38.6, 38.6), pattern_hz=(97.3, 61.9), min_range=1.0,
                        max_range=190.0, mount_height=1.8, detect_range_m=80.0, base_dropout=0.005,
                        weak_ring_fraction=0.0, range_noise=0.02, unit_seed=6),
    # Livox Mid-360-like: 360 x 59 deg (-7..52 deg), 4 lasers, 50 kHz firings (200k points/s), 10 Hz.
    "mid360": SensorModel("mid360", np.linspace(-1.5, 1.5, 4), columns=5000, pattern="mid360",
                          fov_deg=(-180.0, 180.0, -7.0, 52.0), pattern_hz=(23.7, 1587.3), min_range=0.5,
                          max_range=70.0, mount_height=1.8, detect_range_m=40.0, base_dropout=0.005,
                          weak_ring_fraction=0.0, range_noise=0.02, unit_seed=360),
}


def get_sensor(name: str, columns: int | None = None) -> SensorModel:
    """The named sensor model, optionally with another number of azimuth columns."""
    try:
        sensor = SENSORS[name]
    except KeyError:
        raise UserError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}") from None
    return sensor if columns is None else sensor.with_columns(columns)

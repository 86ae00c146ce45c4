"""Scenes: the ego's lane stays clear, presets differ the way they promise, traffic moves."""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros.simulator.meshes import BUILDING, GROUND, VEGETATION
from pointdifformer_ros.simulator.presets import PRESETS
from pointdifformer_ros.simulator.simulate import RAIN_LABEL, SimConfig, Simulator

SMALL = dict(sensor="vlp16", columns=360, frames=20, seed=2)


@pytest.fixture(scope="module", params=sorted(PRESETS))
def sim(request):
    return Simulator(SimConfig(preset=request.param, **SMALL))


def test_nothing_stands_in_the_ego_lane(sim):
    """Every static face near the ego's path is either ground or overhead (crowns, tunnel roof, gantries)."""
    mesh = sim.scene.static
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    proj = sim.road.project(centroid[:, :2])
    ego_d = -sim.preset.lane_offset
    lane = (np.abs(proj.d - ego_d) < 1.4) & (proj.s > 1.0) & (proj.s < sim.road.length - 1.0)
    above = centroid[:, 2] - sim.scene.ground.height(centroid[:, :2], proj)
    blocking = lane & (mesh.label != GROUND) & (above < 3.2)
    assert not blocking.any(), f"{blocking.sum()} faces in the ego lane"


def test_moving_cars_never_touch_the_ego(sim):
    poses = sim.poses()
    for stamp, ego in zip(sim.stamps, poses):
        cars = sim.scene.actor_poses(stamp)
        if len(cars):
            assert np.min(np.linalg.norm(cars[:, :2, 3] - ego[:2, 3], axis=1)) > 2.2


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_traffic_moves(preset):
    sim = Simulator(SimConfig(preset=preset, **{**SMALL, "seed": 1}))  # seed 1 draws moving cars in every preset
    assert sim.scene.actors, f"no traffic drawn for {preset}"
    a, b = sim.scene.actor_poses(0.0), sim.scene.actor_poses(1.0)
    moved = np.linalg.norm(a[:, :2, 3] - b[:, :2, 3], axis=1)
    assert np.any(moved > 3.0)
    assert np.all((moved > 3.0) | (moved == 0.0))  # clipped at the road's ends


def test_scans_have_no_returns_from_inside_the_vehicle(sim):
    scan = sim.scan(10)
    r = np.linalg.norm(scan.points, axis=1)
    assert len(scan.points) > 1000
    assert np.percentile(r, 1) > 1.0


def _label_fraction(sim, label):
    scans = [sim.scan(i) for i in (0, 10)]
    return np.mean([np.mean(s.label == label) for s in scans])


def test_presets_have_their_character():
    urban = Simulator(SimConfig(preset="urban", **SMALL))
    corridor = Simulator(SimConfig(preset="corridor", **SMALL))
    highway = Simulator(SimConfig(preset="highway", **SMALL))
    assert _label_fraction(corridor, BUILDING) > 0.3 > _label_fraction(highway, BUILDING)
    assert _label_fraction(urban, VEGETATION) > 0.01
    speed = lambda s: np.linalg.norm(s.poses()[-1, :3, 3] - s.poses()[0, :3, 3]) / (s.stamps[-1] - s.stamps[0])  # noqa
    assert speed(highway) > 13.0 > speed(urban)


def test_rain_adds_near_returns_and_drops_far_ones():
    dry = Simulator(SimConfig(preset="urban", **SMALL)).scan(5)
    wet = Simulator(SimConfig(preset="rain", **SMALL)).scan(5)
    rain = wet.label == RAIN_LABEL
    assert rain.sum() > 20
    r = np.linalg.norm(wet.points[rain], axis=1)
    assert np.median(r) < 8.0 and np.all(wet.intensity[rain] <= 0.06)
    assert not wet.dynamic[rain].any()
    assert np.mean(np.linalg.norm(wet.points, axis=1) > 30) < np.mean(np.linalg.norm(dry.points, axis=1) > 30)

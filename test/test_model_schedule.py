"""model_schedule: on demand the model stays off the critical path of ordinary scans and gives their
poses as on every scan; a knock, a gap or a chain's second scan asks for it; the settings are checked."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import invert, make_pose, transform_points
from pointdifformer_ros.model.runtime import load_registrar
from pointdifformer_ros.odometry.config import PipelineConfig
from pointdifformer_ros.odometry.pipeline import OdometryPipeline
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

KNOCK = make_pose(Rotation.from_euler("z", 20.0, degrees=True).as_matrix(), [2.0, -1.5, 0.0])


@pytest.fixture(scope="module")
def urban():
    return list(simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=10, seed=4242, traffic=False)))


def _run(schedule: str, frames, knocked: int | None = None, **settings):
    """(results, pipeline stats, true relative motions, per scan whether KISS-ICP's step ran from the
    prediction) over ``frames``, scan ``knocked`` seen from KNOCK."""
    registrar = load_registrar(load=False)
    pipeline = OdometryPipeline(registrar, PipelineConfig(preprocess=registrar.preprocess, model_schedule=schedule,
                                                          **settings))
    fine, stepped = pipeline.refiner.fine, []

    def spy(scan, start):
        if start.candidate == "velocity" and start.fit == 0.0:  # the step from the prediction itself
            stepped[-1] = True
        return fine(scan, start)

    pipeline.refiner.fine = spy
    results, truths = [], []
    try:
        for i, f in enumerate(frames):
            pose, points = f.pose, f.points
            if i == knocked:
                pose, points = pose @ KNOCK, transform_points(invert(KNOCK), f.points)
            truths.append(None if i == 0 else invert(previous) @ pose)
            previous = pose
            stepped.append(False)
            results.append(pipeline.process(f.stamp, points, f.time))
    finally:
        pipeline.close()
    return results, pipeline.stats, truths, stepped


def _error(relative, truth) -> tuple[float, float]:
    e = invert(truth) @ relative
    return float(np.linalg.norm(e[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1))))


def test_on_demand_the_model_sees_only_the_second_pair_of_ordinary_scans_and_the_poses_are_every_scans(urban):
    on_demand, demand_stats, _, stepped = _run("on_demand", urban)
    every, every_stats, _, _ = _run("every_scan", urban)
    assert all(stepped[1:])  # KISS-ICP's step on every scan after the first
    assert demand_stats.model_pairs == 1 and every_stats.model_pairs == len(urban) - 1
    assert [r.candidate for r in on_demand[2:]] == ["velocity"] * (len(urban) - 2)
    assert all(r.model_relative is None for r in on_demand[2:]) and "model_wait" not in on_demand[-1].timings_ms
    assert all(r.model_relative is not None for r in every[1:])
    np.testing.assert_allclose(np.array([r.pose for r in on_demand]), np.array([r.pose for r in every]), atol=1e-9)


def test_a_knocked_scan_asks_the_model_and_keeps_the_pair(urban):
    results, stats, truths, stepped = _run("on_demand", urban, knocked=6)
    asked = [i for i, r in enumerate(results) if "model_wait" in r.timings_ms]
    assert asked[0] == 1 and 6 in asked and 7 in asked  # the knocked pair and the one back out of it
    assert not stepped[6] and stepped[5]  # the knocked prediction fits too poorly for KISS-ICP's step
    for i in (6, 7):
        translation, rotation = _error(results[i].relative, truths[i])
        assert translation < 0.3 and rotation < 1.0, (i, translation, rotation)
    assert stats.map_restarts == 0


def test_without_the_prediction_check_kiss_icps_step_runs_from_the_knocked_prediction(urban):
    """velocity_step_fit 0: KISS-ICP's step runs from the knocked prediction (and fails its checks, so the
    model is still asked); with the default it is skipped, the prediction's own fit being under 0.25."""
    _, _, _, checked = _run("on_demand", urban, knocked=6)
    unchecked, _, truths, stepped = _run("on_demand", urban, knocked=6, velocity_step_fit=0.0)
    assert stepped[6] and not checked[6]
    assert "model_wait" in unchecked[6].timings_ms
    assert _error(unchecked[6].relative, truths[6])[0] < 0.3


@pytest.mark.parametrize("settings, message", [({"model_schedule": "sometimes"}, "model_schedule must be one of"),
                                               ({"velocity_step_fit": 1.5}, "velocity_step_fit must be in [0, 1]"),
                                               ({"velocity_step_fit": float("nan")}, "velocity_step_fit must be in")])
def test_schedule_settings_are_checked(settings, message):
    with pytest.raises(UserError, match=message.replace("[", r"\[").replace("]", r"\]")):
        PipelineConfig(**settings)

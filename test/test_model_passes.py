"""Model passes: each further pass registers the current scan moved by the estimate so far."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import invert, make_pose
from pointdifformer_ros.odometry.pipeline import PipelineConfig
from pointdifformer_ros.registration import Registration, register_passes
from pointdifformer_ros.training.validation import iterate_passes

TRUE = make_pose(Rotation.from_euler("z", 40.0, degrees=True).as_matrix(), np.array([6.0, -2.0, 0.3]))


def half_way(src: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Half of the rigid motion taking src onto ref (known correspondences): a registrar that
    always answers half of what is left, as a model that shrinks large motions."""
    sc, rc = src.mean(0), ref.mean(0)
    u, _, vt = np.linalg.svd((src - sc).T @ (ref - rc))
    r = (u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt).T
    full = make_pose(r, rc - r @ sc)
    rot = Rotation.from_matrix(full[:3, :3]).as_rotvec()
    half = make_pose(Rotation.from_rotvec(0.5 * rot).as_matrix(), np.zeros(3))
    # the half pose moves the centroid half way to where the full motion puts it
    half[:3, 3] = 0.5 * (full[:3, :3] @ sc + full[:3, 3]) + 0.5 * sc - half[:3, :3] @ sc
    return half


class HalfWayRegistrar:
    num_points = None

    def __init__(self):
        self.encoded = 0

    def encode(self, points: np.ndarray) -> np.ndarray:
        self.encoded += 1
        return np.asarray(points, dtype=np.float64)

    def register(self, previous: np.ndarray, current: np.ndarray) -> Registration:
        pose = half_way(current, previous)
        return Registration(pose[:3, :3], pose[:3, 3], 0.5, True)


@pytest.fixture()
def scans() -> tuple[np.ndarray, np.ndarray]:
    ref = np.random.default_rng(3).uniform(-20, 20, (200, 3))
    src = (ref - TRUE[:3, 3]) @ TRUE[:3, :3]  # ref = R src + t
    return src, ref


def _error(pose: np.ndarray) -> tuple[float, float]:
    delta = invert(TRUE) @ pose
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(Rotation.from_matrix(delta[:3, :3]).magnitude()))


def test_each_pass_composes_the_correction_onto_the_estimate(scans):
    src, ref = scans
    registrar = HalfWayRegistrar()
    errors = []
    for passes in (1, 2, 4, 8):
        reg = register_passes(registrar, registrar.encode(ref), registrar.encode(src), src.astype(np.float32), passes)
        errors.append(_error(make_pose(reg.rotation, reg.translation)))
    # half of what is left, each pass: the rotation error halves exactly, the estimate converges
    rot = [e[1] for e in errors]
    np.testing.assert_allclose(rot, [20.0, 10.0, 2.5, 40.0 / 256], rtol=1e-3)
    assert errors[-1][0] < 0.05 < errors[0][0]
    assert registrar.encoded == 2 * 4 + (0 + 1 + 3 + 7)  # two per call here, one more per further pass


def test_a_pass_that_fails_keeps_the_estimate_so_far(scans):
    src, ref = scans

    class FailsSecond(HalfWayRegistrar):
        calls = 0

        def register(self, previous, current):
            self.calls += 1
            return super().register(previous, current) if self.calls == 1 else Registration(np.eye(3), np.zeros(3), 0.0, False)

    registrar = FailsSecond()
    one = register_passes(HalfWayRegistrar(), ref, src, src, 1)
    three = register_passes(registrar, ref, src, src, 3)
    assert three.valid and registrar.calls == 2
    np.testing.assert_allclose(three.translation, one.translation)


def test_validation_passes_match_the_pipeline_passes(scans):
    """training.validation.iterate_passes (batched, torch) composes like registration.register_passes."""
    src, ref = scans

    class HalfWayModel:
        """PointDifformer's encode/register interface (the encoding: the points themselves)."""

        def encode(self, points, _hks):
            return points

        def register(self, s, _s_encoded, r, _r_encoded):
            poses = [half_way(a.double().numpy(), b.double().numpy()) for a, b in zip(s, r)]
            rot = torch.tensor(np.array([p[:3, :3] for p in poses]))
            return {"rotation": rot, "translation": torch.tensor(np.array([p[:3, 3] for p in poses])),
                    "valid": torch.tensor([True] * len(poses))}

    model = HalfWayModel()

    batch = {"src_points": torch.tensor(src)[None], "ref_points": torch.tensor(ref)[None],
             "src_hks": torch.zeros(1, 200, 4), "ref_hks": torch.zeros(1, 200, 4)}
    first = model.register(batch["src_points"], None, batch["ref_points"], None)
    rotation, translation = iterate_passes(model, batch, first, 4)
    reg = register_passes(HalfWayRegistrar(), ref, src, src, 4)
    np.testing.assert_allclose(rotation[0].numpy(), reg.rotation, atol=1e-9)
    np.testing.assert_allclose(translation[0].numpy(), reg.translation, atol=1e-9)


@pytest.mark.parametrize("passes", [0, 11, 2.0, True])
def test_model_passes_must_be_an_integer_in_range(passes):
    with pytest.raises(UserError, match="model_passes"):
        PipelineConfig(model_passes=passes)

"""The registers-or-guesses checks tell a registration from a motion regressor (no model needed)."""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros.model.diagnostics import main, reversal_loop_cm, shift_response
from pointdifformer_ros.registration import Registration


class CentroidRegistrar:
    """Registers by centroids: shift-equivariant and consistent both ways, like a real registration."""

    num_points = 64

    def encode(self, points):
        return np.asarray(points, dtype=np.float64)

    def register(self, previous, current):
        return Registration(np.eye(3), previous.mean(axis=0) - current.mean(axis=0), 1.0, True)


class ForwardGuess(CentroidRegistrar):
    """'About 1 m forward', whatever the scans: the failure the checks exist for."""

    def register(self, previous, current):
        return Registration(np.eye(3), np.array([1.0, 0.0, 0.0]), 1.0, True)


@pytest.fixture
def scans():
    rng = np.random.default_rng(0)
    world = rng.uniform(-20, 20, (400, 3))
    return [(world - [0.8 * k, 0.0, 0.0]).astype(np.float32) for k in range(4)]


def test_a_registration_responds_to_shifts_and_closes_the_loop(scans):
    assert shift_response(CentroidRegistrar(), scans) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(reversal_loop_cm(CentroidRegistrar(), scans), 0.0, atol=1e-3)


def test_a_motion_guess_ignores_shifts_and_breaks_the_loop(scans):
    assert shift_response(ForwardGuess(), scans) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(reversal_loop_cm(ForwardGuess(), scans), 200.0)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("diagnostics: error:")

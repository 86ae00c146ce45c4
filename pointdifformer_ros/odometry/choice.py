"""Which refined guess the pipeline keeps: the best fit (the motion prior wins a tie), whether the
velocity and model guesses agree (no recovery needed), and mirror solutions of symmetric scenes."""
from __future__ import annotations

import numpy as np

from pointdifformer_ros.odometry.refinement import Alignment, RefinementConfig


def yaw_deg(relative: np.ndarray) -> float:
    """The yaw (degrees) of a relative pose."""
    return float(np.degrees(np.arctan2(relative[1, 0], relative[0, 0])))


def yaw_apart(a: np.ndarray, b: np.ndarray) -> float:
    """How far (degrees, 0-180) the yaws of two relative poses lie apart."""
    return abs((yaw_deg(a) - yaw_deg(b) + 180.0) % 360.0 - 180.0)


def mirror_twin(alignments: list[Alignment], best: Alignment, ambiguity: float) -> Alignment | None:
    """An alignment that fits about as well as ``best`` (within ``ambiguity``) but is turned more
    than 90 deg of yaw from it: the mirror solution of a nearly symmetric scene, or None."""
    for other in alignments:
        if other.fit >= best.fit - ambiguity and yaw_apart(other.relative, best.relative) > 90.0:
            return other
    return None


def guesses_agree(alignments: list[Alignment], best: Alignment, config: RefinementConfig) -> bool:
    """Whether the velocity guess and the model's guess, refined, lie in one basin and ``best`` fits
    (>= min_fit): two guesses, one with no motion prior, found the same pose, so the yaw hypotheses are
    not needed. A long gap lowers a right fit (live, 0.8 s at 5 m/s: 0.36 for a pose 0.12 m off); the
    recovery (then 2-3 s) made the next gap longer still."""
    if best.fit < config.min_fit:
        return False
    # the coarse results (KISS-ICP's step, listed first under "velocity", is overwritten)
    refined = {a.candidate: a.relative for a in alignments if a.candidate in ("velocity", "model")}
    return len(refined) == 2 and config.same_basin(refined["velocity"], refined["model"])


def guesses_turn_alike(alignments: list[Alignment], degrees: float) -> bool:
    """Whether the velocity and the model guesses, refined, turn alike (their yaws within ``degrees``): a
    knock turns at least one of them away, so where they turn alike only their translation is in doubt
    (a gap: walls sliding along walls), which the recovery's shifted starts search, not its yaw hypotheses."""
    refined = {a.candidate: a.relative for a in alignments if a.candidate in ("velocity", "model")}
    if len(refined) < 2:
        return False
    return yaw_apart(refined["velocity"], refined["model"]) < degrees


def best_alignment(alignments: list[Alignment], config: RefinementConfig) -> Alignment:
    """The best-fitting alignment; the first (the velocity guess, when run) wins a tie (within
    ``config.tie``): where the data cannot tell candidates apart (a corridor), the motion prior is the
    better bet. A tie does not take the pick under ``config.min_fit`` when the top fits over it: a
    velocity guess at 0.299 beside a model guess at 0.311 would rebuild the map though a guess passed."""
    top, tie, gate = max(a.fit for a in alignments), config.tie, config.min_fit
    floor = top - tie if top < gate else max(top - tie, gate)
    return next(a for a in alignments if a.fit >= floor)

"""The pipeline's settings (the node's parameters and replay's flags mirror them), checked on creation."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.odometry.refinement import RefinementConfig
from pointdifformer_ros.preprocess import PreprocessConfig

MAX_SAMPLINGS = 16
MAX_PASSES = 10
REFINEMENTS = ("map", "none")
INITIAL_GUESSES = ("auto", "model", "velocity")
MODEL_SCHEDULES = ("on_demand", "every_scan")
DEFAULT_RECOVERY_YAWS = (30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 180.0)
DEFAULT_RECOVERY_FIT = 0.4
DEFAULT_RECOVERY_MAX_GAP = 1.5
DEFAULT_RECOVERY_SHIFT_M = 2.0
MAX_RECOVERY_SHIFT_M = 10.0
DEFAULT_VELOCITY_STEP_GAP = 0.45
DEFAULT_VELOCITY_STEP_FIT = 0.25
MAX_GAP = 60.0  # s: the largest time setting accepted (recovery_max_gap, recovery_time_limit, velocity_step_gap)
# the node's recovery_time_limit (s): with one coarse step in flight, the model's hypothesis in hand and the
# fine step after it, a scan takes at most ~0.8 s more, so the next gap stays under max_time_gap (3 s)
LIVE_RECOVERY_TIME_LIMIT = 1.5


@dataclass
class PipelineConfig:
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    seed: int = 0  # sampling seed, the same for every scan: same scan, same samples
    samplings: int = 1  # independent samplings per scan whose registrations are averaged
    max_time_gap: float = 3.0  # seconds; a forward gap up to this is bridged, a larger one resets (<= 0: never)
    reset_on_backwards: bool = True  # a stamp going backwards resets the chain (else the scan is skipped)
    refinement: str = "map"  # map: the model's proposal refined against a local map; none: the model alone
    initial_guess: str = "auto"  # auto: model and constant velocity, best fit wins; or only one of them
    # on_demand: the model registers a pair only when KISS-ICP's velocity step fails its checks (no velocity,
    # a long gap, a fit under min_fit, a step outside the prediction's basin), off the critical path
    # otherwise; every_scan: every pair, the main path waiting for it (the model's own row in replay)
    model_schedule: str = "on_demand"
    # the model process encodes each new scan while idle, so that a pair it is asked for is answered sooner.
    # Off by default: on a 2-core CPU the encodings beside the refinement made the demo's scans 12-15 % slower
    # (docs/measurements.md, Where the time goes); for a model on a GPU or a CPU with cores to spare
    model_encode_ahead: bool = False
    refine: RefinementConfig = field(default_factory=RefinementConfig)
    # over a longer gap (s) since the last accepted scan, once a velocity is known, the velocity guess goes
    # coarse to fine like the others instead of straight into KISS-ICP's step (0: never). Live at a turn that
    # step ran 0.5-1.3 s from the poor prediction and landed in wrong minima where scan-to-scan GICP from it
    # took 0.04-0.15 s and was right, and its slowness opened the next, longer gap (docs/measurements.md, Live).
    # 0.25 s made the held-out drive's --drop-frames 10 row worse (4.99 against 4.65 cm); 0.45 did not (4.59)
    velocity_step_gap: float = DEFAULT_VELOCITY_STEP_GAP
    # likewise where the prediction itself fits the last scan below this (the fit score; 0: never): a knock,
    # or a velocity a knock made wrong. From such a prediction KISS-ICP's step ran 70-1100 ms a scan and
    # landed wrong on half of them (held-out drive with knocks); right predictions fit 0.35-0.7 (the demo,
    # the corridor: 5th percentile 0.6)
    velocity_step_fit: float = DEFAULT_VELOCITY_STEP_FIT
    recovery_yaws_deg: tuple[float, ...] = DEFAULT_RECOVERY_YAWS  # tried when the primary guesses fit poorly
    # the yaw hypotheses run when the best primary guess fits below this (0: never). Above min_fit on
    # purpose: a wrong local minimum can fit just over it, where right alignments of the simulated
    # tuning drives (docs/design.md, Recovery) fit 0.40 or more and wrong ones at most 0.25
    recovery_fit: float = DEFAULT_RECOVERY_FIT
    # and only over a gap up to this (s; 0: any gap). A recovery cost 2-3 s on a 2-core CPU (the yaws first,
    # full clouds), so live it opened a gap that long, over which a right pose fits poorly too, and the next
    # recovery the next (a turn: gaps of 1.0, 2.4, 2.5, 2.0 s, four map restarts, 73 m off). Above every gap where a recovery helped
    # (knocks with --drop-frames 10: 0 of 38 off with it or without; 0.6 s failed 3; docs/design.md, Recovery)
    recovery_max_gap: float = DEFAULT_RECOVERY_MAX_GAP
    # then, still below recovery_fit, coarse again from the best moved this far along +-x and +-y (m; 0:
    # not): starts 2.5-5 m off land in a wrong minimum. On four simulated tuning drives (scripts/shift_search.py,
    # docs/design.md, Recovery) 2 m mended 246 of 253 such pairs, 1.5 m 234, 0.5 m 89, 3 m 246; none broke a right one
    recovery_shift_m: float = DEFAULT_RECOVERY_SHIFT_M
    # wall time (s) from a scan's arrival after which its recovery tries no further hypothesis and no shifted
    # start (0: no limit, the same poses on any host). For a live node: a recovery blocks the stream, and a
    # scan that takes over max_time_gap resets the chain (docs/measurements.md, Live); with a limit, poses depend
    # on the host's speed
    recovery_time_limit: float = 0.0
    # translation condition number above which the geometry counts as degenerate: replay medians
    # (metrics.json condition_median) 8.9 on real KITTI, 93.5 on the simulated highway, 166 in the corridor
    degenerate_condition: float = 150.0
    # above this (weakly constrained geometry) scan-to-scan GICP's step is tried beside KISS-ICP's:
    # replay medians 9 in streets, 94 on the simulated highway (25 -> 6 cm RMSE), 177 in the corridor
    slide_condition: float = 30.0
    # the model in its own process, on another core beside the refinement (refinement map, a model file);
    # false: one after the other in this process
    model_process: bool = True
    model_threads: int = 1  # torch threads of the model process for sampling and encoding (beside the refinement)
    # torch threads of the model process for the registration and recovery, fixed for a run (the count moves
    # torch's results in the last bit: it must not follow timing); 0: auto (worker.register_threads;
    # docs/measurements.md, Speed)
    model_register_threads: int = 0
    # passes of the model per pair: each further one registers the current scan moved by the estimate so
    # far (train_global.yaml's held-out pairs within 1 m / 5 deg: 29.6 % with 1 pass, 44.8 % with 5)
    model_passes: int = 1

    def __post_init__(self) -> None:
        if not 1 <= self.samplings <= MAX_SAMPLINGS:
            raise UserError(f"samplings must be in [1, {MAX_SAMPLINGS}], got {self.samplings}")
        if self.refinement not in REFINEMENTS:
            raise UserError(f"refinement must be one of {', '.join(REFINEMENTS)}, got {self.refinement!r}")
        if self.initial_guess not in INITIAL_GUESSES:
            raise UserError(f"initial_guess must be one of {', '.join(INITIAL_GUESSES)}, got {self.initial_guess!r}")
        if self.model_schedule not in MODEL_SCHEDULES:
            raise UserError(f"model_schedule must be one of {', '.join(MODEL_SCHEDULES)}, got {self.model_schedule!r}")
        if self.refinement == "none" and self.initial_guess == "velocity":
            raise UserError("initial_guess velocity needs refinement map (without it there is no estimate)")
        _check_count("model_threads", self.model_threads)
        _check_count("model_register_threads (0: auto)", self.model_register_threads, minimum=0)
        _check_count("model_passes", self.model_passes, MAX_PASSES)
        if not all(np.isfinite(self.recovery_yaws_deg)) or any(abs(y) > 180 for y in self.recovery_yaws_deg):
            raise UserError(f"recovery_yaws_deg must be finite degrees in [-180, 180], "
                            f"got {list(self.recovery_yaws_deg)}")
        if not 0.0 <= self.velocity_step_fit <= 1.0:  # also rejects NaN
            raise UserError(f"velocity_step_fit must be in [0, 1] (0: never), got {self.velocity_step_fit}")
        if not 0.0 <= self.recovery_fit <= 1.0:  # also rejects NaN
            raise UserError(f"recovery_fit must be in [0, 1] (0: no recovery), got {self.recovery_fit}")
        for name, zero in (("recovery_max_gap", "any gap"), ("velocity_step_gap", "never"),
                           ("recovery_time_limit", "no limit")):
            value = getattr(self, name)
            if not 0.0 <= value <= MAX_GAP:  # also rejects NaN
                raise UserError(f"{name} must be in [0, {MAX_GAP:g}] s (0: {zero}), got {value}")
        if not 0.0 <= self.recovery_shift_m <= MAX_RECOVERY_SHIFT_M:
            raise UserError(f"recovery_shift_m must be in [0, {MAX_RECOVERY_SHIFT_M:g}] m (0: no shifted starts), "
                            f"got {self.recovery_shift_m}")

    @property
    def uses_model(self) -> bool:
        return self.refinement == "none" or self.initial_guess != "velocity"


def _check_count(name: str, value: object, maximum: int | None = None, minimum: int = 1) -> None:
    """A one-line UserError unless value is an integer >= minimum (and <= maximum)."""
    out_of_range = value < minimum or (maximum is not None and value > maximum) if isinstance(value, int) else True
    if isinstance(value, bool) or out_of_range:
        bounds = f"in [{minimum}, {maximum}]" if maximum is not None else f">= {minimum}"
        raise UserError(f"{name} must be an integer {bounds}, got {value!r}")

"""PointDifformer hyper-parameters: one JSON-serialisable dataclass.

Defaults follow the paper's "Experimental Details" (K = 20, d = 256, 2d = 512, 4 heads x 128,
EdgeConv widths [6,16] [16,16] [16,32] [32,64] [128,3] / [6,64] [64,64] [64,128] [128,256] [512,256] /
[256,256] [768,256]). Values the paper does not give (HKS scales, ODE horizons, FFN width, coordinate
scale, ...) are chosen here and documented at the field.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from pointdifformer_ros.errors import UserError

FIXED_STEP_METHODS = ("euler", "midpoint", "rk4")
ADAPTIVE_METHODS = ("dopri5", "bosh3", "adaptive_heun", "dopri8")


@dataclass
class ODEConfig:
    """How one graph neural PDE dZ/dt = f(Z) is integrated from t = 0 to t = T (torchdiffeq).

    Fixed-step methods keep the computation graph static, which export requires; adaptive ones
    (dopri5, ...) are allowed for eager training/evaluation only.
    """

    method: str = "rk4"
    T: float = 1.0
    step_size: float = 1.0
    rtol: float = 1e-3  # adaptive methods only
    atol: float = 1e-4  # adaptive methods only

    def validate(self, name: str) -> None:
        if self.method not in FIXED_STEP_METHODS + ADAPTIVE_METHODS:
            raise UserError(f"model config {name}.method: unknown ODE solver {self.method!r} "
                            f"(fixed-step: {', '.join(FIXED_STEP_METHODS)}; adaptive: {', '.join(ADAPTIVE_METHODS)})")
        if not self.T > 0 or not self.step_size > 0:
            raise UserError(f"model config {name}: T and step_size must be > 0 (got T={self.T}, step_size={self.step_size})")

    @property
    def fixed_step(self) -> bool:
        return self.method in FIXED_STEP_METHODS


@dataclass
class HKSConfig:
    """Heat kernel signature h(x, t) = sum_i exp(-lambda_i t) phi_i(x)^2 of a scan (see model/hks.py).

    Operator: symmetric normalised Laplacian of a kNN graph with self-tuning Gaussian weights
    exp(-d_ij^2 / (s_i s_j)), s_i the distance to the i-th point's knn-th neighbour (density adaptive,
    scale free). Times: ``num_times`` values log-spaced over [4 ln10 / lambda_m, 4 ln10 / lambda_1]
    (Sun et al. 2009; lambda_1 the smallest non-zero eigenvalue), so the dropped terms i > m weigh
    < 1e-4 and the truncated sum matches the full-spectrum HKS. Each column is divided by its mean over
    the scan (heat-trace normalisation), so values are O(1) and independent of N.
    """

    num_eigenpairs: int = 16  # m smallest eigenpairs kept in the sum
    num_times: int = 16  # S: HKS channels
    knn: int = 10  # neighbours of the Laplacian graph
    # "shift_invert": Lanczos on (L + 1e-3 I)^-1 (default, fast); "eigsh": Lanczos for the smallest
    # magnitude eigenvalues of L (reference); "dense": full eigendecomposition.
    method: str = "shift_invert"
    tol: float = 1e-6  # Lanczos convergence tolerance

    def validate(self) -> None:
        if self.method not in ("shift_invert", "eigsh", "dense"):
            raise UserError(f"model config hks.method: unknown {self.method!r} (shift_invert, eigsh, dense)")
        if self.num_eigenpairs < 2 or self.num_times < 1 or self.knn < 2:
            raise UserError("model config hks: need num_eigenpairs >= 2, num_times >= 1, knn >= 2")
        if not self.tol > 0:
            raise UserError(f"model config hks.tol must be > 0 (got {self.tol})")


@dataclass
class ModelConfig:
    """Everything that defines a PointDifformer network (saved in checkpoints and artifacts)."""

    num_points: int = 1024  # N the exported artifact is specialised to (eager code accepts any N)
    k: int = 20  # K of every kNN graph
    # Metric LiDAR coordinates are multiplied by this before the networks see them (20 m -> 1), a pure
    # reparametrisation; correspondences and the SVD use the original metric points.
    input_scale: float = 0.05
    # Point-Diffusion Net. 3D points refinement f_GNN_P: EdgeConv widths, then concat -> 3.
    point_dims: tuple[int, ...] = (16, 16, 32, 64)
    # F_GNN_G (DGCNN) widths; concat -> feature_dim.
    dgcnn_dims: tuple[int, ...] = (64, 64, 128, 256)
    feature_dim: int = 256  # d
    # True: DGCNN rebuilds its kNN graph in feature space before every layer (DGCNN's "dynamic" graph).
    # False (default): one kNN graph of the refined points Z_p(T_p) serves all DGCNN layers; it saves
    # three N x N kNN searches (~25 ms CPU per scan at N = 1024), which the odometry budget needs.
    dynamic_graph: bool = False
    leaky_slope: float = 0.2
    # Solvers (the paper names none): explicit midpoint (2nd order, 2 field evaluations) for the cheap
    # 3-d point and 16-d HKS flows; one Euler step for the 256-d feature flow, whose field evaluation
    # costs as much as the rest of the backbone. All fixed-step, so export sees a static graph.
    ode_points: ODEConfig = field(default_factory=lambda: ODEConfig("midpoint", 1.0, 1.0))
    ode_features: ODEConfig = field(default_factory=lambda: ODEConfig("euler", 1.0, 1.0))
    ode_hks: ODEConfig = field(default_factory=lambda: ODEConfig("midpoint", 1.0, 1.0))
    hks: HKSConfig = field(default_factory=HKSConfig)
    hks_hidden: int = 32  # width of the EdgeConv layers of the HKS graph-PDE filter
    hks_embed_dim: int = 64  # FC output after the HKS filter
    hks_head_dim: int = 32  # d_H per head of the additive HKS attention term
    # Self-cross attention.
    d_model: int = 512  # 2d
    heads: int = 4
    ffn_hidden: int = 512
    # Correspondences and SVD.
    topk_ratio: float = 0.75  # K' / N
    weight_hidden: int = 64  # MLP predicting the per-correspondence SVD weights
    svd_rank_tol: float = 1e-5  # sigma_2 / sigma_1 below this -> degenerate (collinear / identical)
    quality_scale: float = 0.2  # metres; residual at which a correspondence counts ~37 % as inlier

    def __post_init__(self) -> None:
        # from JSON, tuples arrive as lists and nested configs as dicts
        self.point_dims = tuple(int(v) for v in self.point_dims)
        self.dgcnn_dims = tuple(int(v) for v in self.dgcnn_dims)
        for name in ("ode_points", "ode_features", "ode_hks"):
            value = getattr(self, name)
            if isinstance(value, dict):
                setattr(self, name, _from_dict(ODEConfig, value, f"model config {name}"))
        if isinstance(self.hks, dict):
            self.hks = _from_dict(HKSConfig, self.hks, "model config hks")
        self.validate()

    def validate(self) -> None:
        if self.num_points < 16 or self.k < 2 or self.k > self.num_points:
            raise UserError(f"model config: need num_points >= 16 and 2 <= k <= num_points (got {self.num_points}, {self.k})")
        if self.d_model != 2 * self.feature_dim:
            raise UserError(f"model config: d_model ({self.d_model}) must be 2 * feature_dim ({self.feature_dim})")
        if self.d_model % self.heads:
            raise UserError(f"model config: d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        if not 0 < self.topk_ratio <= 1:
            raise UserError(f"model config: topk_ratio must be in (0, 1] (got {self.topk_ratio})")
        if not self.point_dims or not self.dgcnn_dims:
            raise UserError("model config: point_dims and dgcnn_dims must not be empty")
        if not self.input_scale > 0 or not self.quality_scale > 0:
            raise UserError("model config: input_scale and quality_scale must be > 0")
        for name in ("ode_points", "ode_features", "ode_hks"):
            getattr(self, name).validate(name)
        self.hks.validate()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Inverse of ``dataclasses.asdict``; unknown keys are an error (a typo must not pass silently)."""
        return _from_dict(cls, data, "model config")

    @classmethod
    def small(cls, **overrides: Any) -> "ModelConfig":
        """A narrow variant with the same structure, fast enough for CPU unit tests."""
        base = dict(num_points=128, k=8, point_dims=(8, 8, 8, 8), dgcnn_dims=(16, 16, 32, 32), feature_dim=32,
                    d_model=64, heads=4, ffn_hidden=64, hks=HKSConfig(num_eigenpairs=12, num_times=8, knn=8),
                    hks_hidden=8, hks_embed_dim=16, hks_head_dim=8, weight_hidden=16)
        base.update(overrides)
        return cls(**base)


def _from_dict(cls: type, data: dict[str, Any], what: str) -> Any:
    if not isinstance(data, dict):
        raise UserError(f"{what}: expected a mapping, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{what}: unknown field(s) {', '.join(unknown)}")
    try:
        return cls(**data)
    except TypeError as exc:
        raise UserError(f"{what}: {exc}") from None

"""Graph neural PDEs dZ/dt = f(Z; graph), Z(0) = Z0, integrated with torchdiffeq.

The vector field f is an EdgeConv stack whose outputs are concatenated and mapped back to the state
width (the paper's "[16,16] ... concat -> 3" pattern). The kNN graph is built once from Z(0) and
held fixed while integrating (as in GRAND): the field is then an ordinary autonomous ODE on a fixed
graph, and the computation stays static for export.

torchdiffeq's input checks assert on tensor values, which torch.export cannot trace; while exporting,
the same fixed-grid schemes (euler, midpoint, and torchdiffeq's default "rk4", the 3/8-rule variant)
run from ``fixed_grid_odeint`` below, which reproduces torchdiffeq's grid and arithmetic (tested).
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import nn
from torchdiffeq import odeint

from pointdifformer_ros.model.config import ODEConfig
from pointdifformer_ros.model.modules.edgeconv import EdgeConv, PointwiseLinear, neighbour_max

Field = Callable[[torch.Tensor], torch.Tensor]


def fixed_grid_odeint(field: Field, z0: torch.Tensor, method: str, T: float, step_size: float) -> torch.Tensor:
    """Z(T) by torchdiffeq's fixed-grid scheme, for an autonomous field (no value-dependent control flow)."""
    steps = max(1, math.ceil(T / step_size - 1e-9))
    z = z0
    for i in range(steps):
        dt = min(step_size, T - i * step_size) if i == steps - 1 else step_size
        k1 = field(z)
        if method == "euler":
            dz = dt * k1
        elif method == "midpoint":
            dz = dt * field(z + k1 * (0.5 * dt))
        elif method == "rk4":  # torchdiffeq.rk4_alt_step_func
            k2 = field(z + dt * k1 * (1.0 / 3.0))
            k3 = field(z + dt * (k2 - k1 * (1.0 / 3.0)))
            k4 = field(z + dt * (k1 - k2 + k3))
            dz = (k1 + 3 * (k2 + k3) + k4) * dt * 0.125
        else:
            raise ValueError(f"fixed_grid_odeint: {method!r} is not a fixed-step method")
        z = z + dz
    return z


def integrate(field: Field, z0: torch.Tensor, cfg: ODEConfig) -> torch.Tensor:
    """Solve dZ/dt = field(Z) on [0, cfg.T] and return Z(T)."""
    if torch.compiler.is_exporting():
        if not cfg.fixed_step:
            raise RuntimeError(f"ODE method {cfg.method!r} is adaptive; export needs a fixed-step solver")
        return fixed_grid_odeint(field, z0, cfg.method, cfg.T, cfg.step_size)
    t = torch.tensor([0.0, cfg.T], dtype=z0.dtype, device=z0.device)
    if cfg.fixed_step:
        options = {"step_size": cfg.step_size}
        return odeint(lambda _t, z: field(z), z0, t, method=cfg.method, options=options)[-1]
    return odeint(lambda _t, z: field(z), z0, t, method=cfg.method, rtol=cfg.rtol, atol=cfg.atol)[-1]


class EdgeConvField(nn.Module):
    """f(Z) = Linear(concat_l h_l) with h_l = EdgeConv_l(h_{l-1}) on a fixed graph; width-preserving.

    No BatchNorm inside an ODE field: batch statistics would change between the solver's function
    evaluations. The output layer is linear (a derivative may take any sign) and starts small so the
    flow starts close to the identity.
    """

    def __init__(self, width: int, hidden: Sequence[int], slope: float = 0.2, out_init_scale: float = 0.1):
        super().__init__()
        dims = [width, *hidden]
        self.layers = nn.ModuleList(EdgeConv(dims[i], dims[i + 1], batch_norm=False, slope=slope)
                                    for i in range(len(hidden)))
        self.out = PointwiseLinear(sum(hidden), width, batch_norm=False, activation=False)
        with torch.no_grad():
            self.out.linear.weight.mul_(out_init_scale)
            self.out.linear.bias.zero_()

    def forward(self, z: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        hs = []
        h = z
        for layer in self.layers:
            h = layer(h, idx)
            hs.append(h)
        return self.out(torch.cat(hs, dim=-1))


class FeatureField(nn.Module):
    """f_GNN_F: EdgeConv [C -> C], then a linear map of [max_j (z_j - z_i, z_i) (2C), EdgeConv out (C)] = 3C -> C.

    The paper lists this block as EdgeConv [256,256] and [768,256]; 768 = 3 x 256 is read as the
    max-pooled 2C-wide edge features of the state concatenated with the first layer's C outputs.
    max_j [z_j - z_i, z_i] = [max_j z_j - z_i, z_i] exactly, so no edge tensor is formed.
    """

    def __init__(self, width: int, slope: float = 0.2, out_init_scale: float = 0.1):
        super().__init__()
        self.conv = EdgeConv(width, width, batch_norm=False, slope=slope)
        self.out = PointwiseLinear(3 * width, width, batch_norm=False, activation=False)
        with torch.no_grad():
            self.out.linear.weight.mul_(out_init_scale)
            self.out.linear.bias.zero_()

    def forward(self, z: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        h = self.conv(z, idx)
        edge_max = torch.cat([neighbour_max(z, idx) - z, z], dim=-1)
        return self.out(torch.cat([edge_max, h], dim=-1))


class GraphODE(nn.Module):
    """Z(T) for dZ/dt = field(Z; G) with G the kNN graph of Z(0)."""

    def __init__(self, field: nn.Module, cfg: ODEConfig):
        super().__init__()
        self.field = field
        self.cfg = cfg

    def forward(self, z0: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return integrate(lambda z: self.field(z, idx), z0, self.cfg)

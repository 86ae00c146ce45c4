"""Dynamic int8 linear layers for CPUs without bfloat16 units (an inference precision, like bf16).

``pointdifformer::linear_int8(x, weight, bias)`` is ``F.linear`` on int8 operands: the float32 weight is
quantised per output channel (symmetric, scale max|w| / 127) once and packed for fbgemm, the input per
call per tensor (torch's ``quantized::linear_dynamic``, which keeps 7 bits on x86 against overflow);
accumulation is int32, the output float32. fbgemm's int8 kernels run the attention's matrix products
~2.5x faster than float32 on an AVX2 core.

The op takes the ordinary float32 parameters, so an exported int8 program stores no weights of its
own (the artifact keeps one copy for every precision) and holds no opaque packed objects, which
``torch.export`` cannot serialise; the packed copy lives in a cache beside the parameter tensor, dropped
with it, and rebuilt when the tensor is changed in place.
"""
from __future__ import annotations

import functools
import warnings
import weakref

import torch
from torch import nn

# id(weight) -> ((weight's version, id(bias), bias's version) when packed, packed weight and bias)
_packed: dict[int, tuple[tuple[int, int, int], object]] = {}


def _pack(weight: torch.Tensor, bias: torch.Tensor) -> object:
    key, state = id(weight), (weight._version, id(bias), bias._version)
    entry = _packed.get(key)
    if entry is not None and entry[0] == state:
        return entry[1]
    w = weight.detach().float()
    scale = (w.abs().amax(dim=1).clamp_min(1e-12) / 127.0).double()
    zero = torch.zeros(w.shape[0], dtype=torch.long)
    with warnings.catch_warnings():  # torch marks quantized tensors deprecated (int8_supported: still there)
        warnings.simplefilter("ignore", UserWarning)
        qweight = torch.quantize_per_channel(w, scale, zero, 0, torch.qint8)
    packed = torch.ops.quantized.linear_prepack(qweight, bias.detach().float())
    if entry is None:
        weakref.finalize(weight, _packed.pop, key, None)
    _packed[key] = (state, packed)
    return packed


@torch.library.custom_op("pointdifformer::linear_int8", mutates_args=())
def linear_int8(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``F.linear(x, weight, bias)`` with int8 weights and dynamically quantised int8 input (CPU)."""
    return torch.ops.quantized.linear_dynamic(x.float().contiguous(), _pack(weight, bias), True)


@linear_int8.register_fake
def _(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    return x.new_empty((*x.shape[:-1], weight.shape[0]), dtype=torch.float32)


class Int8Linear(nn.Module):
    """An ``nn.Linear``'s parameters (shared, not copied) applied through :func:`linear_int8`."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.weight = linear.weight
        self.bias = linear.bias if linear.bias is not None else nn.Parameter(torch.zeros(linear.out_features),
                                                                           requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return linear_int8(x, self.weight, self.bias)


def quantize_linears(module: nn.Module, names: tuple[str, ...]) -> nn.Module:
    """``module`` with the ``nn.Linear`` layers inside the named submodules run in int8 (in place)."""
    for name in names:
        _swap(module.get_submodule(name))
    return module


def _swap(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.Linear):
            setattr(module, name, Int8Linear(child))
        else:
            _swap(child)


@functools.cache
def int8_supported() -> bool:
    """Whether this torch build has what the op needs: the x86 int8 kernels (fbgemm) and quantized tensors.
    (Checked without running it: a first int8 product sets up fbgemm, ~80 MB, in a process that may never
    run the model.)"""
    ops = torch.ops.quantized
    return ("fbgemm" in torch.backends.quantized.supported_engines and hasattr(torch, "quantize_per_channel")
            and hasattr(ops, "linear_dynamic") and hasattr(ops, "linear_prepack"))

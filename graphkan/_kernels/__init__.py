"""Optional fused CPU kernels, compiled on first use with torch's C++ extension loader.

The kernels build the KAN feature block ``[silu(x), B_0(x), ..., B_{n-1}(x)]`` in one
pass (and its input gradient in another), which makes :class:`~graphkan.nn.KANLinear`
little more than one matrix product. They need a C++ compiler and ``ninja`` (a
dependency of graphkan); the build takes about a minute once per machine and is cached
by torch (``TORCH_EXTENSIONS_DIR``). If they cannot be built, or
``GRAPHKAN_DISABLE_KERNELS=1`` is set, graphkan computes the same values with plain
torch operations (slower, identical to rounding). :func:`available` tells which applies.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from types import ModuleType

import torch

_SOURCE = Path(__file__).with_name("kan_features.cpp")
_module: ModuleType | None = None
_failed: str | None = None


def _load() -> ModuleType | None:
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    if os.environ.get("GRAPHKAN_DISABLE_KERNELS", "") not in ("", "0"):
        _failed = "disabled by GRAPHKAN_DISABLE_KERNELS"
        return None
    try:
        from torch.utils.cpp_extension import load

        _module = load(
            name="graphkan_kan_features",
            sources=[str(_SOURCE)],
            extra_cflags=["-O3"],
            verbose=False,
        )
    except Exception as error:  # no compiler, no ninja, ...: fall back, say why once
        _failed = f"{type(error).__name__}: {error}"
        warnings.warn(
            f"graphkan: fused CPU kernels unavailable ({_failed.splitlines()[0][:200]}); "
            "using the torch implementation",
            RuntimeWarning,
            stacklevel=3,
        )
    return _module


def available() -> bool:
    """Whether the fused kernels are built (builds them on the first eager call)."""
    if _module is not None:
        return True
    if _failed is not None or torch.compiler.is_compiling():
        return False  # never build while tracing: a compiled graph uses what eager had
    return _load() is not None


def unavailable_reason() -> str | None:
    """Why the kernels are not used, or ``None`` when they are."""
    _load()
    return _failed


@torch.library.custom_op("graphkan::kan_features", mutates_args=())
def kan_features(
    x: torch.Tensor, grid: torch.Tensor, base: torch.Tensor, order: int, uniform: bool, clamp: bool
) -> torch.Tensor:
    """The feature block ``[base, B_0, ..., B_{n-1}]`` of ``x`` (rows, in) as
    ``(rows, in * width)``; ``base`` holds the base activation's values (rows, in), or is
    empty for a block of B-splines only."""
    module = _load()
    assert module is not None, "graphkan kernels are not available"
    return module.kan_features(
        x.contiguous(), grid.contiguous(), base.contiguous(), order, uniform, clamp
    )


@kan_features.register_fake
def _(x, grid, base, order, uniform, clamp):
    width = grid.size(1) - order - 1 + int(base.dim() == 2)
    return x.new_empty(x.size(0), x.size(1) * width)


@torch.library.custom_op("graphkan::kan_features_grad_x", mutates_args=())
def kan_features_grad_x(
    x: torch.Tensor,
    grid: torch.Tensor,
    grad: torch.Tensor,
    base_grad: torch.Tensor,
    order: int,
    uniform: bool,
    clamp: bool,
) -> torch.Tensor:
    """``dL/dx`` (rows, in) from ``dL/dfeatures`` (rows, in * width); ``base_grad`` is the
    base activation's derivative at ``x`` (or empty, for a block without base slot)."""
    module = _load()
    assert module is not None, "graphkan kernels are not available"
    return module.kan_features_grad_x(
        x.contiguous(),
        grid.contiguous(),
        grad.contiguous(),
        base_grad.contiguous(),
        order,
        uniform,
        clamp,
    )


@kan_features_grad_x.register_fake
def _(x, grid, grad, base_grad, order, uniform, clamp):
    return torch.empty_like(x)

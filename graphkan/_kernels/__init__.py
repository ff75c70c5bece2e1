"""Optional fused CPU kernels, compiled on first use with torch's C++ extension loader.

``kan_features.cpp`` runs :class:`~graphkan.nn.KANLinear`'s whole forward and backward
on the CPU: a pass that writes the planar feature block ``[silu(x), B_0(x), ...,
B_{n-1}(x)]``, a backward pass that turns the block's gradient into the input gradient and
writes the block over it, the packing of the weights, and the products between, in tiles
of rows through per-thread scratch buffers. The layer is then little more than its three
matrix products. The kernels need a C++ compiler and ``ninja`` (a dependency of
graphkan); the build takes under a minute once per machine and is cached by torch
(``TORCH_EXTENSIONS_DIR``). If they cannot be built, or ``GRAPHKAN_DISABLE_KERNELS=1`` is
set, graphkan computes the same values with plain torch operations (slower, identical to
rounding). :func:`available` tells which applies.

Eager calls go to the compiled module directly (:func:`eager_module`); the
:mod:`torch.library` custom ops at the end of this file wrap the same two entry points for
``torch.compile``.
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path
from types import ModuleType

import torch

_NAME = "graphkan_kan_features"
_SOURCE = Path(__file__).with_name("kan_features.cpp")
_module: ModuleType | None = None
_failed: str | None = None


def _build_is_current() -> bool:
    """Whether a compiled library newer than the source is in torch's extension cache (a
    cheap guess for the message below: torch itself decides by a hash of the sources)."""
    try:
        from torch.utils.cpp_extension import _get_build_directory

        libraries = list(Path(_get_build_directory(_NAME, False)).glob(f"{_NAME}*.so"))
    except Exception:  # noqa: BLE001 - only decides whether to print a notice
        return False
    source_time = _SOURCE.stat().st_mtime
    return any(library.stat().st_mtime >= source_time for library in libraries)


def _load() -> ModuleType | None:
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    if os.environ.get("GRAPHKAN_DISABLE_KERNELS", "") not in ("", "0"):
        _failed = "disabled by GRAPHKAN_DISABLE_KERNELS"
        return None
    try:
        from torch.utils.cpp_extension import load

        # The first use on a machine compiles for 30-60 s: say so, instead of a silent
        # freeze. Processes that start together (torchrun) wait for one build: torch's
        # loader holds a lock file in the build folder while it compiles.
        announce = not _build_is_current()
        if announce:
            print(
                "graphkan: compiling the fused CPU kernels (once per machine, about a "
                "minute; `python -m graphkan.kernels build` does it ahead of time)...",
                file=sys.stderr,
                flush=True,
            )
        start = time.perf_counter()
        _module = load(name=_NAME, sources=[str(_SOURCE)], extra_cflags=["-O3"], verbose=False)
        if announce:
            print(
                f"graphkan: kernels ready in {time.perf_counter() - start:.0f} s",
                file=sys.stderr,
                flush=True,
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


def eager_module() -> ModuleType | None:
    """The compiled module itself, for eager calls: the :mod:`torch.library` wrappers below
    (which ``torch.compile`` needs) cost tens of microseconds per call, which small layers
    notice. Besides the two layer entry points it has the passes themselves
    (``kan_features``, ``kan_features_grad_x``, ``kan_pack_weight``, ``kan_unpack_grad``,
    which the tests compare with the torch reference) and ``set_isa``. ``None`` when the
    kernels are unavailable or while compiling."""
    if torch.compiler.is_compiling():
        return None
    return _module if _module is not None else _load()


def release_workspace() -> None:
    """Free the scratch buffers that the kernels keep between calls in the calling thread.

    :class:`~graphkan.nn.KANLinear` on the CPU builds its feature block in tiles of rows
    through one buffer per thread (about 1M values: 4 MiB in float32) and packs its weights
    into another, both reused by the next call, because torch has no caching allocator on
    the CPU and fresh memory costs a page fault per 4 KiB on first touch. A buffer never
    grows beyond 2**24 values (larger requests are allocated per call), and it is
    allocated again when needed after this call.
    """
    if _module is not None:
        _module.release_workspace()


def workspace_bytes() -> int:
    """Bytes that the calling thread's scratch buffers hold."""
    return int(_module.workspace_bytes()) if _module is not None else 0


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


@torch.library.custom_op("graphkan::kan_linear_forward", mutates_args=())
def kan_linear_forward(
    x: torch.Tensor,
    grid: torch.Tensor,
    base_weight: torch.Tensor,
    spline_weight: torch.Tensor,
    spline_scaler: torch.Tensor,
    bias: torch.Tensor,
    order: int,
    uniform: bool,
    clamp: bool,
    tile_elements: int,
    min_tile_rows: int,
) -> torch.Tensor:
    """The whole KANLinear forward (SiLU plane when ``base_weight`` is (out, in); empty
    tensors for an absent base weight, scaler or bias): ``(rows, in) -> (rows, out)``."""
    module = _load()
    assert module is not None, "graphkan kernels are not available"
    return module.kan_linear_forward(
        x,
        grid,
        base_weight,
        spline_weight,
        spline_scaler,
        bias,
        order,
        uniform,
        clamp,
        tile_elements,
        min_tile_rows,
    )


@kan_linear_forward.register_fake
def _(
    x,
    grid,
    base_weight,
    spline_weight,
    spline_scaler,
    bias,
    order,
    uniform,
    clamp,
    tile_elements,
    min_tile_rows,
):
    return x.new_empty(x.size(0), spline_weight.size(0))


@torch.library.custom_op("graphkan::kan_linear_backward", mutates_args=())
def kan_linear_backward(
    grad_out: torch.Tensor,
    x: torch.Tensor,
    grid: torch.Tensor,
    base_weight: torch.Tensor,
    spline_weight: torch.Tensor,
    spline_scaler: torch.Tensor,
    order: int,
    uniform: bool,
    clamp: bool,
    need_x: bool,
    need_base: bool,
    need_spline: bool,
    need_scaler: bool,
    need_bias: bool,
    tile_elements: int,
    min_tile_rows: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients ``(x, base_weight, spline_weight, spline_scaler, bias)`` of the layer; an
    empty tensor for each one not asked for or absent."""
    module = _load()
    assert module is not None, "graphkan kernels are not available"
    grads = module.kan_linear_backward(
        grad_out,
        x,
        grid,
        base_weight,
        spline_weight,
        spline_scaler,
        order,
        uniform,
        clamp,
        need_x,
        need_base,
        need_spline,
        need_scaler,
        need_bias,
        tile_elements,
        min_tile_rows,
    )
    return tuple(grads)


@kan_linear_backward.register_fake
def _(
    grad_out,
    x,
    grid,
    base_weight,
    spline_weight,
    spline_scaler,
    order,
    uniform,
    clamp,
    need_x,
    need_base,
    need_spline,
    need_scaler,
    need_bias,
    tile_elements,
    min_tile_rows,
):
    empty = x.new_empty(0)
    out_features, in_features = spline_weight.shape[:2]
    has_base, has_scaler = base_weight.dim() == 2, spline_scaler.dim() == 2
    return (
        torch.empty_like(x) if need_x else empty,
        x.new_empty(out_features, in_features) if need_base and has_base else empty,
        torch.empty_like(spline_weight) if need_spline else empty,
        x.new_empty(out_features, in_features) if need_scaler and has_scaler else empty,
        x.new_empty(out_features) if need_bias else empty,
    )

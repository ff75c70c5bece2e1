"""Optional fused CPU kernels: torch.library operators ``graphkan::*`` from ``kan_features.cpp``.

``kan_features.cpp`` runs :class:`~graphkan.nn.KANLinear`'s whole forward and backward
on the CPU: a pass that writes the planar feature block ``[silu(x), B_0(x), ...,
B_{n-1}(x)]``, a backward pass that turns the block's gradient into the input gradient and
writes the block over it, the packing of the weights, and the products between, in tiles
of rows through per-thread scratch buffers. The layer is then little more than its three
matrix products. If the kernels cannot be loaded, or ``GRAPHKAN_DISABLE_KERNELS=1`` is set,
graphkan computes the same values with plain torch operations (slower, identical to
rounding). :func:`available` tells which applies.

Where the library comes from, in this order:

1. **Built at install time.** ``pip install --no-build-isolation .`` (torch importable while
   building) compiles ``_kan_features*.so`` beside this file with a ``_kan_features.json``
   that records the torch version, its C++ ABI and the source's hash; it is used when all
   three match the running torch and ``kan_features.cpp`` (see ``setup.py``).
2. **Compiled on first use** otherwise (30-60 s once per torch build, compiler and source,
   announced on stderr with its time) into a user cache folder keyed by all of them
   (``~/.cache/graphkan/kernels/<key>``; see :mod:`graphkan._kernels.build`), which every
   environment with the same torch shares, under a lock that a killed build cannot leave
   stuck. ``python -m graphkan.kernels build`` does it ahead of time.

Eager code and :func:`torch.compile` call the same operators, ``torch.ops.graphkan.*``
(their fake versions for tracing are at the end of this file); optional tensors are
``None``, and every option travels in one ``int[]`` described by :class:`KernelOptions`.
``README.md`` beside this file says how to add an order, a basis or an ISA variant.
"""

from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor
from torch.utils.flop_counter import register_flop_formula

from graphkan._kernels import build as _build

_NAME = _build.NAME
_SOURCE = _build.SOURCE
_PREBUILT = "_kan_features"  # setup.py's extension: graphkan/_kernels/_kan_features*.so
COMPILE_FLAGS = _build.COMPILE_FLAGS  # both builds' flags (graphkan/_kernels/build.py)
LINK_FLAGS = _build.LINK_FLAGS
build_info = _build.build_info
_origin: str | None = None  # "prebuilt" or "jit" once loaded
_failed: str | None = None


# Rows per tile of the operators: about TILE_ELEMENTS block values per thread, at least
# MIN_TILE_ROWS rows (the rule and why: tile_rows in kan_features.cpp). Read at each call by
# KernelSpec.packed, so that tests can change them.
TILE_ELEMENTS = 1 << 20
MIN_TILE_ROWS = 64


# The local route (KernelSpec.local): B-splines of order >= 1 with at least this many
# functions per input (G + k) take it, smaller grids the dense block. Read at each spec
# build (KANLinear._set_spec), so that tests can change it. Measured with
# benchmarks/kan_grids.py (1024 rows, one thread, training steps): the dense block and the
# local route break even at about 15 functions on 240 -> 240 layers (G = 12, k = 3: within
# noise; 17-19 functions: local 25-40 % faster) and about 19-23 on 64 -> 64 layers.
LOCAL_MIN_FUNCTIONS = 18


def local_route(order: int, functions: int) -> bool:
    """Whether a B-spline layer of ``order`` with ``functions`` (``G + k``) B-splines per
    input computes by the local route: ``k + 1`` coefficient rows per row and input, a
    cost independent of ``G``, instead of the dense ``(G + k)``-plane block."""
    return order >= 1 and functions >= LOCAL_MIN_FUNCTIONS


class KernelOptions(NamedTuple):
    """The ``int[] options`` of the ``graphkan::*`` operators, field by field: the layout of
    ``Options`` in ``kan_features.cpp`` (``GRAPHKAN_KERNEL_OPTIONS``), the same fields in the
    same order, which a test checks against the library's ``option_names()``. Built only by
    :meth:`KernelSpec.packed`; read back (``KernelOptions(*options)``) by the fake kernels
    and FLOP formulas below."""

    order: int
    uniform: bool
    clamp: bool
    write_block: bool  # kan_features_grad_x: write the block over its gradient
    tile_elements: int  # rows per tile: about this many block elements per thread,
    min_tile_rows: int  # but at least this many rows
    need_x: bool  # kan_linear_backward: the gradients asked for
    need_base: bool
    need_spline: bool
    need_scaler: bool
    need_bias: bool
    basis: int  # 0 B-splines, 1 rbf, 2 chebyshev, 3 fourier (graphkan.functional.bases)
    num_bases: int  # functions per input of a basis other than B-splines
    local: bool  # B-splines by the local route: a cost independent of the grid size


class KernelSpec(NamedTuple):
    """What a KAN layer's forward and backward compute, fixed by the layer's configuration
    and grid: built once by :class:`~graphkan.nn.KANLinear` (``kernel_spec``, rebuilt when
    its grid, basis, order, clamping or base branch change), handed whole to the operators
    and to the torch reference (``graphkan.nn._kan_function``), and packed into the
    operators' ``int[]`` by :meth:`packed` alone.

    Immutable and hashable (a ``NamedTuple``): ``torch.compile`` keeps it as a constant of
    the graph, and its packings are cached by value."""

    order: int  # B-spline order k; 0 for the other bases
    uniform: bool  # equally spaced knots: the uniform basis may be used
    clamp: bool  # out_of_grid="clamp": the basis sees x clamped to its range
    silu: bool = False  # the SiLU base branch is plane 0 of the block (fused)
    basis: int = 0  # index in graphkan.functional.bases.BASES
    num_bases: int = 0  # functions per input (G + k B-splines, G rbf, G + 1, 2G)
    local: bool = False  # B-splines by the local route (see local_route)

    @classmethod
    def from_options(cls, options: tuple[int, ...] | list[int], silu: bool) -> KernelSpec:
        """The spec an operator's ``int[] options`` were packed from (the inverse of
        :meth:`packed` for the spec's own fields), for the torch implementations of the
        operators (``export``'s decomposition, the reference backward). ``silu``: whether
        the operator was given the SiLU branch's weight, which fuses it."""
        o = KernelOptions(*options)
        return cls(
            order=o.order,
            uniform=bool(o.uniform),
            clamp=bool(o.clamp),
            silu=silu,
            basis=o.basis,
            num_bases=o.num_bases,
            local=bool(o.local),
        )

    def packed(
        self,
        needs: tuple[bool, bool, bool, bool, bool] = (False,) * 5,
        write_block: bool = False,
    ) -> tuple[int, ...]:
        """The operators' ``int[] options``: this spec with the call's own options, the
        gradients asked of ``kan_linear_backward`` (``needs``: x, base weight, spline weight,
        scaler, bias) and ``write_block`` of ``kan_features_grad_x``."""
        # Cached by value in eager code (a layer asks for the same list at every call, and
        # building it took a few microseconds of a small layer's call); traced code builds
        # it directly: dynamo warns about lru_cache wrappers, and a compiled graph holds
        # the list as a constant anyway.
        key = (self, needs, write_block, TILE_ELEMENTS, MIN_TILE_ROWS)
        if torch.compiler.is_compiling():
            return _pack(*key)
        return _cached_pack(*key)


def _pack(
    spec: KernelSpec,
    needs: tuple[bool, bool, bool, bool, bool],
    write_block: bool,
    tile_elements: int,
    min_tile_rows: int,
) -> tuple[int, ...]:
    need_x, need_base, need_spline, need_scaler, need_bias = needs
    options = KernelOptions(
        order=spec.order,
        uniform=spec.uniform,
        clamp=spec.clamp,
        write_block=write_block,
        tile_elements=tile_elements,
        min_tile_rows=min_tile_rows,
        need_x=need_x,
        need_base=need_base,
        need_spline=need_spline,
        need_scaler=need_scaler,
        need_bias=need_bias,
        basis=spec.basis,
        num_bases=spec.num_bases,
        local=spec.local,
    )
    return tuple(int(value) for value in options)


_cached_pack = functools.lru_cache(maxsize=256)(_pack)


def _prebuilt_library(folder: Path | None = None) -> Path | None:
    """The library built at install time, if it was built for this torch and this source."""
    return _build.prebuilt_library(folder or _SOURCE.parent, _PREBUILT)


def _jit_build() -> None:
    """Load the operators from the kernel cache, compiling them there first if needed."""
    _build.find_or_build()


def _load() -> bool:
    """Load the operators once per process (prebuilt, else JIT); ``False`` if impossible."""
    global _origin, _failed
    if _origin is not None or _failed is not None:
        return _origin is not None
    if os.environ.get("GRAPHKAN_DISABLE_KERNELS", "") not in ("", "0"):
        _failed = "disabled by GRAPHKAN_DISABLE_KERNELS"
        return False
    try:
        prebuilt = _prebuilt_library()
        if prebuilt is not None:
            try:
                torch.ops.load_library(str(prebuilt))
                _origin = "prebuilt"
            except Exception as error:  # noqa: BLE001 - a broken install: compile instead
                warnings.warn(
                    f"graphkan: the kernels built at install time do not load ({error}); "
                    "compiling them",
                    RuntimeWarning,
                    stacklevel=3,
                )
        if _origin is None:
            _jit_build()
            _origin = "jit"
    except Exception as error:  # no compiler, no ninja, ...: fall back, say why once
        _origin = None
        _failed = f"{type(error).__name__}: {error}"
        warnings.warn(
            f"graphkan: fused CPU kernels unavailable ({_failed.splitlines()[0][:200]}); "
            "using the torch implementation",
            RuntimeWarning,
            stacklevel=3,
        )
    return _origin is not None


def computes_for(t: Tensor) -> bool:
    """Whether the operators compute for tensors like ``t``: CPU float32 / float64, with the
    kernels loaded (half precision and other devices take the torch path)."""
    return t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64) and available()


def available() -> bool:
    """Whether the fused kernels are loaded (loads them on the first eager call)."""
    if _origin is not None:
        return True
    if _failed is not None:
        return False
    if torch.compiler.is_compiling() and not _exporting_without_dynamo():
        return False  # never build while tracing: a compiled graph uses what eager had
    return _load()


def _exporting_without_dynamo() -> bool:
    """torch.export's default (non-strict) tracing runs Python as eager code does: loading
    there gives an exported program the fused operator even before any eager call."""
    return torch.compiler.is_exporting() and not torch.compiler.is_dynamo_compiling()


def origin() -> str | None:
    """Where the loaded kernels came from: ``"prebuilt"`` (built at install time),
    ``"jit"`` (compiled on first use or found in torch's cache), or ``None``."""
    available()
    return _origin


def unavailable_reason() -> str | None:
    """Why the kernels are not used, or ``None`` when they are."""
    _load()
    return _failed


def release_workspace() -> None:
    """Free the scratch buffers that the kernels keep between calls in the calling thread.

    :class:`~graphkan.nn.KANLinear` on the CPU builds its feature block in tiles of rows
    through one buffer per calling thread (about 1M values, 4 MiB in float32, for each of
    the ``torch.get_num_threads()`` threads that share a tile, counted up to 16) and packs
    its weights into another, both reused by the next call, because torch has no caching
    allocator on the CPU and fresh memory costs a page fault per 4 KiB on first touch. A
    buffer never grows beyond 2**24 values (larger requests are allocated per call), and it
    is allocated again when needed after this call.
    """
    if _origin is not None:
        torch.ops.graphkan.release_workspace()


def parallel_threads(rows: int = 1024, grain: int = 16) -> int:
    """How many threads the kernels' row loops get for ``rows`` rows (at most
    ``torch.get_num_threads()``; 0 without kernels). 1 on several threads would mean a
    library compiled without OpenMP, whose loops all run on one thread."""
    return int(torch.ops.graphkan.parallel_threads(rows, grain)) if available() else 0


#: The kernels' vector variants by level (``set_isa``): AVX-512 CPUs also run the AVX2
#: variant where its 512-bit code was slower (see README.md beside this file).
ISA_NAMES = {0: "baseline", 1: "AVX2 + FMA", 2: "AVX-512"}


def instruction_set() -> str | None:
    """The vector variant the kernels run (``"AVX-512"``, ``"AVX2 + FMA"`` or
    ``"baseline"``: the compiler's default, e.g. SSE2 or NEON), or ``None`` without
    kernels. The best the CPU supports unless a test lowered it."""
    return ISA_NAMES[int(torch.ops.graphkan.isa())] if available() else None


def workspace_bytes() -> int:
    """Bytes that the calling thread's scratch buffers hold."""
    return int(torch.ops.graphkan.workspace_bytes()) if _origin is not None else 0


_constants: dict[str, str] = {}


def kernel_constants() -> dict[str, str]:
    """The constants that the library defines and Python reads from it instead of typing
    them again (``constants()`` in ``kan_features.cpp``): ``max_order`` (the highest spline
    order the kernels evaluate), ``max_tile_threads``, ``max_vector_knots`` and ``bases``
    (the basis names by id, ``|``-separated). Empty without kernels."""
    if not _constants and available():
        pairs = str(torch.ops.graphkan.constants()).split(",")
        _constants.update(pair.split("=", 1) for pair in pairs)
    return _constants


_max_order: int | None = None


# A constant for dynamo, which would otherwise trace the str-returning operator.
@torch.compiler.assume_constant_result
def max_order() -> int:
    """The highest spline order the kernels evaluate (``kMaxOrder`` in C++); -1 without
    kernels. Higher orders run on the torch path."""
    global _max_order
    if _max_order is None:
        constants = kernel_constants()
        if not constants:
            return -1
        _max_order = int(constants["max_order"])
    return _max_order


# ------------------------------------------------------------------------ operators
# The layer's operators, defined here at import, before the library that implements them
# for the CPU is loaded (lazily, on the first forward: the library adds the helpers
# set_isa, isa, release_workspace, workspace_bytes, option_names, constants and
# parallel_threads). Their
# fake kernels (shapes only, for torch.compile's tracing) and FLOP formulas are registered
# with them, so a FlopCounterMode or a compilation that starts before the first forward
# knows them too.

_SCHEMAS = {
    "kan_linear_forward": "(Tensor x, Tensor grid, Tensor? base_weight, Tensor spline_weight, "
    "Tensor? spline_scaler, Tensor? bias, int[] options) -> Tensor",
    "kan_linear_backward": "(Tensor grad_out, Tensor x, Tensor grid, Tensor? base_weight, "
    "Tensor spline_weight, Tensor? spline_scaler, int[] options) "
    "-> (Tensor, Tensor, Tensor, Tensor, Tensor)",
    # The two passes alone, for the tests: the block, and the input gradient from the
    # block's gradient (with write_block, `grad` is overwritten by the block).
    # kan_linear_backward's gradients as torch operations that autograd records: what the
    # C++ autograd of kan_linear_forward calls under backward(create_graph=True). Implemented
    # in Python (CompositeImplicitAutograd, graphkan/nn/_kan_function.py); an empty tensor
    # for each gradient not asked for.
    "kan_linear_backward_reference": "(Tensor grad_out, Tensor x, Tensor grid, "
    "Tensor? base_weight, Tensor spline_weight, Tensor? spline_scaler, int[] options) "
    "-> (Tensor, Tensor, Tensor, Tensor, Tensor)",
    "kan_features": "(Tensor x, Tensor grid, bool silu, int[] options) -> Tensor",
    "kan_features_grad_x": "(Tensor x, Tensor grid, Tensor(a!) grad, bool silu, "
    "int[] options) -> Tensor",
    # SpectralModulation's dense product over P's non-zeros, P in CSR form (graphkan/nn/
    # spectral_modulation.py): out[..., i, :] = sum_{j: P[i, j] != 0} P[i, j] x[..., j, :].
    "pattern_product": "(Tensor start, Tensor column, Tensor value, Tensor x) -> Tensor",
}
_LIBRARY = torch.library.Library("graphkan", "FRAGMENT")  # kept: dropping it undefines them
for _name, _schema in _SCHEMAS.items():
    _LIBRARY.define(_name + _schema)


def _fake_forward(
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    bias: Tensor | None,
    options: list[int],
) -> Tensor:
    return x.new_empty(x.size(0), spline_weight.size(0))


def _fake_backward(
    grad_out: Tensor,
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    options: list[int],
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    o = KernelOptions(*options)
    empty = x.new_empty(0)
    out_features, in_features = spline_weight.shape[:2]
    need_weight = o.need_base or o.need_spline or o.need_scaler
    if not (o.need_x or need_weight):
        return empty, empty, empty, empty, x.new_empty(out_features) if o.need_bias else empty
    has_base, has_scaler = base_weight is not None, spline_scaler is not None
    return (
        torch.empty_like(x) if o.need_x else empty,
        x.new_empty(out_features, in_features) if o.need_base and has_base else empty,
        torch.empty_like(spline_weight) if o.need_spline else empty,
        x.new_empty(out_features, in_features) if o.need_scaler and has_scaler else empty,
        x.new_empty(out_features) if o.need_bias else empty,
    )


torch.library.register_fake("graphkan::kan_linear_forward", _fake_forward, lib=_LIBRARY)
torch.library.register_fake("graphkan::kan_linear_backward", _fake_backward, lib=_LIBRARY)
torch.library.register_fake(
    "graphkan::pattern_product",
    lambda start, column, value, x: torch.empty_like(x, memory_format=torch.contiguous_format),
    lib=_LIBRARY,
)


# --------------------------------------------------------------------- flop formulas
# torch.utils.flop_counter.FlopCounterMode counts only the operators it knows: without
# these, a model's fused KAN layers would count 0 FLOPs. The fused layer does the products
# of its floor, nn.Linear(width * in, out) on the feature block (width = the functions per
# input, plus the SiLU plane): 2 * rows * out * width * in per product, counted as
# FlopCounterMode counts addmm / mm (multiply-adds times 2; the basis itself, like every
# elementwise op, is not counted). The local route's width is k + 1 (+ the SiLU plane).


def _block_product_flops(x_shape, base_weight_shape, spline_weight_shape, options) -> int:
    rows = x_shape[0]
    out_features, in_features, num_bases = spline_weight_shape
    o = KernelOptions(*options)
    # The local route multiplies k + 1 coefficient rows per input instead of the G + k planes.
    functions = o.order + 1 if o.local else num_bases
    width = functions + (1 if base_weight_shape is not None else 0)
    return 2 * rows * out_features * width * in_features


def _forward_flops(
    x, grid, base_weight, spline_weight, spline_scaler, bias, options, *_, out_shape=None, **__
) -> int:
    return _block_product_flops(x, base_weight, spline_weight, options)


def _backward_flops(
    grad_out, x, grid, base_weight, spline_weight, spline_scaler, options, *_, **__
) -> int:
    o = KernelOptions(*options)
    products = int(o.need_x) + int(o.need_base or o.need_spline or o.need_scaler)
    return products * _block_product_flops(x, base_weight, spline_weight, options)


def _register_flop_formulas() -> None:
    register_flop_formula(torch.ops.graphkan.kan_linear_forward)(_forward_flops)
    register_flop_formula(torch.ops.graphkan.kan_linear_backward)(_backward_flops)


_register_flop_formulas()

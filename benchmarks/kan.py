"""Benchmark of B-spline KAN layers against the matrix-product floor.

A KAN layer with grid ``G`` and order ``k`` computes ``silu(x) W_b^T + B(x) C^T`` where
``B(x)`` holds ``G + k`` B-splines per input. Its cheapest possible form is therefore one
product with ``(G + k + 1) * in`` columns: the **floor** is ``nn.Linear((G+k+1)*in, out)``
applied to a precomputed input of that width (9 * in at grid 5, order 3). Everything else
is measured against it in the same run, with the same rows and ``out``:

- ``floor Linear(9·in, out)`` (input requires grad, like a hidden layer's input);
- ``Linear(in, out)``: an ordinary MLP layer, for scale;
- ``graphkan KANLinear``, eager and under ``torch.compile``;
- ``naive (efficient-kan style)``: written here from the maths: the Cox--de Boor recursion
  in plain autograd (it keeps every intermediate for backward), SiLU base branch, spline
  scaler; eager and compiled;
- ``flashkan`` (its basis is ``torch.compile``'d as shipped; also run with its eager
  basis), ``inkan`` (``basis_mode="dense"``, compiled and eager basis) and ``pykan``
  (``kan.KANLayer``), when installed.

Measured: forward+backward time (``y.backward(g)``, gradients of the input and all
parameters; interleaved round-robin, median and IQR), peak memory of one
forward+backward (allocator events of the torch profiler: the most tensor memory the
step holds beyond its inputs and parameters, gradients included; graphkan's kept scratch
buffers are freed first so that they count), and exactness: the
relative error of the output and of the input gradient against an independent float64
reference built from scipy's ``BSpline.basis_element`` with each layer's own weights
(in float32, and in float64 where the layer runs in float64).

Run ``python benchmarks/kan.py --help`` for the options.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

try:  # imported as benchmarks.kan (tests) or run as a script
    from benchmarks import _harness as H
except ImportError:  # pragma: no cover - script mode
    import _harness as H  # type: ignore[no-redef]

warnings.filterwarnings("ignore", category=DeprecationWarning)

GRID_SIZE, ORDER = 5, 3
NUM_BASES = GRID_SIZE + ORDER
MIB = 1024**2
GIB = 1024**3
ALL_METHODS = [
    "floor Linear(9·in, out)",
    "Linear(in, out)",
    "graphkan KANLinear",
    "graphkan KANLinear (compiled)",
    "naive efficient-kan style",
    "naive efficient-kan style (compiled)",
    "flashkan (compiled basis)",
    "flashkan (eager basis)",
    "inkan dense (compiled basis)",
    "inkan dense (eager)",
    "pykan",
]
COMPILED = {m for m in ALL_METHODS if "compiled" in m}
REL_TOL_FP32 = 1e-5


class SkipMethodError(Exception):
    """A method that cannot or should not run here (the message says why)."""


# ----------------------------------------------------------------------------- naive
class NaiveKANLinear(nn.Module):
    """The efficient-kan-style formulation, written from the maths as a reference.

    ``y = silu(x) W_b^T + B(x) (w_s * C)^T`` with the basis from the Cox--de Boor
    recursion evaluated in autograd on an extended uniform grid, so every level of the
    recursion is kept for backward.

    Args:
        in_features: Inputs.
        out_features: Outputs.
        grid_size: Grid intervals G (default: 5).
        spline_order: Order k (default: 3).
    """

    def __init__(self, in_features: int, out_features: int, grid_size: int = GRID_SIZE,
                 spline_order: int = ORDER) -> None:
        super().__init__()
        self.k = spline_order
        h = 2.0 / grid_size
        knots = torch.arange(-spline_order, grid_size + spline_order + 1) * h - 1.0
        self.register_buffer("grid", knots.expand(in_features, -1).contiguous())
        bound = 1.0 / math.sqrt(in_features)
        self.base_weight = nn.Parameter(torch.empty(out_features, in_features).uniform_(
            -bound, bound))
        self.spline_weight = nn.Parameter(
            torch.empty(out_features, in_features, grid_size + spline_order).uniform_(
                -0.1, 0.1))
        self.spline_scaler = nn.Parameter(torch.empty(out_features, in_features).uniform_(
            -bound, bound))

    def basis(self, x: Tensor) -> Tensor:
        """Cox--de Boor: ``(rows, in)`` -> ``(rows, in, G + k)``."""
        g = self.grid
        x = x.unsqueeze(-1)
        b = ((x >= g[:, :-1]) & (x < g[:, 1:])).to(x.dtype)
        for p in range(1, self.k + 1):
            left = (x - g[:, : -(p + 1)]) / (g[:, p:-1] - g[:, : -(p + 1)]) * b[..., :-1]
            right = (g[:, p + 1:] - x) / (g[:, p + 1:] - g[:, 1:(-p)]) * b[..., 1:]
            b = left + right
        return b

    def forward(self, x: Tensor) -> Tensor:
        weight = (self.spline_weight * self.spline_scaler.unsqueeze(-1)).flatten(1)
        return F.linear(F.silu(x), self.base_weight) + F.linear(self.basis(x).flatten(1),
                                                                 weight)


# ----------------------------------------------------------------------------- methods
@dataclass
class Impl:
    """One ready-to-run implementation.

    Attributes:
        fn: ``x -> y``.
        params: Tensors whose gradients the step computes (reset to None each step).
        module: The layer (None for plain products), used by the exactness check.
        spec: ``module -> (W_b, C, knots, bias)`` in the common form
            ``y = silu(x) W_b^T + sum_ij C[o,i,j] B_j(x_i) + bias``; None if not a KAN.
        width: Columns of the input (9·in for the floor).
    """

    fn: Callable[[Tensor], Tensor]
    params: list[Tensor]
    module: nn.Module | None
    spec: Callable[[nn.Module], tuple[Tensor, Tensor, Tensor, Tensor | None]] | None
    width: int


def _uniform_knots(in_features: int, dtype: torch.dtype) -> Tensor:
    h = 2.0 / GRID_SIZE
    knots = torch.arange(-ORDER, GRID_SIZE + ORDER + 1, dtype=torch.float64) * h - 1.0
    return knots.expand(in_features, -1).to(dtype)


def _import_pykan_layer() -> Any:
    """``kan.KANLayer`` from pykan, not this file (which is also named kan.py)."""
    here = os.path.dirname(os.path.abspath(__file__))
    saved = list(sys.path)
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != here]
    try:
        from kan.KANLayer import KANLayer  # type: ignore[import-not-found]
    finally:
        sys.path[:] = saved
    return KANLayer


def make_impl(name: str, rows: int, in_f: int, out_f: int, budget: float) -> Impl:
    """Build one implementation; raises SkipMethodError when it is missing or too big."""
    if name.startswith("floor"):
        lin = nn.Linear((NUM_BASES + 1) * in_f, out_f)
        return Impl(lin, list(lin.parameters()), None, None, (NUM_BASES + 1) * in_f)
    if name == "Linear(in, out)":
        lin = nn.Linear(in_f, out_f)
        return Impl(lin, list(lin.parameters()), None, None, in_f)
    compiled = "(compiled" in name
    fn_override: Callable[[Tensor], Tensor] | None = None
    if name.startswith("graphkan"):
        try:
            from graphkan.nn import KANLinear
        except ImportError as exc:
            raise SkipMethodError(f"graphkan not importable ({exc})") from exc
        module = KANLinear(in_f, out_f, grid_size=GRID_SIZE, spline_order=ORDER)

        def spec(m: nn.Module) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
            return m.base_weight, m.scaled_spline_weight(), m.grid, m.bias
    elif name.startswith("naive"):
        need = 12 * rows * in_f * NUM_BASES * 4
        if need > budget:
            raise SkipMethodError(f"needs ~{need / GIB:.1f} GiB > budget")
        module = NaiveKANLinear(in_f, out_f)

        def spec(m: nn.Module) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
            return (m.base_weight, m.spline_weight * m.spline_scaler.unsqueeze(-1), m.grid,
                    None)
    elif name.startswith("flashkan"):
        try:
            import flashkan
            import flashkan.basis as fbasis
            import flashkan.layer as flayer
        except ImportError as exc:
            raise SkipMethodError("flashkan not installed") from exc
        module = flashkan.KANLayer(in_f, out_f, grid_size=GRID_SIZE, spline_order=ORDER)
        if name.endswith("(eager basis)"):
            layer = module

            def eager(x: Tensor) -> Tensor:
                # flashkan compiles its basis at import; swap in its own eager version.
                shipped = flayer.bspline_basis
                flayer.bspline_basis = fbasis.bspline_basis_eager
                try:
                    return layer(x)
                finally:
                    flayer.bspline_basis = shipped

            fn_override = eager
        compiled = False  # as shipped: only the basis is compiled, by flashkan itself

        def spec(m: nn.Module) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
            return m.base_weight, m.spline_weight, _uniform_knots(
                m.in_features, m.spline_weight.dtype), None
    elif name.startswith("inkan"):
        try:
            import inkan
        except ImportError as exc:
            raise SkipMethodError("inkan not installed") from exc
        module = inkan.KANLayer(in_f, out_f, grid_size=GRID_SIZE, spline_order=ORDER,
                                basis_mode="dense", compile_basis="compiled" in name)
        compiled = False  # inkan compiles its basis itself when compile_basis=True

        def spec(m: nn.Module) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
            return m.base_weight, m.spline_weight, _uniform_knots(
                m.in_features, m.weight.dtype), None
    elif name == "pykan":
        # Its forward materialises several (rows, in, out) tensors.
        need = 6 * rows * in_f * out_f * 4
        if need > budget:
            raise SkipMethodError(f"needs ~{need / GIB:.1f} GiB > budget")
        try:
            layer_cls = _import_pykan_layer()
        except ImportError as exc:
            raise SkipMethodError(f"pykan not importable ({exc})") from exc
        module = layer_cls(in_dim=in_f, out_dim=out_f, num=GRID_SIZE, k=ORDER)

        def spec(m: nn.Module) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
            coef = m.scale_sp.t().unsqueeze(-1) * m.coef.permute(1, 0, 2) * m.mask.t()[..., None]
            return (m.scale_base * m.mask).t(), coef, m.grid, None

        pykan_layer = module
        fn_override = lambda x: pykan_layer(x)[0]  # noqa: E731
    else:
        raise ValueError(f"unknown method {name!r}; expected one of {ALL_METHODS}")
    params = [p for p in module.parameters() if p.requires_grad]
    fn = fn_override or module
    if compiled:
        fn = torch.compile(fn)
    return Impl(fn, params, module, spec, in_f)


# ----------------------------------------------------------------------------- exactness
def _silu_np(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sig = 1.0 / (1.0 + np.exp(-x))
    return x * sig, sig * (1.0 + x * (1.0 - sig))


def reference_output(x: np.ndarray, g: np.ndarray, wb: np.ndarray, coef: np.ndarray,
                     knots: np.ndarray, bias: np.ndarray | None) -> tuple[np.ndarray,
                                                                        np.ndarray]:
    """Float64 ``y`` and ``dL/dx`` (``L = sum(y * g)``) from scipy's B-spline elements."""
    from scipy.interpolate import BSpline

    rows, in_f = x.shape
    nb = coef.shape[-1]
    k = knots.shape[1] - nb - 1
    basis = np.zeros((rows, in_f, nb))
    deriv = np.zeros((rows, in_f, nb))
    unique, inverse = np.unique(knots, axis=0, return_inverse=True)
    for u, t in enumerate(unique):
        cols = np.flatnonzero(inverse.reshape(-1) == u)
        pts = x[:, cols]
        for j in range(nb):
            elem = BSpline.basis_element(t[j:j + k + 2], extrapolate=False)
            basis[:, cols, j] = np.nan_to_num(elem(pts), nan=0.0)
            deriv[:, cols, j] = np.nan_to_num(elem.derivative()(pts), nan=0.0)
    s, ds = _silu_np(x)
    flat = coef.reshape(coef.shape[0], -1)  # (out, in * nb)
    y = s @ wb.T + basis.reshape(rows, -1) @ flat.T
    if bias is not None:
        y = y + bias
    grad = ds * (g @ wb) + ((g @ flat).reshape(rows, in_f, nb) * deriv).sum(-1)
    return y, grad


def _float64_twin(name: str, impl: Impl, rows: int, budget: float) -> Impl:
    """The same layer built in float64 (its own float64 grid), with impl's weights."""
    saved = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        out_f = impl.spec(impl.module)[1].shape[0]
        twin = make_impl(name, rows, impl.width, out_f, budget)
    finally:
        torch.set_default_dtype(saved)
    assert twin.module is not None and impl.module is not None
    twin.module.double()  # layers that build float32 buffers regardless stay as they are
    with torch.no_grad():
        mine = dict(impl.module.named_parameters())
        for pname, param in twin.module.named_parameters():
            if param.requires_grad:  # trainable weights; grids keep their float64 values
                param.copy_(mine[pname])
    return twin


def check_exactness(impl: Impl, name: str, rows: int, seed: int, budget: float
                    ) -> dict[str, float | None]:
    """Relative errors of y and dL/dx vs the float64 scipy reference (fp32 and fp64).

    The fp32 layer is compared with the reference on its own (float32) knots and weights;
    the fp64 check builds the layer in float64 from scratch (exact knots), copies the
    weights in, and compares it with the reference on *its* knots.
    """
    if impl.spec is None or impl.module is None:
        return {}
    gen = torch.Generator().manual_seed(seed)
    in_f = impl.width
    x64 = torch.rand(rows, in_f, generator=gen, dtype=torch.float64) * 1.96 - 0.98
    out_f = impl.spec(impl.module)[1].shape[0]
    g64 = torch.randn(rows, out_f, generator=gen, dtype=torch.float64)

    def reference(module: nn.Module) -> tuple[Tensor, Tensor]:
        # The common form is built from a float64 copy (a product such as scaler * coef
        # taken in float32 would already be rounded).
        wb, coef, knots, bias = (None if t is None else t.detach().double().numpy()
                                 for t in impl.spec(copy.deepcopy(module).double()))
        y_ref, gx_ref = reference_output(x64.numpy(), g64.numpy(), wb, coef, knots, bias)
        return torch.from_numpy(y_ref), torch.from_numpy(gx_ref)

    def run(fn: Callable[[Tensor], Tensor], dtype: torch.dtype, module: nn.Module
            ) -> tuple[float, float]:
        y_ref, gx_ref = reference(module)
        x = x64.to(dtype).requires_grad_(True)
        y = fn(x)
        y.backward(g64.to(dtype))
        return H.max_rel_err(y, y_ref), H.max_rel_err(x.grad, gx_ref)

    out: dict[str, float | None] = {}
    out["y_fp32"], out["grad_x_fp32"] = run(impl.fn, torch.float32, impl.module)
    out["y_fp64"] = out["grad_x_fp64"] = None
    if name not in COMPILED:
        try:
            twin = _float64_twin(name, impl, rows, budget)
            assert twin.module is not None
            out["y_fp64"], out["grad_x_fp64"] = run(twin.fn, torch.float64, twin.module)
        except Exception as exc:  # a layer that cannot run in float64 is reported as such
            out["fp64_error"] = f"{type(exc).__name__}: {exc}"  # type: ignore[assignment]
    return out


# ----------------------------------------------------------------------------- running
def parse_shape(spec: str) -> tuple[int, int, int]:
    """``ROWSxINxOUT`` -> (rows, in, out)."""
    try:
        rows, in_f, out_f = (int(v) for v in spec.lower().split("x"))
        if min(rows, in_f, out_f) >= 1:
            return rows, in_f, out_f
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"shape must look like 1024x240x240, received {spec!r}")


def _step(impl: Impl, x: Tensor, g: Tensor) -> Callable[[], None]:
    def step() -> None:
        for p in impl.params:
            p.grad = None
        x.grad = None
        impl.fn(x).backward(g)
    return step


def run_shape(shape: tuple[int, int, int], methods: list[str], args: argparse.Namespace,
              log: Callable[[str], None]) -> dict[str, Any]:
    """Check, time and measure all methods at one shape."""
    rows, in_f, out_f = shape
    torch._dynamo.reset()  # fresh compilation per shape (static shapes)
    name_of_shape = f"{rows}x{in_f}->{out_f}"
    log(f"== {name_of_shape}")
    budget = args.memory_budget_gib * GIB
    gen = torch.Generator().manual_seed(args.seed)
    x = (torch.rand(rows, in_f, generator=gen) * 1.96 - 0.98).requires_grad_(True)
    x_wide = torch.rand(rows, (NUM_BASES + 1) * in_f, generator=gen).requires_grad_(True)
    g = torch.randn(rows, out_f, generator=gen)
    result: dict[str, Any] = {"shape": name_of_shape, "rows": rows, "in": in_f, "out": out_f,
                              "methods": {}}
    steps: dict[str, Callable[[], None]] = {}
    call_s: dict[str, float] = {}
    impls: dict[str, Impl] = {}
    for name in methods:
        entry: dict[str, Any] = {"skipped": None, "exactness": {}}
        result["methods"][name] = entry
        torch.manual_seed(args.seed)
        try:
            impl = make_impl(name, rows, in_f, out_f, budget)
            t0 = time.perf_counter()
            xin = x_wide if impl.width != in_f else x
            _step(impl, xin, g)()  # first call: compilation happens here
            entry["first_call_s"] = time.perf_counter() - t0
            if shape == tuple(args.exact_shape) or args.exact_all:
                # Same rows as the timed shape: a compiled layer is not recompiled.
                entry["exactness"] = check_exactness(impl, name, rows, args.seed + 7,
                                                     budget)
        except SkipMethodError as exc:
            entry["skipped"] = str(exc)
            log(f"   skip {name}: {exc}")
            continue
        except Exception as exc:  # report a broken implementation, keep going
            entry["skipped"] = f"error: {type(exc).__name__}: {exc}"
            log(f"   ERROR {name}: {type(exc).__name__}: {exc}")
            continue
        ex = entry["exactness"]
        if ex:
            log(f"   {name}: rel. err y {ex['y_fp32']:.1e} (fp32) "
                f"{_e(ex.get('y_fp64'))} (fp64), dx {ex['grad_x_fp32']:.1e} / "
                f"{_e(ex.get('grad_x_fp64'))}")
        step = _step(impl, xin, g)
        t0 = time.perf_counter()
        step()  # a second call (compiled, kernels built): too slow to time? which group?
        entry["second_call_s"] = once = time.perf_counter() - t0
        if once > args.max_call_s:
            entry["skipped"] = (f"too slow: one call took {once:.1f} s > "
                                f"--max-call-s {args.max_call_s:g}")
            log(f"   skip {name}: {entry['skipped']}")
            continue
        impls[name] = impl
        steps[name] = step
        call_s[name] = once
    log(f"   timing forward+backward: {len(steps)} methods")
    stats, floor_for = H.interleaved_groups(
        steps, ALL_METHODS[0], call_s, reps=args.reps, warmup=args.warmup,
        min_sample_s=args.min_sample_ms / 1e3, max_total_s=args.max_seconds_per_shape,
        log=log)
    for name, st in stats.items():
        result["methods"][name]["stats"] = st
        result["methods"][name]["ratio"] = H.paired_ratio(st, floor_for.get(name))
        if not args.no_memory:
            # graphkan keeps reusable scratch buffers between calls; free them first so
            # that the measured peak counts them.
            release_workspace()
            result["methods"][name]["peak_bytes"] = H.peak_memory_bytes(steps[name])
    floor = result["methods"].get(ALL_METHODS[0], {})
    for entry in result["methods"].values():
        entry.setdefault("ratio", None)
        peak, fpeak = entry.get("peak_bytes"), floor.get("peak_bytes")
        entry["memory_ratio"] = peak / fpeak if peak is not None and fpeak else None
    return result


def _e(v: float | None) -> str:
    return "—" if v is None else f"{v:.1e}"


# ----------------------------------------------------------------------------- goals
def evaluate_goals(shapes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Issue 3's KANLinear goals at every shape where they apply."""
    goals = []

    def add(goal: str, shape: str, value: float | None, limit: float, le: bool = True
            ) -> None:
        met = None if value is None else (value <= limit if le else value >= limit)
        goals.append({"goal": goal, "shape": shape, "value": value, "limit": limit,
                      "met": met})

    def get(res: dict[str, Any], method: str, key: str) -> Any:
        return res["methods"].get(method, {}).get(key)

    def fastest(res: dict[str, Any], prefix: str) -> dict[str, Any] | None:
        """The entry of the variant with the lowest paired ratio to the floor."""
        timed = [e for m, e in res["methods"].items()
                 if m.startswith(prefix) and e.get("ratio") is not None]
        return min(timed, key=lambda e: e["ratio"], default=None)

    for res in shapes:
        shp = res["shape"]
        best = fastest(res, "graphkan KANLinear")
        if res["in"] == 2:
            add("input layer fwd+bwd <= 1.5 ms (best graphkan)", shp,
                best["stats"].median * 1e3 if best else None, 1.5)
            continue
        add("fwd+bwd <= 1.2x floor (best graphkan)", shp, best["ratio"] if best else None,
            1.2)
        add("eager fwd+bwd <= 2x floor", shp, get(res, "graphkan KANLinear", "ratio"), 2.0)
        add("peak memory <= 1.3x floor's (eager)", shp,
            get(res, "graphkan KANLinear", "memory_ratio"), 1.3)
        for peer in ("flashkan", "inkan"):
            other = fastest(res, peer)
            add(f"faster than {peer} (best graphkan / best {peer})", shp,
                best["ratio"] / other["ratio"] if best and other else None, 1.0)
        for key in ("y_fp32", "grad_x_fp32"):
            ex = res["methods"].get("graphkan KANLinear", {}).get("exactness", {})
            if key in ex:
                add(f"exact: {key} rel. err <= 1e-5 vs float64 scipy", shp, ex[key],
                    REL_TOL_FP32)
    return goals


# ----------------------------------------------------------------------------- output
def render_markdown(payload: dict[str, Any]) -> str:
    """Ratio table, goals, and per-shape details (time, IQR, memory, exactness)."""
    shapes, methods = payload["shapes"], payload["config"]["methods"]
    out = [f"# KAN layer benchmark ({'quick' if payload['config']['quick'] else 'full'})",
           "", H.env_markdown(payload["env"]),
           f"- graphkan KANLinear backend: {payload['env'].get('graphkan_kernels')}", "",
           "Forward+backward per call. Ratios are to the floor "
           "`nn.Linear(9·in, out)` on a precomputed input, in the same run: the median over "
           "rounds of the per-round ratio (both timed moments apart). Cells: "
           "median ms (ratio to floor). '—': skipped (see details).", ""]
    rows = []
    for name in methods:
        row = [name]
        for res in shapes:
            entry = res["methods"].get(name, {})
            st = entry.get("stats")
            if st:
                row.append(f"{H.fmt_ms(st.median)} ({H.fmt_ratio(entry['ratio'])})")
            elif str(entry.get("skipped")).startswith("too slow"):
                row.append(f"≈{H.fmt_ms(entry['second_call_s'])} (1 call)")
            else:
                row.append("—")
        rows.append(row)
    out += [H.markdown_table(["method"] + [r["shape"] for r in shapes], rows), ""]
    out += ["## Peak memory of forward+backward (MiB, ratio to floor)", ""]
    rows = []
    for name in methods:
        row = [name]
        for res in shapes:
            entry = res["methods"].get(name, {})
            peak = entry.get("peak_bytes")
            row.append("—" if peak is None else
                       f"{peak / MIB:.1f} ({H.fmt_ratio(entry.get('memory_ratio'))})")
        rows.append(row)
    out += [H.markdown_table(["method"] + [r["shape"] for r in shapes], rows), ""]
    out += ["## Goals of issue 3", ""]
    rows = [[g["goal"], g["shape"], "—" if g["value"] is None else f"{g['value']:.3g}",
             f"{g['limit']:g}",
             {True: "met", False: "**not met**", None: "not measured"}[g["met"]]]
            for g in payload["goals"]]
    out += [H.markdown_table(["goal", "shape", "value", "limit", "status"], rows), ""]
    out += ["## Exactness (max relative error vs float64 scipy B-splines)", ""]
    rows = []
    for res in shapes:
        for name in methods:
            ex = res["methods"].get(name, {}).get("exactness") or {}
            if ex:
                rows.append([res["shape"], name, _e(ex.get("y_fp32")), _e(ex.get("grad_x_fp32")),
                             _e(ex.get("y_fp64")), _e(ex.get("grad_x_fp64"))])
    out += [H.markdown_table(["shape", "method", "y fp32", "dL/dx fp32", "y fp64",
                              "dL/dx fp64"], rows), ""]
    out += ["## Details", ""]
    for res in shapes:
        out += [f"### {res['shape']}", ""]
        rows = []
        for name in methods:
            entry = res["methods"].get(name)
            if entry is None:
                continue
            st = entry.get("stats")
            if st is None:
                rows.append([name, entry.get("skipped") or "—", "", "", "", ""])
                continue
            rows.append([name, H.fmt_ms(st.median), H.fmt_ms(st.iqr),
                         H.fmt_ratio(entry["ratio"]), f"{st.n}x{st.number}",
                         f"{entry.get('first_call_s', float('nan')):.1f}"])
        out += [H.markdown_table(["method", "fwd+bwd ms", "IQR ms", "× floor", "samples",
                                  "first call s"], rows), ""]
    return "\n".join(out)


def plot(payload: dict[str, Any], path: Path) -> None:
    """Time vs rows·in, log-log, one line per method."""
    series: dict[str, list[tuple[float, float]]] = {}
    ticks = {}
    for res in payload["shapes"]:
        pos = float(res["rows"] * res["in"])
        ticks[pos] = res["shape"]
        for name in payload["config"]["methods"]:
            st = res["methods"].get(name, {}).get("stats")
            if st is not None:
                series.setdefault(name, []).append((pos, st.median * 1e3))
    if series:
        H.plot_loglog(path, [("forward+backward", series)], "rows × in_features",
                      "median time (ms)",
                      f"KAN layers, grid {GRID_SIZE}, order {ORDER} ({payload['env']['cpu']}, "
                      f"{payload['env']['torch_threads']} thread(s))", ticks,
                      references=[ALL_METHODS[0]])


def build_parser() -> argparse.ArgumentParser:
    """The command line (every option documented for --help)."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0] + " See the module docstring for the methods.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="shapes 1024x240x240 and 1024x2x240 only, no torch.compile, no pykan "
                        "(unless named in --methods), few repetitions: finishes in under "
                        "a minute; writes kan_quick.* files")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--shapes", nargs="+", type=parse_shape, metavar="RxIxO",
                   help="rows x in x out (default: 1024x240x240 16384x240x240 1024x2x240)")
    p.add_argument("--methods", nargs="+", choices=ALL_METHODS, metavar="NAME",
                   help=f"subset of methods (default: all installed): {ALL_METHODS}")
    p.add_argument("--no-compile", action="store_true",
                   help="skip the methods that use torch.compile (implied by --quick)")
    p.add_argument("--compile", action="store_true",
                   help="keep the torch.compile methods even with --quick")
    p.add_argument("--reps", type=int, default=None,
                   help="interleaved samples per method (default 25, quick 7)")
    p.add_argument("--warmup", type=int, default=None,
                   help="untimed calls per method first (default 2, quick 1)")
    p.add_argument("--min-sample-ms", type=float, default=None,
                   help="each sample repeats its method until it lasts this long "
                        "(default 10, quick 5)")
    p.add_argument("--max-seconds-per-shape", type=float, default=None,
                   help="lower the repetitions so each shape is timed in about this long "
                        "(default 40, quick 8)")
    p.add_argument("--max-call-s", type=float, default=4.0,
                   help="do not time a method whose second call (compiled, kernels built) "
                        "took longer; that call's time is reported instead")
    p.add_argument("--memory-budget-gib", type=float, default=4.0,
                   help="skip methods whose estimated memory exceeds this")
    p.add_argument("--no-memory", action="store_true", help="do not measure peak memory")
    p.add_argument("--exact-shape", type=parse_shape, default=(1024, 240, 240),
                   help="shape at which exactness is checked")
    p.add_argument("--exact-all", action="store_true", help="check exactness at every shape")
    p.add_argument("--seed", type=int, default=0, help="seed of inputs and weights")
    p.add_argument("--out-dir", type=Path, default=H.RESULTS_DIR,
                   help="where kan[_quick].{json,md,png} go")
    p.add_argument("--name", default=None,
                   help="output file stem (default: the script name, + _quick with --quick)")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    return p


def release_workspace() -> None:
    """Free graphkan's kept scratch buffers (if graphkan is importable)."""
    try:
        from graphkan.nn import release_workspace as release
    except ImportError:
        return
    release()


def _graphkan_kernels() -> str:
    """Whether graphkan's fused C++ kernels are in use (else its torch fallback)."""
    try:
        from graphkan import _kernels
    except ImportError:
        return "graphkan has no _kernels module"
    try:
        if _kernels.available():
            return "fused C++ kernels"
        reason = getattr(_kernels, "unavailable_reason", lambda: None)()
        return f"torch fallback ({reason})"
    except Exception as exc:  # never let a probe stop the benchmark
        return f"unknown ({type(exc).__name__}: {exc})"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the payload also written to JSON."""
    args = build_parser().parse_args(argv)
    argv = sys.argv if argv is None else ["benchmarks/kan.py", *argv]
    q = args.quick
    args.reps = args.reps or (7 if q else 25)
    args.warmup = args.warmup if args.warmup is not None else (1 if q else 2)
    args.min_sample_ms = args.min_sample_ms or (5.0 if q else 10.0)
    args.max_seconds_per_shape = args.max_seconds_per_shape or (8.0 if q else 40.0)
    threads = H.set_threads(args.threads)
    shapes = args.shapes or ([(1024, 240, 240), (1024, 2, 240)] if q else
                             [(1024, 240, 240), (16384, 240, 240), (1024, 2, 240)])
    methods = list(args.methods or ALL_METHODS)
    if (args.no_compile or q) and not args.compile:
        methods = [m for m in methods if m not in COMPILED]
    if q and not args.methods:
        methods.remove("pykan")  # seconds per call: too slow for a one-minute run
    torch._dynamo.config.automatic_dynamic_shapes = False
    torch._dynamo.config.recompile_limit = 64
    env = H.env_info(threads, ["graphkan", "numpy", "scipy", "flashkan", "inkan", "pykan"],
                     argv)
    env["graphkan_kernels"] = _graphkan_kernels()
    log = H.log_to_stderr
    log(f"KAN benchmark: {len(shapes)} shapes, {len(methods)} methods, {threads} thread(s), "
        f"{env['cpu']}")
    start = time.perf_counter()
    results = [run_shape(s, methods, args, log) for s in shapes]
    payload = {
        "env": env,
        "config": {"quick": q, "threads": threads, "reps": args.reps, "warmup": args.warmup,
                   "min_sample_ms": args.min_sample_ms, "grid_size": GRID_SIZE,
                   "spline_order": ORDER, "memory_budget_gib": args.memory_budget_gib,
                   "methods": methods, "memory": "peak of torch profiler allocator events "
                   "during one fwd+bwd, grads reset to None first"},
        "shapes": results,
        "goals": evaluate_goals(results),
        "elapsed_s": time.perf_counter() - start,
    }
    stem = args.name or ("kan_quick" if q else "kan")
    H.write_json(args.out_dir / f"{stem}.json", payload)
    H.write_text(args.out_dir / f"{stem}.md", render_markdown(payload))
    if not args.no_plot:
        plot(payload, args.out_dir / f"{stem}.png")
    log(f"done in {payload['elapsed_s']:.0f} s; wrote {args.out_dir / stem}.*")
    return payload


if __name__ == "__main__":
    main()

"""KANLinear's cost against its grid size: the local route (issue 27) against the same layer
at G = 5, and against the dense block it replaces.

A B-spline layer's dense route builds the ``rows x (G+k)·in`` feature block and multiplies
it with the coefficients, so its cost grows with ``G``; the local route
(``KernelSpec.local``, :func:`graphkan._kernels.local_route`) adds the ``k + 1``
coefficient rows of each input's span, ``(k+1)/(G+k)`` of the dense work. For every grid
size (default 5, 20, 50, 100), spline order (1-4), grid (uniform, and after
``update_grid``: non-uniform knots), row count (1024, 16384), width (240→240, 64→64),
thread count (1, 2) and mode (eager, ``torch.compile``), this times one training step
(forward and backward of every parameter and the input) of

- ``layer G``: ``KANLinear`` as it comes, the route its rule chooses (at G = 5 the dense
  block), and
- ``dense G``: the same layer held on the dense route (``LOCAL_MIN_FUNCTIONS`` raised
  while it is built), what every grid size ran before the local route; only at 1024
  rows, where it stays affordable,

interleaved in one process (every method of a case shares the rounds), and reports the
median and IQR of the per-round ratio over ``layer 5``. Goals (issue 27): ``layer 20``,
``layer 50``, ``layer 100`` within 1.3x, 1.6x and 2.0x of ``layer 5``.

Peak memory of one step (the harness's allocator trace, beyond the inputs and
parameters) is reported over the bytes of the coefficients' gradient, the part of a
step's memory that must grow with G. ``--grid-ops`` also times ``extend_grid`` (G = 50 to
100) and ``update_grid`` at G = 100 on a 240 x 240 layer.

``--quick`` (1024 rows, 240 wide, order 3, uniform grid, eager, one thread, 5 rounds)
runs in about a minute on two idle cores. Run ``python benchmarks/kan_grids.py --help``
for the options.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

try:  # imported as benchmarks.kan_grids (tests) or run as a script
    from benchmarks import _harness as H
except ImportError:  # pragma: no cover - script mode
    import _harness as H  # type: ignore[no-redef]

from graphkan import _kernels
from graphkan.nn import KANLinear

GOALS = {20: 1.3, 50: 1.6, 100: 2.0}
REFERENCE_GRID = 5
MIB = 1024**2


def make_layer(width: int, grid_size: int, order: int, grid: str, dense: bool, x: torch.Tensor,
               seed: int) -> KANLinear:  # fmt: skip
    """A ``width x width`` layer; ``dense`` holds it on the dense route."""
    saved = _kernels.LOCAL_MIN_FUNCTIONS
    if dense:
        _kernels.LOCAL_MIN_FUNCTIONS = 1 << 30
    try:
        torch.manual_seed(seed)
        layer = KANLinear(width, width, grid_size=grid_size, spline_order=order,
                          out_of_grid="ignore")  # fmt: skip
        if grid == "update_grid":
            with torch.no_grad():
                layer.update_grid(x)
        layer.kernel_spec  # noqa: B018 - built now, under the threshold set here
    finally:
        _kernels.LOCAL_MIN_FUNCTIONS = saved
    return layer


def training_step(
    layer: torch.nn.Module, x: torch.Tensor, grad: torch.Tensor
) -> Callable[[], None]:
    def step() -> None:
        for p in layer.parameters():
            p.grad = None
        x.grad = None
        layer(x).backward(grad)

    return step


def measure_case(args: argparse.Namespace, rows: int, width: int, order: int, grid: str,
                 compiled: bool, log: Callable[[str], None]) -> dict[str, Any]:  # fmt: skip
    generator = torch.Generator().manual_seed(args.seed)
    x = (torch.rand(rows, width, generator=generator) * 1.8 - 0.9).requires_grad_()
    grad = torch.randn(rows, width, generator=generator)
    methods: dict[str, Callable[[], None]] = {}
    layers: dict[str, KANLinear] = {}
    for g in args.grids:
        variants = [("layer", False)]
        if g != REFERENCE_GRID and rows <= args.dense_max_rows:
            variants.append(("dense", True))
        for kind, dense in variants:
            layer = make_layer(width, g, order, grid, dense, x.detach(), args.seed)
            name = f"{kind} {g}"
            layers[name] = layer
            module = torch.compile(layer) if compiled else layer
            methods[name] = training_step(module, x, grad)
    for step in methods.values():  # compile and warm before the rounds
        step()
    reference = f"layer {REFERENCE_GRID}"
    stats = H.interleaved(methods, reps=args.reps, warmup=args.warmup,
                          min_sample_s=args.min_sample_ms / 1e3,
                          max_total_s=args.max_seconds_per_case, log=log)  # fmt: skip
    results = []
    for name, s in stats.items():
        layer = layers[name]
        H.release_workspace()
        peak = H.peak_memory_bytes(methods[name])
        coefficients = layer.spline_weight.numel() * layer.spline_weight.element_size()
        results.append({
            "method": name, "grid_size": int(name.split()[1]), "local": layer.kernel_spec.local,
            "median_ms": s.median * 1e3, "iqr_ms": s.iqr * 1e3, "n": s.n,
            "ratio": H.paired_ratio(s, stats[reference]),
            "peak_mb": peak / MIB, "coefficient_grad_mb": coefficients / MIB,
        })  # fmt: skip
    return {"rows": rows, "width": width, "order": order, "grid": grid,
            "mode": "compiled" if compiled else "eager", "methods": results}  # fmt: skip


def grid_operations(log: Callable[[str], None]) -> dict[str, float]:
    """Seconds of extend_grid (50 -> 100) and update_grid at G = 100, 240 x 240."""
    layer = KANLinear(240, 240, grid_size=50)
    x = torch.rand(1024, 240) * 1.8 - 0.9
    start = time.perf_counter()
    layer.extend_grid(100)
    extend = time.perf_counter() - start
    start = time.perf_counter()
    with torch.no_grad():
        layer.update_grid(x)
    update = time.perf_counter() - start
    log(f"  extend_grid 50 -> 100: {extend:.2f} s; update_grid at 100: {update:.2f} s")
    return {"extend_grid_50_to_100_s": extend, "update_grid_100_s": update}


def body(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    cases = []
    for threads in args.threads:
        H.set_threads(threads)
        for rows in args.rows:
            for width in args.widths:
                for order in args.orders:
                    for grid in args.grid_kinds:
                        for compiled in [False, True] if args.use_compile else [False]:
                            log(
                                f"{H.threads_label(threads)}, {rows} x {width} -> {width}, "
                                f"order {order}, {grid}, {'compiled' if compiled else 'eager'}"
                            )
                            case = measure_case(args, rows, width, order, grid, compiled, log)
                            case["threads"] = threads
                            cases.append(case)
    extra = {}
    if args.grid_ops:  # on the first thread count: BLAS and LAPACK threads, timed once
        H.set_threads(args.threads[0])
        extra = {**grid_operations(log), "grid_ops_threads": args.threads[0]}
    return {
        "cases": cases,
        **extra,
        "config": {"local_min_functions": _kernels.LOCAL_MIN_FUNCTIONS},
    }


def goal_rows(payload: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for case in payload["cases"]:
        for m in case["methods"]:
            goal = GOALS.get(m["grid_size"])
            if not m["method"].startswith("layer") or goal is None:
                continue
            met = m["ratio"] is not None and m["ratio"] <= goal
            rows.append([case["threads"], case["rows"], case["width"], case["order"], case["grid"],
                         case["mode"], m["grid_size"], H.fmt_ratio(m["ratio"]), f"<= {goal}",
                         "met" if met else "NOT met"])  # fmt: skip
    return rows


def render(payload: dict[str, Any]) -> str:
    lines = ["# KANLinear against its grid size: the local route (issue 27)", "",
             H.env_markdown(payload["env"]), "",
             f"Local route from G + k >= {payload['config']['local_min_functions']} functions "
             "per input (`graphkan._kernels.LOCAL_MIN_FUNCTIONS`). Ratios: the median over "
             "rounds of each method's training step over `layer 5`'s in the same round.",
             ""]  # fmt: skip
    table = []
    for case in payload["cases"]:
        for m in case["methods"]:
            table.append([case["threads"], case["rows"], case["width"], case["order"],
                          case["grid"], case["mode"], m["method"],
                          "local" if m["local"] else "dense", f"{m['median_ms']:.2f}",
                          f"{m['iqr_ms']:.2f}", H.fmt_ratio(m["ratio"]),
                          f"{m['peak_mb']:.1f}", f"{m['coefficient_grad_mb']:.1f}"])  # fmt: skip
    lines.append(H.markdown_table(
        ["threads", "rows", "width", "k", "grid", "mode", "method", "route", "median ms",
         "IQR ms", "/ layer 5", "peak MiB", "dW MiB"], table))  # fmt: skip
    lines += ["", "## Goals", "", H.markdown_table(
        ["threads", "rows", "width", "k", "grid", "mode", "G", "ratio", "goal", ""],
        goal_rows(payload))]  # fmt: skip
    if "extend_grid_50_to_100_s" in payload:
        threads = payload.get("grid_ops_threads", "?")
        lines += ["", f"`extend_grid` 50 → 100 at 240 × 240: "
                  f"{payload['extend_grid_50_to_100_s']:.2f} s; `update_grid` at G = 100 "
                  f"(1024 samples): {payload['update_grid_100_s']:.2f} s ({threads} "
                  "thread(s))."]  # fmt: skip
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    parser = H.benchmark_parser(
        __doc__, "kan_grids",
        full=H.Rounds(reps=9, warmup=2, min_sample_ms=20.0, max_seconds_per_case=40.0),
        quick=H.Rounds(reps=5, warmup=1, min_sample_ms=10.0, max_seconds_per_case=20.0),
        quick_help="1024 rows, 240 wide, order 3, uniform grid, eager, one thread",
        threads=(1, 2), plot=False, quick_threads=(1,),
    )  # fmt: skip
    parser.add_argument(
        "--grids",
        type=int,
        nargs="+",
        default=[5, 20, 50, 100],
        help="grid sizes G (the first ratio's reference is G = 5)",
    )
    parser.add_argument(
        "--orders",
        type=int,
        nargs="+",
        default=None,
        help="spline orders (default 1 2 3 4; quick 3)",
    )
    parser.add_argument(
        "--rows",
        type=int,
        nargs="+",
        default=None,
        help="batch rows (default 1024 16384; quick 1024)",
    )
    parser.add_argument(
        "--widths",
        type=int,
        nargs="+",
        default=None,
        help="in = out features (default 240 64; quick 240)",
    )
    parser.add_argument(
        "--grid-kinds",
        nargs="+",
        choices=["uniform", "update_grid"],
        default=None,
        help="default both; quick uniform",
    )
    parser.add_argument(
        "--dense-max-rows",
        type=int,
        default=1024,
        help="time the dense-route layers only up to this many rows",
    )
    parser.add_argument(
        "--grid-ops",
        action="store_true",
        help="also time extend_grid 50 -> 100 and update_grid at G = 100",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = build_parser()

    def run(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
        if REFERENCE_GRID not in args.grids:
            raise SystemExit(f"--grids must include the reference G = {REFERENCE_GRID}")
        args.orders = args.orders or ([3] if args.quick else [1, 2, 3, 4])
        args.rows = args.rows or ([1024] if args.quick else [1024, 16384])
        args.widths = args.widths or ([240] if args.quick else [240, 64])
        args.grid_kinds = args.grid_kinds or (["uniform"] if args.quick else
                                              ["uniform", "update_grid"])  # fmt: skip
        return body(args, log)

    return H.run_benchmark(parser, argv, __file__, ["torch", "graphkan"], run, render)


if __name__ == "__main__":
    main()

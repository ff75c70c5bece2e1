"""KANLinear on every grid size, spline order and grid against its own matrix-product floor.

For grid size ``G`` and order ``k`` the layer's floor is ``nn.Linear((G+k+1)*in, out)`` on
a precomputed input of that width (the one product any implementation must do). For
every grid size (default 3, 5, 8, 10) and order (1-4), on the uniform grid and after
``update_grid`` (which makes the grid non-uniform: the case every KAN user meets), eager
and under ``torch.compile``, at 1024 and 16384 rows, on 1 and 2 threads, this times
graphkan's forward+backward and its floor interleaved in one process (the four layer
variants of one ``(rows, G, k)`` and their floor share the rounds), and reports:

- the median and IQR of the per-round ratio layer / floor;
- the speed-up from 1 to 2 threads of the layer and of the floor, side by side (a layer
  that scales like its floor keeps its ratio);
- peak memory of one forward+backward over the floor's peak, and over the memory floor
  ``y + dL/dx + dL/dθ`` (output, input gradient, gradient of the ``(G+k+1)·in·out + out``
  parameters: what any implementation must allocate in the step);
- exactness of every grid size, order and grid against float64 scipy B-splines
  (``scipy.interpolate.BSpline.basis_element`` on the layer's own knots), in float64
  and in float32;
- the goals of issue 13 (ratio <= 1.3, 2-thread ratio at most 0.1 above the 1-thread
  one, peak memory <= 1.3x the floor's, float64 within 1e-12 of scipy, float32 within
  1e-5).

Duration. The default run does 16 ``(G, k)`` pairs x 2 row counts x 2 thread counts,
each with 5 methods; its cost is dominated by the 16384-row floor products
(``16384 x (G+k+1)·240 x 240``, three per step), so the rounds at 16384 rows are capped
by ``--max-seconds-per-case`` (default 25 s per group and thread count: about 8 rounds on
one thread) while the cheap 1024-row groups get the full ``--reps`` (15). Estimated from
the floor's arithmetic at about 100 GFLOP/s per core (the rate the 1024×2160→240 floor
runs at here when the machine is idle; 57-67 GFLOP/s were measured under a load average
of 4.7), plus the warm-up calls, one profiled step per method for memory and about 1 s
per compilation (64 of them): about 22-25 minutes on 2 idle cores. ``--quick`` (1024
rows, grid sizes 3 and 10, eager only, 5 rounds) runs in about a minute on idle cores
(108 s under a load average of 4.7).

Run ``python benchmarks/kan_orders.py --help`` for the options.
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

try:  # imported as benchmarks.kan_orders (tests) or run as a script
    from benchmarks import _harness as H
    from benchmarks.kan_layer import WarmFloor, reference_output
except ImportError:  # pragma: no cover - script mode
    import _harness as H  # type: ignore[no-redef]
    from kan_layer import WarmFloor, reference_output  # type: ignore[no-redef]

from graphkan.nn import KANLinear

MIB = 1024**2
GRIDS = ("uniform", "update_grid")
FLOOR = "floor"
WARM_FLOOR = "floor, warm buffers"
LIMIT_RATIO = 1.3
LIMIT_THREADS = 0.1
LIMIT_MEMORY = 1.3
# What names a cell apart from its thread count (the speed-ups pair cells on these).
CELL_KEYS = ("rows", "grid_size", "order", "grid", "mode")


def variants(grids: list[str], compiled: bool) -> list[str]:
    """The layer variants timed against one floor: each grid, eager (and compiled)."""
    names = []
    for grid in grids:
        names.append(grid)
        if compiled:
            names.append(f"{grid} (compiled)")
    return names


def memory_floor_bytes(rows: int, in_f: int, out_f: int, width: int) -> int:
    """``y + dL/dx + dL/dθ`` with ``θ`` the ``width·in·out + out`` minimal parameters."""
    return 4 * (rows * out_f + rows * in_f + width * in_f * out_f + out_f)


def build_group(
    rows: int,
    in_f: int,
    out_f: int,
    grid_size: int,
    order: int,
    names: list[str],
    seed: int,
    warm_floor: bool = False,
) -> tuple[dict[str, Callable[[], None]], dict[str, KANLinear]]:
    """The floor and every layer variant of one ``(rows, G, k)`` as forward+backward steps.

    All layers start from the same weights (same seed); the ``update_grid`` ones have their
    grid moved to the data (``x``), which makes it non-uniform. With ``warm_floor`` the
    floor's products are also timed into buffers kept between calls
    (:class:`kan_layer.WarmFloor`: no allocation, no first-touch page faults).

    Returns:
        ``(steps, layers)``: name -> step, and name -> the (uncompiled) layer.
    """
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(rows, in_f, generator=gen) * 1.8 - 0.9
    g = torch.randn(rows, out_f, generator=gen)
    width = grid_size + order + 1
    floor = nn.Linear(width * in_f, out_f)
    block = torch.randn(rows, width * in_f, generator=gen, requires_grad=True)
    steps: dict[str, Callable[[], None]] = {}

    def floor_step() -> None:
        floor.weight.grad = floor.bias.grad = block.grad = None
        floor(block).backward(g)

    steps[FLOOR] = floor_step
    if warm_floor:
        steps[WARM_FLOOR] = WarmFloor(floor, rows).step(block, g)
    layers: dict[str, KANLinear] = {}
    for name in names:
        torch.manual_seed(seed)
        layer = KANLinear(in_f, out_f, grid_size=grid_size, spline_order=order)
        if name.startswith("update_grid"):
            layer.update_grid(x)
        fn = torch.compile(layer) if name.endswith("(compiled)") else layer
        xr = x.clone().requires_grad_(True)
        steps[name] = _layer_step(layer, fn, xr, g)
        layers[name] = layer
    return steps, layers


def exactness(layer: KANLinear, rows: int, seed: int) -> dict[str, float]:
    """Relative errors of y and dL/dx against float64 scipy B-splines, in float64 (the
    layer converted, same knots and weights) and in float32 (the layer as timed).

    Inputs are drawn inside each input's own grid (``update_grid`` grids differ per
    input); the reference is :func:`kan_layer.reference_output`, built from
    ``scipy.interpolate.BSpline.basis_element`` on the float64 layer's knots.
    """
    k = layer.spline_order
    twin = copy.deepcopy(layer).double()
    knots = twin.grid.detach()
    lo, hi = knots[:, k], knots[:, -k - 1]
    gen = torch.Generator().manual_seed(seed)
    unit = 0.001 + 0.998 * torch.rand(rows, knots.shape[0], generator=gen, dtype=torch.float64)
    x64 = lo + (hi - lo) * unit
    g64 = torch.randn(rows, layer.out_features, generator=gen, dtype=torch.float64)
    spec = (twin.base_weight, twin.scaled_spline_weight(), knots, twin.bias)
    y_ref, gx_ref = reference_output(
        x64.numpy(), g64.numpy(), *(None if t is None else t.detach().numpy() for t in spec)
    )
    y_ref, gx_ref = torch.from_numpy(y_ref), torch.from_numpy(gx_ref)
    out = {}
    for label, module, dtype in (("fp64", twin, torch.float64), ("fp32", layer, torch.float32)):
        x = x64.to(dtype, copy=True).requires_grad_(True)  # a leaf of its own
        module(x).backward(g64.to(dtype))
        out[f"y_{label}"] = H.max_rel_err(module(x.detach()), y_ref)
        out[f"grad_x_{label}"] = H.max_rel_err(x.grad, gx_ref)
    return out


def _layer_step(
    layer: nn.Module, fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, g: torch.Tensor
) -> Callable[[], None]:
    params = list(layer.parameters())

    def step() -> None:
        for p in params:
            p.grad = None
        x.grad = None
        fn(x).backward(g)

    return step


def _iqr(values: list[float]) -> list[float]:
    summary = H.summarize(values, number=1)
    return [summary.q1, summary.q3]


def run_group(
    rows: int, grid_size: int, order: int, args: argparse.Namespace, log: Callable[[str], None]
) -> list[dict[str, Any]]:
    """One ``(rows, G, k)`` on every thread count: one record per variant and count."""
    torch._dynamo.reset()  # each group compiles its own layers (guard lists stay short)
    names = variants(args.grids, args.use_compile)
    steps, layers = build_group(
        rows,
        args.in_features,
        args.out_features,
        grid_size,
        order,
        names,
        args.seed,
        warm_floor=args.warm_floor,
    )
    exact: dict[str, dict[str, float]] = {}
    if not args.no_exact and rows == args.rows[0]:  # the same layers at every row count
        for name, layer in layers.items():
            if not name.endswith("(compiled)"):  # compiled: the same layer
                exact[name] = exactness(layer, args.exact_rows, args.seed + 7)
    width = grid_size + order + 1
    mem_floor = memory_floor_bytes(rows, args.in_features, args.out_features, width)
    records = []
    for threads in args.threads:
        H.set_threads(threads)
        H.release_workspace()
        stats = H.interleaved(
            steps,
            reps=args.reps,
            warmup=args.warmup,
            min_sample_s=args.min_sample_ms / 1e3,
            max_total_s=args.max_seconds_per_case,
        )
        peaks: dict[str, int] = {}
        if not args.no_memory:
            for name, step in steps.items():
                if name == WARM_FLOOR:
                    continue  # its buffers live outside the step: nothing to measure
                H.release_workspace()  # graphkan's kept buffers are counted in its peak
                peaks[name] = H.peak_memory_bytes(step)
        floor = stats[FLOOR]
        for name in names:
            st = stats[name]
            per_round = [a / b for a, b in zip(st.samples, floor.samples, strict=True)]
            peak = peaks.get(name)
            record = {
                "rows": rows,
                "grid_size": grid_size,
                "order": order,
                "grid": name.split()[0],
                "mode": "compiled" if name.endswith("(compiled)") else "eager",
                "threads": threads,
                "layer_ms": st.median * 1e3,
                "floor_ms": floor.median * 1e3,
                "ratio": H.paired_ratio(st, floor),
                "ratio_iqr": _iqr(per_round),
                # Over the warm-buffer floor (same rounds): the arithmetic alone.
                "ratio_warm": H.paired_ratio(st, stats[WARM_FLOOR])
                if WARM_FLOOR in stats
                else None,
                "rounds": st.n,
                "peak_bytes": peak,
                "floor_peak_bytes": peaks.get(FLOOR),
                "memory_floor_bytes": mem_floor,
                "memory_ratio": peak / peaks[FLOOR] if peak is not None and peaks[FLOOR] else None,
                "memory_floor_ratio": peak / mem_floor if peak is not None else None,
                "exactness": exact.get(name) if threads == args.threads[0] else None,
                "layer_samples": st.samples,
                "floor_samples": floor.samples,
            }
            records.append(record)
            mem = record["memory_ratio"]
            log(
                f"rows {rows:5d} G {grid_size:2d} k {order} {name:24s} {threads}T: "
                f"ratio {record['ratio']:.2f} (IQR {record['ratio_iqr'][0]:.2f}-"
                f"{record['ratio_iqr'][1]:.2f}, n={st.n})"
                + ("" if mem is None else f", memory {mem:.2f}x floor")
            )
    return records


def _find(results: list[dict[str, Any]], **key: Any) -> dict[str, Any] | None:
    for r in results:
        if all(r[k] == v for k, v in key.items()):
            return r
    return None


def speedups(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Time on 1 thread over time on 2, of the layer and of its floor, per cell."""
    out = []
    for r in results:
        if r["threads"] != 1:
            continue
        key = {k: r[k] for k in CELL_KEYS}
        two = _find(results, threads=2, **key)
        if two is None:
            continue
        warm = r.get("ratio_warm"), two.get("ratio_warm")
        out.append(
            {
                **key,
                "layer": r["layer_ms"] / two["layer_ms"],
                "floor": r["floor_ms"] / two["floor_ms"],
                "ratio_change": two["ratio"] - r["ratio"],
                # Over the warm-buffer floor (--warm-floor): the same comparison without
                # the floor's page faults on its fresh buffers, which two threads share.
                "ratio_change_warm": None if None in warm else warm[1] - warm[0],
            }
        )
    return out


def thread_changes(ups: list[dict[str, Any]], key: str = "ratio_change") -> list[dict[str, Any]]:
    """Per row count, the distribution over the cells of the 2-thread ratio minus the
    1-thread ratio (``key``: ``ratio_change`` or ``ratio_change_warm``). A thread penalty
    moves the whole distribution (its median); run-to-run noise spreads the cells around
    it, so a few cells beyond the limit with a median near 0 read as noise."""
    out = []
    for rows in sorted({s["rows"] for s in ups}):
        values = [s[key] for s in ups if s["rows"] == rows and s[key] is not None]
        if not values:
            continue
        summary = H.summarize(values, number=1)
        out.append(
            {
                "rows": rows,
                "cells": len(values),
                "median": summary.median,
                "q1": summary.q1,
                "q3": summary.q3,
                "min": min(values),
                "max": max(values),
                "above_limit": sum(v > LIMIT_THREADS for v in values),
            }
        )
    return out


def evaluate_goals(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Issue 13's goals, one line per goal with its worst cell and how many cells miss."""
    goals = []

    def add(goal: str, values: list[tuple[str, float]], limit: float) -> None:
        misses = [(cell, v) for cell, v in values if v > limit]
        worst = max(values, key=lambda cv: cv[1], default=None)
        goals.append(
            {
                "goal": goal,
                "limit": limit,
                "cells": len(values),
                "missed": len(misses),
                "worst": worst[1] if worst else None,
                "worst_cell": worst[0] if worst else None,
                "met": None if not values else not misses,
            }
        )

    def cell(r: dict[str, Any]) -> str:
        return f"{r['rows']} rows, G={r['grid_size']}, k={r['order']}, {r['grid']}, {r['mode']}" + (
            f", {r['threads']}T" if "threads" in r else ""
        )

    add(
        "fwd+bwd <= 1.3x its floor",
        [(cell(r), r["ratio"]) for r in results if r["ratio"] is not None],
        LIMIT_RATIO,
    )
    ups = speedups(results)
    add(
        "ratio on 2 threads - ratio on 1 thread <= 0.1",
        [(cell(s), s["ratio_change"]) for s in ups],
        LIMIT_THREADS,
    )
    warm = [(cell(s), s["ratio_change_warm"]) for s in ups if s["ratio_change_warm"] is not None]
    if warm:
        add("over the warm floor: ratio on 2 threads - on 1 thread <= 0.1", warm, LIMIT_THREADS)
    for key, limit in (
        ("y_fp64", 1e-12),
        ("grad_x_fp64", 1e-12),
        ("y_fp32", 1e-5),
        ("grad_x_fp32", 1e-5),
    ):
        add(
            f"exact: {key} rel. err <= {limit:g} vs float64 scipy",
            [(cell(r), r["exactness"][key]) for r in results if r.get("exactness")],
            limit,
        )
    add(
        "peak memory <= 1.3x the floor's",
        [(cell(r), r["memory_ratio"]) for r in results if r["memory_ratio"] is not None],
        LIMIT_MEMORY,
    )
    return goals


def render_markdown(payload: dict[str, Any]) -> str:
    """Ratio tables per rows, threads and mode; speed-ups; memory; goals."""
    cfg = payload["config"]
    results = payload["results"]
    modes = ["eager"] + (["compiled"] if cfg["use_compile"] else [])
    lines = [
        "# KANLinear on every grid size, order and grid: fwd+bwd over its own floor",
        "",
        H.env_markdown(payload["env"]),
        "",
        f"{cfg['in_features']} -> {cfg['out_features']}. Cells: the median over "
        "interleaved rounds of the per-round ratio of graphkan's forward+backward to its "
        "floor `nn.Linear((G+k+1)·in, out)` on a precomputed input (IQR in brackets). "
        "'update_grid': the grid moved to the data by `KANLinear.update_grid` "
        "(non-uniform)."
        + (
            " 'warm': the same layer over the floor's products into warm, reused buffers "
            "(`out=`, no autograd, no allocation): the ratio of arithmetic alone."
            if cfg.get("warm_floor")
            else ""
        ),
        "",
    ]
    orders = cfg["orders"]
    for rows in cfg["rows"]:
        for threads in cfg["threads"]:
            for mode in modes:
                lines += [f"## {rows} rows, {H.threads_label(threads)}, {mode}", ""]
                table = []
                for grid_size in cfg["grid_sizes"]:
                    for grid in cfg["grids"]:
                        cells = [f"G={grid_size}, {grid}"]
                        for order in orders:
                            r = _find(
                                results,
                                rows=rows,
                                threads=threads,
                                mode=mode,
                                grid_size=grid_size,
                                grid=grid,
                                order=order,
                            )
                            if r is None:
                                cells.append("—")
                                continue
                            low, high = r["ratio_iqr"]
                            warm = r.get("ratio_warm")
                            cells.append(
                                f"{r['ratio']:.2f} [{low:.2f}–{high:.2f}]"
                                + ("" if warm is None else f", warm {warm:.2f}")
                            )
                        table.append(cells)
                lines += [H.markdown_table(["grid", *(f"order {k}" for k in orders)], table), ""]
    ups = speedups(results)
    if ups:
        lines += [
            "## Speed-up from 1 to 2 threads: layer / floor",
            "",
            "Cells: time on 1 thread over time on 2, of the layer and of its floor (each "
            "a ratio of medians of its own rounds). Equal numbers: the layer scales as its "
            "floor does.",
            "",
        ]
        for rows in cfg["rows"]:
            for mode in modes:
                lines += [f"### {rows} rows, {mode}", ""]
                table = []
                for grid_size in cfg["grid_sizes"]:
                    for grid in cfg["grids"]:
                        cells = [f"G={grid_size}, {grid}"]
                        for order in orders:
                            s = _find(
                                ups,
                                rows=rows,
                                mode=mode,
                                grid_size=grid_size,
                                grid=grid,
                                order=order,
                            )
                            cells.append(
                                "—" if s is None else f"{s['layer']:.2f} / {s['floor']:.2f}"
                            )
                        table.append(cells)
                lines += [H.markdown_table(["grid", *(f"order {k}" for k in orders)], table), ""]
        lines += [
            "### The thread change over all cells",
            "",
            "The ratio on 2 threads minus the ratio on 1 thread (the goal: <= "
            f"{LIMIT_THREADS}), its distribution over the cells of each row count: a "
            "penalty of two threads would move the median; noise spreads the cells around "
            "it.",
            "",
        ]
        table = []
        for floor, key in (("floor", "ratio_change"), ("warm floor", "ratio_change_warm")):
            for t in thread_changes(ups, key):
                table.append(
                    [
                        str(t["rows"]),
                        floor,
                        str(t["cells"]),
                        f"{t['median']:+.3f}",
                        f"{t['q1']:+.3f} to {t['q3']:+.3f}",
                        f"{t['min']:+.3f} to {t['max']:+.3f}",
                        f"{t['above_limit']}",
                    ]
                )
        headers = ["rows", "over", "cells", "median", "IQR", "range", f"> +{LIMIT_THREADS}"]
        lines += [H.markdown_table(headers, table), ""]
    if any(r["peak_bytes"] is not None for r in results):
        lines += [
            "## Peak memory of forward+backward",
            "",
            "Cells: peak over the floor's measured peak / peak over the memory floor "
            "(output + input gradient + gradient of the (G+k+1)·in·out + out parameters), "
            f"on {H.threads_label(cfg['threads'][0])}.",
            "",
        ]
        for rows in cfg["rows"]:
            for mode in modes:
                lines += [f"### {rows} rows, {mode}", ""]
                table = []
                for grid_size in cfg["grid_sizes"]:
                    for grid in cfg["grids"]:
                        cells = [f"G={grid_size}, {grid}"]
                        for order in orders:
                            r = _find(
                                results,
                                rows=rows,
                                threads=cfg["threads"][0],
                                mode=mode,
                                grid_size=grid_size,
                                grid=grid,
                                order=order,
                            )
                            if r is None or r["memory_ratio"] is None:
                                cells.append("—")
                            else:
                                cells.append(
                                    f"{r['memory_ratio']:.2f} / {r['memory_floor_ratio']:.2f}"
                                )
                        table.append(cells)
                lines += [H.markdown_table(["grid", *(f"order {k}" for k in orders)], table), ""]
    exact = [r for r in results if r.get("exactness")]
    if exact:
        lines += [
            "## Exactness against float64 scipy B-splines",
            "",
            "Cells: the larger relative error of y and dL/dx, float64 layer / float32 layer "
            f"({cfg['exact_rows']} rows inside the grid, eager).",
            "",
        ]
        table = []
        for grid_size in cfg["grid_sizes"]:
            for grid in cfg["grids"]:
                cells = [f"G={grid_size}, {grid}"]
                for order in orders:
                    r = _find(exact, grid_size=grid_size, grid=grid, order=order, mode="eager")
                    if r is None:
                        cells.append("—")
                        continue
                    e = r["exactness"]
                    cells.append(
                        f"{max(e['y_fp64'], e['grad_x_fp64']):.1e} / "
                        f"{max(e['y_fp32'], e['grad_x_fp32']):.1e}"
                    )
                table.append(cells)
        lines += [H.markdown_table(["grid", *(f"order {k}" for k in orders)], table), ""]
    lines += ["## Goals of issue 13", ""]
    lines += [H.goals_table(payload["goals"]), ""]
    return "\n".join(lines)


FULL = H.Rounds(reps=15, warmup=2, min_sample_ms=20.0, max_seconds_per_case=25.0)
QUICK = H.Rounds(reps=5, warmup=1, min_sample_ms=5.0, max_seconds_per_case=3.0)


def build_parser() -> argparse.ArgumentParser:
    """The command line (every option documented for --help)."""
    p = H.benchmark_parser(
        __doc__,
        "kan_orders",
        FULL,
        QUICK,
        threads=(1, 2),
        plot=False,
        quick_help="1024 rows, grid sizes 3 and 10, eager only, 5 rounds: about a minute",
    )
    p.add_argument(
        "--rows",
        type=int,
        nargs="+",
        default=None,
        help="batch rows (default 1024 16384; quick 1024)",
    )
    p.add_argument(
        "--grid-sizes",
        type=int,
        nargs="+",
        default=None,
        help="grid intervals G (default 3 5 8 10; quick 3 10)",
    )
    p.add_argument("--orders", type=int, nargs="+", default=[1, 2, 3, 4], help="spline orders k")
    p.add_argument(
        "--grids",
        nargs="+",
        choices=GRIDS,
        default=list(GRIDS),
        help="uniform grid and/or after update_grid",
    )
    p.add_argument("--in-features", type=int, default=240, help="layer inputs")
    p.add_argument("--out-features", type=int, default=240, help="layer outputs")
    p.add_argument("--no-memory", action="store_true", help="do not measure peak memory")
    p.add_argument(
        "--exact-rows",
        type=int,
        default=128,
        help="rows of the exactness check against float64 scipy (each grid size, order "
        "and grid, eager, once)",
    )
    p.add_argument("--no-exact", action="store_true", help="skip the exactness check")
    p.add_argument(
        "--warm-floor",
        action="store_true",
        help="also time the floor into warm, reused buffers (out=, no autograd) and report "
        "each layer over it: the allocator's share of the ratio (about +20%% time)",
    )
    return p


def run(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    """Every ``(rows, G, k)`` group (the body of :func:`_harness.run_benchmark`)."""
    args.rows = args.rows or ([1024] if args.quick else [1024, 16384])
    args.grid_sizes = args.grid_sizes or ([3, 10] if args.quick else [3, 5, 8, 10])
    results = []
    for rows in args.rows:
        for grid_size in args.grid_sizes:
            for order in args.orders:
                results += run_group(rows, grid_size, order, args, log)
    return {
        "config": {"rows": args.rows, "grid_sizes": args.grid_sizes},
        "results": results,
        "speedups": speedups(results),
        "goals": evaluate_goals(results),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the payload also written to JSON."""
    return H.run_benchmark(
        build_parser(), argv, "benchmarks/kan_orders.py", ["graphkan"], run, render_markdown
    )


if __name__ == "__main__":
    main()

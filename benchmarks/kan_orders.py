"""KANLinear on every spline order and grid against its own matrix-product floor.

For grid size ``G`` and order ``k`` the layer's floor is ``nn.Linear((G+k+1)*in, out)`` on
a precomputed input of that width (the one product any implementation must do). For
every order 1-4, on the uniform grid and after ``update_grid`` (which makes the grid
non-uniform: the case every KAN user meets), this times graphkan's forward+backward and
its floor interleaved in one process, and reports the median and IQR of the per-round
ratio, at 1 and 2 threads.

Run ``python benchmarks/kan_orders.py --help`` for the options.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

try:  # imported as benchmarks.kan_orders (tests) or run as a script
    from benchmarks import _harness as H
except ImportError:  # pragma: no cover - script mode
    import _harness as H  # type: ignore[no-redef]

from graphkan.nn import KANLinear, release_workspace

GRIDS = ("uniform", "update_grid")


def cases(
    rows: int, in_f: int, out_f: int, grid_size: int, order: int, grid: str, seed: int
) -> dict[str, Any]:
    """The layer and its floor as zero-argument forward+backward steps."""
    torch.manual_seed(seed)
    layer = KANLinear(in_f, out_f, grid_size=grid_size, spline_order=order)
    x = torch.rand(rows, in_f) * 1.8 - 0.9
    if grid == "update_grid":
        layer.update_grid(x)
    x.requires_grad_()
    width = grid_size + order + 1
    floor = nn.Linear(width * in_f, out_f)
    block = torch.randn(rows, width * in_f, requires_grad=True)
    g = torch.randn(rows, out_f)

    def kan() -> None:
        layer(x).backward(g)

    def floor_step() -> None:
        floor(block).backward(g)

    return {"graphkan": kan, "floor": floor_step}


def run(args: argparse.Namespace) -> dict[str, Any]:
    results = []
    for threads in args.threads:
        H.set_threads(threads)
        for rows in args.rows:
            for order in args.orders:
                for grid in GRIDS:
                    release_workspace()
                    steps = cases(
                        rows,
                        args.in_features,
                        args.out_features,
                        args.grid_size,
                        order,
                        grid,
                        args.seed,
                    )
                    stats = H.interleaved(
                        steps, reps=args.reps, warmup=2, min_sample_s=args.min_sample_ms / 1e3
                    )
                    ratio = H.paired_ratio(stats["graphkan"], stats["floor"])
                    ratios = [
                        a / b
                        for a, b in zip(
                            stats["graphkan"].samples, stats["floor"].samples, strict=True
                        )
                    ]
                    ratios.sort()
                    quart = len(ratios) // 4
                    record = {
                        "threads": threads,
                        "rows": rows,
                        "order": order,
                        "grid": grid,
                        "graphkan_ms": stats["graphkan"].median * 1e3,
                        "floor_ms": stats["floor"].median * 1e3,
                        "ratio": ratio,
                        "ratio_iqr": [ratios[quart], ratios[-quart - 1]],
                    }
                    results.append(record)
                    H.log_to_stderr(
                        f"threads {threads} rows {rows} order {order} {grid:11s} "
                        f"ratio {ratio:.2f} (IQR {ratios[quart]:.2f}-{ratios[-quart - 1]:.2f})"
                    )
    env = H.env_info(max(args.threads), ["graphkan"], sys.argv)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    return {"env": env, "args": settings, "results": results}


def render_markdown(payload: dict[str, Any]) -> str:
    args = payload["args"]
    lines = [
        "# KANLinear on every order and grid: fwd+bwd over its own floor",
        "",
        H.env_markdown(payload["env"]),
        "",
        f"{args['in_features']} -> {args['out_features']}, grid size {args['grid_size']}. "
        "Cells: the median over interleaved rounds of the per-round ratio of graphkan's "
        "forward+backward to the floor `nn.Linear((G+k+1)·in, out)` on a precomputed input "
        "(IQR in brackets).",
        "",
    ]
    for threads in args["threads"]:
        for rows in args["rows"]:
            lines.append(f"## {rows} rows, {threads} thread{'s' if threads > 1 else ''}")
            lines.append("")
            header = ["grid", *(f"order {k}" for k in args["orders"])]
            table = []
            for grid in GRIDS:
                cells = [grid]
                for order in args["orders"]:
                    (r,) = [
                        r
                        for r in payload["results"]
                        if (r["threads"], r["rows"], r["order"], r["grid"])
                        == (threads, rows, order, grid)
                    ]
                    low, high = r["ratio_iqr"]
                    cells.append(f"{r['ratio']:.2f} [{low:.2f}–{high:.2f}]")
                table.append(cells)
            lines.append(H.markdown_table(header, table))
            lines.append("")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="KANLinear forward+backward over its floor for every order and grid.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads")
    p.add_argument("--rows", type=int, nargs="+", default=[1024, 16384], help="batch rows")
    p.add_argument("--orders", type=int, nargs="+", default=[1, 2, 3, 4], help="spline orders")
    p.add_argument("--in-features", type=int, default=240, help="layer inputs")
    p.add_argument("--out-features", type=int, default=240, help="layer outputs")
    p.add_argument("--grid-size", type=int, default=5, help="grid intervals G")
    p.add_argument("--reps", type=int, default=15, help="interleaved samples per method")
    p.add_argument(
        "--min-sample-ms",
        type=float,
        default=30.0,
        help="each sample repeats its step until it lasts this long",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--out-dir",
        type=Path,
        default=Path(__file__).with_name("results"),
        help="where kan_orders.json and kan_orders.md go",
    )
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    payload = run(args)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    H.write_json(args.out_dir / "kan_orders.json", payload)
    H.write_text(args.out_dir / "kan_orders.md", render_markdown(payload))
    H.log_to_stderr(f"wrote {args.out_dir / 'kan_orders.md'}")
    return payload


if __name__ == "__main__":
    main()

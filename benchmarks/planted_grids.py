"""The planted-formula example (``examples/symbolic``) refined to G = 20 and G = 50, on the
local route and held on the dense route (the code before issue 27), alternating, twice.

Prints and writes (``--out``) per run the total time, the time after pruning (refining,
retraining, the symbolic fit and its polish: the part that depends on the refined grid)
and the refined training alone, on one thread. The network is 2 -> 5 -> 1, so most of
the total is the G = 5 training before pruning, the same in every run.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
from pathlib import Path

import torch

from examples.symbolic.planted_formula import run
from graphkan import _kernels

DENSE = 1 << 30  # a threshold no layer reaches: the dense route


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=2, help="rounds of the four runs")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/planted_grids.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    local = _kernels.LOCAL_MIN_FUNCTIONS
    variants = [("G=20 dense (before)", 20, DENSE), ("G=50 local", 50, local),
                ("G=20 local", 20, local), ("G=50 dense (before)", 50, DENSE)]  # fmt: skip
    results = []
    try:
        for repeat in range(args.repeats):
            for label, grid, threshold in variants:
                _kernels.LOCAL_MIN_FUNCTIONS = threshold
                log = io.StringIO()
                with contextlib.redirect_stdout(log):
                    result = run(fine_grid=grid, verbose=True)
                pattern = r"\[\s*([\d.]+)s\] (\w+)"  # the example's "[  12.6s] pruned ..." lines
                stamps = {m.group(2): float(m.group(1))
                          for m in re.finditer(pattern, log.getvalue())}  # fmt: skip
                row = {"repeat": repeat, "variant": label, "total_s": result["seconds"],
                       "after_pruning_s": result["seconds"] - stamps["pruned"],
                       "refined_training_s": stamps["retrained"] - stamps["pruned"],
                       "kan_test_r2": result["kan_test_r2"]}  # fmt: skip
                results.append(row)
                print(f"{label}: total {row['total_s']:.1f} s, after pruning "
                      f"{row['after_pruning_s']:.2f} s", flush=True)  # fmt: skip
    finally:
        _kernels.LOCAL_MIN_FUNCTIONS = local
    args.out.write_text(json.dumps(results, indent=1) + "\n")
    return results


if __name__ == "__main__":
    main()

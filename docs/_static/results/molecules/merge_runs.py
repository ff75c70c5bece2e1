"""Merge the records of two ``compare`` invocations of one comparison into one results.json.

A comparison that a session could not finish is finished by a later ``compare`` with the
same preset, split and options for the missing ``--models`` / ``--seeds`` (possibly on
another machine: the run folders of the first did not survive it). This script checks
that both were the same comparison (every config field but the model, seed and output
folder), that no (model, seed) appears twice, and that the parameter count and width of a
model agree between the parts; it writes the union of the records, the first part's
``meta`` with the full lists of models and seeds, and each part's own meta, with the
(model, seed) pairs it ran, under ``meta["parts"]``. Peak memory is a property of the
architecture and the batch (the same for every seed): a model that has it in only one part
gets it on the other's records; one that has it in neither gets it from ``--measure``
(the model built at its recorded width, one step on the split's first training batch, as
``compare`` measures after its runs).

    python docs/_static/results/molecules/merge_runs.py A/results.json B/results.json \
        --out docs/_static/results/molecules/full-scaffold/results.json --measure
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

IGNORED = {"model", "seed", "out_dir", "run_name", "progress"}


def _same_comparison(a: dict[str, Any], b: dict[str, Any]) -> None:
    fa = {k: v for k, v in a["config"].items() if k not in IGNORED}
    fb = {k: v for k, v in b["config"].items() if k not in IGNORED}
    differ = sorted(k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k))
    if differ or a.get("preset") != b.get("preset"):
        raise SystemExit(f"merge_runs: not the same comparison: config fields {differ} differ "
                         f"(preset {a.get('preset')!r} vs {b.get('preset')!r})")  # fmt: skip


def merge(parts: list[dict[str, Any]]) -> dict[str, Any]:
    first = parts[0]["meta"]
    for other in parts[1:]:
        _same_comparison(first, other["meta"])
    records: dict[tuple[str, int], dict[str, Any]] = {}
    shapes: dict[str, tuple[int, int]] = {}
    for part in parts:
        for r in part["records"]:
            key = (r["model"], r["seed"])
            if key in records:
                raise SystemExit(f"merge_runs: {key} is in two parts")
            shape = (r["params"], r["hidden"])
            if shapes.setdefault(r["model"], shape) != shape:
                raise SystemExit(f"merge_runs: {r['model']}: params/hidden {shape} vs "
                                 f"{shapes[r['model']]} in another part")  # fmt: skip
            records[key] = dict(r)
    peaks = {r["model"]: r["peak_memory_mb"] for r in records.values() if "peak_memory_mb" in r}
    for r in records.values():
        if r["model"] in peaks:
            r["peak_memory_mb"] = peaks[r["model"]]
    models = list(dict.fromkeys(m for p in parts for m in p["meta"]["models"]))
    seeds = sorted({s for p in parts for s in p["meta"]["seeds"]})
    meta = {**first, "models": models, "seeds": seeds,
            "wall_seconds": sum(p["meta"]["wall_seconds"] for p in parts),
            "parts": [{**{k: v for k, v in p["meta"].items() if k != "edge_scores"},
                       "runs": [[r["model"], r["seed"]] for r in p["records"]]}
                      for p in parts]}  # fmt: skip
    # Edge scores come from each KAN model's first seed: keep the first part's, add others.
    scores = {}
    for part in parts:
        for name, value in part["meta"].get("edge_scores", {}).items():
            scores.setdefault(name, value)
    meta["edge_scores"] = scores
    order = {m: i for i, m in enumerate(models)}
    ordered = sorted(records.values(), key=lambda r: (r["seed"], order[r["model"]]))
    return {"meta": meta, "records": ordered}


def measure_missing_peaks(results: dict[str, Any]) -> None:
    """Peak memory of one training step for the models that have none (see the module)."""
    import torch

    from examples.molecules.models import build_model
    from examples.molecules.train import Config, _batch, load_data, step_peak_memory_mb

    missing = {r["model"]: r for r in results["records"] if "peak_memory_mb" not in r}
    if not missing:
        return
    config = Config.from_dict(results["meta"]["config"])
    data = load_data(config, print)
    index = data["split"]["train"][: config.batch_size]
    batch = _batch(data, index, torch.device("cpu"))
    for name, record in missing.items():
        model = build_model(name, record["hidden"], len(config.target_names()), config.num_layers)
        peak = step_peak_memory_mb(model.train(), batch)
        print(f"{name}: peak {peak:.1f} MB")
        for r in results["records"]:
            if r["model"] == name:
                r["peak_memory_mb"] = peak


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("parts", nargs="+", type=Path, help="results.json of each part")
    parser.add_argument("--out", type=Path, required=True, help="merged results.json")
    parser.add_argument("--measure", action="store_true",
                        help="measure the peak memory of models that have none")  # fmt: skip
    parser.add_argument("--cpu", action="append", default=[], metavar="PART=NAME",
                        help="the CPU model of part PART (0-based) where its meta has none "
                             "(compare records it since 2026-12-24); marked as added")  # fmt: skip
    args = parser.parse_args(argv)
    from examples.molecules.files import read_json, write_json

    results = merge([read_json(p, "comparison results") for p in args.parts])
    for item in args.cpu:
        index, _, name = item.partition("=")
        machine = results["meta"]["parts"][int(index)]["machine"]
        if "cpu" not in machine:
            machine["cpu"], machine["cpu_added_by"] = name, "merge_runs.py --cpu"
    if args.measure:
        measure_missing_peaks(results)
    write_json(args.out, results)
    print(f"{args.out}: {len(results['records'])} records")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The results page's full-preset sections, from synthetic comparison results."""

from __future__ import annotations

import json

import pytest

from examples.molecules.report import _full_section

TARGETS = ("mu", "alpha", "gap")


def _record(model: str, seed: int, error: float) -> dict:
    return {
        "model": model, "seed": seed, "split": "scaffold", "params": 30_000, "hidden": 16,
        "test_mae": {t: error for t in TARGETS}, "test_rmse": {t: 2 * error for t in TARGETS},
        "test_mae_std_mean": error, "epoch_seconds": 20.0, "samples_per_second": 5000.0,
        "epochs": 20, "best_epoch": 20, "train_molecules": 104_000, "test_molecules": 13_000,
        "peak_memory_mb": 50.0,
    }  # fmt: skip


def _write(folder, records, seeds=(0, 1, 2)) -> None:
    folder.mkdir(parents=True)
    meta = {"models": ["gin", "gin_kan"], "seeds": list(seeds), "config": {}}
    (folder / "results.json").write_text(json.dumps({"meta": meta, "records": records}))
    baseline = {"test_mae": {t: 9.0 for t in TARGETS}, "test_mae_std_mean": 0.5, "elements": [6]}
    (folder / "linear_baseline.json").write_text(json.dumps(baseline))


def test_a_finished_split_says_so_and_gives_the_verdicts(tmp_path):
    records = [_record(m, s, 0.10 + 0.01 * s + (0.05 if m == "gin_kan" else 0.0))
               for m in ("gin", "gin_kan") for s in (0, 1, 2)]  # fmt: skip
    _write(tmp_path / "full-scaffold", records)
    text, ran = _full_section(tmp_path, "scaffold")
    assert ran
    assert "## Full preset, scaffold split" in text
    assert "All 6 planned runs" in text and "the seed spread" in text
    assert "`gin_kan` against `gin`: overall (MAE / std) **worse**" in text
    assert "| gin_kan vs gin | 2 | 0.1700 | 0.1200 | +0.0500 |" in text


def test_an_unfinished_split_names_the_finished_runs(tmp_path):
    records = [_record("gin", 0, 0.1), _record("gin_kan", 0, 0.12), _record("gin", 1, 0.11)]
    _write(tmp_path / "full-scaffold", records)
    text, ran = _full_section(tmp_path, "scaffold")
    assert ran and "**3 of the 6 planned runs finished**" in text
    assert "`gin` seeds [0, 1], `gin_kan` seeds [0]" in text
    assert "beyond the seed spread" not in text  # no verdicts from a single seed


@pytest.mark.parametrize("split", ["random", "scaffold"])
def test_no_results_no_section(tmp_path, split):
    assert _full_section(tmp_path, split) == ("", False)


def test_the_published_table_takes_the_full_split_only_when_finished(tmp_path):
    from examples.molecules.report import _finished_full, _published_table

    records = [_record(m, s, 0.1) for m in ("gin", "gin_kan") for s in (0, 1, 2)]
    _write(tmp_path / "full-random", records[:5])
    assert _finished_full(tmp_path, "random") is None
    meta = {"models": ["gin", "gin_kan"], "seeds": [0, 1, 2], "config": {}}
    (tmp_path / "full-random" / "results.json").write_text(
        json.dumps({"meta": meta, "records": records})
    )
    full = _finished_full(tmp_path, "random")
    assert full is not None and len(full) == 6
    table = _published_table(records[:3], full)
    assert "this page, quick preset" in table and "| gin | this page, full preset" in table
    assert "| 0.20 ± 0.00 | 0.20 ± 0.00 |" in table.splitlines()[-1]  # RMSE = 2 x 0.1


def _merge_module():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[2] / "docs/_static/results/molecules/merge_runs.py"
    spec = importlib.util.spec_from_file_location("merge_runs", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _part(records, models, seeds, started, peak=True, lr=0.003):
    if not peak:
        records = [{k: v for k, v in r.items() if k != "peak_memory_mb"} for r in records]
    meta = {"models": models, "seeds": seeds, "preset": "full", "started": started,
            "config": {"model": models[0], "seed": 0, "lr": lr, "epochs": 20, "out_dir": "a"},
            "wall_seconds": 100.0, "machine": {"loadavg": [1.5, 1.0, 1.0]},
            "edge_scores": {"gin_kan": [0.1, 0.2]}}  # fmt: skip
    return {"meta": meta, "records": records}


def test_two_parts_of_a_comparison_merge_into_one_finished_split(tmp_path):
    merge = _merge_module().merge
    first = _part([_record(m, s, 0.1 + 0.01 * s) for m in ("gin", "gin_kan") for s in (0, 1)]
                  + [_record("gin", 2, 0.12)], ["gin", "gin_kan"], [0, 1, 2], "Wed")  # fmt: skip
    # no peak memory in the second part: taken from the first (the same architecture)
    second = _part([_record("gin_kan", 2, 0.13)], ["gin_kan"], [2], "Thu", peak=False)
    merged = merge([first, second])
    assert [(r["model"], r["seed"]) for r in merged["records"]] == [
        ("gin", 0), ("gin_kan", 0), ("gin", 1), ("gin_kan", 1), ("gin", 2), ("gin_kan", 2)]
    assert all(r["peak_memory_mb"] == 50.0 for r in merged["records"])
    assert merged["meta"]["seeds"] == [0, 1, 2] and merged["meta"]["wall_seconds"] == 200.0
    assert merged["meta"]["parts"][1]["runs"] == [["gin_kan", 2]]
    folder = tmp_path / "full-scaffold"
    _write(folder, [])
    merged["meta"]["config"] = {}
    (folder / "results.json").write_text(json.dumps(merged))
    text, _ = _full_section(tmp_path, "scaffold")
    assert "All 6 planned runs" in text
    assert "from 2 invocations" in text and "1 runs (gin_kan [2]) started Thu" in text
    assert "5 runs (gin [0, 1, 2], gin_kan [0, 1]) started Wed" in text


def test_parts_of_different_comparisons_or_twice_the_same_run_are_refused():
    merge = _merge_module().merge
    one = _part([_record("gin", 0, 0.1)], ["gin"], [0], "Wed")
    with pytest.raises(SystemExit, match="not the same comparison: config fields \\['lr'\\]"):
        merge([one, _part([_record("gin", 1, 0.1)], ["gin"], [1], "Thu", lr=0.001)])
    with pytest.raises(SystemExit, match="is in two parts"):
        merge([one, _part([_record("gin", 0, 0.1)], ["gin"], [0], "Thu")])
    other_width = _part([{**_record("gin", 1, 0.1), "hidden": 17}], ["gin"], [1], "Thu")
    with pytest.raises(SystemExit, match="params/hidden"):
        merge([one, other_width])

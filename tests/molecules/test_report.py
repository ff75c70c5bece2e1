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

"""``compare``: every model, the same loop, data, epochs and selection, over seeds.

Each run is one :func:`examples.molecules.train.train` into ``OUT/runs/<model>-seed<k>``
(checkpoint chosen on validation), then one evaluation of its ``best.pt`` on the test
split. A finished run of the same config is reused and an interrupted one resumed from its
``last.pt``, so a stopped comparison continues where it stopped. ``results.json`` is
rewritten after every run; ``summary.md``, ``params_vs_error.png`` and
``edge_scores.png`` (the first KAN layer's edge scores per atom feature) come at the end.
Peak memory is measured afterwards, one model at a time in this process, so no run's
number is taken while another trains.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import platform
import shutil
import statistics
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from examples.molecules.files import read_json, write_json
from examples.molecules.models import ATOM_DIM, ATOM_FEATURES, COUNTERPART, KAN_MODELS
from examples.molecules.train import (
    Config,
    _batch,
    evaluate_checkpoint,
    load_data,
    load_trained,
    read_summary,
    step_peak_memory_mb,
    train,
)
from graphkan.kernels import cpu_model

__all__ = ["compare", "edge_score_table", "pair_verdicts", "summary_markdown"]


def _run(config: Config, device: str, data: dict | None = None) -> dict[str, Any]:
    """Train (or reuse, or resume) one run and evaluate its best checkpoint on test."""
    run_dir = config.run_dir()
    tag = f"[{config.model} seed {config.seed}]"

    def log(line: str) -> None:
        print(f"{tag} {line}", flush=True)

    summary = read_summary(run_dir)
    saved = run_dir / "config.json"
    if saved.is_file() and read_json(saved, "run config") != config.to_dict():
        raise ValueError(f"{run_dir} holds a run of another config; remove it or choose "
                         "another --out")  # fmt: skip
    if summary is None:
        resume = (run_dir / "last.pt").is_file()
        if saved.is_file() and not resume:  # stopped before its first epoch ended
            shutil.rmtree(run_dir)
        data = data or load_data(config, log)
        summary = train(config, resume=resume, data=data, log=log, device=device)
    test = evaluate_checkpoint(run_dir / "best.pt", "test", data, device)
    return {
        "model": config.model, "seed": config.seed, "split": config.split,
        "params": summary["params"], "hidden": summary["hidden"],
        "test_mae": test["mae"], "test_rmse": test["rmse"],
        "test_mae_std_mean": test["mae_std_mean"],
        "epoch_seconds": summary["epoch_seconds"],
        "samples_per_second": summary["samples_per_second"],
        "epochs": summary["epochs"], "best_epoch": summary["best_epoch"],
        "best_val_mae_std_mean": summary["best_val_mae_std_mean"],
        "train_molecules": summary["train_molecules"], "test_molecules": test["molecules"],
        "checkpoint": str(run_dir / "best.pt"),
    }  # fmt: skip


def _machine() -> dict[str, Any]:
    import os

    return {"platform": platform.platform(), "cpu": cpu_model(), "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "loadavg": [round(v, 2) for v in os.getloadavg()]}  # fmt: skip


def compare(configs: Sequence[Config], out: Path, meta: dict[str, Any], jobs: int = 1,
            device: str = "cpu") -> list[dict[str, Any]]:  # fmt: skip
    """Run every config (``jobs`` at a time in spawned workers), write the results."""
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    info = {**meta, "jobs": jobs, "machine": _machine(), "started": time.ctime()}
    records: list[dict[str, Any] | None] = [None] * len(configs)

    def save() -> None:
        info["wall_seconds"] = time.perf_counter() - start
        write_json(out / "results.json",
                   {"meta": info, "records": [r for r in records if r is not None]})  # fmt: skip

    data = load_data(configs[0], print)  # builds the cache once, before any worker
    info["dataset_seconds"] = time.perf_counter() - start
    if jobs == 1:
        for i, config in enumerate(configs):
            records[i] = _run(config, device, data)
            save()
    else:  # spawn: a fork of a process that has run torch's thread pools can hang
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context) as pool:
            futures = {pool.submit(_run, c, device): i for i, c in enumerate(configs)}
            for future in concurrent.futures.as_completed(futures):
                records[futures[future]] = future.result()
                save()
    done = [r for r in records if r is not None]
    _measure_memory(done, data, configs[0].batch_size, device)
    info["edge_scores"] = edge_score_table(done, data, device)
    save()
    return done


def _measure_memory(records: list[dict], data: dict, batch_size: int, device: str) -> None:
    """Peak memory of one training step at ``batch_size`` molecules, per model (the same
    for every seed: the same architecture and batch)."""
    index = data["split"]["train"][:batch_size]
    peaks: dict[str, float] = {}
    for record in records:
        if record["model"] not in peaks:
            model, _, _ = load_trained(record["checkpoint"])
            model.to(device).train()
            peaks[record["model"]] = step_peak_memory_mb(model, _batch(data, index, device))
        record["peak_memory_mb"] = peaks[record["model"]]


def edge_score_table(records: list[dict], data: dict, device: str = "cpu",
                     molecules: int = 512) -> dict[str, list[float]]:  # fmt: skip
    """Per KAN model (its first seed's best checkpoint): the edge scores of its first KAN
    layer (:func:`graphkan.interpret.edge_scores`, the spread of each edge's activation)
    on the validation molecules, reduced to one score per atom feature: the largest score
    of an edge leaving any of that feature's ``ATOM_DIM`` input channels."""
    from graphkan.interpret import edge_scores, kan_inputs

    out: dict[str, list[float]] = {}
    index = data["split"]["val"][:molecules]
    for record in sorted(records, key=lambda r: r["seed"]):
        if record["model"] not in KAN_MODELS or record["model"] in out:
            continue
        model, _, _ = load_trained(record["checkpoint"])
        model.to(device)
        layer = model.first_kan()
        name = next(n for n, m in model.named_modules() if m is layer)
        inputs = kan_inputs(model, _batch(data, index, device))[name]
        scores = edge_scores(layer, inputs).detach().cpu()  # (out, in)
        per_channel = scores.amax(0)
        out[record["model"]] = [
            float(per_channel[i * ATOM_DIM : (i + 1) * ATOM_DIM].max())
            for i in range(len(ATOM_FEATURES))
        ]
    return out


# ------------------------------------------------------------------ tables and plots
def mean_sd(values: Sequence[float]) -> tuple[float, float]:
    values = [float(v) for v in values]
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def _fmt(values: Sequence[float], digits: int = 3) -> str:
    m, s = mean_sd(values)
    return f"{m:.{digits}g}" if len(values) == 1 else f"{m:.{digits}g} ± {s:.2g}"


def _groups(records: Sequence[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in records:
        out.setdefault(r["model"], []).append(r)
    return out


def accuracy_table(records: Sequence[dict], metric: str = "test_mae",
                   targets: Sequence[str] | None = None) -> str:  # fmt: skip
    """Rows: models; columns: targets (mean ± sd over seeds, the target's unit), then the
    standardised mean; the lowest mean of each column in bold."""
    groups = _groups(records)
    targets = list(targets or next(iter(records))[metric])
    columns = [[[r[metric][t] for r in rs] for t in targets] for rs in groups.values()]
    head = "| model | params | seeds | " + " | ".join(targets)
    if metric == "test_mae":
        head += " | MAE / std (mean) |"
        for cols, rs in zip(columns, groups.values(), strict=True):
            cols.append([r["test_mae_std_mean"] for r in rs])
    else:
        head += " |"
    best = [min(mean_sd(c[j])[0] for c in columns) for j in range(len(columns[0]))]
    lines = [head, "|---|---|---|" + "---|" * len(columns[0])]
    for (model, rs), cols in zip(groups.items(), columns, strict=True):
        cells = [(f"**{_fmt(v)}**" if mean_sd(v)[0] == best[j] else _fmt(v))
                 for j, v in enumerate(cols)]  # fmt: skip
        lines.append(f"| {model} | {rs[0]['params']:,} | {len(rs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def cost_table(records: Sequence[dict]) -> str:
    lines = ["| model | hidden | params | epochs | time per epoch (s) | training molecules/s | "
             "peak memory of a step (MB) | best epoch |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for model, rs in _groups(records).items():
        lines.append(
            f"| {model} | {rs[0]['hidden']} | {rs[0]['params']:,} | {rs[0]['epochs']} | "
            f"{_fmt([r['epoch_seconds'] for r in rs])} | "
            f"{_fmt([r['samples_per_second'] for r in rs])} | "
            f"{rs[0].get('peak_memory_mb', float('nan')):.1f} | "
            f"{', '.join(str(r['best_epoch']) for r in rs)} |"
        )
    return "\n".join(lines) + "\n"


def pair_verdicts(records: Sequence[dict]) -> dict[str, dict[str, str]]:
    """Per KAN model and target (and ``mean``, the standardised mean): ``better`` /
    ``worse`` when its mean test MAE differs from its MLP counterpart's by more than the
    two seed spreads (sample sd) added, else ``within spread``."""
    groups = _groups(records)
    out: dict[str, dict[str, str]] = {}
    for kan, mlp in COUNTERPART.items():
        if kan not in groups or mlp not in groups:
            continue
        verdict = {}
        for target in [*groups[kan][0]["test_mae"], "mean"]:
            def values(model: str, t: str = target) -> list[float]:
                return [r["test_mae_std_mean"] if t == "mean" else r["test_mae"][t]
                        for r in groups[model]]  # fmt: skip

            (mk, sk), (mm, sm) = mean_sd(values(kan)), mean_sd(values(mlp))
            verdict[target] = ("better" if mk + sk + sm < mm else
                               "worse" if mk > mm + sk + sm else "within spread")  # fmt: skip
        out[f"{kan} vs {mlp}"] = verdict
    return out


def verdict_table(records: Sequence[dict]) -> str:
    verdicts = pair_verdicts(records)
    if not verdicts:
        return ""
    targets = list(next(iter(verdicts.values())))
    lines = ["| KAN vs MLP | " + " | ".join(targets) + " |",
             "|---|" + "---|" * len(targets)]  # fmt: skip
    for pair, verdict in verdicts.items():
        lines.append(f"| {pair} | " + " | ".join(verdict[t] for t in targets) + " |")
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def params_plot(records: Sequence[dict], path: Path) -> Path:
    """Parameters against the standardised test MAE, error bars = sd over seeds."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for model, rs in _groups(records).items():
        m, s = mean_sd([r["test_mae_std_mean"] for r in rs])
        ax.errorbar(rs[0]["params"], m, yerr=s, fmt="s" if model in KAN_MODELS else "o",
                    capsize=4, label=model)  # fmt: skip
    ax.set_xlabel("parameters")
    ax.set_ylabel("test MAE / training std, mean over targets")
    ax.set_title(f"{records[0]['split']} split: mean ± sd over seeds")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def edge_scores_plot(scores: dict[str, list[float]], path: Path) -> Path | None:
    if not scores:
        return None
    plt = _plt()
    models = list(scores)
    grid = torch.tensor([scores[m] for m in models])
    fig, ax = plt.subplots(figsize=(8, 0.6 * len(models) + 1.8))
    image = ax.imshow(grid / grid.amax(1, keepdim=True).clamp_min(1e-12), cmap="viridis")
    ax.set_xticks(range(len(ATOM_FEATURES)), ATOM_FEATURES, rotation=35, ha="right")
    ax.set_yticks(range(len(models)), models)
    for i in range(len(models)):
        for j in range(len(ATOM_FEATURES)):
            ax.text(j, i, f"{float(grid[i, j]):.2f}", ha="center", va="center", fontsize=7,
                    color="white" if grid[i, j] < 0.5 * grid[i].max() else "black")  # fmt: skip
    ax.set_title("first KAN layer: largest edge score per atom feature (row-normalised)")
    fig.colorbar(image, ax=ax, fraction=0.03)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary_markdown(results: dict[str, Any]) -> str:
    """The tables of one comparison (written to ``summary.md`` and used by the docs page)."""
    records, meta = results["records"], results["meta"]
    units = meta.get("units", {})
    targets = list(records[0]["test_mae"])
    unit_line = ", ".join(f"{t} [{units.get(t, '?')}]" for t in targets)
    return "\n".join([
        f"Split `{records[0]['split']}`; seeds {meta.get('seeds')}; "
        f"{records[0]['train_molecules']} training and {records[0]['test_molecules']} test "
        f"molecules; {records[0]['epochs']} epochs; wall time "
        f"{meta.get('wall_seconds', float('nan')):.0f} s with --jobs {meta.get('jobs')} "
        f"on {meta.get('machine', {}).get('cpus')} CPUs.", "",
        f"**Test MAE** per target (units: {unit_line}), mean ± sd over seeds:", "",
        accuracy_table(records, "test_mae"),
        "**Test RMSE** per target, mean ± sd over seeds:", "",
        accuracy_table(records, "test_rmse"),
        "**KAN layer against its MLP counterpart** (test MAE; `better`/`worse`: the means "
        "differ by more than the two seed sds added):", "",
        verdict_table(records),
        "**Cost** (training epoch time and throughput as measured during the runs; peak "
        "memory: one training step of a batch, measured afterwards):", "",
        cost_table(records),
    ])  # fmt: skip


def finish(out: Path) -> Path:
    results = read_json(out / "results.json", "results")
    records = results["records"]
    params_plot(records, out / "params_vs_error.png")
    edge = edge_scores_plot(results["meta"].get("edge_scores", {}), out / "edge_scores.png")
    text = f"# compare\n\nCommand: `{results['meta'].get('command', '')}`\n\n"
    text += summary_markdown(results) + "\n![parameters vs error](params_vs_error.png)\n"
    if edge is not None:
        text += "\n![edge scores](edge_scores.png)\n"
    path = out / "summary.md"
    path.write_text(text)
    return path


def configs_for(models: Sequence[str], seeds: Sequence[int], base: Config, out: Path) -> list:
    return [replace(base, model=m, seed=s, out_dir=str(out / "runs"), run_name=f"{m}-seed{s}",
                    progress=False).validate() for s in seeds for m in models]  # fmt: skip

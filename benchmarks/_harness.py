"""Shared machinery for the benchmark scripts: timing, memory, environment, output.

Timing is *interleaved*: every repetition runs each method once, in an order that changes
from one round to the next (:func:`round_orders`: each method starts as often as any
other, and follows each other method as often). On a shared machine the load then falls
on all methods alike, so the ratios between them stay meaningful even when the absolute
times drift; and no method always runs right after the same one, whose working set
may have evicted the next one's inputs from the caches (measured: under a plain
rotation, which keeps each method's predecessor, the method after ``torch.sparse CSR x2``
in ``propagation.py``'s B = 1024 forward read 30-40 % slower, whichever it was). Each
sample repeats its method ``number`` times, chosen so one sample lasts at least
``min_sample_s`` (the clock's resolution and Python's overhead
then do not matter), and reports the time per call.

Peak memory is read from the torch profiler's allocator events (``profile_memory=True``):
every allocation and free made through c10's CPU allocator, including those of
``torch.compile``-generated code, in time order, with their addresses. The largest amount
of memory allocated during the step and not yet freed is what the step held *on top of*
what was alive before it (inputs and parameters): what a training step costs beyond its
inputs. Frees of memory allocated before the step are not subtracted.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib.metadata
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from graphkan.kernels import cpu_model

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def set_threads(threads: int) -> int:
    """Pin torch's intra-op (and, where still possible, inter-op) thread pools.

    Args:
        threads: Number of intra-op threads (must be >= 1).

    Returns:
        The thread count torch reports afterwards.
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1, received {threads}")
    torch.set_num_threads(threads)
    # Only settable before the first parallel work; the intra-op count is what matters.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(threads)
    return torch.get_num_threads()


def package_version(name: str) -> str | None:
    """Installed version of a distribution, or None when it is not installed."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_commit() -> str | None:
    """The repository's HEAD commit (with ``-dirty`` when tracked files changed)."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", "graphkan"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "")


def env_info(
    threads: int | Sequence[int], packages: Sequence[str], argv: Sequence[str]
) -> dict[str, Any]:
    """Everything needed to interpret (and reproduce) a run.

    Args:
        threads: The intra-op thread count(s) the run uses (one, or one per pass).
        packages: Distribution names whose versions to record (None = not installed).
        argv: The command line of the run.

    Returns:
        A JSON-serialisable dictionary.
    """
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "command": shlex.join(["python", *argv]),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "torch_threads": threads if isinstance(threads, int) else list(threads),
        "interop_threads": torch.get_num_interop_threads(),
        # Thread pools other than torch's read these (MKL, OpenMP in graphkan's kernels).
        "thread_env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")},
        "torch": torch.__version__,
        "versions": {name: package_version(name) for name in packages},
        "git_commit": git_commit(),
    }


@dataclass
class Stats:
    """Summary of one method's per-call times, in seconds.

    Attributes:
        median: Median time per call.
        q1: First quartile.
        q3: Third quartile.
        n: Number of samples.
        number: Calls per sample.
        samples: The raw per-call times, one per sample.
    """

    median: float
    q1: float
    q3: float
    n: int
    number: int
    samples: list[float] = field(default_factory=list)

    @property
    def iqr(self) -> float:
        """Interquartile range (q3 - q1)."""
        return self.q3 - self.q1

    def to_dict(self) -> dict[str, Any]:
        """JSON form, with milliseconds alongside the raw seconds."""
        out = asdict(self)
        out.update(median_ms=self.median * 1e3, iqr_ms=self.iqr * 1e3)
        return out


def summarize(samples: Sequence[float], number: int) -> Stats:
    """Median and quartiles of a list of per-call times.

    Args:
        samples: Per-call times in seconds (at least one).
        number: Calls per sample (recorded only).

    Returns:
        The summary.
    """
    if not samples:
        raise ValueError("summarize needs at least one sample, received none")
    data = sorted(samples)
    if len(data) >= 2:
        q1, _, q3 = statistics.quantiles(data, n=4, method="inclusive")
    else:
        q1 = q3 = data[0]
    return Stats(statistics.median(data), q1, q3, len(data), number, list(samples))


def paired_ratio(value: Stats | None, reference: Stats | None) -> float | None:
    """Median over rounds of ``value``'s sample / ``reference``'s sample of the same round.

    Both come from one :func:`interleaved` call, so sample ``r`` of each was taken in round
    ``r``, moments apart: a load change that slows one round slows both, and the ratio
    cancels it. This is steadier than the ratio of the two medians on a busy machine.
    """
    if value is None or reference is None:
        return None
    if len(value.samples) != len(reference.samples) or not value.samples:
        return value.median / reference.median
    return statistics.median(a / b for a, b in zip(value.samples, reference.samples, strict=True))


def _time_once(fn: Callable[[], Any], number: int) -> float:
    start = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - start) / number


def round_orders(count: int) -> list[list[int]]:
    """Orders of ``count`` methods, one per round, cycled: a Williams design, in which each
    method comes first once and follows each other method once per ``count`` rounds
    (twice per ``2 * count`` for an odd ``count``, whose rows are also run reversed)."""
    first, low, high = [0], 1, count - 1
    for position in range(1, count):
        if position % 2:
            first.append(low)
            low += 1
        else:
            first.append(high)
            high -= 1
    rows = [[(index + shift) % count for index in first] for shift in range(count)]
    if count % 2:
        rows += [row[::-1] for row in rows]
    return rows


def interleaved(
    methods: dict[str, Callable[[], Any]],
    reps: int,
    warmup: int = 2,
    min_sample_s: float = 0.02,
    max_total_s: float | None = None,
    min_reps: int = 3,
    slow_s: float = 1.0,
    log: Callable[[str], None] | None = None,
) -> dict[str, Stats]:
    """Time several zero-argument callables interleaved, in :func:`round_orders`.

    Args:
        methods: Name -> callable doing one unit of work (e.g. one forward+backward).
        reps: Target number of samples per method.
        warmup: Untimed calls of each method first (compilation, caches, allocator);
            at least one.
        min_sample_s: Each sample repeats its callable until it lasts this long.
        max_total_s: If given, ``reps`` is lowered (not below ``min_reps``) so the timed
            part is expected to take at most this long.
        min_reps: Lower bound on the number of samples.
        slow_s: After one warm-up call, a method slower than this is not warmed further.
        log: Optional progress printer.

    Returns:
        Name -> Stats of the time per call.
    """
    names = list(methods)
    if not names:
        return {}
    # Warm-up, timed: the last warm-up call calibrates the sample length. A method whose
    # call is already slow skips the remaining warm-ups (callers compile beforehand).
    warm: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(max(warmup, 1)):
        for name in names:
            if warm[name] and warm[name][-1] > slow_s:
                continue
            warm[name].append(_time_once(methods[name], 1))
    single = {name: warm[name][-1] for name in names}
    number = {
        name: max(1, min(10_000, math.ceil(min_sample_s / max(t, 1e-7))))
        for name, t in single.items()
    }
    per_round = sum(single[n] * number[n] for n in names)
    if max_total_s is not None and per_round * reps > max_total_s:
        reps = max(min_reps, int(max_total_s / max(per_round, 1e-9)))
    samples: dict[str, list[float]] = {name: [] for name in names}
    orders = round_orders(len(names))
    gc_was_enabled = gc.isenabled()
    try:
        for r in range(reps):
            gc.collect()
            gc.disable()  # a collection inside one method's sample would bias it alone
            for name in (names[i] for i in orders[r % len(orders)]):
                samples[name].append(_time_once(methods[name], number[name]))
            if gc_was_enabled:
                gc.enable()
    finally:
        if gc_was_enabled:
            gc.enable()
    stats = {name: summarize(samples[name], number[name]) for name in names}
    if log is not None:
        for name in names:
            s = stats[name]
            log(
                f"    {name:<38s} {s.median * 1e3:10.3f} ms  (IQR {s.iqr * 1e3:.3f}, "
                f"n={s.n}x{s.number})"
            )
    return stats


def interleaved_groups(
    methods: dict[str, Callable[[], Any]],
    reference: str,
    call_s: dict[str, float],
    factor: float = 10.0,
    max_total_s: float | None = None,
    **kwargs: Any,
) -> tuple[dict[str, Stats], dict[str, Stats]]:
    """:func:`interleaved`, with methods over ``factor`` x the reference timed apart.

    A method a hundred times slower than the rest would stretch every round to seconds,
    so paired samples would no longer be moments apart. Such methods get their own rounds,
    each with the reference again, and are paired with *that* reference timing.

    Args:
        methods: Name -> callable (the reference included).
        reference: Name of the reference method.
        call_s: Name -> time of one (post-warm-up) call, to sort methods into groups.
        factor: Slower than this multiple of the reference: timed in the second group.
        max_total_s: Time budget of the first group (the second group gets half of it).
        **kwargs: Passed on to :func:`interleaved`.

    Returns:
        ``(stats, reference_for)``: each method's Stats, and the reference's Stats from
        the rounds that method was timed in (for :func:`paired_ratio`).
    """
    if reference not in methods:
        stats = interleaved(methods, max_total_s=max_total_s, **kwargs)
        return stats, {}
    limit = factor * call_s.get(reference, math.inf)
    slow = [n for n in methods if n != reference and call_s.get(n, 0.0) > limit]
    fast = {n: fn for n, fn in methods.items() if n not in slow}
    stats = interleaved(fast, max_total_s=max_total_s, **kwargs)
    reference_for = {n: stats[reference] for n in fast}
    if slow:
        group = {reference: methods[reference], **{n: methods[n] for n in slow}}
        half = None if max_total_s is None else max_total_s / 2
        second = interleaved(group, max_total_s=half, **kwargs)
        for n in slow:
            stats[n] = second[n]
            reference_for[n] = second[reference]
    return stats, reference_for


def peak_memory_bytes(step: Callable[[], Any]) -> int:
    """Peak extra tensor memory (bytes) that one call of ``step`` holds on the CPU.

    Only memory allocated during the call counts: each allocation event carries its
    address, and a free is subtracted only when it frees one of those. Frees of tensors
    allocated before the call (a step that first drops the previous step's gradients, say)
    are ignored; subtracting them made the peak depend on what earlier profiled calls had
    left alive (the profiler knows the size of every block allocated while it was on), and
    gave the floor's peak at 0.1-1x its true value in some cases.

    Args:
        step: The work to measure. Whatever it returns is dropped before the profiler
            stops, so outputs that the step keeps alive are still counted at their peak.

    Returns:
        The maximum over the call of the bytes it had allocated and not yet freed (0 if
        none).
    """
    from torch._C._profiler import _EventType
    from torch.profiler import ProfilerActivity, profile

    gc.collect()
    with (
        _silenced_stderr(),
        profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof,
    ):
        step()
    allocations = []
    pending = list(prof.profiler.kineto_results.experimental_event_tree())
    while pending:  # every node of every thread's tree
        node = pending.pop()
        pending.extend(node.children)
        if node.tag == _EventType.Allocation and node.extra_fields.device.type == "cpu":
            allocations.append((node.start_time_ns, node.extra_fields))
    allocations.sort(key=lambda item: item[0])
    live: dict[int, int] = {}
    current = peak = 0
    for _, event in allocations:
        if event.alloc_size > 0:
            live[event.ptr] = event.alloc_size
            current += event.alloc_size
            peak = max(peak, current)
        else:
            current -= live.pop(event.ptr, 0)
    return peak


@contextlib.contextmanager
def _silenced_stderr() -> Any:
    """Mute file descriptor 2 (kineto prints start/stop lines there from C++)."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def max_rel_err(value: torch.Tensor, reference: torch.Tensor) -> float:
    """max|value - reference| / max|reference| (in float64; inf on a shape mismatch)."""
    if tuple(value.shape) != tuple(reference.shape):
        return math.inf
    ref = reference.detach().to(torch.float64)
    scale = ref.abs().max().item()
    err = (value.detach().to(torch.float64) - ref).abs().max().item()
    return err / scale if scale > 0 else err


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub/MyST pipe table."""

    def cell(v: Any) -> str:
        return str(v).replace("|", "\\|")

    lines = [
        "| " + " | ".join(cell(h) for h in headers) + " |",
        "|" + "|".join("---" for _ in headers) + "|",
    ]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def goals_table(goals: Sequence[dict[str, Any]]) -> str:
    """The goals of an issue as a table: each goal's cells within the limit, its worst cell
    and whether it is met (``met`` ``None``: not measured)."""
    rows = [
        [
            g["goal"],
            f"{g['cells'] - g['missed']} of {g['cells']}",
            "—" if g["worst"] is None else f"{g['worst']:.3g} ({g['worst_cell']})",
            {True: "met", False: "**not met**", None: "not measured"}[g["met"]],
        ]
        for g in goals
    ]
    return markdown_table(["goal", "cells within", "worst cell", "status"], rows)


def fmt_ms(seconds: float | None) -> str:
    """Milliseconds with about three significant digits ('—' for missing)."""
    if seconds is None or not math.isfinite(seconds):
        return "—"
    ms = seconds * 1e3
    if ms >= 100:
        return f"{ms:.0f}"
    if ms >= 10:
        return f"{ms:.1f}"
    if ms >= 1:
        return f"{ms:.2f}"
    return f"{ms:.3f}"


def fmt_ratio(value: float | None) -> str:
    """A ratio such as '1.07×' ('—' for missing)."""
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.2f}×" if value < 100 else f"{value:.0f}×"


def env_markdown(env: dict[str, Any]) -> str:
    """A short bullet list describing the machine and software of a run."""
    versions = ", ".join(f"{k} {v}" for k, v in env["versions"].items() if v is not None)
    missing = ", ".join(k for k, v in env["versions"].items() if v is None)

    def load(key: str) -> str:
        return ", ".join(f"{x:.2f}" for x in env.get(key) or []) or "—"

    threads = env["torch_threads"]
    threads = ", ".join(map(str, threads)) if isinstance(threads, list) else threads
    lines = [
        f"- command: `{env['command']}`",
        f"- date (UTC): {env['date_utc']}; git: {env.get('git_commit')}",
        f"- CPU: {env['cpu']} ({env['logical_cpus']} logical CPUs); load average (1, 5, "
        f"15 min) at start {load('load_average')}, at end {load('load_average_end')}",
        f"- torch threads: {threads}",
        f"- python {env['python']}, torch {env['torch']}; {versions}",
    ]
    if env.get("graphkan_kernels"):
        lines.append(f"- graphkan KANLinear backend: {env['graphkan_kernels']}")
    if missing:
        lines.append(f"- not installed: {missing}")
    return "\n".join(lines)


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` as indented JSON (creating the folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(payload, fh, indent=1, default=_json_default)
        fh.write("\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Stats):
        return obj.to_dict()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def write_text(path: Path, text: str) -> None:
    """Write a text file (creating the folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")


def plot_loglog(
    path: Path,
    panels: Sequence[tuple[str, dict[str, list[tuple[float, float]]]]],
    xlabel: str,
    ylabel: str,
    suptitle: str,
    xticklabels: dict[float, str] | None = None,
    references: Sequence[str] = (),
) -> None:
    """Save a row of log-log panels, one line per method.

    Args:
        path: Output PNG path.
        panels: (title, {method: [(x, y), ...]}) per panel.
        xlabel: X-axis label.
        ylabel: Y-axis label.
        suptitle: Figure title.
        xticklabels: Optional x position -> label for the ticks.
        references: Methods drawn in black (the references of the ratios).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = 2 if len(panels) > 2 else len(panels)
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(6.5 * ncols, 4.8 * nrows), squeeze=False)
    markers = "os^vD<>pPX*h"
    palette = [
        "#1f77b4",
        "#ff7f0e",
        "#2ca02c",
        "#d62728",
        "#9467bd",
        "#8c564b",
        "#e377c2",
        "#7f7f7f",
        "#bcbd22",
        "#17becf",
        "#393b79",
        "#e7969c",
    ]
    # One colour and marker per method across all panels.
    everyone = list(dict.fromkeys(m for _, series in panels for m in series))
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    for ax, (title, series) in zip(axes.flat, panels, strict=False):
        for method, points in series.items():
            i = everyone.index(method)
            pts = sorted(p for p in points if p[1] is not None and p[1] > 0)
            if not pts:
                continue
            # graphkan drawn thick, the references black; compiled methods dashed.
            color = "black" if method in references else palette[i % len(palette)]
            ax.plot(
                [p[0] for p in pts],
                [p[1] for p in pts],
                marker=markers[i % len(markers)],
                label=method,
                color=color,
                linewidth=2.6 if method.startswith("graphkan") else 1.3,
                linestyle="--" if "compile" in method else "-",
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        if xticklabels:
            ax.set_xticks(list(xticklabels))
            ax.set_xticklabels(list(xticklabels.values()), rotation=30, fontsize=8)
            ax.minorticks_off()
        ax.legend(fontsize=7)
    fig.suptitle(suptitle)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def log_to_stderr(message: str) -> None:
    """Progress output that does not mix with a piped result."""
    print(message, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- CLI
@dataclass(frozen=True)
class Rounds:
    """How long a run measures each case: the defaults of one mode (full or --quick).

    Attributes:
        reps: Interleaved samples per method.
        warmup: Untimed calls per method first.
        min_sample_ms: Each sample repeats its method until it lasts this long.
        max_seconds_per_case: The repetitions are lowered so one case is timed in about
            this long (None: no limit).
    """

    reps: int
    warmup: int
    min_sample_ms: float
    max_seconds_per_case: float | None


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default only where the help text does not already say it (None: the
    mode decides, and the help says how)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        # Identity, not equality: a default of 0 is still shown (0 == False).
        hidden = action.default is None or action.default is False
        if hidden or action.default is argparse.SUPPRESS or "default" in text:
            return text
        return super()._get_help_string(action) or text


def benchmark_parser(
    doc: str | None,
    stem: str,
    full: Rounds,
    quick: Rounds,
    quick_help: str,
    threads: Sequence[int] = (1,),
    plot: bool = True,
    quick_threads: Sequence[int] | None = None,
) -> argparse.ArgumentParser:
    """The options every benchmark shares; a script adds its own to the returned parser.

    Args:
        doc: The script's module docstring (its first paragraph is the description).
        stem: Output file stem (``<stem>[_quick].{json,md,png}``).
        full: Default rounds of the full run.
        quick: Default rounds of ``--quick``.
        quick_help: What ``--quick`` leaves out (for ``--help``).
        threads: Default ``--threads``.
        plot: Whether the script writes a PNG (adds ``--no-plot``).
        quick_threads: Default ``--threads`` of ``--quick`` (None: as ``threads``).
    """
    first = (doc or "").strip().split("\n\n")[0]
    p = argparse.ArgumentParser(
        description=first + " See the module docstring for the methods.",
        formatter_class=_HelpFormatter,
    )
    quick_threads = list(threads if quick_threads is None else quick_threads)
    p.set_defaults(
        _stem=stem, _full=full, _quick=quick, _threads=list(threads), _quick_threads=quick_threads
    )
    p.add_argument(
        "--quick", action="store_true", help=f"{quick_help}; writes {stem}_quick.* files"
    )
    p.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=None,
        help="torch intra-op thread counts, one pass per count (the interop "
        f"pool is pinned once, to the first); default {list(threads)}, "
        f"quick {quick_threads}",
    )
    p.add_argument(
        "--reps",
        type=int,
        default=None,
        help=f"interleaved samples per method (default {full.reps}, quick {quick.reps})",
    )
    p.add_argument(
        "--warmup",
        type=int,
        default=None,
        help=f"untimed calls per method first (default {full.warmup}, quick {quick.warmup})",
    )
    p.add_argument(
        "--min-sample-ms",
        type=float,
        default=None,
        help="each sample repeats its method until it lasts this long "
        f"(default {full.min_sample_ms:g}, quick {quick.min_sample_ms:g})",
    )
    p.add_argument(
        "--max-seconds-per-case",
        type=float,
        default=None,
        help="lower the repetitions so each case is timed in about this long "
        f"(default {full.max_seconds_per_case}, quick "
        f"{quick.max_seconds_per_case})",
    )
    p.add_argument(
        "--no-compile",
        action="store_true",
        help="skip the torch.compile variants (implied by --quick)",
    )
    p.add_argument(
        "--compile", action="store_true", help="keep the torch.compile variants even with --quick"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of inputs and weights")
    p.add_argument(
        "--out-dir",
        type=Path,
        default=RESULTS_DIR,
        help=f"where {stem}[_quick].{{json,md{',png' if plot else ''}}} go",
    )
    p.add_argument(
        "--name", default=None, help=f"output file stem (default {stem}, {stem}_quick with --quick)"
    )
    if plot:
        p.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    return p


def resolve_args(args: argparse.Namespace) -> argparse.Namespace:
    """Fill the rounds left unset from the mode's defaults; decide ``args.use_compile``."""
    rounds: Rounds = args._quick if args.quick else args._full
    for key in ("reps", "warmup", "min_sample_ms", "max_seconds_per_case"):
        if getattr(args, key) is None:
            setattr(args, key, getattr(rounds, key))
    if args.threads is None:
        args.threads = args._quick_threads if args.quick else args._threads
    if any(t < 1 for t in args.threads):
        raise SystemExit(f"--threads must be >= 1, received {args.threads}")
    args.use_compile = not args.no_compile and (args.compile or not args.quick)
    return args


def config_of(args: argparse.Namespace) -> dict[str, Any]:
    """The parsed options as JSON values (private entries left out)."""
    return {
        k: (str(v) if isinstance(v, Path) else v)
        for k, v in vars(args).items()
        if not k.startswith("_")
    }


def graphkan_kernels() -> str | None:
    """Whether graphkan's fused C++ kernels are in use (else its torch fallback)."""
    try:
        from graphkan import _kernels
    except ImportError:
        return None
    try:
        if _kernels.available():
            return f"fused C++ kernels ({_kernels.instruction_set()} vectors)"
        reason = str(getattr(_kernels, "unavailable_reason", lambda: None)())
        # A failed build's reason is the compiler log: its first line says enough.
        return f"torch fallback ({reason.splitlines()[0][:160] if reason else None})"
    except Exception as exc:  # never let a probe stop the benchmark
        return f"unknown ({type(exc).__name__}: {exc})"


def release_workspace() -> None:
    """Free graphkan's kept scratch buffers (if graphkan is importable), so that a
    memory measurement that follows counts them."""
    try:
        from graphkan.nn import release_workspace as release
    except ImportError:
        return
    release()


def run_benchmark(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    script: str,
    packages: Sequence[str],
    body: Callable[[argparse.Namespace, Callable[[str], None]], dict[str, Any]],
    render: Callable[[dict[str, Any]], str],
    plot: Callable[[dict[str, Any], Path], None] | None = None,
) -> dict[str, Any]:
    """The main flow every benchmark shares: parse, record the environment, run, write.

    Args:
        parser: From :func:`benchmark_parser`, with the script's own options added.
        argv: Command-line arguments (None: ``sys.argv[1:]``).
        script: The script's path, for the recorded command line.
        packages: Distributions whose versions the run records.
        body: ``(args, log) -> results``: the measurements (a dict merged into the
            payload). It sets the thread counts itself (:func:`set_threads`), one pass per
            ``args.threads`` entry.
        render: ``payload -> markdown``.
        plot: ``(payload, png path) -> None``, or None for no figure.

    Returns:
        The payload also written to ``<out-dir>/<stem>.json`` (and ``.md``, ``.png``):
        ``env`` (machine, versions, threads, load average at start and end), ``config``
        (every option), the body's results and ``elapsed_s``.
    """
    args = resolve_args(parser.parse_args(argv))
    command = list(sys.argv) if argv is None else [script, *argv]
    # The interop pool can be sized only once per process: pin it to the first count.
    set_threads(args.threads[0])
    torch._dynamo.config.automatic_dynamic_shapes = False  # fixed shapes: compile statically
    torch._dynamo.config.recompile_limit = 256
    env = env_info(args.threads, packages, command)
    env["graphkan_kernels"] = graphkan_kernels()
    log = log_to_stderr
    log(
        f"{script}: threads {args.threads}, {'quick' if args.quick else 'full'} run, "
        f"{env['cpu']}, load average {env['load_average']}"
    )
    start = time.perf_counter()
    results = body(args, log)
    env["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    payload = {
        "env": env,
        "config": {**config_of(args), **results.pop("config", {})},
        **results,
        "elapsed_s": time.perf_counter() - start,
    }
    stem = args.name or (args._stem + ("_quick" if args.quick else ""))
    write_json(args.out_dir / f"{stem}.json", payload)
    write_text(args.out_dir / f"{stem}.md", render(payload))
    if plot is not None and not getattr(args, "no_plot", True):
        plot(payload, args.out_dir / f"{stem}.png")
    log(f"done in {payload['elapsed_s']:.0f} s; wrote {args.out_dir / stem}.*")
    return payload


def threads_label(threads: int) -> str:
    """'1 thread', '2 threads'."""
    return f"{threads} thread{'s' if threads != 1 else ''}"

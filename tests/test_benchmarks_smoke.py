"""Smoke tests of benchmarks/: tiny configurations, checked for correctness only.

No timing assertions: the benchmarks measure speed, the tests check that every path
computes the right thing and that the reports are written and consistent.
"""

from __future__ import annotations

import importlib
import json
import statistics
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

propagation = importlib.import_module("benchmarks.propagation")
kan_bench = importlib.import_module("benchmarks.kan_layer")
harness = importlib.import_module("benchmarks._harness")

FAST = ["--reps", "2", "--warmup", "1", "--min-sample-ms", "0.1", "--no-compile"]


def test_harness_statistics_and_interleaving() -> None:
    stats = harness.summarize([4.0, 1.0, 3.0, 2.0, 5.0], number=1)
    assert stats.median == 3.0
    assert (stats.q1, stats.q3, stats.iqr) == (2.0, 4.0, 2.0)
    calls: list[str] = []
    out = harness.interleaved(
        {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")},
        reps=4,
        warmup=1,
        min_sample_s=0.0,
    )
    assert set(out) == {"a", "b"} and all(s.n == 4 for s in out.values())
    # Each round runs both, the first method alternates.
    timed = calls[2:]  # one warm-up call each (it also calibrates), then 4 rounds x 2
    assert len(timed) == 8 and timed.count("a") == timed.count("b") == 4
    assert timed[0] != timed[2]
    # Paired ratios cancel a load change that hits both methods in the same round.
    slow = harness.summarize([2.0, 20.0, 4.0], number=1)
    fast = harness.summarize([1.0, 10.0, 2.0], number=1)
    assert harness.paired_ratio(slow, fast) == 2.0
    assert harness.paired_ratio(None, fast) is None


@pytest.mark.parametrize("count", [1, 2, 3, 4, 5, 8])
def test_round_orders_balance_first_places_and_predecessors(count) -> None:
    from collections import Counter

    orders = harness.round_orders(count)
    assert all(sorted(order) == list(range(count)) for order in orders)
    firsts = Counter(order[0] for order in orders)
    assert len(firsts) == count and len(set(firsts.values())) == 1
    follows = Counter((a, b) for order in orders for a, b in zip(order, order[1:], strict=False))
    pairs = count * (count - 1)
    assert len(follows) == pairs and len(set(follows.values())) <= 1


def test_peak_memory_counts_a_known_allocation() -> None:
    import torch

    def step() -> None:
        big = torch.empty(1024, 1024)  # 4 MiB, freed at the end of the step
        big.fill_(1.0)

    peak = harness.peak_memory_bytes(step)
    assert 4 * 2**20 <= peak < 5 * 2**20


def test_peak_memory_ignores_frees_of_memory_from_before_the_step() -> None:
    # A step that first drops what an earlier (profiled) step kept, as the benchmarks'
    # steps drop the previous gradients: its peak is what it allocates itself, 2 MiB.
    import torch

    kept: list[torch.Tensor] = []
    first = harness.peak_memory_bytes(lambda: kept.append(torch.ones(1 << 20)))  # 4 MiB
    assert 4 * 2**20 <= first < 5 * 2**20 and kept

    def step() -> None:
        kept.clear()
        a, b = torch.ones(1 << 18), torch.ones(1 << 18)  # 1 MiB each, held together
        assert a.sum() == b.sum()

    peak = harness.peak_memory_bytes(step)
    assert 2 * 2**20 <= peak < 3 * 2**20


def test_propagation_tiny_all_paths_agree(tmp_path: Path) -> None:
    payload = propagation.main(
        ["--sizes", "skeleton:3", "random:300:2000", *FAST, "--out-dir", str(tmp_path)]
    )
    names = {"propagation.json", "propagation.md", "propagation.png"}
    assert names <= {p.name for p in tmp_path.iterdir()}
    data = json.loads((tmp_path / "propagation.json").read_text())
    assert len(data["cases"]) == 2 and data["env"]["torch_threads"] == [1]
    assert len(data["env"]["load_average"]) == 3 and data["config"]["threads"] == [1]
    for case in payload["cases"]:
        for name, entry in case["methods"].items():
            if name.startswith("graphkan") and "not importable" in str(entry["skipped"]):
                continue
            # Tiny graphs fit any budget: every method must run and agree with float64.
            assert entry["skipped"] == {}, (case["name"], name, entry["skipped"])
            for mode in ("fwd", "fwdbwd"):
                assert entry["rel_err"][mode] <= propagation.REL_TOL, (case["name"], name)
                assert entry["stats"][mode].median > 0
        auto = case["methods"]["graphkan auto"]
        if not auto["skipped"]:
            assert set(auto["auto_choice"].values()) <= {"dense", "sparse"}
        for name, entry in case["methods"].items():  # ratios: see test_reported_ratios_*
            if entry["skipped"] == {}:
                assert all(0 < r < float("inf") for r in entry["ratio"].values()), name
        # PyG's own SpMM routes ran, computing the same P as graphkan: each matched the
        # float64 reference (checked above) before it was timed.
        for name in ("PyG SpMM: torch.sparse CSR adj_t", "PyG SpMM: EdgeIndex"):
            assert case["methods"][name]["stats"]["fwdbwd"].median > 0, name
    assert "## Goals of issue 3" in (tmp_path / "propagation.md").read_text()


def test_propagation_pyg_spmm_agrees_with_graphkan() -> None:
    import torch

    from graphkan.nn import SpectralModulation

    case = propagation.parse_size("random:200:1200", None)
    propagation.build_graph(case, seed=5)
    x = torch.randn(case.x_shape(), dtype=torch.float32)
    expected = SpectralModulation(s=0.2, cached=True)(x, case.edge_index)
    for name in ("PyG SpMM: torch.sparse CSR adj_t", "PyG SpMM: EdgeIndex"):
        fn = propagation.make_method(name, case, 0.2, 2**30, "fwdbwd")
        assert harness.max_rel_err(fn(x), expected) <= 1e-5, name
    # The EdgeIndex route is PyG's fused SpMM, not a fall-back to per-edge messages.
    module = propagation.TwoHopSpMM()
    assert module.fuse and module.SUPPORTS_FUSED_EDGE_INDEX


def test_propagation_budget_skips_dense(tmp_path: Path) -> None:
    payload = propagation.main(
        [
            "--sizes",
            "random:2000:8000",
            "--methods",
            "dense P (precomputed)",
            "torch.sparse CSR x2",
            *FAST,
            "--memory-budget-gib",
            "0.01",
            "--out-dir",
            str(tmp_path),
            "--no-plot",
            "--modes",
            "fwd",
        ]
    )
    methods = payload["cases"][0]["methods"]
    assert "budget" in methods["dense P (precomputed)"]["skipped"]["fwd"]
    assert methods["torch.sparse CSR x2"]["stats"]["fwd"].median > 0


def test_propagation_graph_is_symmetric_without_loops() -> None:
    case = propagation.parse_size("random:500:4000", None)
    propagation.build_graph(case, seed=3)
    ei = case.edge_index
    assert (ei[0] != ei[1]).all()
    pairs = set(map(tuple, ei.t().tolist()))
    assert len(pairs) == ei.shape[1] and all((b, a) in pairs for a, b in pairs)
    with pytest.raises(Exception, match="skeleton:B"):
        propagation.parse_size("skeleton", None)


def test_naive_reference_matches_scipy() -> None:
    import torch

    name = kan_bench.EFFICIENT_KAN
    impl = kan_bench.make_impl(name, 64, 5, 7, budget=2**30)
    errors = kan_bench.check_exactness(impl, name, 64, seed=1, budget=2**30)
    assert errors["y_fp32"] <= 1e-5 and errors["grad_x_fp32"] <= 1e-5
    assert errors["y_fp64"] <= 1e-12 and errors["grad_x_fp64"] <= 1e-12
    # Partition of unity inside the grid range: the reference basis sums to one.
    basis = impl.module.basis(torch.linspace(-0.99, 0.99, 11).unsqueeze(1).expand(-1, 5))
    assert torch.allclose(basis.sum(-1), torch.ones(11, 5), atol=1e-6)


def test_kan_tiny_runs_and_reports(tmp_path: Path) -> None:
    methods = [
        kan_bench.FLOOR,
        kan_bench.FLOOR_WARM,
        kan_bench.MLP_WIDTH,
        kan_bench.MLP_PARAMS,
        "graphkan KANLinear",
        kan_bench.EFFICIENT_KAN,
    ]
    payload = kan_bench.main(
        [
            "--shapes",
            "32x4x8",
            "--exact-shape",
            "32x4x8",
            *FAST,
            "--threads",
            "1",
            "2",
            "--methods",
            *methods,
            "--out-dir",
            str(tmp_path),
        ]
    )
    names = {"kan_layer.json", "kan_layer.md", "kan_layer.png"}
    assert names <= {p.name for p in tmp_path.iterdir()}
    assert [s["threads"] for s in payload["shapes"]] == [1, 2]
    assert payload["env"]["torch_threads"] == [1, 2]
    assert len(payload["env"]["load_average_end"]) == 3
    for shape in payload["shapes"]:
        for name in methods:
            entry = shape["methods"][name]
            if name.startswith("graphkan") and entry["skipped"]:
                assert "not importable" in entry["skipped"]
                continue
            assert entry["skipped"] is None, (name, entry["skipped"])
            assert entry["stats"].median > 0 and entry["ratio_warm"] > 0
            if name == kan_bench.FLOOR_WARM:
                # Same arithmetic as the autograd floor, into buffers kept between calls.
                assert entry["rel_err_vs_floor"] <= 1e-5
                assert entry["kept_bytes"] == 4 * (32 * 8 + 32 * 36 + 8 * 36 + 8)
            else:
                assert entry["peak_bytes"] > 0 and entry["memory_floor_ratio"] > 0
            if name in ("graphkan KANLinear", kan_bench.EFFICIENT_KAN):
                ex = entry["exactness"]
                assert ex["y_fp32"] <= 1e-5 and ex["grad_x_fp32"] <= 1e-5, (name, ex)
                assert ex["y_fp64"] <= 1e-12 and ex["grad_x_fp64"] <= 1e-12, (name, ex)
        # The memory floor: output + input gradient + the 9·in·out + out parameters.
        assert shape["memory_floor_bytes"] == 4 * (32 * 8 + 32 * 4 + 9 * 4 * 8 + 8)
        info = shape["methods"][kan_bench.MLP_PARAMS]["info"]
        assert info["hidden"] == kan_bench.equal_params_hidden(4, 8, info["kan_parameters"])
        assert abs(info["parameters"] - info["kan_parameters"]) <= 4 + 8 + 1
    assert any(g["goal"].startswith("exact") for g in payload["goals"])
    text = (tmp_path / "kan_layer.md").read_text()
    assert "not on PyPI" in text and "memory floor" in text and "1 to 2 threads" in text


def test_equal_parameter_mlp_width_matches_the_kan_layer() -> None:
    # 240 -> 240 at grid 5, order 3: the hidden width makes the MLP as big as the layer.
    params = kan_bench.kan_parameter_count(240, 240)
    hidden = kan_bench.equal_params_hidden(240, 240, params)
    mlp = kan_bench.mlp_parameter_count(240, hidden, 240)
    assert abs(mlp - params) <= 240 + 240 + 1  # one hidden unit's worth at most


def test_kan_shape_parser() -> None:
    assert kan_bench.parse_shape("16384x240x240") == (16384, 240, 240)
    with pytest.raises(Exception, match="1024x240x240"):
        kan_bench.parse_shape("16x0x3")


class _FakeTiming:
    """Stands in for ``interleaved_groups``: every method still runs once, and gets
    per-round times ``f_m * base * noise_m`` with a known factor ``f_m``. The noise is
    1 in two of three rounds, so the paired ratio (median over rounds of the per-round
    ratio) to the reference is exactly ``f_m / f_ref``, while the ratio of the medians
    would be 1.5 times off: a report that shows the wrong ratio, or the ratio to the
    wrong method, fails."""

    BASE = (1.0e-3, 3.0e-3, 2.0e-3)

    def __init__(self) -> None:
        self.factor: dict[str, float] = {}
        self.reference: list[str] = []

    def __call__(self, methods, reference, call_s, **kwargs):
        self.reference.append(reference)
        stats = {}
        for name, fn in methods.items():
            fn()
            factor = self.factor.setdefault(name, 1.0 + 0.25 * len(self.factor))
            noise = (1.0, 1.0, 1.0) if name == reference else (1.0, 1.0, 1.5)
            times = [factor * b * k for b, k in zip(self.BASE, noise, strict=True)]
            stats[name] = harness.summarize(times, number=1)
        return stats, {name: stats[reference] for name in methods}


def test_reported_ratios_are_paired_ratios_to_the_reference(tmp_path, monkeypatch) -> None:
    fake = _FakeTiming()
    monkeypatch.setattr(harness, "interleaved_groups", fake)
    payload = propagation.main(
        ["--sizes", "random:300:2000", *FAST, "--out-dir", str(tmp_path), "--no-plot"]
    )
    case = payload["cases"][0]
    assert set(fake.reference) == {case["reference"]} == {"torch.sparse CSR x2"}
    timed = 0
    for name, entry in case["methods"].items():
        for mode, ratio in entry["ratio"].items():
            expected = fake.factor[name] / fake.factor[case["reference"]]
            assert ratio == pytest.approx(expected, rel=1e-12), (name, mode)
            timed += 1
    assert timed >= 6

    fake = _FakeTiming()
    monkeypatch.setattr(harness, "interleaved_groups", fake)
    methods = [kan_bench.FLOOR, kan_bench.MLP_WIDTH, "graphkan KANLinear"]
    payload = kan_bench.main(
        [
            "--shapes",
            "32x4x8",
            *FAST,
            "--methods",
            *methods,
            "--no-memory",
            "--no-plot",
            "--threads",
            "1",
            "--exact-shape",
            "32x4x8",
            "--out-dir",
            str(tmp_path / "kan"),
        ]
    )
    entries = payload["shapes"][0]["methods"]
    assert fake.reference == [methods[0]]
    for name in fake.factor:
        expected = fake.factor[name] / fake.factor[methods[0]]
        assert entries[name]["ratio"] == pytest.approx(expected, rel=1e-12), name
    assert len(fake.factor) == 3


def test_kan_orders_benchmark_smoke(tmp_path):
    # One grid size: every variant is compiled (inductor: seconds of CPU each, more on a
    # cold cache), and one (G, k) group holds every code path of the report.
    from benchmarks import kan_orders

    payload = kan_orders.main(
        [
            "--rows",
            "64",
            "--grid-sizes",
            "10",
            "--orders",
            "2",
            "--threads",
            "1",
            "2",
            "--reps",
            "2",
            "--warmup",
            "1",
            "--min-sample-ms",
            "0.5",
            "--in-features",
            "16",
            "--out-features",
            "8",
            "--exact-rows",
            "32",
            "--warm-floor",
            "--out-dir",
            str(tmp_path),
        ]
    )
    assert payload["config"]["use_compile"]  # the full mode compiles unless told not to
    cells = {
        (r["grid_size"], r["order"], r["grid"], r["mode"], r["threads"]) for r in payload["results"]
    }
    assert cells == {
        (g, k, grid, mode, t)
        for g in (10,)
        for k in (2,)
        for grid in ("uniform", "update_grid")
        for mode in ("eager", "compiled")
        for t in (1, 2)
    }
    for record in payload["results"]:
        low, high = record["ratio_iqr"]
        assert 0 < low <= record["ratio"] <= high
        assert record["layer_ms"] > 0 and record["floor_ms"] > 0
        assert record["memory_ratio"] > 0 and record["memory_floor_ratio"] > 0
        assert record["ratio_warm"] > 0  # over the warm-buffer floor of the same rounds
        width = record["grid_size"] + record["order"] + 1
        assert record["memory_floor_bytes"] == 4 * (64 * 8 + 64 * 16 + width * 16 * 8 + 8)
    # Exactness of every grid size, order and grid (eager, first thread count) vs scipy.
    exact = [r for r in payload["results"] if r["exactness"]]
    assert {(r["grid_size"], r["grid"], r["mode"], r["threads"]) for r in exact} == {
        (g, grid, "eager", 1) for g in (10,) for grid in ("uniform", "update_grid")
    }
    for r in exact:
        e = r["exactness"]
        assert e["y_fp64"] <= 1e-12 and e["grad_x_fp64"] <= 1e-12, e
        assert e["y_fp32"] <= 1e-5 and e["grad_x_fp32"] <= 1e-5, e
    # One speed-up per cell measured on both thread counts, the floor's beside the layer's.
    assert len(payload["speedups"]) == len(payload["results"]) // 2
    assert all(s["layer"] > 0 and s["floor"] > 0 for s in payload["speedups"])
    for s in payload["speedups"]:  # the thread comparison over the warm floor too
        cell = {k: s[k] for k in kan_orders.CELL_KEYS}
        one, two = (kan_orders._find(payload["results"], threads=t, **cell) for t in (1, 2))
        assert s["ratio_change_warm"] == pytest.approx(two["ratio_warm"] - one["ratio_warm"])
    # The distribution of the thread change: its median and count beyond the limit from
    # the speed-ups' own values, per row count, the same as the goal's count of misses.
    changes = kan_orders.thread_changes(payload["speedups"])
    assert [t["rows"] for t in changes] == [64]
    values = [s["ratio_change"] for s in payload["speedups"]]
    assert changes[0]["cells"] == len(values)
    assert changes[0]["median"] == pytest.approx(statistics.median(values))
    assert changes[0]["min"] == min(values) and changes[0]["max"] == max(values)
    goals = {g["goal"]: g for g in payload["goals"]}
    assert (
        changes[0]["above_limit"]
        == goals["ratio on 2 threads - ratio on 1 thread <= 0.1"]["missed"]
    )
    assert "fwd+bwd <= 1.3x its floor" in goals
    warm_goal = goals["over the warm floor: ratio on 2 threads - on 1 thread <= 0.1"]
    assert warm_goal["cells"] == len(payload["speedups"])
    text = (tmp_path / "kan_orders.md").read_text()
    assert "## 64 rows, 1 thread, compiled" in text and "| G=10, update_grid |" in text
    assert "Speed-up from 1 to 2 threads" in text and "load average" in text
    assert "### The thread change over all cells" in text


def test_pose3d_training_benchmark_smoke(tmp_path: Path) -> None:
    import torch

    pose3d_train = importlib.import_module("benchmarks.pose3d_train")
    deterministic = torch.are_deterministic_algorithms_enabled()
    payload = pose3d_train.main(
        [
            "--frames",
            "256",
            "--set",
            "hidden=8",
            "--threads",
            "1",
            "--reps",
            "2",
            "--warmup",
            "1",
            "--min-sample-ms",
            "1",
            "--out-dir",
            str(tmp_path),
        ]
    )
    by_method = {r["method"]: r for r in payload["results"]}
    assert set(by_method) == set(pose3d_train.METHODS)
    reference = by_method[pose3d_train.REFERENCE]
    assert reference["model"] == "posegcn" and reference["ratio"] == pytest.approx(1.0)
    for record in payload["results"]:
        assert record["samples_per_s"] > 0 and record["ratio"] > 0 and record["hidden"] == 8
    kan = by_method["posekan (after update_grid)"]
    # Same architecture, KANLinear in place of nn.Linear: more parameters, same width.
    assert kan["model"] == "posekan" and kan["parameters"] > reference["parameters"]
    assert len(payload["goals"]) == 2 and payload["config"]["overrides"] == {"hidden": 8}
    floor = by_method[pose3d_train.FLOOR_MODEL]
    assert floor["ratio_to_floor_model"] == pytest.approx(1.0) and floor["model"] == "posegcn"
    # The benchmark sets the trainer's determinism for its steps and restores it after.
    assert torch.are_deterministic_algorithms_enabled() == deterministic
    assert "× posegcn" in (tmp_path / "pose3d_train.md").read_text()


def test_the_pose3d_floor_model_does_posekans_products() -> None:
    # The floor model stands for PoseKAN with every KAN layer at its floor: FlopCounterMode
    # (which counts the fused KAN operators as their products) must give both the same
    # FLOPs, forward and backward, and the floor model must have PoseKAN's shapes.
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from examples.pose3d.config import resolve_config
    from examples.pose3d.model import build_model
    from examples.pose3d.skeleton import get_skeleton

    pose3d_train = importlib.import_module("benchmarks.pose3d_train")
    flops = {}
    for name in ("posekan", "floor"):
        config = resolve_config(
            "quick", overrides={"model": "posegcn" if name == "floor" else name, "hidden": 8}
        )
        model = build_model(config, get_skeleton(config.num_joints).edge_index())
        if name == "floor":
            copies = config.grid_size + config.spline_order + 1
            model = pose3d_train.floor_model(model, copies)
            linears = [m for m in model.modules() if isinstance(m, pose3d_train.CopiedBlockLinear)]
            assert linears and all(m.linear.in_features % copies == 0 for m in linears)
        x = torch.rand(3, config.num_joints, 2) * 2 - 1
        with FlopCounterMode(display=False) as counter:
            model(x).sum().backward()
        flops[name] = counter.get_total_flops()
    assert flops["posekan"] == flops["floor"] > 0


def test_shared_cli_fills_each_mode_and_thread_defaults() -> None:
    full = harness.Rounds(reps=9, warmup=2, min_sample_ms=20.0, max_seconds_per_case=30.0)
    quick = harness.Rounds(reps=3, warmup=1, min_sample_ms=5.0, max_seconds_per_case=2.0)

    def parse(*argv: str):
        parser = harness.benchmark_parser(
            "Doc.", "stem", full, quick, "tiny", threads=(1, 2), quick_threads=(1,)
        )
        return harness.resolve_args(parser.parse_args(list(argv)))

    args = parse()
    assert (args.reps, args.warmup, args.threads, args.use_compile) == (9, 2, [1, 2], True)
    args = parse("--quick")
    assert (args.reps, args.max_seconds_per_case, args.threads) == (3, 2.0, [1])
    assert not args.use_compile
    args = parse("--quick", "--compile", "--threads", "2", "--reps", "4")
    assert (args.reps, args.threads, args.use_compile) == (4, [2], True)
    assert not parse("--no-compile").use_compile
    assert "_stem" not in harness.config_of(args)


def test_kan_grids_benchmark_smoke(tmp_path):
    from benchmarks import kan_grids

    payload = kan_grids.main(
        ["--grids", "5", "20", "--orders", "3", "--rows", "64", "--widths", "16",
         "--grid-kinds", "uniform", "update_grid", "--threads", "1", "--reps", "2",
         "--warmup", "1", "--min-sample-ms", "0.5", "--no-compile", "--out-dir",
         str(tmp_path)]
    )  # fmt: skip
    assert len(payload["cases"]) == 2
    for case in payload["cases"]:
        methods = {m["method"]: m for m in case["methods"]}
        assert set(methods) == {"layer 5", "layer 20", "dense 20"}
        assert methods["layer 5"]["ratio"] == 1.0
        assert methods["layer 20"]["local"] and not methods["dense 20"]["local"]
        assert not methods["layer 5"]["local"]
        assert all(m["peak_mb"] > 0 and m["median_ms"] > 0 for m in methods.values())
    text = (tmp_path / "kan_grids.md").read_text()
    assert "## Goals" in text and "| 20 |" in text

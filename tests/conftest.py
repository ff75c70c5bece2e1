"""Shared test helpers, the property tests' example budget, and the order tests start in."""

import gc
import io
import os
import signal
import socket
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from hypothesis import settings

from graphkan import _kernels
from graphkan.nn import _kan_function
from graphkan.nn import spectral_modulation as _spectral_modulation

KAN_BACKENDS = ["kernels", "torch"]

# Property tests (hypothesis) run on a bounded budget. The profile in force caps every
# property test's examples at its max_examples: a test that asks for fewer (its own
# @settings) keeps its number, one that asks for more, or for nothing (hypothesis' default
# is 100), gets the cap. No deadline: a shared 2-core machine makes per-example times
# noise, not a signal. HYPOTHESIS_PROFILE=thorough lifts the cap to 1000 examples for a
# longer search by hand (tests then run what they ask for, 1000 where they ask nothing).
settings.register_profile("ci", max_examples=30, deadline=None, print_blob=True)
settings.register_profile("thorough", max_examples=1000, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# The tests that take the longest (each several seconds of CPU: they start Python
# processes, which import torch and PyG, compile or export), measured (CPU seconds of a
# full run, 2026-12-23); they start first, so that under pytest-xdist (scripts/test.sh:
# 2 workers, worksteal) no long test is left running alone at the end. Only the order
# changes: every test still runs. Node-id prefixes, the longest first; a name that no
# longer exists costs nothing. A file whose tests share a module-scoped fixture moves as a
# whole (tests/test_export.py), or the fixture would be built twice.
START_FIRST = (
    "tests/pose3d/test_distributed.py::",  # 18 s: the suite's one real torchrun launch
    "tests/test_export.py::",  # 14 s: the ONNX export 7 s, the decomposition 4 s
    "tests/pose3d/test_compare.py::test_compare_tiny",  # 8 s
    "tests/test_kernels.py::test_a_flop_counter_entered_before_the_kernels_load",  # 7 s
    "tests/pose3d/test_integrity.py::test_top_level_error_through_python_dash_m",  # 7 s
    "tests/test_kernels.py::test_the_operators_and_their_fakes_exist_before",  # 7 s
    "tests/test_benchmarks_smoke.py::test_kan_orders_benchmark_smoke",  # 6 s
    "tests/test_interpret.py::test_planted_formula_is_recovered",  # 6 s
    "tests/pose3d/test_integrity.py::test_two_concurrent_infers",  # 6 s
    "tests/test_kan_linear_citizen.py::test_every_route_compiles_in_one_graph",  # 5 s
    "tests/pose3d/test_compare.py::test_compare_jobs_",  # 5 s
    "tests/test_kernel_build.py::test_prebuild_cli_builds",  # 5 s
    "tests/test_graph_tasks_smoke.py::test_quick_run_writes_consistent_reports",  # 5 s
    "tests/pose3d/test_train.py::test_sigkill_mid_run_then_resume",  # 4 s
    "tests/test_compile.py::test_inductor_compiled_layer_equals_eager",  # 4 s
    "tests/test_benchmarks_smoke.py::test_propagation_tiny_all_paths_agree",  # 3 s
    "tests/test_benchmarks_smoke.py::test_kan_tiny_runs_and_reports",  # 3 s
)


def _start_rank(nodeid: str) -> int:
    for rank, prefix in enumerate(START_FIRST):
        if nodeid.startswith(prefix):
            return rank
    return len(START_FIRST)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    cap = settings().max_examples  # the loaded profile's
    for item in items:
        # hypothesis keeps a test's own @settings on the test function (no public setter).
        test = getattr(getattr(item, "obj", None), "hypothesis", None)
        own = getattr(item.obj, "_hypothesis_internal_use_settings", None) if test else None
        if own is not None and own.max_examples > cap:
            item.obj._hypothesis_internal_use_settings = settings(own, max_examples=cap)
    items.sort(key=lambda item: _start_rank(item.nodeid))  # stable: the rest keep their order


def pytest_collection_finish(session: pytest.Session) -> None:
    # What is alive now (torch, PyG, every test module and item) lives to the end: frozen,
    # a garbage collection no longer walks it. The benchmarks that the smoke tests run
    # call gc.collect() before each timed round; over the heap of a whole collected suite
    # that cost ~0.5 s of CPU each (a third of the suite's benchmark time), and Python's
    # own full collections walked it too. Objects made later are collected as usual.
    gc.collect()
    gc.freeze()


@pytest.fixture(params=["pattern", "matmul"])
def dense_route(request, monkeypatch):
    """SpectralModulation's dense method by the kernel over P's non-zeros (at any fill,
    where the kernels are loaded) or by torch.matmul with its no-mixing check (never)."""
    if request.param == "pattern" and not _kernels.available():
        pytest.skip(f"fused kernels unavailable: {_kernels.unavailable_reason()}")
    threshold = 1.0 if request.param == "pattern" else -1.0
    monkeypatch.setattr(_spectral_modulation, "PATTERN_MAX_FILL", threshold)
    return request.param


@pytest.fixture(params=[2, 1, 0], ids=["avx512", "avx2", "baseline"])
def isa(request):
    """Run on each compiled vector variant this CPU can execute (the kernels' tests:
    ``set_isa`` lowers the variant in use; a CPU without it skips)."""
    level = torch.ops.graphkan.set_isa(request.param)
    try:
        if level != request.param:
            pytest.skip(f"this CPU cannot run vector variant {request.param}")
        yield level
    finally:
        torch.ops.graphkan.set_isa(-1)


@pytest.fixture(autouse=True)
def _torch_threads_restored():
    """Each test starts on the thread count the worker started with (1 under
    scripts/test.sh). A benchmark's `--threads 1 2` pass or a CLI's `--threads N` run in
    this process leaves torch on N threads; the tests after it then ran on 2 OpenMP
    threads that, on a loaded 2-core machine, spin waiting for each other: the symbolic
    regression test after the benchmark smoke tests took 107 s of CPU (5 s on 1 thread)."""
    threads = torch.get_num_threads()
    yield
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def use_kan_backend(name: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run KANLinear on the fused C++ kernels or on the plain torch implementation (the
    kernels' test is skipped where they cannot be built)."""
    if name == "torch":
        monkeypatch.setattr(_kan_function, "_use_kernels", lambda x, order: False)
    elif not _kernels.available():
        pytest.skip(f"fused kernels unavailable: {_kernels.unavailable_reason()}")
    return name


class Forked:
    """A forked copy of this test process running one function (see :func:`forked`)."""

    def __init__(self, pid: int, stdout: Path, stderr: Path) -> None:
        self.pid, self._stdout, self._stderr = pid, stdout, stderr
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """The exit code (``-N`` for signal ``N``, as subprocess), or None while it runs."""
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() > deadline:
                self.send_signal(signal.SIGKILL)
                raise TimeoutError(f"forked process {self.pid} still ran after {timeout} s")
            time.sleep(0.01)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    @property
    def stdout(self) -> str:
        return self._stdout.read_text()

    @property
    def stderr(self) -> str:
        return self._stderr.read_text()


@pytest.fixture
def forked(tmp_path_factory):
    """Start ``fn(*args)`` in a forked copy of this process: a process of its own (its own
    files, locks and signals: SIGKILL it, race it against another) that starts in
    milliseconds, where ``python -c``/``-m`` spends seconds of CPU importing torch and PyG
    again. It computes on one torch thread. Its exit code is what ``fn`` returns (or
    raises in SystemExit; 70 and a traceback on stderr for an exception); its stdout and
    stderr go to files (one file with ``merge_stderr``). Children still running at the
    end of the test are killed."""
    children: list[Forked] = []

    def start(fn: Callable[..., int | None], *args, merge_stderr: bool = False) -> Forked:
        folder = tmp_path_factory.mktemp("forked")
        out = folder / "stdout"
        err = out if merge_stderr else folder / "stderr"
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child: never returns into pytest
            code = 70
            try:
                # One thread: a pool of OpenMP threads the parent ran does not exist in the
                # child, and a parallel region on more than one thread would wait for it.
                torch.set_num_threads(1)
                for fd, path in ((1, out), (2, err)):
                    target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
                    os.dup2(target, fd)
                    os.close(target)
                sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), write_through=True)
                sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), write_through=True)
                result = fn(*args)
                code = 0 if result is None else int(result)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
            except BaseException:  # noqa: BLE001 - reported on the child's stderr
                traceback.print_exc()
            finally:
                os._exit(code)
        children.append(Forked(pid, out, err))
        return children[-1]

    yield start
    for child in children:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)


def _as_rank(environment: dict[str, str], fn: Callable[..., int | None], *args) -> int | None:
    os.environ.update(environment)
    return fn(*args)


@pytest.fixture
def torchrun_ranks(forked):
    """Run ``fn(*args)`` as ``nproc`` ranks of one process group, each in a forked copy of
    this process (see :func:`forked`) with the environment torchrun gives its workers
    (``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``LOCAL_WORLD_SIZE``, ``GROUP_RANK``,
    ``MASTER_ADDR``, ``MASTER_PORT``, ...), which is all the examples read. torchrun itself
    starts its launcher and one fresh interpreter per rank, each importing torch and PyG:
    ~10 s of CPU a launch, so tests/pose3d/test_distributed.py keeps one real torchrun
    launch and the others use this. Waits for every rank; when one fails the others are
    killed (as torchrun does). Returns the ranks (their exit codes and merged output)."""

    def start(nproc: int, fn: Callable[..., int | None], *args, timeout: float = 300) -> list:
        with socket.socket() as probe:  # a free port for rank 0's TCP store
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        common = {
            "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": str(nproc),
            "LOCAL_WORLD_SIZE": str(nproc), "GROUP_RANK": "0", "ROLE_WORLD_SIZE": str(nproc),
            "TORCHELASTIC_RUN_ID": "forked", "OMP_NUM_THREADS": "1",
        }  # fmt: skip
        ranks = [
            forked(
                _as_rank,
                {**common, "RANK": str(r), "LOCAL_RANK": str(r), "ROLE_RANK": str(r)},
                fn,
                *args,
                merge_stderr=True,
            )
            for r in range(nproc)
        ]
        deadline = time.monotonic() + timeout
        while any(rank.poll() is None for rank in ranks):
            if any(rank.poll() not in (None, 0) for rank in ranks):
                for rank in ranks:
                    rank.send_signal(signal.SIGKILL)
            elif time.monotonic() > deadline:
                for rank in ranks:
                    rank.send_signal(signal.SIGKILL)
                raise TimeoutError(f"{nproc} ranks still ran after {timeout} s")
            time.sleep(0.01)
        return ranks

    return start

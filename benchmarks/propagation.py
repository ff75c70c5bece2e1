"""Benchmark of the spectral propagation ``P @ x`` with ``P = (1 - s) Â + s Â²``.

``Â = D^-1/2 A D^-1/2`` is the symmetrically normalised adjacency (no self loops). Sizes go
from skeleton batches (one 16-joint graph shared by ``B`` samples, ``x`` of shape
``[B, 16, F]``) to large random graphs (100k nodes / 1M edges and 1M nodes / 10M edges,
``x`` of shape ``[N, F]``). Methods:

- ``graphkan auto`` / ``graphkan dense`` / ``graphkan sparse``: ``SpectralModulation``
  (``cached=True``, the graph is static) with ``method=`` forced or automatic (the dense
  method multiplies by ``P``'s non-zeros only where the kernels run and ``P`` is at most
  half non-zero, as on the skeleton: ``graphkan::pattern_product``);
- ``dense P (precomputed)``: ``P`` built once as a dense matrix, then one broadcast
  ``torch.matmul`` (the reference for skeleton batches);
- ``torch.sparse CSR x2``: ``Â`` as a CSR matrix (block-diagonal for batches), two
  ``torch.sparse.mm`` products; backward = two products with a CSR ``Â^T`` built once
  (the reference for large graphs);
- ``torch.sparse CSR x2 (plain autograd)``: the same products with torch's own backward,
  which re-sorts ``Â`` into ``Â^T`` on every call (what a user gets by default);
- ``PyG gather/scatter``: a two-propagate ``MessagePassing`` written here, which
  materialises one message per edge, eager and under ``torch.compile``;
- ``PyG SpMM: torch.sparse CSR adj_t`` and ``PyG SpMM: EdgeIndex``: PyG's own fast path,
  the route ``GCNConv``/``SGConv`` take when given a sparse adjacency: a
  ``MessagePassing`` whose ``message_and_aggregate`` calls ``torch_geometric.utils.spmm``,
  so ``propagate`` fuses message and aggregation into one sparse-dense product. It is
  given either a ``torch.sparse`` CSR ``adj_t`` (rows = targets, built once) or a
  ``torch_geometric.EdgeIndex`` sorted by column with its index cache filled (its
  ``matmul(..., transpose=True)`` SpMM route), with PyG's own ``gcn_norm`` weights
  (``add_self_loops=False``): the same ``Â`` as graphkan's ``P``, checked edge by edge
  and, like every method, on the output and input gradient against the float64
  reference before timing. Eager and under ``torch.compile``.

Skeleton batches go to the sparse methods as PyG batches them: one block-diagonal graph of
``B·J`` nodes.

Every method is first checked against an independent float64 scipy computation (output
and input gradient, relative error <= 1e-5); a method that disagrees is not timed. Then
forward (under ``no_grad``) and forward+backward (``x`` requires grad, ``y.backward(g)``)
are timed round-robin. Dense methods are skipped where their estimated memory exceeds
``--memory-budget-gib`` (a dense ``Â`` of a 100k-node graph needs 37 GiB).

Run ``python benchmarks/propagation.py --help`` for the options; the full run (one
thread) takes about 15 minutes on 2 idle cores, ``--quick`` under a minute.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

try:  # imported as benchmarks.propagation (tests) or run as a script
    from benchmarks import _harness as H
except ImportError:  # pragma: no cover - script mode
    import _harness as H  # type: ignore[no-redef]

warnings.filterwarnings("ignore", category=DeprecationWarning)
from torch_geometric import EdgeIndex  # noqa: E402
from torch_geometric.nn import MessagePassing  # noqa: E402
from torch_geometric.nn.conv.gcn_conv import gcn_norm  # noqa: E402
from torch_geometric.utils import spmm, to_torch_csr_tensor  # noqa: E402

# The 16-joint Human3.6M tree (hip, right leg, left leg, spine, thorax, head, left arm,
# right arm): parent of each joint, -1 for the root. 15 bones.
SKELETON_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 8, 10, 11, 8, 13, 14]

REL_TOL = 1e-5
GIB = 1024**3
ALL_METHODS = [
    "graphkan auto",
    "graphkan dense",
    "graphkan sparse",
    "dense P (precomputed)",
    "torch.sparse CSR x2",
    "torch.sparse CSR x2 (plain autograd)",
    "PyG gather/scatter",
    "PyG gather/scatter (compiled)",
    "PyG SpMM: torch.sparse CSR adj_t",
    "PyG SpMM: torch.sparse CSR adj_t (compiled)",
    "PyG SpMM: EdgeIndex",
    "PyG SpMM: EdgeIndex (compiled)",
]
PYG_SPMM = [m for m in ALL_METHODS if m.startswith("PyG SpMM")]
MODES = {"fwd": "forward", "fwdbwd": "forward+backward"}


class SkipMethodError(Exception):
    """A method that cannot or should not run at this size (the message says why)."""


@dataclass
class Case:
    """One benchmarked size.

    Attributes:
        kind: "skeleton" (one small graph shared by a batch) or "random".
        nodes: Nodes of the graph (J for a skeleton, N for a random graph).
        batch: Samples per batch (skeleton) or None.
        target_edges: Directed edges requested for a random graph (both directions).
        features: Feature width F.
    """

    kind: str
    nodes: int
    batch: int | None
    target_edges: int
    features: int
    edge_index: torch.Tensor = field(default=None, repr=False)  # type: ignore[assignment]

    @property
    def name(self) -> str:
        if self.kind == "skeleton":
            return f"skeleton J={self.nodes} B={self.batch} F={self.features}"
        return f"graph N={_si(self.nodes)} E={_si(self.num_edges)} F={self.features}"

    @property
    def short(self) -> str:
        if self.kind == "skeleton":
            return f"B={self.batch}"
        return f"{_si(self.nodes)}/{_si(self.num_edges)}"

    @property
    def total_nodes(self) -> int:
        return self.nodes * (self.batch or 1)

    @property
    def num_edges(self) -> int:
        return int(self.edge_index.shape[1]) if self.edge_index is not None else self.target_edges

    def x_shape(self) -> tuple[int, ...]:
        if self.kind == "skeleton":
            return (self.batch, self.nodes, self.features)
        return (self.nodes, self.features)


def _si(n: int | None) -> str:
    if n is None:
        return "-"
    if n >= 950_000:
        return f"{n / 1e6:.3g}M"
    if n >= 1000:
        return f"{n / 1e3:.3g}k"
    return str(n)


def parse_size(spec: str, features: int | None) -> Case:
    """Parse ``skeleton:B`` or ``random:N:E`` (E = directed edges) into a Case."""
    parts = spec.split(":")
    try:
        if parts[0] == "skeleton" and len(parts) == 2:
            return Case("skeleton", len(SKELETON_PARENTS), int(parts[1]), 0, features or 240)
        if parts[0] == "random" and len(parts) == 3:
            return Case("random", int(float(parts[1])), None, int(float(parts[2])), features or 64)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(
        f"size must look like 'skeleton:B' or 'random:N:E', received {spec!r}"
    )


def default_cases(quick: bool) -> list[Case]:
    """The sizes issue 3 asks for (the 1M/10M graph only in the full run)."""
    sizes = (
        ["skeleton:64", "skeleton:1024"]
        if quick
        else ["skeleton:64", "skeleton:1024", "skeleton:16384", "random:1e5:1e6", "random:1e6:1e7"]
    )
    if quick:
        sizes.append("random:1e4:1e5")
    return [parse_size(s, None) for s in sizes]


def build_graph(case: Case, seed: int) -> None:
    """Fill ``case.edge_index`` (both directions, no self loops, no duplicates)."""
    if case.kind == "skeleton":
        bones = [(c, p) for c, p in enumerate(SKELETON_PARENTS) if p >= 0]
        src = [c for c, p in bones] + [p for c, p in bones]
        dst = [p for c, p in bones] + [c for c, p in bones]
        case.edge_index = torch.tensor([src, dst], dtype=torch.long)
        return
    gen = torch.Generator().manual_seed(seed)
    n = case.nodes
    pairs = torch.randint(0, n, (2, case.target_edges // 2), generator=gen)
    pairs = pairs[:, pairs[0] != pairs[1]]
    both = torch.cat([pairs, pairs.flip(0)], dim=1)
    # Coalesce: sort by (target, source) key and drop duplicates; CSR-friendly order.
    key = torch.unique(both[1] * n + both[0])
    case.edge_index = torch.stack([key % n, key // n])


def edge_norm(
    edge_index: torch.Tensor, num_nodes: int, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """``D^-1/2 A D^-1/2`` edge weights (isolated nodes get 0, as in PyG's gcn_norm)."""
    row, col = edge_index
    deg = torch.zeros(num_nodes, dtype=dtype).index_add_(
        0, col, torch.ones(col.numel(), dtype=dtype)
    )
    dinv = deg.pow(-0.5)
    dinv.masked_fill_(torch.isinf(dinv), 0.0)
    return dinv[row] * dinv[col]


class TwoHopGatherScatter(MessagePassing):
    """``P x`` as two PyG propagations of ``w_ij x_j`` (gather, multiply, scatter-add).

    The textbook MessagePassing formulation: each propagate materialises an
    ``[..., E, F]`` message tensor. Used as the reference of "what PyG does by default".

    Args:
        s: Weight of the two-hop term (default: 0.2).
    """

    def __init__(self, s: float = 0.2) -> None:
        super().__init__(aggr="add", node_dim=-2)
        self.s = s

    def forward(
        self, x: torch.Tensor, edge_index: torch.Tensor, edge_weight: torch.Tensor
    ) -> torch.Tensor:
        t = self.propagate(edge_index, x=x, edge_weight=edge_weight)
        u = self.propagate(edge_index, x=t, edge_weight=edge_weight)
        return (1.0 - self.s) * t + self.s * u

    def message(self, x_j: torch.Tensor, edge_weight: torch.Tensor) -> torch.Tensor:
        return edge_weight.view(-1, 1) * x_j


# ----------------------------------------------------------------------------- reference
class TwoHopSpMM(MessagePassing):
    """``P x`` as two PyG propagations through its fused SpMM route.

    ``message_and_aggregate`` is what ``GCNConv`` and ``SGConv`` implement: given a sparse
    adjacency (a ``torch.sparse`` ``adj_t`` or an ``EdgeIndex`` sorted by column),
    ``propagate`` skips the per-edge messages and calls it, one sparse-dense product.

    Args:
        s: Weight of the two-hop term (default: 0.2).
    """

    SUPPORTS_FUSED_EDGE_INDEX = True  # as PyG's GraphConv: an EdgeIndex takes the SpMM

    def __init__(self, s: float = 0.2) -> None:
        super().__init__(aggr="add")
        self.s = s

    def forward(
        self, x: torch.Tensor, adj: Any, edge_weight: torch.Tensor | None = None
    ) -> torch.Tensor:
        t = self.propagate(adj, x=x, edge_weight=edge_weight)
        u = self.propagate(adj, x=t, edge_weight=edge_weight)
        return (1.0 - self.s) * t + self.s * u

    def message(self, x_j: torch.Tensor, edge_weight: torch.Tensor) -> torch.Tensor:
        # Only reached if PyG declined to fuse (it would then be gather/scatter again).
        return edge_weight.view(-1, 1) * x_j

    def message_and_aggregate(
        self, adj: Any, x: torch.Tensor, edge_weight: torch.Tensor | None = None
    ) -> torch.Tensor:
        if isinstance(adj, EdgeIndex):
            # Messages flow source -> target: out = A^T x for A indexed (source, target).
            return adj.matmul(x, input_value=edge_weight, reduce="sum", transpose=True)
        return spmm(adj, x, reduce="sum")  # adj_t: rows are targets, weights inside


def scipy_reference(
    case: Case, s: float, x: np.ndarray, g: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Float64 ``P x`` and ``P^T g`` computed with scipy only (independent of torch ops)."""
    import scipy.sparse as sp

    ei = case.edge_index.numpy()
    n = case.nodes
    ones = np.ones(ei.shape[1])
    deg = np.bincount(ei[1], weights=ones, minlength=n)
    with np.errstate(divide="ignore"):
        dinv = np.where(deg > 0, 1.0 / np.sqrt(deg), 0.0)
    # Message j -> i lands in row i: the matrix is indexed (target, source).
    a = sp.csr_matrix((dinv[ei[0]] * dinv[ei[1]], (ei[1], ei[0])), shape=(n, n))
    if case.kind == "skeleton":
        ad = a.toarray()
        p = (1 - s) * ad + s * ad @ ad
        return np.einsum("ij,bjf->bif", p, x), np.einsum("ji,bjf->bif", p, g)
    at = a.T.tocsr()

    def apply(m: Any, v: np.ndarray) -> np.ndarray:
        t = m @ v
        return (1 - s) * t + s * (m @ t)

    return apply(a, x), apply(at, g)


# ----------------------------------------------------------------------------- methods
def _csr_pair(edge_index: torch.Tensor, num_nodes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``Â`` (rows = targets) and ``Â^T`` as float32 CSR matrices."""
    w = edge_norm(edge_index, num_nodes)
    size = (num_nodes, num_nodes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "CSR support is in beta" etc.
        adj = torch.sparse_coo_tensor(edge_index.flip(0), w, size).coalesce().to_sparse_csr()
        adj_t = torch.sparse_coo_tensor(edge_index, w, size).coalesce().to_sparse_csr()
    return adj, adj_t


class _SpMMCachedTranspose(torch.autograd.Function):
    """``adj @ x`` whose backward is ``adj_t @ g`` with a transpose built once, not per call."""

    @staticmethod
    def forward(ctx: Any, adj: torch.Tensor, adj_t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        ctx.adj_t = adj_t
        return torch.sparse.mm(adj, x)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[None, None, torch.Tensor]:
        return None, None, torch.sparse.mm(ctx.adj_t, grad)


def _check_dense(n: int, act: int, budget_bytes: float, max_nodes: int) -> None:
    """Skip dense methods whose N x N matrices exceed the budget or whose Â² is too dear."""
    if 3 * n * n * 4 + 4 * act > budget_bytes:
        raise SkipMethodError(
            f"over the memory budget: a dense N x N matrix is {n * n * 4 / GIB:.1f} GiB, "
            "and building P holds three"
        )
    if n > max_nodes:
        raise SkipMethodError(
            f"N = {n} > --dense-max-nodes {max_nodes}: building P densely takes N^3 = "
            f"{n**3:.1e} multiply-adds (seconds to minutes), far slower than sparse"
        )


def make_method(
    name: str, case: Case, s: float, budget_bytes: float, mode: str, dense_max_nodes: int = 4096
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Build one method for one case; raises SkipMethodError with a reason when it cannot run.

    Returns:
        A function ``x -> P x`` (3-D ``x`` for skeleton batches, 2-D otherwise).
    """
    n, f, b = case.nodes, case.features, case.batch or 1
    edge_index = case.edge_index
    act = case.total_nodes * f * 4  # one activation tensor
    if name.startswith("graphkan"):
        try:
            from graphkan.nn import SpectralModulation
        except ImportError as exc:
            raise SkipMethodError(f"graphkan not importable ({exc})") from exc
        method = name.split()[1]
        if method == "dense":
            _check_dense(n, act, budget_bytes, dense_max_nodes)
        module = SpectralModulation(s=s, cached=True, method=method)

        def graphkan_fn(x: torch.Tensor) -> torch.Tensor:
            return module(x, edge_index)

        graphkan_fn.module = module  # type: ignore[attr-defined]  # to report auto's choice
        return graphkan_fn
    if name == "dense P (precomputed)":
        _check_dense(n, act, budget_bytes, dense_max_nodes)
        a = torch.zeros(n, n)
        a.index_put_((edge_index[1], edge_index[0]), edge_norm(edge_index, n), accumulate=True)
        p = (1 - s) * a + s * (a @ a)
        del a
        return lambda x: torch.matmul(p, x)
    if name.startswith("torch.sparse CSR x2"):
        ei, total = _batched_edges(case)  # block-diagonal adjacency of a skeleton batch
        adj, adj_t = _csr_pair(ei, total)
        shape = case.x_shape()
        if name.endswith("(plain autograd)"):

            def spmm(h: torch.Tensor) -> torch.Tensor:
                return torch.sparse.mm(adj, h)
        else:

            def spmm(h: torch.Tensor) -> torch.Tensor:
                return _SpMMCachedTranspose.apply(adj, adj_t, h)

        def csr(x: torch.Tensor) -> torch.Tensor:
            t = spmm(x.reshape(total, f))
            return t.mul(1.0 - s).add_(spmm(t), alpha=s).view(shape)

        return csr
    if name.startswith("PyG gather/scatter"):
        # One [B, E, F] message tensor per propagate; backward keeps them alive.
        need = (2 if mode == "fwd" else 4) * b * case.num_edges * f * 4 + 4 * act
        if need > budget_bytes:
            raise SkipMethodError(f"messages need ~{need / GIB:.1f} GiB > budget")
        w = edge_norm(edge_index, n)
        module = TwoHopGatherScatter(s)
        if name.endswith("(compiled)"):
            compiled = torch.compile(module)
            return lambda x: compiled(x, edge_index, w)
        return lambda x: module(x, edge_index, w)
    if name.startswith("PyG SpMM"):
        return _pyg_spmm(name, case, s)
    raise ValueError(f"unknown method {name!r}; expected one of {ALL_METHODS}")


def _pyg_spmm(name: str, case: Case, s: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """PyG's SpMM route on a CSR ``adj_t`` or a sorted ``EdgeIndex`` (see the docstring)."""
    ei, total = _batched_edges(case)
    if "EdgeIndex" in name:
        adj, _ = EdgeIndex(ei, sparse_size=(total, total)).sort_by("col")
        adj = adj.fill_cache_()  # indptr and the transpose's permutation, built once
        edges = adj.as_tensor()
    else:
        edges = ei
    _, weight = gcn_norm(edges, None, total, add_self_loops=False)
    # Same Â as graphkan's P: PyG's normalisation against the benchmark's, edge by edge.
    err = H.max_rel_err(weight, edge_norm(edges, total))
    if not err <= 1e-6:
        raise RuntimeError(f"gcn_norm differs from D^-1/2 A D^-1/2 by {err:.1e}")
    module = TwoHopSpMM(s)
    if "EdgeIndex" in name:
        args: tuple[Any, ...] = (adj, weight)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
            adj_t = to_torch_csr_tensor(edges.flip(0), weight, size=(total, total))
        args = (adj_t,)
    fn = torch.compile(module) if name.endswith("(compiled)") else module
    shape = case.x_shape()
    f = case.features

    def pyg(x: torch.Tensor) -> torch.Tensor:
        return fn(x.reshape(total, f), *args).view(shape)

    return pyg


def _batched_edges(case: Case) -> tuple[torch.Tensor, int]:
    """The case's edges and node count; a skeleton batch as one block-diagonal graph."""
    ei, total = case.edge_index, case.nodes
    if case.kind == "skeleton":
        b = case.batch or 1
        offsets = (torch.arange(b) * case.nodes).repeat_interleave(ei.shape[1])
        ei = ei.repeat(1, b) + offsets
        total = case.nodes * b
    return ei, total


# ----------------------------------------------------------------------------- running
def run_case(
    case: Case, methods: list[str], args: argparse.Namespace, log: Callable[[str], None]
) -> list[dict[str, Any]]:
    """Build one case's graph and float64 reference, then verify and time all methods on
    each thread count of ``args.threads`` (one result per count)."""
    t0 = time.perf_counter()
    build_graph(case, args.seed)
    log(f"== {case.name}  (graph built in {time.perf_counter() - t0:.1f} s)")
    gen = torch.Generator().manual_seed(args.seed + 1)
    x = torch.randn(case.x_shape(), generator=gen)
    g = torch.randn(case.x_shape(), generator=gen)
    t0 = time.perf_counter()
    y_ref, gx_ref = scipy_reference(case, args.s, x.double().numpy(), g.double().numpy())
    y_ref, gx_ref = torch.from_numpy(y_ref), torch.from_numpy(gx_ref)
    log(f"   float64 scipy reference in {time.perf_counter() - t0:.1f} s")
    results = []
    for threads in args.threads:
        H.set_threads(threads)
        results.append(_time_case(case, x, g, y_ref, gx_ref, methods, args, log, threads))
    return results


def _time_case(
    case: Case,
    x: torch.Tensor,
    g: torch.Tensor,
    y_ref: torch.Tensor,
    gx_ref: torch.Tensor,
    methods: list[str],
    args: argparse.Namespace,
    log: Callable[[str], None],
    threads: int,
) -> dict[str, Any]:
    """Verify and time all methods on one case on ``threads`` threads."""
    torch._dynamo.reset()  # fresh compile caches for each size (static shapes)
    many = len(args.threads) > 1
    if many:
        log(f"   {H.threads_label(threads)}")
    budget = args.memory_budget_gib * GIB
    result: dict[str, Any] = {
        "name": case.name + (f", {H.threads_label(threads)}" if many else ""),
        "short": case.short + (f", {threads}T" if many else ""),
        "threads": threads,
        "kind": case.kind,
        "nodes": case.nodes,
        "batch": case.batch,
        "edges": case.num_edges,
        "features": case.features,
        "total_nodes": case.total_nodes,
        "methods": {},
    }
    for mode in args.modes:
        fns: dict[str, Callable[[], Any]] = {}
        call_s: dict[str, float] = {}
        for name in methods:
            entry = result["methods"].setdefault(
                name, {"skipped": {}, "rel_err": {}, "stats": {}, "single_call_s": {}}
            )
            try:
                fn = make_method(name, case, args.s, budget, mode, args.dense_max_nodes)
                t0 = time.perf_counter()
                breaks_before = _graph_breaks()
                with _quiet_fake_tensor_errors():
                    if mode == "fwd":
                        with torch.no_grad():
                            err = H.max_rel_err(fn(x), y_ref)
                    else:
                        xr = x.detach().requires_grad_(True)
                        fn(xr).backward(g)
                        err = H.max_rel_err(xr.grad, gx_ref)
                entry.setdefault("first_call_s", {})[mode] = time.perf_counter() - t0
                if "compiled" in name:
                    # A compiled row that broke its graph runs partly eager: say so.
                    entry.setdefault("graph_breaks", {})[mode] = _graph_breaks() - breaks_before
                if name == "graphkan auto":
                    entry.setdefault("auto_choice", {})[mode] = _auto_choice(fn)
            except SkipMethodError as exc:
                entry["skipped"][mode] = str(exc)
                log(f"   skip {name} [{mode}]: {exc}")
                continue
            except Exception as exc:  # a broken method is reported, not fatal
                entry["skipped"][mode] = f"error: {type(exc).__name__}: {exc}"
                log(f"   ERROR {name} [{mode}]: {type(exc).__name__}: {exc}")
                continue
            entry["rel_err"][mode] = err
            if not err <= REL_TOL:
                entry["skipped"][mode] = f"numerics: rel. error {err:.2e} > {REL_TOL:g}"
                log(f"   NUMERICS {name} [{mode}]: rel. error {err:.2e}")
                continue
            step = _step(fn, x, g, mode)
            t0 = time.perf_counter()
            step()  # a second call: caches built and code compiled by the first
            once = entry["single_call_s"][mode] = time.perf_counter() - t0
            if once > args.max_call_s:
                entry["skipped"][mode] = (
                    f"too slow: one call took {once:.1f} s > --max-call-s {args.max_call_s:g}"
                )
                log(f"   skip {name} [{mode}]: {entry['skipped'][mode]}")
                continue
            fns[name] = step
            call_s[name] = once  # sorts it into a timing group
        log(f"   timing {MODES[mode]}: {len(fns)} methods")
        ref = "dense P (precomputed)" if case.kind == "skeleton" else "torch.sparse CSR x2"
        stats, ref_for = H.interleaved_groups(
            fns,
            ref,
            call_s,
            reps=args.reps,
            warmup=args.warmup,
            min_sample_s=args.min_sample_ms / 1e3,
            max_total_s=args.max_seconds_per_case,
            log=log,
        )
        for name, st in stats.items():
            entry = result["methods"][name]
            entry["stats"][mode] = st
            entry.setdefault("ratio", {})[mode] = H.paired_ratio(st, ref_for.get(name))
        fns.clear()
    result["reference"] = (
        "dense P (precomputed)" if case.kind == "skeleton" else "torch.sparse CSR x2"
    )
    for entry in result["methods"].values():
        entry.setdefault("ratio", {})
    return result


def _graph_breaks() -> int:
    """Graph breaks torch.compile has recorded in this process so far."""
    from torch._dynamo.utils import counters

    return sum(counters["graph_break"].values())


@contextlib.contextmanager
def _quiet_fake_tensor_errors() -> Any:
    """Mute the tracebacks dynamo logs when it cannot trace a sparse CSR tensor (it then
    breaks the graph, which :func:`_graph_breaks` counts and the report shows)."""
    logger = logging.getLogger("torch._subclasses.fake_tensor")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _auto_choice(fn: Callable[[torch.Tensor], torch.Tensor]) -> str | None:
    """The path SpectralModulation(method="auto") took, read from its memo (best effort)."""
    memo = getattr(getattr(fn, "module", None), "_memo", None)
    try:
        return str(memo[1][0])  # (key, (method, operator)) in graphkan 0.1
    except (TypeError, IndexError, KeyError):
        return None


def _step(
    fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, g: torch.Tensor, mode: str
) -> Callable[[], Any]:
    if mode == "fwd":

        def forward() -> None:
            with torch.no_grad():
                fn(x)

        return forward
    xr = x.detach().requires_grad_(True)

    def forward_backward() -> None:
        xr.grad = None
        fn(xr).backward(g)

    return forward_backward


# ----------------------------------------------------------------------------- goals
def _ratio(case: dict[str, Any], method: str, mode: str) -> float | None:
    return case["methods"].get(method, {}).get("ratio", {}).get(mode)


def _relative(case: dict[str, Any], a: str, b: str, mode: str) -> float | None:
    """Time of ``a`` over ``b``, through their paired ratios to the same reference."""
    ra, rb = _ratio(case, a, mode), _ratio(case, b, mode)
    return ra / rb if ra is not None and rb else None


def evaluate_goals(cases: list[dict[str, Any]], modes: list[str]) -> list[dict[str, Any]]:
    """Issue 3's propagation goals, checked at every case where both sides were timed.

    Values are paired ratios to the reference (see :func:`_harness.paired_ratio`), or
    quotients of two of them.
    """
    goals = []

    def add(
        goal: str, case: dict[str, Any], mode: str, value: float | None, limit: float, better: str
    ) -> None:
        met = None if value is None else (value <= limit if better == "le" else value >= limit)
        goals.append(
            {
                "goal": goal,
                "case": case["short"],
                "mode": mode,
                "value": value,
                "limit": limit,
                "met": met,
            }
        )

    for case in cases:
        for mode in modes:
            auto = "graphkan auto"
            if case["kind"] == "skeleton":
                add(
                    "auto <= 1.1x dense precomputed P",
                    case,
                    mode,
                    _ratio(case, auto, mode),
                    1.1,
                    "le",
                )
                add(
                    "auto >= 10x faster than PyG gather/scatter",
                    case,
                    mode,
                    _relative(case, "PyG gather/scatter", auto, mode),
                    10.0,
                    "ge",
                )
            else:
                add(
                    "auto <= 1.2x two torch.sparse CSR products",
                    case,
                    mode,
                    _ratio(case, auto, mode),
                    1.2,
                    "le",
                )
            # Against the faster of the two forced paths, i.e. the larger of the two ratios.
            ratios = [_relative(case, auto, f"graphkan {p}", mode) for p in ("dense", "sparse")]
            ratios = [r for r in ratios if r is not None]
            add(
                "auto <= 1.1x the better graphkan path",
                case,
                mode,
                max(ratios) if ratios else None,
                1.1,
                "le",
            )
            # Issue 13: against PyG at its best, the fastest of its SpMM routes.
            pyg = [_relative(case, auto, m, mode) for m in PYG_SPMM]
            pyg = [r for r in pyg if r is not None]
            add(
                "auto <= 1.0x PyG's fastest SpMM route (auto / best PyG)",
                case,
                mode,
                max(pyg) if pyg else None,
                1.0,
                "le",
            )
    return goals


# ----------------------------------------------------------------------------- output
def render_markdown(payload: dict[str, Any]) -> str:
    """Tables of medians and ratios (per mode), details per case, and the goals."""
    cases, modes = payload["cases"], payload["config"]["modes"]
    methods = payload["config"]["methods"]
    out = [
        f"# Propagation benchmark ({'quick' if payload['config']['quick'] else 'full'})",
        "",
        H.env_markdown(payload["env"]),
        "",
        "Ratios are to the reference of the same run and size: dense precomputed P for "
        "skeleton batches, two torch.sparse CSR products for large graphs; each ratio is "
        "the median over rounds of the per-round ratio (both timed moments apart). "
        "Cells: median ms (ratio). '—': skipped (see details).",
        "",
    ]
    for mode in modes:
        out += [f"## {MODES[mode]}", ""]
        rows = []
        for name in methods:
            row = [name]
            for case in cases:
                entry = case["methods"].get(name, {})
                st = entry.get("stats", {}).get(mode)
                ratio = entry.get("ratio", {}).get(mode)
                once = entry.get("single_call_s", {}).get(mode)
                if st:
                    row.append(f"{H.fmt_ms(st.median)} ({H.fmt_ratio(ratio)})")
                elif once and entry["skipped"].get(mode, "").startswith("too slow"):
                    row.append(f"≈{H.fmt_ms(once)} (1 call)")
                else:
                    row.append("—")
            rows.append(row)
        out += [H.markdown_table(["method"] + [c["short"] for c in cases], rows), ""]
    out += ["## Goals of issue 3", ""]
    rows = [
        [
            g["goal"],
            g["case"],
            MODES[g["mode"]],
            "—" if g["value"] is None else f"{g['value']:.3f}",
            {True: "met", False: "**not met**", None: "not measured"}[g["met"]],
        ]
        for g in payload["goals"]
    ]
    out += [H.markdown_table(["goal", "size", "mode", "value", "status"], rows), ""]
    out += ["## Details", ""]
    for case in cases:
        out += [f"### {case['name']}", ""]
        rows = []
        for name in methods:
            entry = case["methods"].get(name)
            if entry is None:
                continue
            choice = sorted({c for c in entry.get("auto_choice", {}).values() if c})
            breaks = sum(entry.get("graph_breaks", {}).values())
            row = [
                name
                + (f" (chose {'/'.join(choice)})" if choice else "")
                + (f" ({breaks} graph breaks: partly eager)" if breaks else "")
            ]
            for mode in modes:
                st = entry["stats"].get(mode)
                if st is None:
                    row += [entry["skipped"].get(mode, "—"), "", ""]
                else:
                    row += [
                        H.fmt_ms(st.median),
                        H.fmt_ms(st.iqr),
                        H.fmt_ratio(entry["ratio"].get(mode)),
                    ]
            errs = [f"{entry['rel_err'][m]:.1e}" for m in modes if m in entry["rel_err"]]
            row.append(" / ".join(errs) or "—")
            rows.append(row)
        headers = ["method"]
        for mode in modes:
            headers += [f"{MODES[mode]} ms", "IQR ms", "ratio"]
        headers.append("rel. err vs float64")
        out += [H.markdown_table(headers, rows), ""]
    return "\n".join(out)


def plot(payload: dict[str, Any], path: Path) -> None:
    """Time vs total nodes, log-log, one line per method; skeleton and graphs apart."""
    panels = []
    for kind, title in (
        ("skeleton", "skeleton batches (J=16, F=240)"),
        ("random", "random graphs (F=64)"),
    ):
        for threads in payload["config"]["threads"]:
            cases = [
                c
                for c in payload["cases"]
                if c["kind"] == kind and c.get("threads", threads) == threads
            ]
            if not cases:
                continue
            for mode in payload["config"]["modes"]:
                series: dict[str, list[tuple[float, float]]] = {}
                for name in payload["config"]["methods"]:
                    pts = []
                    for c in cases:
                        st = c["methods"].get(name, {}).get("stats", {}).get(mode)
                        if st is not None:
                            pts.append((float(c["total_nodes"]), st.median * 1e3))
                    if pts:
                        series[name] = pts
                panels.append((f"{title}, {MODES[mode]}, {H.threads_label(threads)}", series))
    if panels:
        H.plot_loglog(
            path,
            panels,
            "nodes in the batch / graph",
            "median time (ms)",
            "P @ x, P = (1-s)Â + sÂ²  (" + payload["env"]["cpu"] + f", "
            f"threads {payload['env']['torch_threads']})",
            references=["dense P (precomputed)", "torch.sparse CSR x2"],
        )


FULL = H.Rounds(reps=25, warmup=2, min_sample_ms=10.0, max_seconds_per_case=12.0)
QUICK = H.Rounds(reps=7, warmup=1, min_sample_ms=5.0, max_seconds_per_case=3.0)


def build_parser() -> argparse.ArgumentParser:
    """The command line (every option documented for --help)."""
    p = H.benchmark_parser(
        __doc__,
        "propagation",
        FULL,
        QUICK,
        quick_help="small sizes (B=64, B=1024, 10k/100k), no torch.compile, few "
        "repetitions: under a minute",
    )
    p.add_argument(
        "--sizes",
        nargs="+",
        metavar="SPEC",
        help="sizes as 'skeleton:B' or 'random:N:E' (E directed edges, both "
        "directions); default: B=64,1024,16384 and 100k/1M, 1M/10M",
    )
    p.add_argument(
        "--features",
        type=int,
        default=None,
        help="feature width F for --sizes (default 240 skeleton, 64 random)",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        choices=ALL_METHODS,
        metavar="NAME",
        help=f"subset of methods (default: all): {ALL_METHODS}",
    )
    p.add_argument(
        "--modes",
        nargs="+",
        choices=list(MODES),
        default=list(MODES),
        help="fwd = forward under no_grad; fwdbwd = forward + backward",
    )
    p.add_argument(
        "--max-call-s",
        type=float,
        default=12.0,
        help="do not time a method whose second call (caches built, code "
        "compiled) took longer; that call's time is reported instead",
    )
    p.add_argument(
        "--dense-max-nodes",
        type=int,
        default=4096,
        help="skip the dense methods on graphs with more nodes (their N^3 build)",
    )
    p.add_argument(
        "--memory-budget-gib",
        type=float,
        default=8.0,
        help="skip methods whose estimated memory exceeds this",
    )
    p.add_argument("--s", type=float, default=0.2, help="two-hop weight s of P")
    return p


def run(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    """Every size on every thread count (the body of :func:`_harness.run_benchmark`)."""
    cases = (
        [parse_size(s, args.features) for s in args.sizes]
        if args.sizes
        else default_cases(args.quick)
    )
    methods = list(args.methods or ALL_METHODS)
    if not args.use_compile:
        methods = [m for m in methods if "compiled" not in m]
    log(f"propagation benchmark: {len(cases)} sizes, {len(methods)} methods")
    results = [r for c in cases for r in run_case(c, methods, args, log)]
    return {
        "config": {"methods": methods, "rel_tol": REL_TOL},
        "cases": results,
        "goals": evaluate_goals(results, args.modes),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the payload also written to JSON."""
    return H.run_benchmark(
        build_parser(),
        argv,
        "benchmarks/propagation.py",
        [
            "torch-geometric",
            "numpy",
            "scipy",
            "torch-scatter",
            "torch-sparse",
            "pyg-lib",
            "graphkan",
        ],
        run,
        render_markdown,
        plot,
    )


if __name__ == "__main__":
    main()

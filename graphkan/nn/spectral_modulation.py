from __future__ import annotations

import math
import warnings
from typing import Any, NamedTuple

import torch
from torch import Tensor
from torch_geometric.nn.conv import MessagePassing

from graphkan import _kernels
from graphkan._deploy import refuse_torchscript
from graphkan.nn._pyg import check_devices

try:  # torch-sparse is optional: SparseTensor inputs only work when it is installed.
    from torch_sparse import SparseTensor
except ImportError:  # pragma: no cover - depends on the environment
    SparseTensor = None

_METHODS = ("auto", "dense", "sparse", "message_passing")

# torch's CSR product has no float16/bfloat16 kernel on the CPU ("addmm_out_sparse_csr_impl_mkl
# not implemented for 'Half'"): the sparse path computes in float32 for these dtypes.
_HALF = (torch.float16, torch.bfloat16)

# The automatic choice (see the class docstring); calibrated by benchmarks/propagation.py.
DENSE_MAX_NODES = 4096
DENSE_ALWAYS_NODES = 256
DENSE_DENSITY_FACTOR = 10.0
# The dense method multiplies by P's non-zeros only (graphkan::pattern_product, CSR) where
# at most this fraction of P is non-zero: measured against torch.matmul (MKL) on the idle
# 2-core EPYC, 1 and 2 threads, it is 3.2-3.8x faster on a 16-joint skeleton (5 non-zeros
# in a row of 16), 6-11x at a fill of 0.07 (N = 256, 1024), 0.8-1.1x the time at 0.6 and
# 1.6-1.8x at a full P (benchmarks/results/issue23_before_after.md), so above this fill
# the product stays torch.matmul's, with its no-mixing check.
PATTERN_MAX_FILL = 0.5


class _Graph(NamedTuple):
    """A graph as a normalised edge list: ``out[col] += weight * x[row]``."""

    row: Tensor
    col: Tensor
    weight: Tensor
    num_nodes: int


def _csr(row: Tensor, col: Tensor, graph: _Graph) -> Tensor:
    """The matrix with ``weight`` at ``(row, col)`` (duplicates summed), in CSR form.

    Eager only: TorchDynamo cannot trace torch.sparse constructors (nor the
    ``warnings.catch_warnings`` block), so compiled code uses :func:`_edge_product`.
    """
    n = graph.num_nodes
    with warnings.catch_warnings():  # torch's "CSR support is in beta" notice
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support")
        indices = torch.stack([row, col])
        coo = torch.sparse_coo_tensor(indices, graph.weight, (n, n), check_invariants=False)
        return coo.coalesce().to_sparse_csr()


def _edge_product(graph: _Graph, x: Tensor) -> Tensor:
    """``Â @ x`` for ``x`` of shape ``[N, F]``, from the edge list (gather, scale, scatter).

    The sparse path's form where torch.sparse is unavailable: inside :func:`torch.compile`
    (inductor fuses the gather and the scale into the scatter, so no ``E x F`` message
    tensor is kept) and on the ``meta`` device. Differentiable in ``x`` like the CSR one.
    """
    messages = x.index_select(0, graph.row) * graph.weight.unsqueeze(-1)
    return x.new_zeros(graph.num_nodes, x.size(-1)).index_add(0, graph.col, messages)


class _SparseProduct(torch.autograd.Function):
    """``A @ x`` for a constant CSR ``A``, with backward ``A^T @ grad`` from a kept ``A^T``."""

    @staticmethod
    def forward(ctx: Any, adj: Tensor, adj_t: Tensor, x: Tensor) -> Tensor:  # type: ignore[override]
        ctx.adj_t = adj_t
        return torch.sparse.mm(adj, x)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[None, None, Tensor]:
        return None, None, torch.sparse.mm(ctx.adj_t, grad)


def _all_finite(t: Tensor) -> bool:
    """Whether ``t`` holds no NaN or inf: its sum is finite (one reduction, no mask).

    A huge finite tensor whose sum overflows reads as non-finite: the caller then takes
    the edge-list route, which gives the same values.
    """
    # Half-precision sums in float32: 65504 is soon reached by finite features. The test
    # on the Python float: torch.isfinite of a 0-d tensor costs several element-wise ops.
    total = t.sum(dtype=torch.float32) if t.dtype in _HALF else t.sum()
    return math.isfinite(total.item())


def _product_finite(product: Tensor) -> bool:
    """Whether a dense product ``product = M @ y`` met no NaN or inf in ``y``: its first
    row tells, a pass over ``1/N`` of it instead of over all of ``y``.

    Every row of a dense product sums over every row of ``y``, ``M``'s zeros included, and
    ``0 * nan`` and ``0 * inf`` are NaN: one non-finite ``y[..., i, f]`` makes
    ``product[..., 0, f]`` non-finite. (A BLAS that skipped the zeros of ``M`` would keep
    the NaN to ``M``'s non-zero pattern, which is the edge list's result: nothing to redo.)
    A finite ``y`` whose product overflows in row 0 reads as non-finite: the caller then
    takes the edge list, which gives the same values.
    """
    return product.size(-2) == 0 or _all_finite(product.select(-2, 0))


def _edge_list_propagation(graph: _Graph, x: Tensor, s: float) -> Tensor:
    """``A((1 - s) x + s A x)`` from the edge list: each sum holds a node's neighbours only."""
    if x.dim() == 3:  # [B, N, F] -> [N, B*F]
        b, n, f = x.shape
        flat = x.transpose(0, 1).reshape(n, b * f)
        return _edge_list_propagation(graph, flat, s).reshape(n, b, f).transpose(0, 1)
    first = _edge_product(graph, x)
    return _edge_product(graph, torch.lerp(x, first, s))


def _pattern(graph: _Graph) -> Tensor:
    """Where ``P = (1 - s)A + sA^2`` may be non-zero: the edges and the two-hop pairs."""
    n = graph.num_nodes
    ones = torch.ones_like(graph.weight, dtype=torch.float32).detach()
    adj = ones.new_zeros(n, n).index_put((graph.col, graph.row), ones, accumulate=True)
    return (adj + adj @ adj) > 0


class _Pattern(NamedTuple):
    """``P`` and ``P^T`` by their non-zeros, in CSR form (``start``, ``column``, ``value``):
    the operands of ``graphkan::pattern_product``, built once with the operator."""

    forward: tuple[Tensor, Tensor, Tensor]
    transposed: tuple[Tensor, Tensor, Tensor]


def _csr_of_nonzeros(matrix: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    row, column = matrix.nonzero(as_tuple=True)  # row-major order: CSR's
    counts = torch.bincount(row, minlength=matrix.size(0))
    start = torch.cat([counts.new_zeros(1), counts.cumsum(0)])
    return start, column, matrix[row, column]


def _pattern_of(dense: Tensor) -> _Pattern | None:
    """The CSR operands of the kernel product for ``dense``, or ``None`` where it does not
    apply: no kernels, not CPU float32 / float64, traced code, or more than
    ``PATTERN_MAX_FILL`` of ``P`` non-zero (there torch.matmul is faster). Kept with the
    operator: two CSR copies of 12 bytes per float32 non-zero (16 in float64), beside
    ``P``'s 4 (8) per entry, so at most 3x ``P``'s memory at the threshold; a skeleton's
    16 x 16 ``P`` (74 non-zeros) costs about 2 KB."""
    if (
        torch.compiler.is_compiling()
        or torch.jit.is_tracing()
        or torch._C._functorch.is_functorch_wrapped_tensor(dense)
        or not _kernels.computes_for(dense)
    ):
        return None
    constant = dense.detach()
    if torch.count_nonzero(constant).item() > PATTERN_MAX_FILL * constant.numel():
        return None
    return _Pattern(_csr_of_nonzeros(constant), _csr_of_nonzeros(constant.mT))


class _DenseProduct(torch.autograd.Function):
    """``P @ x`` whose backward keeps each graph's gradients to itself.

    With ``pattern`` both products go over ``P``'s non-zeros only (the kernel), and
    nothing can cross between components. Without it, ``torch.matmul`` multiplies every
    zero of ``P`` too, so a NaN or inf in the incoming gradient of one graph (one
    component of a batch) would reach every node through ``0 * inf``: while the gradient
    is finite the backward is the plain one, otherwise the gradient of ``x`` is taken
    through the edge list (the sparse method's sums). The gradient of ``P`` is kept to
    ``P``'s own non-zero pattern when it met a non-finite value, on both routes.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, dense: Tensor, x: Tensor, graph: _Graph, s: float, pattern: _Pattern | None
    ) -> Tensor:
        ctx.save_for_backward(dense, x)
        ctx.graph, ctx.s, ctx.pattern = graph, s, pattern
        if pattern is not None:
            return torch.ops.graphkan.pattern_product(*pattern.forward, x)
        return torch.matmul(dense, x)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple:  # type: ignore[override]
        dense, x = ctx.saved_tensors
        need_dense, need_x = ctx.needs_input_grad[:2]
        grad_dense = grad_x = None
        graph, pattern = ctx.graph, ctx.pattern
        # The kernel has no derivative of its own: backward(create_graph=True) (grad mode
        # on here) takes the differentiable product.
        if need_x and pattern is not None and not torch.is_grad_enabled():
            # P^T's non-zeros only: nothing crosses, nothing to check.
            grad_x = torch.ops.graphkan.pattern_product(*pattern.transposed, grad)
        elif need_x:
            # Checked after it is made (a NaN or inf in ``grad`` reaches the first row of
            # P^T grad) and redone on the edge list only when it met one: the rare case pays.
            grad_x = torch.matmul(dense.mT, grad)
            if not _product_finite(grad_x):
                constant = graph._replace(weight=graph.weight.detach())
                with torch.enable_grad():
                    leaf = x.detach().requires_grad_()
                    out = _edge_list_propagation(constant, leaf, ctx.s)
                    (grad_x,) = torch.autograd.grad(out, leaf, grad)
        if need_dense:
            grad_dense = torch.matmul(grad, x.mT)
            if grad_dense.dim() == 3:
                grad_dense = grad_dense.sum(0)
            # N x N: a full check costs 1/F of the product. A NaN or inf in x (which the
            # pattern product keeps) or in grad fills whole rows and columns: masked.
            if not _all_finite(grad_dense):
                grad_dense = torch.where(_pattern(graph), grad_dense, 0.0)
        return grad_dense, grad_x, None, None, None


def _add_missing_self_loops(graph: _Graph) -> _Graph:
    """Append a loop of weight 1 for every node that has none.

    The job of PyG's ``add_remaining_self_loops(edge_index, edge_weight, 1.0, n)``, done
    differently because three of its properties would break this module: it moves the
    input's self-loops behind the other edges, while ``edge_modulation`` and an
    explainer's edge mask index the input edges in their order; it selects edges with a
    boolean mask, a shape that depends on the data (a host sync, a graph break under
    :func:`torch.compile`, impossible on the ``meta`` device); and of duplicate input
    self-loops it keeps one, while every other duplicate edge adds up. Here the input
    edges stay where they are and one loop per node follows, of weight 0 where the node
    already has one (the same matrix, fixed shapes).
    """
    row, col, weight, n = graph
    has_loop = torch.zeros(n, dtype=torch.bool, device=row.device)
    has_loop = has_loop.index_put((row,), row == col, accumulate=True)
    loops = torch.arange(n, device=row.device)
    missing = (~has_loop).to(weight.dtype)
    return _Graph(torch.cat([row, loops]), torch.cat([col, loops]), torch.cat([weight, missing]), n)


def _symmetric_normalization(graph: _Graph) -> _Graph:
    r"""The weights of :math:`\mathbf{D}^{-1/2}\mathbf{A}\mathbf{D}^{-1/2}`, :math:`\mathbf{D}`
    the weighted in-degrees.

    PyG's ``gcn_norm(edge_index, edge_weight, n, add_self_loops=False)`` gives the same
    weights wherever every degree is positive (a test checks it), but it computes
    ``degree ** -0.5`` and then masks the infinities: a negative degree (signed weights)
    gives NaN weights, and a zero degree at a node with edges (learnable weights that
    sum to 0) gives NaN gradients to those weights. Here a node of degree <= 0 is cut off
    (its rows and columns are 0) with finite gradients.
    """
    row, col, weight, n = graph
    degree = weight.new_zeros(n).scatter_add_(0, col, weight)
    inv_sqrt = torch.where(degree > 0, degree.clamp_min(1e-30).rsqrt(), 0.0)
    return _Graph(row, col, inv_sqrt[row] * weight * inv_sqrt[col], n)


def _autocast_on(device_type: str) -> bool:
    return torch.amp.is_autocast_available(device_type) and torch.is_autocast_enabled(device_type)


def _same_key(old: tuple, new: tuple) -> bool:
    """Memo keys match: the same graph objects (identity), versions and settings."""
    return all(a is b for a, b in zip(old[:3], new[:3], strict=True)) and old[3:] == new[3:]


class SpectralModulation(MessagePassing):
    r"""Multi-hop propagation by the spectral modulation filter of the `"PoseKAN:
    Adaptive Graph Kolmogorov-Arnold Networks for 3D Human Pose Estimation"`
    paper (3DV 2026, eqs. 9--12):

    .. math::
        \mathbf{X}' = \mathbf{P} \mathbf{X}, \qquad
        \mathbf{P} = (1 - s)\hat{\mathbf{A}} + s \hat{\mathbf{A}}^2
                   = ((1 - s)\mathbf{I} + s\hat{\mathbf{A}})\hat{\mathbf{A}},
        \qquad \hat{\mathbf{A}} = \mathbf{D}^{-1/2}\mathbf{A}\mathbf{D}^{-1/2}.

    In the Laplacian's eigenbasis (:math:`\mathbf{L} = \mathbf{I} - \hat{\mathbf{A}}`)
    :math:`\mathbf{P}` responds with :math:`(1 - s\lambda)(1 - \lambda)` at eigenvalue
    :math:`\lambda` (:meth:`frequency_response`); the paper's filter
    :math:`h_s(\lambda) = 1 / ((1+s)\lambda - s\lambda^2)` is the fixed point of the
    iteration :math:`\mathbf{H} \leftarrow \mathbf{P}\mathbf{H} + \mathbf{X}`
    (:meth:`filter_response`).

    Graph semantics follow :func:`~torch_geometric.nn.conv.gcn_conv.gcn_norm` (with
    :func:`~torch_geometric.utils.add_remaining_self_loops`; where they differ, and why
    the module does these steps itself, is in ``_add_missing_self_loops`` and
    ``_symmetric_normalization`` in this file): messages
    flow from ``edge_index[0]`` (source) to ``edge_index[1]`` (target); duplicate edges
    add up; existing self-loops are kept and ``add_self_loops=True`` adds the missing ones
    with weight 1; :math:`\mathbf{D}` holds the weighted in-degrees, nodes of zero
    (or negative) degree are cut off (their rows and columns of :math:`\hat{\mathbf{A}}`
    are 0, so isolated nodes give zero rows, never inf or NaN); a directed edge stays
    directed. A torch.sparse, ``EdgeIndex``-free adjacency or ``SparseTensor`` is read as
    PyG's ``adj_t``: entry ``[i, j]`` carries node ``j``'s message to node ``i``.

    Three equivalent computations, chosen by ``method``:

    - ``"dense"``: :math:`\mathbf{P}` is built as an :math:`N \times N` matrix and applied
      with one (batched) matrix product. Best for small graphs such as a skeleton shared
      by a batch ``[B, N, F]``. With graphkan's kernels (CPU float32/float64, eager) a
      :math:`\mathbf{P}` at most half non-zero is applied by its non-zeros only
      (``graphkan::pattern_product``, forward and backward): a skeleton's
      :math:`\mathbf{P}` has about 5 in a row of 16, and the product is 3-4x faster than
      ``torch.matmul``; a fuller one keeps ``torch.matmul``.
    - ``"sparse"``: two products with :math:`\hat{\mathbf{A}}` in CSR form, right to
      left, :math:`\hat{\mathbf{A}}((1-s)\mathbf{X} + s\hat{\mathbf{A}}\mathbf{X})`;
      :math:`\hat{\mathbf{A}}^2` is never formed; memory :math:`O(NF + E)`.
    - ``"message_passing"``: two rounds of PyG gather/scatter message passing (the
      reference; it materialises an :math:`E \times F` message tensor).
    - ``"auto"`` (default): dense when :math:`N \le 256`, or when :math:`N \le 4096` and
      :math:`N^2 \le 10 \cdot \text{nnz}(\hat{\mathbf{A}})` (where one dense product
      costs about as much as two sparse ones: measured by
      ``benchmarks/propagation.py``, see ``docs/benchmarks.md``); sparse otherwise.
      Edge weights that need gradients use dense (small graphs) or message passing.

    The normalised operator is memoised between calls as long as the graph tensors are
    the same objects, unmodified (their version counters are checked), with the same
    ``s``, so a static graph costs its normalisation once; any change recomputes it. With
    ``cached=True`` the first graph is reused for every later call without that check
    (PyG semantics; only for a graph that never changes). Under :func:`torch.compile`
    the operator is recomputed inside the compiled graph, and the sparse method, whose
    torch.sparse tensors TorchDynamo cannot trace, computes each product from the edge
    list (gather, scale, scatter-add: the same sums, which inductor fuses into one loop);
    every method compiles with ``fullgraph=True``. On the ``meta`` device the sparse
    method takes the edge-list form as well, and no value is read back to the host.

    Dtypes: the output has the dtype of ``x`` on every method. Propagation is not an
    autocast op: under :func:`torch.autocast` it runs in the dtype of its input (a float32
    input stays float32, a bfloat16 one stays bfloat16), so the method ``"auto"`` picks
    never changes the output dtype. float16/bfloat16 inputs of the sparse method are
    propagated in float32 and cast back (torch has no half-precision CSR product on the
    CPU), which also keeps the sums accurate.

    Explanations: PyG's explainers (:class:`torch_geometric.explain.Explainer`, which puts
    a mask on the messages of :meth:`propagate` through ``set_masks``) work with every
    method: while the module is in explain mode it takes the message-passing path, where
    each input edge's two messages (one per hop) are scaled by its mask entry
    (:meth:`explain_message`).

    Non-finite features are not hidden, and stay in their graph: on every method a NaN or
    inf reaches the nodes within two hops, never another graph of a mini-batch (another
    component) nor another sample of ``[B, N, F]``, in the outputs and in the gradients.
    A dense matrix product would spread it everywhere (:math:`0 \cdot \text{NaN} =
    \text{NaN}`): the kernel product never multiplies a zero of :math:`\mathbf{P}`, and
    where ``torch.matmul`` applies :math:`\mathbf{P}` a product that met a non-finite
    ``x`` (or incoming gradient) is propagated through the edge list instead (telling
    reads the product's first row, :math:`1/N` of it). Compiled code,
    :mod:`torch.func` transforms and the ``meta`` device keep the plain dense product
    (there, use ``method="sparse"`` for batches that may hold non-finite values).

    Args:
        s (float, optional): The modulation :math:`s \in [0, 1]` balancing one- and
            two-hop neighbours (default: ``0.2``).
        normalize (bool, optional): Use :math:`\hat{\mathbf{A}}`; if ``False`` the
            (weighted) adjacency is used as it is (default: ``True``).
        add_self_loops (bool, optional): Add missing self-loops of weight 1 before
            normalising (default: ``False``).
        cached (bool, optional): Reuse the first graph's operator for all calls
            (default: ``False``).
        method (str, optional): ``"auto"``, ``"dense"``, ``"sparse"`` or
            ``"message_passing"`` (default: ``"auto"``).

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F)` or :math:`(B, |\mathcal{V}|,
          F)` (one graph shared by the batch), edge indices :math:`(2, |\mathcal{E}|)` or
          a sparse matrix :math:`(|\mathcal{V}|, |\mathcal{V}|)`, edge weights
          :math:`(|\mathcal{E}|)` *(optional)*
        - **output:** the shape of the input features
    """

    __prepare_scriptable__ = refuse_torchscript  # one sentence: use torch.export

    def __init__(
        self,
        s: float = 0.2,
        normalize: bool = True,
        add_self_loops: bool = False,
        cached: bool = False,
        method: str = "auto",
    ) -> None:
        super().__init__(aggr="add", node_dim=-2)
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not 0.0 <= s <= 1.0:
            raise ValueError(f"s must be a number in [0, 1], got {s!r}")
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        self.s = float(s)
        self.normalize = normalize
        self.add_self_loops = add_self_loops
        self.cached = cached
        self.method = method
        self._memo: tuple | None = None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Clear the memoised operator (the module has no parameters)."""
        super().reset_parameters()
        self._memo = None

    # --------------------------------------------------------------- graph
    def _read_graph(self, x: Tensor, edge_index, edge_weight: Tensor | None) -> _Graph:
        num_nodes = x.size(-2)
        if SparseTensor is not None and isinstance(edge_index, SparseTensor):
            if edge_weight is not None:
                raise ValueError("edge_weight must be None when the graph is a SparseTensor")
            col, row, weight = edge_index.coo()  # adj_t[target, source]
            size = edge_index.sizes()
            weight = torch.ones_like(row, dtype=x.dtype) if weight is None else weight
            self._check_square(size, num_nodes)
            return _Graph(row, col, weight.to(x.dtype), num_nodes)
        if not isinstance(edge_index, Tensor):
            raise TypeError(
                "edge_index must be a LongTensor [2, num_edges], an EdgeIndex, a torch.sparse "
                f"adjacency or a SparseTensor, got {type(edge_index).__name__}"
            )
        if edge_index.is_sparse or edge_index.layout in (torch.sparse_csr, torch.sparse_csc):
            if edge_weight is not None:
                raise ValueError("edge_weight must be None when the graph is a sparse matrix")
            self._check_square(tuple(edge_index.shape), num_nodes)
            coo = edge_index.to_sparse_coo().coalesce()
            col, row = coo.indices()
            return _Graph(row, col, coo.values().to(x.dtype), num_nodes)

        # EdgeIndex -> plain indices; not in torch.export, whose inputs are FakeTensors: a
        # plain view of one would be captured in the exported program as a constant.
        if type(edge_index) is not Tensor and not torch.compiler.is_exporting():
            edge_index = edge_index.as_subclass(Tensor)
        if edge_index.dim() != 2 or edge_index.size(0) != 2:
            raise ValueError(
                f"edge_index must have shape [2, num_edges], got {tuple(edge_index.shape)}"
            )
        if edge_index.dtype not in (torch.long, torch.int32):
            raise TypeError(
                f"edge_index must be an integer tensor (torch.long), got {edge_index.dtype}"
            )
        # The range check reads two numbers back to the host: not inside a compiled graph,
        # and impossible on the meta device (no data).
        if (
            not torch.compiler.is_compiling()
            and edge_index.device.type != "meta"
            and edge_index.numel() > 0
        ):
            low, high = int(edge_index.min()), int(edge_index.max())
            if low < 0 or high >= num_nodes:
                raise ValueError(
                    f"edge_index holds node indices in [{low}, {high}], but x has "
                    f"{num_nodes} nodes (valid: 0..{num_nodes - 1})"
                )
        edge_index = edge_index.long()
        num_edges = edge_index.size(1)
        if edge_weight is None:
            weight = torch.ones(num_edges, dtype=x.dtype, device=x.device)
        else:
            if edge_weight.dim() != 1 or edge_weight.size(0) != num_edges:
                raise ValueError(
                    f"edge_weight must have shape [{num_edges}] (one per edge), "
                    f"got {tuple(edge_weight.shape)}"
                )
            weight = edge_weight.to(x.dtype)
        return _Graph(edge_index[0], edge_index[1], weight, num_nodes)

    @staticmethod
    def _check_square(size: tuple, num_nodes: int) -> None:
        if len(size) != 2 or size[0] != num_nodes or size[1] != num_nodes:
            raise ValueError(
                f"the adjacency must be [{num_nodes}, {num_nodes}] to match x, got {list(size)}"
            )

    def normalized_graph(
        self,
        x: Tensor,
        edge_index,
        edge_weight: Tensor | None = None,
        edge_modulation: Tensor | None = None,
    ) -> _Graph:
        r"""The edges of :math:`\hat{\mathbf{A}}` (or :math:`\mathbf{A}`) with their weights.

        ``edge_modulation`` (one value per input edge) is added to the weights after
        normalisation.
        """
        graph = self._read_graph(x, edge_index, edge_weight)
        num_input_edges = graph.row.numel()
        if self.add_self_loops:
            graph = _add_missing_self_loops(graph)
        if self.normalize:
            graph = _symmetric_normalization(graph)
        row, col, weight, n = graph
        if edge_modulation is not None:
            if edge_modulation.shape != (num_input_edges,):
                raise ValueError(
                    f"edge_modulation must have shape [{num_input_edges}], "
                    f"got {tuple(edge_modulation.shape)}"
                )
            pad = weight.new_zeros(weight.numel() - num_input_edges)
            weight = weight + torch.cat([edge_modulation.to(weight.dtype), pad])
        return _Graph(row, col, weight, n)

    def _choose(self, graph: _Graph) -> str:
        if self.method != "auto":
            return self.method
        if torch.compiler.is_exporting() or torch.jit.is_tracing():  # one graph, any size
            return "message_passing" if graph.weight.requires_grad else "sparse"
        n, nnz = graph.num_nodes, graph.row.numel()
        if n <= DENSE_ALWAYS_NODES or (
            n <= DENSE_MAX_NODES and n * n <= DENSE_DENSITY_FACTOR * nnz
        ):
            return "dense"
        return "message_passing" if graph.weight.requires_grad else "sparse"

    @staticmethod
    def _dense_adjacency(graph: _Graph) -> Tensor:
        n = graph.num_nodes
        adj = graph.weight.new_zeros(n, n)
        return adj.index_put((graph.col, graph.row), graph.weight, accumulate=True)

    def _dense_propagation(self, graph: _Graph) -> Tensor:
        adj = self._dense_adjacency(graph)
        return (1.0 - self.s) * adj + self.s * (adj @ adj)

    def propagation_matrix(
        self,
        x: Tensor,
        edge_index,
        edge_weight: Tensor | None = None,
        edge_modulation: Tensor | None = None,
    ) -> Tensor:
        r"""The dense :math:`N \times N` matrix :math:`\mathbf{P}` (for inspection and tests)."""
        return self._dense_propagation(
            self.normalized_graph(x, edge_index, edge_weight, edge_modulation)
        )

    def _operator(
        self, x: Tensor, edge_index, edge_weight: Tensor | None, edge_modulation: Tensor | None
    ) -> tuple[str, object]:
        """``(method, operator)``: dense P, CSR Â, or the normalised edge list."""
        # A traced graph (torch.jit.trace) must compute the operator from its inputs too.
        compiling = torch.compiler.is_compiling() or torch.jit.is_tracing()
        # Learnable edge weights make the operator part of the autograd graph: rebuild it
        # on every call. This is decided by the inputs, not by the result, so a call under
        # no_grad (validation, say) cannot leave a gradient-less operator for training.
        learnable = any(t is not None and t.requires_grad for t in (edge_weight, edge_modulation))
        key = None
        if not compiling and not learnable:
            memo = self._memo
            if self.cached and memo is not None:
                return memo[1]
            # The graph tensors themselves are part of the key (compared with `is`, so a
            # freed tensor's id reused by a new one can never hit), with their versions.
            key = (
                edge_index,
                edge_weight,
                edge_modulation,
                getattr(edge_index, "_version", 0),
                None if edge_weight is None else edge_weight._version,
                None if edge_modulation is None else edge_modulation._version,
                self.s,
                self.method,
                x.dtype,
                x.device,
                x.size(-2),
            )
            if memo is not None and _same_key(memo[0], key):
                return memo[1]
        graph = self.normalized_graph(x, edge_index, edge_weight, edge_modulation)
        method = self._choose(graph)
        if method == "dense":
            # The edge list stays beside P: non-finite features take it (see _dense_apply).
            dense = self._dense_propagation(graph)
            op: object = (dense, graph, _pattern_of(dense))
        elif method == "sparse":
            if graph.weight.requires_grad:
                raise ValueError(
                    "method='sparse' does not differentiate edge weights; use 'dense' or "
                    "'message_passing' for edge weights that require gradients"
                )
            if x.dtype in _HALF:  # no half-precision CSR product on the CPU: float32
                graph = graph._replace(weight=graph.weight.float())
            if compiling or x.device.type == "meta":
                op = graph  # no torch.sparse there: the edge-list product
            else:
                # Â and Â^T in CSR, both built once: torch's own backward of a CSR product
                # transposes the matrix on every call, which costs more than the product.
                op = (_csr(graph.col, graph.row, graph), _csr(graph.row, graph.col, graph))
        else:
            op = graph
        result = (method, op)
        if key is not None:
            self._memo = (key, result)
        return result

    # ------------------------------------------------------------- forward
    def forward(
        self,
        x: Tensor,
        edge_index,
        edge_weight: Tensor | None = None,
        edge_modulation: Tensor | None = None,
    ) -> Tensor:
        r"""Compute :math:`\mathbf{P} \mathbf{x}`.

        Args:
            x (torch.Tensor): Node features ``[N, F]`` or ``[B, N, F]``.
            edge_index (torch.Tensor or SparseTensor): The graph (see the class docs).
            edge_weight (torch.Tensor, optional): One weight per edge.
            edge_modulation (torch.Tensor, optional): One value per input edge, added to
                the normalised weights (used by learnable modulation).
        """
        if isinstance(x, (tuple, list)):
            raise ValueError(
                "SpectralModulation does not support bipartite message passing (x given as a "
                "pair (x_src, x_dst)): (1 - s) A + s A^2 needs one node set"
            )
        if not isinstance(x, Tensor) or x.dim() not in (2, 3):
            got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"x must have shape [N, F] or [B, N, F], got {got}")
        if not x.is_floating_point():
            raise TypeError(f"x must be a floating-point tensor, got {x.dtype}")
        # Every method, before any memo: a graph on another device would be read as garbage
        # (a meta edge_index has no values) or have its edges dropped.
        check_devices(
            "SpectralModulation",
            x,
            edge_index=edge_index,
            edge_weight=edge_weight,
            edge_modulation=edge_modulation,
        )
        # The first test is a cheap "any autocast on?" (the public per-device ones cost
        # about 1.5 us a call, a tenth of a small dense propagation).
        if torch._C._is_any_autocast_enabled() and _autocast_on(x.device.type):
            device_type = x.device.type
            # Propagation is not an autocast op: it runs in the dtype of its input, on
            # every path (autocast would turn only the dense path's matmul into bf16, so
            # the output dtype would depend on the graph size through method="auto", and
            # the memo could keep an operator made under autocast for later fp32 calls).
            with torch.autocast(device_type, enabled=False):
                return self._propagate_all(x, edge_index, edge_weight, edge_modulation)
        return self._propagate_all(x, edge_index, edge_weight, edge_modulation)

    def _propagate_all(
        self, x: Tensor, edge_index, edge_weight: Tensor | None, edge_modulation: Tensor | None
    ) -> Tensor:
        if self._explain:
            # PyG's explainers (set_masks) put a mask on the messages of `propagate`: take
            # the message-passing path, rebuilt each call, so the mask gets its gradient.
            method: str = "message_passing"
            op: object = self.normalized_graph(x, edge_index, edge_weight, edge_modulation)
        else:
            method, op = self._operator(x, edge_index, edge_weight, edge_modulation)
        if method == "dense":
            return self._dense_apply(*op, x)
        if method == "sparse":
            return self._sparse_apply(op, x)
        graph = op
        edges = torch.stack([graph.row, graph.col])
        first = self.propagate(edges, x=x, edge_weight=graph.weight)
        mixed = torch.lerp(x, first, self.s)
        return self.propagate(edges, x=mixed, edge_weight=graph.weight)

    def _dense_apply(
        self, dense: Tensor, graph: _Graph, pattern: _Pattern | None, x: Tensor
    ) -> Tensor:
        """``P @ x``, without letting a non-finite value cross between graphs.

        A BLAS product multiplies every zero of ``P`` as well, and ``0 * inf`` is NaN: one
        NaN in one graph of a batch (or one component of a graph) would reach every row.
        Where the kernels run (CPU float32 / float64, ``P`` at most ``PATTERN_MAX_FILL``
        non-zero) the product sums over ``P``'s non-zeros only (``pattern``), forward and
        backward, so a NaN reaches only the rows that ``P`` links it to. Otherwise a
        product that met a non-finite ``x`` (its first row tells) is redone on the edge
        list, whose sums hold only the neighbours, as on the sparse methods, and the
        backward does the same for a non-finite gradient (:class:`_DenseProduct`). Not in
        compiled code, under :mod:`torch.func` or on ``meta``, where no value can be read:
        a plain product.
        """
        if (
            torch.compiler.is_compiling()
            or x.device.type == "meta"
            or torch._C._functorch.is_functorch_wrapped_tensor(x)
        ):
            return torch.matmul(dense, x)
        if pattern is not None and x.dtype != dense.dtype:
            pattern = None  # cached=True reused for another dtype: torch.matmul's own error
        if torch.is_grad_enabled() and (x.requires_grad or dense.requires_grad):
            product = _DenseProduct.apply(dense, x, graph, self.s, pattern)
        elif pattern is not None:
            product = torch.ops.graphkan.pattern_product(*pattern.forward, x)
        else:
            product = torch.matmul(dense, x)
        # The kernel never mixes; torch.matmul's product is checked by its first row, not
        # by a pass over all of x (see _product_finite).
        if pattern is not None or _product_finite(product):
            return product
        return _edge_list_propagation(graph, x, self.s)

    def _sparse_apply(self, adj: tuple[Tensor, Tensor] | _Graph, x: Tensor) -> Tensor:
        if x.dim() == 3:  # [B, N, F] -> [N, B*F]: one sparse product for the whole batch
            b, n, f = x.shape
            flat = x.transpose(0, 1).reshape(n, b * f)
            return self._sparse_apply(adj, flat).reshape(n, b, f).transpose(0, 1)
        compute = adj.weight.dtype if isinstance(adj, _Graph) else adj[0].dtype
        if compute != x.dtype:  # half precision: float32 products, result cast back
            return self._sparse_apply(adj, x.to(compute)).to(x.dtype)
        # Right to left: A((1 - s) x + s A x), two products, A^2 never formed.
        if isinstance(adj, _Graph):
            first = _edge_product(adj, x)
            return _edge_product(adj, torch.lerp(x, first, self.s))
        first = _SparseProduct.apply(adj[0], adj[1], x)
        return _SparseProduct.apply(adj[0], adj[1], torch.lerp(x, first, self.s))

    def message(self, x_j: Tensor, edge_weight: Tensor) -> Tensor:
        return edge_weight.view(-1, 1) * x_j

    def explain_message(self, inputs: Tensor, dim_size: int | None) -> Tensor:
        """Scale each message by the explainer's edge mask (PyG's explain protocol).

        The messages are those of the input edges, in their order (existing self-loops
        included), followed with ``add_self_loops=True`` by one added loop per node. The
        mask covers the input edges; the added loops are not explained (mask 1), as in
        PyG. Unlike PyG's default, which assumes a convolution that drops the input's
        self-loops, an input self-loop keeps its own mask entry.
        """
        edge_mask = self._edge_mask
        if edge_mask is None:
            raise ValueError(
                "SpectralModulation is in explain mode but has no edge mask: set one with "
                "torch_geometric.explain.algorithm.utils.set_masks"
            )
        if self._apply_sigmoid:
            edge_mask = edge_mask.sigmoid()
        num_messages = inputs.size(self.node_dim)
        num_masked = edge_mask.size(0)
        if num_messages != num_masked:
            added = num_messages - num_masked
            if not self.add_self_loops or added != dim_size:
                raise ValueError(
                    f"the edge mask has {num_masked} entries, but the graph has "
                    f"{num_messages - (dim_size if self.add_self_loops else 0)} input edges "
                    "(explanations need the graph as the edge_index the mask was made for)"
                )
            edge_mask = torch.cat([edge_mask, edge_mask.new_ones(added)])
        shape = [1] * inputs.dim()
        shape[self.node_dim] = -1
        return inputs * edge_mask.view(shape)

    # ------------------------------------------------------------ spectrum
    def frequency_response(self, lam: Tensor | float) -> Tensor:
        r"""Response of :math:`\mathbf{P}` at Laplacian eigenvalues :math:`\lambda`.

        That is :math:`(1 - s\lambda)(1 - \lambda)`, for :math:`\lambda \in [0, 2]`.
        """
        lam = torch.as_tensor(lam, dtype=torch.get_default_dtype())
        return (1.0 - self.s * lam) * (1.0 - lam)

    def filter_response(self, lam: Tensor | float) -> Tensor:
        r"""The paper's filter :math:`h_s(\lambda) = 1 / ((1+s)\lambda - s\lambda^2)`.

        It is the response of the fixed point of :math:`\mathbf{H} \leftarrow
        \mathbf{P}\mathbf{H} + \mathbf{X}`, i.e. :math:`1 / (1 - \text{frequency
        response})`; it is infinite at :math:`\lambda = 0` (the constant signal).
        """
        lam = torch.as_tensor(lam, dtype=torch.get_default_dtype())
        return 1.0 / ((1.0 + self.s) * lam - self.s * lam * lam)

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(s={self.s}, method={self.method!r}, "
            f"normalize={self.normalize}, add_self_loops={self.add_self_loops}, "
            f"cached={self.cached})"
        )

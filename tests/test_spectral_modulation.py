"""SpectralModulation against a dense numpy computation of P, on every input type."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch_geometric import EdgeIndex
from torch_geometric.utils import to_torch_csc_tensor, to_torch_csr_tensor

from graphkan.nn import SpectralModulation

METHODS = ["dense", "sparse", "message_passing"]


def numpy_propagation(edges, weights, n, s, normalize=True, self_loops=False) -> np.ndarray:
    """P = (1-s) Â + s Â² from first principles: A[target, source] summed over edges."""
    adjacency = np.zeros((n, n))
    for (source, target), w in zip(edges.T, weights, strict=True):
        adjacency[target, source] += w
    if self_loops:
        for i in range(n):
            if not any(a == i and b == i for a, b in edges.T):
                adjacency[i, i] += 1.0
    if normalize:
        degree = adjacency.sum(axis=1)  # in-degree: messages arriving at each target
        inv_sqrt = np.where(degree > 0, 1 / np.sqrt(np.where(degree > 0, degree, 1)), 0.0)
        adjacency = inv_sqrt[:, None] * adjacency * inv_sqrt[None, :]
    return (1 - s) * adjacency + s * adjacency @ adjacency


def path_graph(n: int) -> torch.Tensor:
    src = torch.arange(n - 1)
    return torch.stack([torch.cat([src, src + 1]), torch.cat([src + 1, src])])


@st.composite
def random_graphs(draw):
    n = draw(st.integers(1, 12))
    e = draw(st.integers(0, 40))
    edges = draw(
        st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), min_size=e, max_size=e)
    )
    weighted = draw(st.booleans())
    weights = draw(st.lists(st.floats(0.1, 3.0), min_size=e, max_size=e)) if weighted else [1.0] * e
    return n, np.array(edges, dtype=np.int64).reshape(-1, 2).T, np.array(weights), weighted


@settings(max_examples=60, deadline=None)
@given(
    graph=random_graphs(),
    s=st.floats(0.0, 1.0),
    self_loops=st.booleans(),
    normalize=st.booleans(),
)
def test_all_methods_match_numpy_on_random_graphs(graph, s, self_loops, normalize):
    """Isolated nodes, self-loops, duplicate and directed edges, weights."""
    n, edges, weights, weighted = graph
    expected_p = numpy_propagation(edges, weights, n, s, normalize, self_loops)
    x = torch.randn(n, 3, dtype=torch.float64)
    edge_index = torch.from_numpy(edges).reshape(2, -1)
    edge_weight = torch.from_numpy(weights) if weighted else None
    for method in METHODS:
        module = SpectralModulation(
            s, normalize=normalize, add_self_loops=self_loops, method=method
        )
        out = module(x, edge_index, edge_weight).numpy()
        np.testing.assert_allclose(out, expected_p @ x.numpy(), atol=1e-10)
        assert np.isfinite(out).all()
    np.testing.assert_allclose(
        SpectralModulation(s, normalize=normalize, add_self_loops=self_loops)
        .propagation_matrix(x, edge_index, edge_weight)
        .numpy(),
        expected_p,
        atol=1e-12,
    )


def test_isolated_nodes_give_zero_rows():
    edge_index = torch.tensor([[0, 1], [1, 0]])
    x = torch.randn(4, 2)
    for method in METHODS:
        out = SpectralModulation(method=method)(x, edge_index)
        assert torch.isfinite(out).all()
        assert (out[2:] == 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_all_graph_input_types_agree(method):
    torch.manual_seed(0)
    n = 9
    edge_index = torch.randint(0, n, (2, 30))
    edge_weight = torch.rand(30) + 0.1
    x = torch.randn(n, 5)
    module = SpectralModulation(0.3, method=method)
    expected = module(x, edge_index, edge_weight)
    # PyG's torch.sparse helpers build adj_t ([target, source]) from edge_index.
    csr = to_torch_csr_tensor(edge_index.flip(0), edge_weight, size=(n, n))
    csc = to_torch_csc_tensor(edge_index.flip(0), edge_weight, size=(n, n))
    coo = torch.sparse_coo_tensor(edge_index.flip(0), edge_weight, (n, n))
    for adj_t in (csr, csc, coo):
        torch.testing.assert_close(module(x, adj_t), expected, atol=1e-6, rtol=0)
    wrapped = EdgeIndex(edge_index, sparse_size=(n, n))
    torch.testing.assert_close(module(x, wrapped, edge_weight), expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(
        module(x, edge_index.int(), edge_weight), expected, atol=1e-6, rtol=0
    )
    torch_sparse = pytest.importorskip("torch_sparse")
    adj = torch_sparse.SparseTensor.from_edge_index(edge_index.flip(0), edge_weight, (n, n))
    torch.testing.assert_close(module(x, adj), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("method", METHODS)
def test_batched_features_share_the_graph(method):
    edge_index = path_graph(6)
    x = torch.randn(4, 6, 3)
    module = SpectralModulation(method=method)
    out = module(x, edge_index)
    for b in range(4):
        torch.testing.assert_close(out[b], module(x[b], edge_index))


def test_frequency_response_is_the_spectrum_of_p():
    edge_index = path_graph(7)
    module = SpectralModulation(0.35)
    p = module.propagation_matrix(torch.zeros(7, 1, dtype=torch.float64), edge_index)
    adjacency = numpy_propagation(edge_index.numpy(), np.ones(12), 7, 0.0)  # Â itself
    laplacian_eigenvalues = np.linalg.eigvalsh(np.eye(7) - adjacency)
    expected = np.sort(module.frequency_response(torch.from_numpy(laplacian_eigenvalues)).numpy())
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(p.numpy())), expected, atol=1e-12)
    lam = torch.linspace(0.1, 2.0, 20, dtype=torch.float64)
    torch.testing.assert_close(
        module.filter_response(lam), 1.0 / (1.0 - module.frequency_response(lam))
    )


def test_memo_follows_graph_changes_and_s():
    module = SpectralModulation(0.2)
    edge_index = path_graph(5)
    x = torch.randn(5, 2)
    first = module(x, edge_index)
    torch.testing.assert_close(module(x, edge_index), first)
    edge_index[1, 0] = 3  # in-place edit: the version counter changes
    expected = torch.from_numpy(numpy_propagation(edge_index.numpy(), np.ones(8), 5, 0.2)).float()
    torch.testing.assert_close(module(x, edge_index), expected @ x)
    module.s = 0.9
    expected = torch.from_numpy(numpy_propagation(edge_index.numpy(), np.ones(8), 5, 0.9)).float()
    torch.testing.assert_close(module(x, edge_index), expected @ x)
    # An in-place edit of the weights that changes Â (scaling all of them would not: the
    # normalisation cancels a common factor), so a memo that missed it would be stale.
    weight = torch.rand(8) + 0.5
    stale = numpy_propagation(edge_index.numpy(), weight.numpy(), 5, 0.9)
    torch.testing.assert_close(module(x, edge_index, weight), torch.from_numpy(stale).float() @ x)
    weight[:4].mul_(3.0)
    expected = numpy_propagation(edge_index.numpy(), weight.numpy(), 5, 0.9)
    assert np.abs(expected - stale).max() > 0.05  # Â did change
    torch.testing.assert_close(
        module(x, edge_index, weight), torch.from_numpy(expected).float() @ x
    )


def test_cached_reuses_the_first_graph():
    module = SpectralModulation(cached=True)
    x = torch.randn(5, 2)
    first = module(x, path_graph(5))
    torch.testing.assert_close(module(x, torch.empty(2, 0, dtype=torch.long)), first)
    module.reset_parameters()
    assert (module(x, torch.empty(2, 0, dtype=torch.long)) == 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_gradcheck(method):
    torch.manual_seed(0)
    edge_index = torch.randint(0, 6, (2, 14))
    x = torch.randn(2, 6, 3, dtype=torch.float64, requires_grad=True)
    module = SpectralModulation(0.4, method=method)
    assert torch.autograd.gradcheck(lambda x: module(x, edge_index), (x,))
    if method != "sparse":
        weight = (torch.rand(14, dtype=torch.float64) + 0.5).requires_grad_()
        assert torch.autograd.gradcheck(lambda x, w: module(x, edge_index, w), (x, weight))
        assert torch.autograd.gradgradcheck(lambda x, w: module(x, edge_index, w), (x, weight))


def test_sparse_refuses_weights_that_need_gradients():
    weight = torch.rand(8, requires_grad=True)
    with pytest.raises(ValueError, match="does not differentiate edge weights"):
        SpectralModulation(method="sparse")(torch.randn(5, 2), path_graph(5), weight)


def test_auto_choice_by_size_and_density():
    module = SpectralModulation()
    x = torch.randn(16, 2)
    assert module._operator(x, path_graph(16), None, None)[0] == "dense"
    big = torch.randn(5000, 2)
    assert module._operator(big, path_graph(5000), None, None)[0] == "sparse"
    weight = torch.rand(2 * 4999, requires_grad=True)
    assert module._operator(big, path_graph(5000), weight, None)[0] == "message_passing"
    torch.testing.assert_close(
        module(big, path_graph(5000)), SpectralModulation(method="dense")(big, path_graph(5000))
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"s": 1.5}, r"s must be a number in \[0, 1\]"),
        ({"s": -0.1}, "s must"),
        ({"method": "x"}, "method"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpectralModulation(**kwargs)


def test_bad_inputs():
    module = SpectralModulation()
    x = torch.randn(5, 2)
    with pytest.raises(ValueError, match=r"shape \[2, num_edges\]"):
        module(x, torch.zeros(3, 4, dtype=torch.long))
    with pytest.raises(TypeError, match="integer tensor"):
        module(x, torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"indices in \[0, 7\], but x has 5 nodes"):
        module(x, torch.tensor([[0, 7], [1, 2]]))
    with pytest.raises(ValueError, match=r"indices in \[-1, 2\]"):
        module(x, torch.tensor([[0, -1], [1, 2]]))
    with pytest.raises(ValueError, match=r"edge_weight must have shape \[8\]"):
        module(x, path_graph(5), torch.ones(3))
    with pytest.raises(ValueError, match=r"\[N, F\] or \[B, N, F\]"):
        module(torch.randn(5), path_graph(5))
    with pytest.raises(TypeError, match="floating-point"):
        module(torch.ones(5, 2, dtype=torch.long), path_graph(5))
    with pytest.raises(ValueError, match=r"must be \[5, 5\]"):
        module(x, torch.eye(4).to_sparse_csr())
    with pytest.raises(TypeError, match="LongTensor"):
        module(x, [[0, 1], [1, 0]])


def test_non_finite_features(dense_route):
    """Documented: every method confines a NaN to its two-hop neighbourhood (the dense
    product takes the edge list for non-finite features), never to other samples."""
    x = torch.randn(2, 6, 1)
    x[0, 0] = float("nan")
    for method in METHODS:
        out = SpectralModulation(method=method)(x, path_graph(6))
        assert torch.isnan(out[0, :3]).all()
        assert torch.isfinite(out[1]).all()
        assert torch.isfinite(out[0, 3:]).all()


CUDA = pytest.param(
    "cuda",
    marks=pytest.mark.skipif(
        not torch.cuda.is_available(), reason="no CUDA device on this machine"
    ),
)
DEVICES = ["cpu", CUDA]


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("method", METHODS)
def test_half_precision_on_every_path(method, dtype):
    """CPU torch.sparse has no half CSR product: the sparse path computes in float32."""
    torch.manual_seed(0)
    edge_index = torch.randint(0, 9, (2, 30))
    module = SpectralModulation(0.3, method=method)
    for shape in ((9, 4), (2, 9, 4)):
        x = torch.randn(shape).to(dtype).requires_grad_()
        out = module(x, edge_index)
        assert out.dtype == dtype
        expected = module(x.detach().double(), edge_index)
        torch.testing.assert_close(out.double(), expected, atol=0.05, rtol=0.02)
        out.sum().backward()
        assert x.grad.dtype == dtype and torch.isfinite(x.grad).all()


@pytest.mark.parametrize("method", ["auto", *METHODS])
def test_autocast_runs_every_path_in_the_input_dtype(method):
    """Propagation is not an autocast op: same dtype and values as without autocast on
    every path, and an operator memoised under autocast serves later fp32 calls."""
    torch.manual_seed(0)
    edge_index = torch.randint(0, 300, (2, 900))  # > 256 nodes: "auto" takes sparse
    module = SpectralModulation(0.3, method=method)
    x = torch.randn(2, 300, 4, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = module(x, edge_index)
        half = module(x.detach().bfloat16(), edge_index)
    assert out.dtype == torch.float32 and half.dtype == torch.bfloat16
    out.sum().backward()
    assert x.grad.dtype == torch.float32
    expected = SpectralModulation(0.3, method=method)(x.detach(), edge_index)
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(module(x.detach(), edge_index), expected)  # memo after autocast


@pytest.mark.parametrize("method", ["auto", *METHODS])
def test_forward_and_backward_on_the_meta_device(method):
    """No tensor of the computation is made on the CPU or read back to the host."""
    edge_index = torch.randint(0, 300, (2, 900), device="meta")
    module = SpectralModulation(method=method)
    for shape in ((300, 4), (2, 300, 4)):
        x = torch.empty(shape, device="meta", requires_grad=True)
        out = module(x, edge_index)
        assert out.device.type == "meta" and out.shape == shape
        out.sum().backward()
        assert x.grad.device.type == "meta" and x.grad.shape == shape
    if method != "sparse":  # learnable edge weights and modulation
        weight = torch.empty(900, device="meta", requires_grad=True)
        modulation = torch.empty(900, device="meta", requires_grad=True)
        module(x, edge_index, weight, edge_modulation=modulation).sum().backward()
        assert weight.grad.device.type == "meta" and modulation.grad.shape == (900,)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("method", METHODS)
def test_every_method_on_every_device(method, device):
    """Everything stays on the input's device; values match the float64 reference."""
    torch.manual_seed(0)
    n = 9
    edge_index = torch.randint(0, n, (2, 30))
    weights = torch.rand(30, dtype=torch.float64) + 0.1
    expected = numpy_propagation(edge_index.numpy(), weights.numpy(), n, 0.3, self_loops=True)
    x = torch.randn(2, n, 3, dtype=torch.float64)
    module = SpectralModulation(0.3, add_self_loops=True, method=method)
    xd = x.to(device, copy=True).requires_grad_()
    out = module(xd, edge_index.to(device), weights.to(device))
    assert out.device == xd.device
    np.testing.assert_allclose(out.detach().cpu().numpy(), expected @ x.numpy(), atol=1e-10)
    out.sum().backward()
    assert xd.grad.device == xd.device


def test_repr_shows_the_settings():
    module = SpectralModulation(0.3, normalize=False, add_self_loops=True, cached=True)
    assert repr(module) == (
        "SpectralModulation(s=0.3, method='auto', normalize=False, add_self_loops=True, "
        "cached=True)"
    )


@pytest.mark.parametrize("method", ["auto", *METHODS])
def test_explain_mask_scales_every_input_edge(method):
    """Under PyG's set_masks every path propagates with the masked weights m_e Â_e, the
    added self-loops unmasked, an input self-loop masked like any edge."""
    from torch_geometric.explain.algorithm.utils import clear_masks, set_masks

    torch.manual_seed(0)
    n = 7
    edge_index = torch.cat([path_graph(n), torch.tensor([[2], [2]])], dim=1)  # one loop
    num_edges = edge_index.size(1)
    x = torch.randn(n, 3, dtype=torch.float64)
    module = SpectralModulation(0.4, add_self_loops=True, method=method)
    graph = module.normalized_graph(x, edge_index)
    mask = torch.rand(num_edges, dtype=torch.float64, requires_grad=True)
    set_masks(module, mask, edge_index, apply_sigmoid=False)
    out = module(x, edge_index)
    clear_masks(module)
    # The reference: the same graph with its input edges' weights scaled by the mask.
    scaled = graph.weight * torch.cat([mask, torch.ones(graph.weight.numel() - num_edges)])
    adjacency = torch.zeros(n, n, dtype=torch.float64).index_put(
        (graph.col, graph.row), scaled, accumulate=True
    )
    expected = ((1 - 0.4) * adjacency + 0.4 * adjacency @ adjacency) @ x
    torch.testing.assert_close(out, expected)
    out.sum().backward()
    assert mask.grad is not None and (mask.grad != 0).all()
    torch.testing.assert_close(module(x, edge_index), module.propagation_matrix(x, edge_index) @ x)
    set_masks(module, torch.ones(3), edge_index)
    with pytest.raises(ValueError, match="the edge mask has 3 entries, but the graph has 13"):
        module(x, edge_index)


def _dense(edge_index: torch.Tensor, weight: torch.Tensor, n: int) -> torch.Tensor:
    """A[target, source], duplicates summed: the matrix an edge list stands for."""
    return torch.zeros(n, n, dtype=weight.dtype).index_put_(
        (edge_index[1], edge_index[0]), weight, accumulate=True
    )


@settings(max_examples=40, deadline=None)
@given(graph=random_graphs(), self_loops=st.booleans())
def test_normalisation_is_pygs_gcn_norm_where_degrees_are_positive(graph, self_loops):
    """The module's own self-loop and normalisation steps give PyG's matrix (the steps
    differ only for degrees <= 0 and in edge order: see spectral_modulation.py)."""
    from torch_geometric.nn.conv.gcn_conv import gcn_norm

    n, edges, weights, _ = graph
    edge_index = torch.from_numpy(edges).reshape(2, -1)
    # One self-loop per node at most: of duplicate loops PyG keeps one, graphkan adds them up.
    keep = torch.ones(edge_index.size(1), dtype=torch.bool)
    seen = set()
    for e, (a, b) in enumerate(edge_index.t().tolist()):
        if a == b:
            keep[e] = a not in seen
            seen.add(a)
    edge_index, weight = edge_index[:, keep], torch.from_numpy(weights)[keep]
    x = torch.zeros(n, 1, dtype=torch.float64)
    module = SpectralModulation(0.5, add_self_loops=self_loops)
    ours = module.normalized_graph(x, edge_index, weight)
    pyg_index, pyg_weight = gcn_norm(edge_index, weight, n, add_self_loops=self_loops)
    expected = _dense(pyg_index, pyg_weight, n)
    torch.testing.assert_close(
        _dense(torch.stack([ours.row, ours.col]), ours.weight, n), expected, rtol=0, atol=1e-14
    )


def test_normalisation_differs_from_gcn_norm_only_where_it_would_give_nan():
    """Degree <= 0: gcn_norm's ``degree ** -0.5`` gives NaN weights (negative degree) and NaN
    gradients (zero degree with edges); graphkan cuts such nodes off, gradients finite."""
    edge_index = torch.tensor([[0, 1, 2, 3], [1, 0, 1, 2]])
    weight = torch.tensor([0.0, 1.0, 0.0, -1.0], dtype=torch.float64, requires_grad=True)
    x = torch.zeros(4, 1, dtype=torch.float64)
    graph = SpectralModulation(normalize=True).normalized_graph(x, edge_index, weight)
    assert graph.weight.tolist() == [0.0, 0.0, 0.0, 0.0]  # nodes 1 (degree 0), 2 (-1) cut off
    graph.weight.sum().backward()
    assert torch.isfinite(weight.grad).all()


def _three_graphs():
    """A PyG mini-batch of three graphs (disconnected components), 0 is the bad one."""
    from torch_geometric.data import Batch, Data

    torch.manual_seed(5)
    graphs = []
    for n in (4, 5, 3):
        ring = torch.arange(n)
        edge_index = torch.stack(
            [torch.cat([ring, (ring + 1) % n]), torch.cat([(ring + 1) % n, ring])]
        )
        graphs.append(Data(x=torch.randn(n, 3), edge_index=edge_index))
    return Batch.from_data_list(graphs)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")], ids=["nan", "inf"])
@pytest.mark.parametrize("method", ["auto", "dense", "sparse", "message_passing"])
def test_non_finite_graph_stays_in_its_graph(method, bad, dense_route):
    """A NaN or inf in one node of graph 0 never reaches the other graphs of the batch:
    their outputs, the gradients of their features and of their edge weights are those of
    a batch without it (on every method; the dense product used to make every row NaN)."""
    batch = _three_graphs()
    others = batch.batch > 0
    other_edges = others[batch.edge_index[0]]
    grad_out = torch.randn(batch.num_nodes, 3)
    edge_weight = torch.rand(batch.edge_index.size(1)) + 0.5

    def run(poison_x: bool, poison_grad: bool):
        x = batch.x.clone()
        if poison_x:
            x[1, 0] = bad
        x.requires_grad_()
        weight = edge_weight.clone().requires_grad_(method != "sparse")
        out = SpectralModulation(method=method)(x, batch.edge_index, weight)
        g = grad_out.clone()
        if poison_grad:
            g[0] = bad
        out.backward(g)
        weight_grad = None if weight.grad is None else weight.grad[other_edges]
        return out[others], x.grad[others], weight_grad

    clean = run(False, False)
    for poison in [(True, False), (False, True), (True, True)]:
        for got, expected in zip(run(*poison), clean, strict=True):
            if expected is not None:
                torch.testing.assert_close(got, expected)


@pytest.mark.parametrize("method", ["auto", "dense", "sparse", "message_passing"])
def test_non_finite_component_of_a_shared_graph(method, dense_route):
    """The same for a [B, N, F] batch on one graph of two components: a NaN in component
    0 of sample 0 (in x, and an inf in the incoming gradient) reaches neither component 1
    nor the other sample, in the outputs and in the gradients of x."""
    edge_index = torch.tensor([[0, 1, 1, 2, 3, 4], [1, 0, 2, 1, 4, 3]])
    x = torch.randn(2, 5, 3)
    grad_out = torch.randn(2, 5, 3)

    def run(poison: bool):
        leaf = x.clone()
        g = grad_out.clone()
        if poison:
            leaf[0, 0, 1] = float("nan")
            g[0, 1, 2] = float("inf")
        leaf.requires_grad_()
        out = SpectralModulation(method=method)(leaf, edge_index)
        out.backward(g)
        return out, leaf.grad

    (clean, clean_grad), (out, grad) = run(False), run(True)
    for got, expected in ((out, clean), (grad, clean_grad)):
        torch.testing.assert_close(got[0, 3:], expected[0, 3:])
        torch.testing.assert_close(got[1], expected[1])

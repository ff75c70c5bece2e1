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
    weight = torch.rand(8)
    changed = module(x, edge_index, weight)
    weight.mul_(2.0)  # scaling all weights leaves Â unchanged; shows the recompute path
    torch.testing.assert_close(module(x, edge_index, weight), changed)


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


def test_non_finite_features():
    """Documented: sparse paths confine a NaN to its two-hop neighbourhood; the dense
    product spreads it over its whole graph (0 * NaN = NaN), never to other samples."""
    x = torch.randn(2, 6, 1)
    x[0, 0] = float("nan")
    for method in METHODS:
        out = SpectralModulation(method=method)(x, path_graph(6))
        assert torch.isnan(out[0, :3]).all()
        assert torch.isfinite(out[1]).all()
        if method == "dense":
            assert torch.isnan(out[0]).all()
        else:
            assert torch.isfinite(out[0, 3:]).all()

"""GraphKANConv: the three residual forms, learnable modulation, PyG conventions, errors."""

import pytest
import torch
from torch_geometric.data import Batch, Data
from torch_geometric.testing import assert_module
from torch_geometric.utils import coalesce

from graphkan.nn import GraphKANConv, KANLinear, SpectralModulation


def path_graph(n: int) -> torch.Tensor:
    src = torch.arange(n - 1)
    return torch.stack([torch.cat([src, src + 1]), torch.cat([src + 1, src])])


def test_residual_forms_follow_their_equations():
    torch.manual_seed(0)
    x, x0 = torch.randn(3, 7, 4), torch.randn(3, 7, 4)
    edge_index = path_graph(7)
    for residual in ("input", "separate", None):
        conv = GraphKANConv(4, 5, s=0.3, residual=residual)
        p = SpectralModulation(0.3).propagation_matrix(x, edge_index)
        h = p @ x
        expected = {
            "input": conv.kan(h + x0),
            "separate": conv.kan(h) + conv.kan(x0),
            None: conv.kan(h),
        }[residual]
        torch.testing.assert_close(conv(x, edge_index, x0=x0), expected)
    conv = GraphKANConv(4, 5)
    p = SpectralModulation(0.2).propagation_matrix(x, edge_index)
    torch.testing.assert_close(conv(x, edge_index), conv.kan(p @ x + x))


def test_learnable_modulation_starts_as_the_plain_layer_and_learns():
    torch.manual_seed(0)
    x = torch.randn(2, 6, 3)
    edge_index = path_graph(6)
    plain = GraphKANConv(3, 4)
    modulated = GraphKANConv(3, 4, learnable_modulation=True)
    modulated.kan.load_state_dict(plain.kan.state_dict())
    torch.testing.assert_close(modulated(x, edge_index), plain(x, edge_index))
    assert modulated.modulation.shape == (10,)
    modulated(x, edge_index).pow(2).sum().backward()
    assert modulated.modulation.grad is not None and modulated.modulation.grad.abs().sum() > 0
    with torch.no_grad():
        modulated.modulation.add_(0.5)
    assert not torch.allclose(modulated(x, edge_index), plain(x, edge_index))
    eager = GraphKANConv(3, 4, learnable_modulation=True, num_edges=10)
    assert eager.modulation.shape == (10,) and (eager.modulation == 0).all()
    with pytest.raises(ValueError, match="holds 10 edge weights, but edge_index has 4"):
        eager(x, path_graph(3).clone().repeat(1, 1)[:, :4].clamp(max=5))
    with pytest.raises(ValueError, match="edge_index tensor"):
        eager(x[0], torch.eye(6).to_sparse_csr())


def test_gradcheck_float64():
    torch.manual_seed(0)
    conv = GraphKANConv(3, 2, learnable_modulation=True, num_edges=8).double()
    x = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    x0 = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    edge_index = path_graph(5)
    params = [conv.modulation, conv.kan.base_weight, conv.kan.spline_weight]
    assert torch.autograd.gradcheck(lambda x, x0, *p: conv(x, edge_index, x0=x0), (x, x0, *params))


def test_pyg_module_conventions():
    torch.manual_seed(0)
    conv = GraphKANConv(8, 16)
    # Without duplicates: PyG's unweighted sparse helpers merge them into one entry.
    edge_index = coalesce(torch.randint(0, 10, (2, 30)), num_nodes=10)
    x = torch.randn(10, 8)
    # Output shape, edge-permutation invariance, CSC / COO / SparseTensor adjacencies.
    expected = assert_module(conv, x, edge_index, expected_size=(10, 16), atol=1e-6)
    perm = torch.randperm(10)
    inverse = torch.empty_like(perm)
    inverse[perm] = torch.arange(10)
    permuted = conv(x[perm], inverse[edge_index])
    torch.testing.assert_close(permuted, expected[perm], atol=1e-6, rtol=1e-5)
    assert repr(conv) == (
        "GraphKANConv(8, 16, s=0.2, residual='input', grid_size=5, spline_order=3, "
        "grid_range=(-1.0, 1.0), method='auto', learnable_modulation=False, normalize=True, "
        "add_self_loops=False, cached=False)"
    )


def test_pyg_mini_batch_of_graphs_equals_each_graph_alone():
    torch.manual_seed(0)
    graphs = [Data(x=torch.randn(n, 3), edge_index=path_graph(n)) for n in (4, 7, 5)]
    batch = Batch.from_data_list(graphs)
    conv = GraphKANConv(3, 6)
    out = conv(batch.x, batch.edge_index)
    for i, graph in enumerate(graphs):
        torch.testing.assert_close(out[batch.batch == i], conv(graph.x, graph.edge_index))


def test_kan_options_pass_through_and_dtypes():
    conv = GraphKANConv(
        3, 2, grid_size=7, spline_order=2, base_activation=torch.nn.GELU, bias=False
    )
    assert isinstance(conv.kan, KANLinear) and conv.kan.grid_size == 7 and conv.kan.bias is None
    out = conv.double()(torch.randn(4, 3, dtype=torch.float64), path_graph(4))
    assert out.dtype == torch.float64


def test_bad_inputs():
    conv = GraphKANConv(3, 2)
    edge_index = path_graph(4)
    with pytest.raises(ValueError, match=r"x of shape \[N, 3\] or \[B, N, 3\], got \(4, 5\)"):
        conv(torch.randn(4, 5), edge_index)
    with pytest.raises(ValueError, match=r"x0 \(the initial residual\) must have the shape of x"):
        conv(torch.randn(4, 3), edge_index, x0=torch.randn(4, 2))
    with pytest.raises(ValueError, match="residual"):
        GraphKANConv(3, 2, residual="both")
    with pytest.raises(ValueError, match="s must"):
        GraphKANConv(3, 2, s=2.0)
    with pytest.raises(ValueError, match="grid_size"):
        GraphKANConv(3, 2, grid_size=0)
    with pytest.raises(ValueError, match="spline_order"):
        GraphKANConv(3, 2, spline_order=-1)
    with pytest.raises(ValueError, match="num_edges"):
        GraphKANConv(3, 2, learnable_modulation=True, num_edges=-3)


def test_modulation_gradient_survives_a_no_grad_call():
    """A validation pass under no_grad must not leave a gradient-less operator behind."""
    conv = GraphKANConv(3, 4, learnable_modulation=True, num_edges=10)
    x, edge_index = torch.randn(2, 6, 3), path_graph(6)
    with torch.no_grad():
        conv(x, edge_index)
    conv(x, edge_index).pow(2).sum().backward()
    assert conv.modulation.grad is not None and conv.modulation.grad.abs().sum() > 0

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


CUDA = pytest.param(
    "cuda",
    marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here"),
)


class TwoLayers(torch.nn.Module):
    """A small node classifier, the kind PyG's explainers are pointed at."""

    def __init__(self, **kwargs) -> None:
        super().__init__()
        self.conv1 = GraphKANConv(3, 8, **kwargs)
        self.conv2 = GraphKANConv(8, 2, **kwargs)

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        return self.conv2(torch.tanh(self.conv1(x, edge_index)), edge_index)


@pytest.mark.parametrize("add_self_loops", [False, True])
def test_gnn_explainer_with_the_default_method(add_self_loops):
    """PyG's Explainer + GNNExplainer, end to end: the edge mask gets gradient on the
    edges within the receptive field of the explained node (two layers of two hops each:
    4 hops) and none elsewhere, with the default method="auto" (dense here)."""
    from torch_geometric.explain import Explainer, GNNExplainer
    from torch_geometric.explain.algorithm.utils import clear_masks, set_masks

    torch.manual_seed(0)
    n = 12
    edge_index = torch.cat([path_graph(n), torch.tensor([[1], [1]])], dim=1)  # and a loop
    x = torch.randn(n, 3)
    model = TwoLayers(add_self_loops=add_self_loops)
    # set_masks reaches the SpectralModulation inside each GraphKANConv.
    mask = torch.zeros(edge_index.size(1), requires_grad=True)
    set_masks(model, mask, edge_index)
    assert model.conv1.propagation.explain and model.conv2.propagation._edge_mask is mask
    model(x, edge_index)[0].sum().backward()
    clear_masks(model)
    within = (edge_index < 4).all(dim=0)  # both ends at most 3 hops from node 0
    beyond = (edge_index > 4).all(dim=0)
    assert (mask.grad[within] != 0).all() and (mask.grad[beyond] == 0).all()

    explainer = Explainer(
        model,
        algorithm=GNNExplainer(epochs=20),
        explanation_type="model",
        node_mask_type="attributes",
        edge_mask_type="object",
        model_config={
            "mode": "multiclass_classification",
            "task_level": "node",
            "return_type": "raw",
        },
    )
    explanation = explainer(x, edge_index, index=0)
    edge_mask = explanation.edge_mask
    assert edge_mask.shape == (edge_index.size(1),)
    assert (edge_mask[within] > 0).all() and (edge_mask[beyond] == 0).all()
    assert edge_mask.max() > edge_mask.min()  # not a constant mask
    # After the explanation the layers are back on their fast path and unchanged.
    assert not model.conv1.propagation.explain
    expected = model.conv1.kan(
        SpectralModulation(add_self_loops=add_self_loops).propagation_matrix(x, edge_index) @ x + x
    )
    torch.testing.assert_close(model.conv1(x, edge_index), expected)


def test_lazy_modulation_loads_from_a_state_dict():
    torch.manual_seed(0)
    x, edge_index = torch.randn(6, 3), path_graph(6)
    trained = GraphKANConv(3, 4, learnable_modulation=True)
    trained(x, edge_index)
    with torch.no_grad():
        trained.modulation.uniform_(-0.5, 0.5)
    fresh = GraphKANConv(3, 4, learnable_modulation=True)  # no num_edges
    fresh.load_state_dict(trained.state_dict())
    assert fresh.modulation.shape == (10,)
    torch.testing.assert_close(fresh.modulation, trained.modulation)
    torch.testing.assert_close(fresh(x, edge_index), trained(x, edge_index))
    # A checkpoint of a layer that never ran holds the uninitialised parameter: no error,
    # the fresh layer stays lazy.
    lazy = GraphKANConv(3, 4, learnable_modulation=True)
    lazy.load_state_dict(GraphKANConv(3, 4, learnable_modulation=True).state_dict())
    assert isinstance(lazy.modulation, torch.nn.parameter.UninitializedParameter)
    with pytest.raises(RuntimeError, match="size mismatch"):
        GraphKANConv(3, 4, learnable_modulation=True, num_edges=7).load_state_dict(
            trained.state_dict()
        )


def test_forward_and_backward_on_the_meta_device():
    conv = GraphKANConv(3, 4, learnable_modulation=True, num_edges=10).to("meta")
    for shape in ((6, 3), (2, 6, 3)):
        x = torch.empty(shape, device="meta", requires_grad=True)
        out = conv(x, path_graph(6).to("meta"))
        assert out.device.type == "meta" and out.shape == (*shape[:-1], 4)
        out.sum().backward()
        assert x.grad.device.type == "meta" and conv.modulation.grad.device.type == "meta"


@pytest.mark.parametrize("device", ["cpu", CUDA])
def test_layer_on_every_device(device):
    torch.manual_seed(0)
    conv = GraphKANConv(3, 4, learnable_modulation=True)
    x, edge_index = torch.randn(2, 6, 3), path_graph(6)
    expected = conv(x, edge_index)  # materialises the modulation on the CPU
    conv = conv.to(device)
    xd = x.to(device, copy=True).requires_grad_()
    out = conv(xd, edge_index.to(device))
    assert out.device == xd.device
    torch.testing.assert_close(out.cpu(), expected, atol=1e-5, rtol=1e-5)
    out.sum().backward()
    assert xd.grad.device == xd.device and conv.modulation.grad.device == xd.device


def test_factory_kwargs_reach_every_parameter():
    conv = GraphKANConv(3, 4, learnable_modulation=True, num_edges=10, dtype=torch.float64)
    assert {p.dtype for p in conv.parameters()} == {torch.float64}
    assert conv.kan.grid.dtype == torch.float64
    out = conv(torch.randn(6, 3, dtype=torch.float64), path_graph(6))
    assert out.dtype == torch.float64
    meta = GraphKANConv(3, 4, learnable_modulation=True, num_edges=10, device="meta")
    assert {p.device.type for p in meta.parameters()} == {"meta"}
    assert all(b.device.type == "meta" for b in meta.buffers())
    lazy = GraphKANConv(3, 4, learnable_modulation=True, device="meta", dtype=torch.float64)
    lazy(torch.empty(6, 3, device="meta", dtype=torch.float64), path_graph(6).to("meta"))
    assert lazy.modulation.device.type == "meta" and lazy.modulation.dtype == torch.float64


def test_lazy_in_channels():
    torch.manual_seed(0)
    conv = GraphKANConv(-1, 4)
    assert repr(conv).startswith("GraphKANConv(-1, 4,")
    x, edge_index = torch.randn(2, 6, 5), path_graph(6)
    out = conv(x, edge_index)
    assert out.shape == (2, 6, 4) and conv.kan.in_features == 5
    torch.testing.assert_close(
        out, conv.kan(SpectralModulation().propagation_matrix(x, edge_index) @ x + x)
    )
    with pytest.raises(ValueError, match="5"):
        conv(torch.randn(6, 3), edge_index)  # the size is fixed after the first call
    fresh = GraphKANConv(-1, 4)
    fresh.load_state_dict(conv.state_dict())  # a lazy layer loads a trained one
    torch.testing.assert_close(fresh(x, edge_index), out)
    with pytest.raises(ValueError, match="in_channels"):
        GraphKANConv(0, 4)


def test_autocast():
    """The propagation runs in the input dtype (see SpectralModulation); the KAN follows
    autocast as KANLinear defines it. Tolerance: bf16 has an 8-bit mantissa."""
    torch.manual_seed(0)
    conv = GraphKANConv(3, 4, learnable_modulation=True)
    x, edge_index = torch.randn(2, 6, 3, requires_grad=True), path_graph(6)
    expected = conv(x, edge_index)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(x, edge_index)
    torch.testing.assert_close(out.float(), expected, atol=0.05, rtol=0.05)
    out.float().sum().backward()
    assert conv.modulation.grad.dtype == torch.float32 and x.grad.dtype == torch.float32
    assert conv.kan.spline_weight.grad.dtype == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):  # a bf16 input, as from autocast
        half = conv(x.detach().bfloat16(), edge_index)
    torch.testing.assert_close(half.float(), expected, atol=0.1, rtol=0.05)


@pytest.mark.parametrize("backend", ["kernels", "torch"])
def test_gradgradcheck_float64(backend, monkeypatch):
    """Second order is exact (a gradient penalty through the layer), on both KAN backends."""
    from graphkan import _kernels
    from graphkan.nn import _kan_function

    if backend == "torch":
        monkeypatch.setattr(_kan_function, "_use_kernels", lambda x, order: False)
    elif not _kernels.available():
        pytest.skip(f"fused kernels unavailable: {_kernels.unavailable_reason()}")
    torch.manual_seed(0)
    conv = GraphKANConv(3, 2, learnable_modulation=True, num_edges=8).double()
    x = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    edge_index = path_graph(5)
    params = [conv.modulation, conv.kan.base_weight, conv.kan.spline_weight]
    assert torch.autograd.gradgradcheck(lambda x, *p: conv(x, edge_index), (x, *params))

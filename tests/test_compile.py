"""torch.compile: no graph breaks, and compiled results equal eager ones."""

import pytest
import torch

from graphkan.nn import GRN, GraphKANConv, KANLinear, SpectralModulation


def path_graph(n: int) -> torch.Tensor:
    src = torch.arange(n - 1)
    return torch.stack([torch.cat([src, src + 1]), torch.cat([src + 1, src])])


def cases():
    edge_index = path_graph(16)
    x = torch.randn(4, 16, 8)
    return {
        "kan_linear": (KANLinear(8, 6), (x,)),
        "spectral_dense": (SpectralModulation(method="dense"), (x, edge_index)),
        "spectral_message_passing": (SpectralModulation(method="message_passing"), (x, edge_index)),
        "graph_kan_conv": (GraphKANConv(8, 6), (x, edge_index)),
        "graph_kan_conv_modulated": (
            GraphKANConv(8, 6, learnable_modulation=True, num_edges=30),
            (x, edge_index),
        ),
        "grn": (GRN(8), (x,)),
    }


@pytest.mark.parametrize("name", list(cases()))
def test_no_graph_breaks(name):
    torch._dynamo.reset()
    module, args = cases()[name]
    explanation = torch._dynamo.explain(module)(*args)
    assert explanation.graph_break_count == 0, explanation.break_reasons
    assert explanation.graph_count == 1


@pytest.mark.parametrize("name", list(cases()))
def test_compiled_forward_and_backward_equal_eager(name):
    """aot_eager traces forward and backward (the custom autograd function included)."""
    torch._dynamo.reset()
    torch.manual_seed(0)
    module, args = cases()[name]
    args = tuple(a.clone().requires_grad_() if a.is_floating_point() else a for a in args)
    eager_out = module(*args)
    eager_out.square().sum().backward()
    eager_grad = args[0].grad.clone()
    args[0].grad = None
    compiled = torch.compile(module, backend="aot_eager", fullgraph=True)
    out = compiled(*args)
    out.square().sum().backward()
    torch.testing.assert_close(out, eager_out)
    torch.testing.assert_close(args[0].grad, eager_grad)


def test_inductor_compiled_layer_equals_eager():
    """One real inductor compile (generated C++ kernels) of the PoseKAN layer."""
    torch._dynamo.reset()
    torch.manual_seed(0)
    conv = GraphKANConv(8, 6)
    x = torch.randn(4, 16, 8, requires_grad=True)
    edge_index = path_graph(16)
    expected = conv(x, edge_index)
    expected.sum().backward()
    grad = x.grad.clone()
    x.grad = None
    out = torch.compile(conv, fullgraph=True)(x, edge_index)
    out.sum().backward()
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(x.grad, grad, atol=1e-5, rtol=1e-5)

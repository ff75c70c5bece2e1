"""torch.compile: no graph breaks, and compiled results equal eager ones.

Compiling is slow on a small machine: each case traces one function that covers its
variants ([N, F] and [B, N, F] inputs, with and without edge modulation) at once.
"""

import pytest
import torch

from graphkan.nn import GRN, GraphKANConv, KANLinear, SpectralModulation


def path_graph(n: int) -> torch.Tensor:
    src = torch.arange(n - 1)
    return torch.stack([torch.cat([src, src + 1]), torch.cat([src + 1, src])])


def assert_one_graph(explanation) -> None:
    # graph_break_count alone is not enough: a skipped call (e.g. into warnings) can be
    # listed in break_reasons while the count stays 0.
    assert explanation.graph_break_count == 0, explanation.break_reasons
    assert not explanation.break_reasons, explanation.break_reasons
    assert explanation.graph_count == 1


def cases():
    edge_index = path_graph(16)
    x = torch.randn(4, 16, 8)
    return {
        "kan_linear": (KANLinear(8, 6), (x,)),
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
    assert_one_graph(explanation)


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


@pytest.mark.parametrize(
    ("method", "num_nodes"),
    [("dense", 16), ("sparse", 16), ("message_passing", 16), ("auto", 300)],
)
def test_propagation_paths_compile_whole_and_match_eager(method, num_nodes):
    """Every path (auto takes sparse above 256 nodes, message passing for learnable
    weights there), [N, F] and [B, N, F], with and without a learnable edge modulation:
    one graph, no breaks, and compiled forward and backward equal to eager."""
    torch._dynamo.reset()
    torch.manual_seed(0)
    module = SpectralModulation(0.3, method=method)
    edge_index = path_graph(num_nodes)
    learnable = method != "sparse"  # the sparse path refuses weights that need gradients

    def run(x2, x3, modulation):
        outs = [module(x2, edge_index), module(x3, edge_index)]
        if learnable:
            outs += [
                module(x2, edge_index, edge_modulation=modulation),
                module(x3, edge_index, edge_modulation=modulation),
            ]
        return outs

    def inputs():
        torch.manual_seed(1)
        return (
            torch.randn(num_nodes, 3, requires_grad=True),
            torch.randn(2, num_nodes, 3, requires_grad=True),
            (0.1 * torch.randn(edge_index.size(1))).requires_grad_(),
        )

    assert_one_graph(torch._dynamo.explain(run)(*inputs()))
    eager_in, compiled_in = inputs(), inputs()
    eager = run(*eager_in)
    compiled = torch.compile(run, backend="aot_eager", fullgraph=True)(*compiled_in)
    sum(o.square().sum() for o in eager).backward()
    sum(o.square().sum() for o in compiled).backward()
    for got, expected in zip(compiled, eager, strict=True):
        torch.testing.assert_close(got, expected)
    for got, expected in zip(compiled_in, eager_in, strict=True):
        if expected.grad is None:
            assert got.grad is None
        else:
            torch.testing.assert_close(got.grad, expected.grad)

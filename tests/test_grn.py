"""GRN: identity at init, the formula, per-graph independence, both input layouts."""

import pytest
import torch

from graphkan.nn import GRN


def reference(x: torch.Tensor, gamma, beta, eps=1e-6) -> torch.Tensor:
    response = x.pow(2).sum(dim=0).sqrt()  # one graph: nodes x channels
    return gamma * x * (response / (response.mean() + eps)) + beta + x


def test_identity_at_init():
    x = torch.randn(4, 16, 8)
    torch.testing.assert_close(GRN(8)(x), x)


def test_formula_and_layouts_agree():
    torch.manual_seed(0)
    grn = GRN(5)
    with torch.no_grad():
        grn.gamma.normal_()
        grn.beta.normal_()
    x = torch.randn(3, 6, 5)
    out = grn(x)
    for b in range(3):
        torch.testing.assert_close(out[b], reference(x[b], grn.gamma, grn.beta))
    flat = x.reshape(18, 5)
    batch = torch.arange(3).repeat_interleave(6)
    torch.testing.assert_close(grn(flat, batch).reshape(3, 6, 5), out)
    torch.testing.assert_close(grn(flat, batch, num_graphs=3).reshape(3, 6, 5), out)
    torch.testing.assert_close(grn(x[0]), out[0])  # no batch vector: one graph


def test_each_graph_is_independent_of_its_batch_mates():
    torch.manual_seed(0)
    grn = GRN(4)
    with torch.no_grad():
        grn.gamma.normal_()
    sizes = [3, 7, 2]
    graphs = [torch.randn(n, 4) for n in sizes]
    batch = torch.cat([torch.full((n,), i) for i, n in enumerate(sizes)])
    out = grn(torch.cat(graphs), batch)
    for i, g in enumerate(graphs):
        torch.testing.assert_close(out[batch == i], grn(g))
    graphs[1] = graphs[1] * 100  # changing a neighbour changes nothing else
    again = grn(torch.cat(graphs), batch)
    torch.testing.assert_close(again[batch != 1], out[batch != 1])


def test_gradcheck_and_zero_channel_gradients():
    torch.manual_seed(0)
    grn = GRN(3).double()
    with torch.no_grad():
        grn.gamma.normal_()
    x = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, g, b: grn(x), (x, grn.gamma, grn.beta))
    zeros = torch.zeros(4, 3, requires_grad=True)
    GRN(3)(zeros).sum().backward()
    assert torch.isfinite(zeros.grad).all()


def test_bad_inputs():
    grn = GRN(4)
    with pytest.raises(ValueError, match=r"\[N, 4\] or \[B, N, 4\], got \(3, 5\)"):
        grn(torch.randn(3, 5))
    with pytest.raises(ValueError, match=r"batch must have shape \[3\]"):
        grn(torch.randn(3, 4), torch.zeros(2, dtype=torch.long))
    with pytest.raises(TypeError, match="integer"):
        grn(torch.randn(3, 4), torch.zeros(3))
    with pytest.raises(ValueError, match="needs 2-D x"):
        grn(torch.randn(2, 3, 4), torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"indices in \[0, 2\], expected 0\.\.1"):
        grn(torch.randn(3, 4), torch.tensor([0, 1, 2]), num_graphs=2)
    with pytest.raises(ValueError, match="channels"):
        GRN(0)
    assert repr(GRN(4)) == "GRN(4)"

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
    with pytest.raises(TypeError, match="floating-point input, got torch.int64"):
        grn(torch.ones(3, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="meta device needs num_graphs"):
        GRN(4, device="meta")(
            torch.empty(3, 4, device="meta"), torch.zeros(3, dtype=torch.long, device="meta")
        )
    with pytest.raises(ValueError, match="channels"):
        GRN(0)
    assert repr(GRN(4)) == "GRN(4)"


CUDA = pytest.param(
    "cuda",
    marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here"),
)


def _trained(channels: int, **kwargs) -> GRN:
    torch.manual_seed(0)
    grn = GRN(channels, **kwargs)
    with torch.no_grad():
        grn.gamma.normal_()
        grn.beta.normal_()
    return grn


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_huge_and_tiny_finite_inputs(dtype):
    """x^2 overflows above ~1.8e19 (float32) / ~1.3e154 (float64), and underflows to 0
    below ~1e-23 / ~1e-162; the norm must do neither. Without beta GRN is positively
    homogeneous: GRN(c x) with eps c e equals c GRN(x) with eps e."""
    grn = _trained(3).to(dtype)
    with torch.no_grad():
        grn.beta.zero_()
    x = torch.randn(2, 5, 3, dtype=dtype)
    batch = torch.arange(2).repeat_interleave(5)
    expected = grn(x)
    for factor in (1e30, 1e-30) if dtype == torch.float32 else (1e200, 1e-200):
        grn.eps = 1e-6 * factor
        out = grn(x * factor)
        assert torch.isfinite(out).all()
        torch.testing.assert_close(out / factor, expected, rtol=1e-5, atol=0)
        flat = grn((x * factor).reshape(10, 3), batch, num_graphs=2)
        torch.testing.assert_close(flat.reshape(2, 5, 3), out)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_input_keeps_its_dtype(dtype):
    grn = _trained(4)
    x = torch.randn(3, 6, 4)
    expected = grn(x)
    xh = x.to(dtype).requires_grad_()
    out = grn(xh)
    assert out.dtype == dtype
    torch.testing.assert_close(out.float(), grn(xh.detach().float()).to(dtype).float())
    torch.testing.assert_close(out.float(), expected, atol=0.1, rtol=0.02)
    out.float().sum().backward()
    assert xh.grad.dtype == dtype and grn.gamma.grad.dtype == torch.float32
    batch = torch.arange(3).repeat_interleave(6)
    assert grn(xh.detach().reshape(18, 4), batch).dtype == dtype


def test_autocast():
    """GRN is no autocast op: an fp32 input stays fp32, a bf16 one (the output of an
    autocast layer) stays bf16."""
    grn = _trained(4)
    x = torch.randn(3, 6, 4, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = grn(x)
        half = grn(torch.nn.functional.linear(x, torch.eye(4)))  # bf16 under autocast
    assert out.dtype == torch.float32 and half.dtype == torch.bfloat16
    torch.testing.assert_close(out, grn(x))
    (out.sum() + half.float().sum()).backward()
    assert x.grad.dtype == torch.float32 and grn.gamma.grad.dtype == torch.float32


def test_zero_channels_have_finite_gradients_on_both_paths():
    grn = _trained(3)
    x = torch.randn(8, 3)
    x[:, 1] = 0.0
    x[4:, 2] = 0.0  # zero in the second graph only
    x.requires_grad_()
    batch = torch.arange(2).repeat_interleave(4)
    grn(x, batch).square().sum().backward()
    grad_flat = x.grad.clone()
    x.grad = None
    grn(x.view(2, 4, 3)).square().sum().backward()
    assert torch.isfinite(grad_flat).all() and torch.isfinite(x.grad).all()
    torch.testing.assert_close(grad_flat, x.grad)


def test_gradgradcheck_float64_both_paths():
    grn = _trained(3).double()
    x = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    params = (grn.gamma, grn.beta)
    assert torch.autograd.gradgradcheck(lambda x, *p: grn(x), (x, *params))
    batch = torch.tensor([0, 0, 0, 1, 1, 1, 1, 1])
    flat = x.detach().reshape(8, 3).requires_grad_()
    assert torch.autograd.gradgradcheck(lambda x, *p: grn(x, batch, 2), (flat, *params))


def test_factory_kwargs_and_meta_device():
    grn = GRN(4, device="meta", dtype=torch.float64)
    assert all(p.device.type == "meta" and p.dtype == torch.float64 for p in grn.parameters())
    for args in (
        (torch.empty(2, 5, 4, device="meta", dtype=torch.float64),),
        (
            torch.empty(10, 4, device="meta", dtype=torch.float64),
            torch.zeros(10, dtype=torch.long, device="meta"),
            3,
        ),
    ):
        x = args[0].requires_grad_()
        out = grn(x, *args[1:])
        assert out.device.type == "meta" and out.shape == x.shape
        out.sum().backward()
        assert x.grad.device.type == "meta" and grn.gamma.grad.device.type == "meta"
    assert GRN(4, dtype=torch.float64)(torch.randn(3, 4, dtype=torch.float64)).dtype == (
        torch.float64
    )


@pytest.mark.parametrize("device", ["cpu", CUDA])
def test_on_every_device(device):
    grn = _trained(4)
    x = torch.randn(10, 4)
    batch = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2, 2])
    expected = grn(x, batch)
    grn = grn.to(device)
    xd = x.to(device, copy=True).requires_grad_()
    out = grn(xd, batch.to(device))
    assert out.device == xd.device
    torch.testing.assert_close(out.cpu(), expected)
    out.sum().backward()
    assert xd.grad.device == xd.device


@pytest.mark.parametrize("shape", [(0, 4), (3, 0, 4)])
def test_a_graph_without_nodes(shape):
    # An empty mini-batch (or B graphs of 0 nodes) passes through as an empty output with
    # zero gradients; the dense layout once failed on amax over its empty node dimension.
    grn = GRN(4)
    torch.nn.init.normal_(grn.gamma)
    x = torch.randn(shape, requires_grad=True)
    out = grn(x)
    assert out.shape == shape
    out.sum().backward()
    assert x.grad.shape == shape
    assert grn.gamma.grad is not None and not grn.gamma.grad.any()
    # the same as the batch-vector layout with no nodes
    flat = torch.randn(0, 4)
    assert grn(flat, torch.empty(0, dtype=torch.long)).shape == (0, 4)

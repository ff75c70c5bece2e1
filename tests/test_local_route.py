"""The local route of the fused kernels (``KernelSpec.local``): B-splines computed from the
``k + 1`` coefficient rows of each input's span, a cost independent of the grid size.

It must give what the dense block gives (the torch reference ``reference_kan_linear`` and
its closed-form backward), to rounding, on every order, uniform and non-uniform grids,
clamped or not, with and without the SiLU branch, scaler and bias, on inputs at knots,
outside the grid, NaN and infinite, on every vector variant; and float64 within 1e-12 of
scipy's B-splines at large grids.
"""

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline

from graphkan import _kernels
from graphkan.nn import KANLinear, _kan_function

pytestmark = pytest.mark.skipif(
    not _kernels.available(), reason=f"fused kernels unavailable: {_kernels.unavailable_reason()}"
)

OPS = torch.ops.graphkan if _kernels.available() else None


def _layer(in_features, out_features, grid_size, order, *, nonuniform, clamp, base, dtype, seed):
    torch.manual_seed(seed)
    layer = KANLinear(
        in_features, out_features, grid_size=grid_size, spline_order=order,
        base_activation=torch.nn.SiLU if base else torch.nn.Identity,
        out_of_grid="clamp" if clamp else "ignore",
    ).to(dtype)  # fmt: skip
    with torch.no_grad():
        layer.spline_weight.normal_()
        if nonuniform:
            layer.update_grid(torch.randn(64, in_features, dtype=dtype) * 0.7)
    return layer


def _inputs(layer, rows, generator):
    """Inputs inside and beyond the grid, some exactly on knots."""
    grid = layer.grid
    low, high = grid[:, 0], grid[:, -1]
    width = high - low
    u = torch.rand(rows, grid.size(0), generator=generator, dtype=grid.dtype)
    x = low - 0.15 * width + 1.3 * width * u
    knots = torch.randint(0, grid.size(1), (rows, grid.size(0)), generator=generator)
    on_knot = torch.rand(rows, grid.size(0), generator=generator) < 0.15
    x[on_knot] = grid.gather(1, knots.t()).t()[on_knot]
    return x


def _operands(layer):
    base = layer.base_weight if layer.kernel_spec.silu else None
    return layer.grid, base, layer.spline_weight, layer.spline_scaler


def _both_routes(layer, x, grad_out, bias=None):
    """(forward, backward) of the operators by the local route, and of the torch reference
    in float64 (in float32 the dense block's sums of G + k terms round further from the
    exact values than the local route's k + 1: 4e-4 against 3e-5 of an input gradient
    of 42 at G = 20, so float32 is compared with the float64 reference)."""
    grid, base, spline, scaler = _operands(layer)
    spec = layer.kernel_spec._replace(local=True)
    needs = (True, base is not None, True, scaler is not None, bias is not None)
    local = (
        OPS.kan_linear_forward(x, grid, base, spline, scaler, bias, spec.packed()),
        OPS.kan_linear_backward(grad_out, x, grid, base, spline, scaler, spec.packed(needs)),
    )
    double = [None if t is None else t.double() for t in (x, grid, base, spline, scaler, bias)]
    x64, grid64, base64, spline64, scaler64, bias64 = double
    reference_spec = spec._replace(local=False)
    y = _kan_function.reference_kan_linear(
        x64, grid64, base64, spline64, scaler64, bias64, reference_spec
    )
    grads = _kan_function.reference_backward(
        grad_out.double(), x64, grid64, base64, spline64, scaler64, reference_spec, True, True
    )
    return local, (y, grads)


def _close(got, want, dtype, name=""):
    """float64 to 1e-11; float32 to 1e-5 of the tensor's scale (it holds sums of many terms)."""
    if dtype == torch.float64:
        torch.testing.assert_close(got, want, rtol=1e-11, atol=1e-11, msg=lambda m: f"{name}: {m}")
        return
    scale = max(1.0, want.abs().max().item()) if want.numel() else 1.0
    torch.testing.assert_close(
        got.double(), want, rtol=1e-5, atol=1e-5 * scale, msg=lambda m: f"{name}: {m}"
    )


CASES = [
    # (in, out, grid_size, order, nonuniform)
    (1, 3, 5, 3, False),
    (7, 17, 5, 3, False),
    (13, 64, 20, 3, False),
    (6, 60, 12, 3, False),  # float32 AVX-512: 60 outputs = 3 vectors (one pass) + a tail of 12
    (9, 70, 30, 3, True),
    (16, 33, 12, 1, False),
    (5, 129, 9, 1, True),
    (11, 8, 14, 2, False),
    (6, 41, 7, 2, True),
    (10, 24, 11, 4, False),
    (4, 19, 25, 4, True),
    (3, 5, 6, 5, True),
    (3, 16, 8, 7, False),
    (8, 10, 6, 0, True),
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("base", [True, False])
@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("case", CASES)
def test_local_route_equals_the_torch_reference(case, clamp, base, dtype):
    in_features, out_features, grid_size, order, nonuniform = case
    layer = _layer(in_features, out_features, grid_size, order, nonuniform=nonuniform,
                   clamp=clamp, base=base, dtype=dtype, seed=grid_size)  # fmt: skip
    generator = torch.Generator().manual_seed(order + 10 * in_features)
    x = _inputs(layer, 45, generator)
    grad_out = torch.randn(45, out_features, generator=generator, dtype=dtype)
    bias = torch.randn(out_features, generator=generator, dtype=dtype)
    (y, grads), (y_ref, grads_ref) = _both_routes(layer, x, grad_out, bias)
    _close(y, y_ref, dtype, "y")
    names = ["x", "base_weight", "spline_weight", "spline_scaler", "bias"]
    for name, got, want in zip(names, grads, grads_ref, strict=True):
        if want is None:
            assert got.numel() == 0, name
        else:
            _close(got, want, dtype, name)


@pytest.mark.parametrize("order", [1, 3])
def test_non_finite_inputs_give_what_the_dense_route_gives(order):
    layer = _layer(6, 20, 24, order, nonuniform=False, clamp=False, base=True,
                   dtype=torch.float64, seed=3)  # fmt: skip
    x = torch.rand(9, 6, dtype=torch.float64) * 1.6 - 0.8
    x[1, 2], x[4, 0], x[4, 5], x[7, 3] = float("nan"), float("inf"), float("-inf"), float("nan")
    grad_out = torch.randn(9, 20, dtype=torch.float64)
    grid, base, spline, scaler = _operands(layer)
    results = []
    for local in (False, True):
        spec = layer.kernel_spec._replace(local=local)
        results.append((
            OPS.kan_linear_forward(x, grid, base, spline, scaler, None, spec.packed()),
            *OPS.kan_linear_backward(grad_out, x, grid, base, spline, scaler,
                                     spec.packed((True, True, True, True, False)))[:4],
        ))  # fmt: skip
    for dense, local in zip(*results, strict=True):
        torch.testing.assert_close(local, dense, rtol=1e-12, atol=1e-12, equal_nan=True)
    y, grad_x = results[1][0], results[1][1]
    assert torch.isnan(y[1]).all() and torch.isnan(y[7]).all()  # a NaN input: a NaN row
    assert torch.isnan(grad_x[1, 2]) and not torch.isnan(grad_x[0]).any()
    assert torch.isnan(results[1][3][:, 2]).all()  # the NaN input's coefficient gradients


def test_empty_batch():
    layer = _layer(5, 7, 30, 3, nonuniform=False, clamp=False, base=True,
                   dtype=torch.float32, seed=0)  # fmt: skip
    assert layer.kernel_spec.local
    x = torch.empty(0, 5, requires_grad=True)
    y = layer(x)
    assert y.shape == (0, 7)
    y.sum().backward()
    assert x.grad.shape == (0, 5)
    assert layer.spline_weight.grad.abs().sum() == 0


def _scipy_layer(layer, x):
    """The layer's output from scipy's B-spline basis elements on its own knots (float64)."""
    grid = layer.grid.detach().numpy()
    k = layer.spline_order
    x_np = x.detach().numpy()
    weights = (layer.spline_weight * layer.spline_scaler[..., None]).detach().numpy()
    out = x_np / (1 + np.exp(-x_np)) @ layer.base_weight.detach().numpy().T
    for i in range(x_np.shape[1]):
        t = grid[i]
        for m in range(len(t) - k - 1):
            element = BSpline.basis_element(t[m : m + k + 2], extrapolate=False)
            values = np.nan_to_num(element(x_np[:, i]))
            out += values[:, None] * weights[:, i, m][None, :]
    return out


@pytest.mark.parametrize("grid_size", [20, 50, 100])
@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_large_grids_equal_scipy_in_float64(grid_size, order):
    layer = _layer(3, 5, grid_size, order, nonuniform=order % 2 == 0, clamp=False, base=True,
                   dtype=torch.float64, seed=grid_size + order)  # fmt: skip
    assert layer.kernel_spec.local
    # Inside the base interval: there the basis elements of scipy sum to the layer's splines.
    low, high = layer.grid_bounds()
    x = low + (high - low) * torch.rand(200, 3, dtype=torch.float64)
    with torch.no_grad():
        y = layer(x).numpy()
    np.testing.assert_allclose(y, _scipy_layer(layer, x), rtol=0, atol=1e-12)


def test_the_rule_takes_the_local_route_from_its_threshold_on(monkeypatch):
    threshold = _kernels.LOCAL_MIN_FUNCTIONS
    assert _kernels.local_route(3, threshold) and not _kernels.local_route(3, threshold - 1)
    assert not _kernels.local_route(0, 10**6)  # order 0 stays dense: one function per input
    small = KANLinear(4, 4, grid_size=threshold - 3 - 1, spline_order=3)
    large = KANLinear(4, 4, grid_size=threshold - 3, spline_order=3)
    assert not small.kernel_spec.local and large.kernel_spec.local
    assert not KANLinear(4, 4, grid_size=64, basis="rbf").kernel_spec.local
    # extend_grid moves a layer onto the local route, and the spec follows.
    small.extend_grid(2 * threshold)
    assert small.kernel_spec.local
    monkeypatch.setattr(_kernels, "LOCAL_MIN_FUNCTIONS", 10**6)
    small.extend_grid(4 * threshold)
    assert not small.kernel_spec.local


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_vector_variant_of_the_local_route(isa, dtype):
    layer = _layer(12, 75, 26, 3, nonuniform=True, clamp=False, base=True, dtype=dtype, seed=1)
    generator = torch.Generator().manual_seed(5)
    x = _inputs(layer, 70, generator)
    grad_out = torch.randn(70, 75, generator=generator, dtype=dtype)
    (y, grads), (y_ref, grads_ref) = _both_routes(layer, x, grad_out)
    _close(y, y_ref, dtype, "y")
    for got, want in zip(grads[:4], grads_ref[:4], strict=True):
        _close(got, want, dtype)


def test_threads_split_the_local_route_without_changing_it():
    layer = _layer(40, 96, 40, 3, nonuniform=False, clamp=False, base=True,
                   dtype=torch.float64, seed=2)  # fmt: skip
    x = torch.rand(300, 40, dtype=torch.float64) * 1.8 - 0.9
    grad_out = torch.randn(300, 96, dtype=torch.float64)
    threads = torch.get_num_threads()
    results = []
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            results.append(_both_routes(layer, x, grad_out)[0])
    finally:
        torch.set_num_threads(threads)
    (y1, g1), (y2, g2) = results
    torch.testing.assert_close(y1, y2, rtol=1e-13, atol=1e-13)
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)


def test_layer_gradcheck_and_double_backward_on_the_local_route():
    layer = _layer(3, 4, 21, 3, nonuniform=True, clamp=False, base=True,
                   dtype=torch.float64, seed=4)  # fmt: skip
    assert layer.kernel_spec.local
    x = (torch.rand(6, 3, dtype=torch.float64) * 1.6 - 0.8).requires_grad_()
    assert torch.autograd.gradcheck(layer, (x,))
    assert torch.autograd.gradgradcheck(layer, (x,))


def test_flop_counter_counts_the_local_products():
    from torch.utils.flop_counter import FlopCounterMode

    rows, in_features, out_features, order = 11, 4, 6, 3
    layer = KANLinear(in_features, out_features, grid_size=40, spline_order=order)
    assert layer.kernel_spec.local
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        layer(torch.rand(rows, in_features))
    width = order + 1 + 1  # k + 1 coefficient rows and the SiLU plane per input
    assert counter.get_total_flops() == 2 * rows * out_features * width * in_features


def test_compiled_local_layer_is_one_graph_and_matches_eager():
    from torch._dynamo.testing import CompileCounterWithBackend

    torch._dynamo.reset()
    layer = _layer(6, 9, 30, 3, nonuniform=False, clamp=False, base=True,
                   dtype=torch.float32, seed=6)  # fmt: skip
    assert layer.kernel_spec.local
    x = torch.rand(40, 6) * 1.8 - 0.9
    x_eager, x_compiled = x.clone().requires_grad_(), x.clone().requires_grad_()
    eager = layer(x_eager)
    eager.square().sum().backward()
    grads = [p.grad.clone() for p in layer.parameters()]
    layer.zero_grad()
    counter = CompileCounterWithBackend("aot_eager")
    compiled = torch.compile(layer, backend=counter, fullgraph=True)(x_compiled)
    compiled.square().sum().backward()
    assert counter.frame_count == 1
    torch.testing.assert_close(compiled, eager)
    torch.testing.assert_close(x_compiled.grad, x_eager.grad)
    for got, want in zip((p.grad for p in layer.parameters()), grads, strict=True):
        torch.testing.assert_close(got, want)


def test_torch_func_and_autocast_on_a_local_layer():
    # torch.func and autocast take the torch reference (as on the dense route): the same
    # values and gradients as the fused local route gives under plain autograd.
    layer = _layer(4, 3, 25, 3, nonuniform=True, clamp=False, base=True,
                   dtype=torch.float64, seed=7)  # fmt: skip
    assert layer.kernel_spec.local
    x = torch.rand(6, 4, dtype=torch.float64) * 1.6 - 0.8
    params = {name: p.detach() for name, p in layer.named_parameters()}

    def loss(p):
        return torch.func.functional_call(layer, p, (x,)).pow(2).sum()

    grads = torch.func.grad(loss)(params)
    layer.zero_grad()
    layer(x).pow(2).sum().backward()
    for name, p in layer.named_parameters():
        torch.testing.assert_close(grads[name], p.grad)
    torch.testing.assert_close(torch.func.vmap(layer)(x), layer(x))
    single = layer.float()
    xf = x.float()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = single(xf)
    assert y.dtype == torch.bfloat16
    assert (y.float() - single(xf)).abs().max() <= 2e-2 * single(xf).abs().max()


@pytest.mark.parametrize("silu", [True, False])
def test_a_spec_is_read_back_from_its_packed_options(silu):
    # The torch implementations of the operators (export's decomposition, the reference
    # backward) rebuild the spec from the options: every field must survive the round trip.
    for spec in (
        _kernels.KernelSpec(3, True, False, silu, 0, 0, True),
        _kernels.KernelSpec(1, False, True, silu, 0, 0, False),
        _kernels.KernelSpec(0, False, False, silu, 3, 8, False),
    ):
        options = spec.packed((True, False, True, False, True), write_block=True)
        assert _kernels.KernelSpec.from_options(options, silu=silu) == spec

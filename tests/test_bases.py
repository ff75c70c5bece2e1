"""KANLinear's other bases (``basis="rbf"``, ``"chebyshev"``, ``"fourier"``).

Each basis is checked against an independent numpy reference written here (float64, to
1e-12, on random inputs and non-default grid ranges), the fused C++ kernels against the
plain-torch path (forward and every gradient, float32 and float64, every row width and
vector variant), gradcheck and gradgradcheck, the grid operations (``update_grid``,
``extend_grid``: exact where the new basis contains the old one, least squares otherwise,
compared with numpy's solution), state dicts, argument errors, ``out_of_grid="clamp"``
and the interpretability functions on a non-B-spline layer.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import KAN_BACKENDS, use_kan_backend
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import chebyshev as npcheb

from graphkan import _kernels
from graphkan._kernels import KernelSpec
from graphkan.functional import bases
from graphkan.interpret import edge_scores, prune_layer
from graphkan.nn import GINKANConv, GraphKANConv, KANLinear, _kan_function

OTHER = ("rbf", "chebyshev", "fourier")
needs_kernels = pytest.mark.skipif(
    not _kernels.available(), reason=f"fused kernels unavailable: {_kernels.unavailable_reason()}"
)


# ------------------------------------------------------------ numpy references
def np_basis(
    name: str, x: np.ndarray, grid: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Values and x-derivatives ``(rows, in, n)`` of basis ``name`` at ``x`` (rows, in) on
    ``grid``, ``size`` the degree (chebyshev) or number of frequencies (fourier; rbf reads
    its centres off the grid), from the formulas of docs/bases.md with numpy's own
    functions (Chebyshev from ``numpy.polynomial``, not a recurrence)."""
    x = x[..., None]
    if name == "rbf":
        centres = grid  # (in, G)
        h = (centres[:, -1] - centres[:, 0]) / (centres.shape[1] - 1)
        u = (x - centres) / h[:, None]
        values = np.exp(-(u**2))
        return values, -2.0 * u / h[:, None] * values
    a, b = grid[:, :1], grid[:, 1:]
    z = (2.0 * x - a - b) / (b - a)
    dz = 2.0 / (b - a)
    if name == "chebyshev":
        degree = size
        t = np.tanh(z[..., 0])
        values = npcheb.chebvander(t, degree)
        eye = np.eye(degree + 1)
        slopes = np.stack(
            [npcheb.chebval(t, npcheb.chebder(eye[i])) for i in range(degree + 1)], -1
        )
        return values, slopes * ((1.0 - t**2)[..., None] * dz)
    k = np.arange(1, size + 1)
    values = np.concatenate([np.cos(k * z), np.sin(k * z)], -1)
    derivs = np.concatenate([-k * np.sin(k * z), k * np.cos(k * z)], -1) * dz
    return values, derivs


def np_bounds(name: str, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return grid[:, 0], grid[:, -1]


def np_edges(layer: KANLinear, x: torch.Tensor) -> np.ndarray:
    """Every edge's activation phi_qp(x_p), ``(rows, out, in)``, from numpy alone."""
    xs = x.detach().double().numpy()
    grid = layer.grid.detach().double().numpy()
    inner = xs
    if layer.out_of_grid == "clamp":
        low, high = np_bounds(layer.basis, grid)
        inner = np.clip(xs, low, high)
    values, _ = np_basis(layer.basis, inner, grid, layer.grid_size)
    coef = layer.spline_weight.detach().double().numpy()
    if layer.spline_scaler is not None:
        coef = coef * layer.spline_scaler.detach().double().numpy()[..., None]
    spline = np.einsum("rpi,qpi->rqp", values, coef)
    silu = xs / (1.0 + np.exp(-xs))
    base = silu[:, None, :] * layer.base_weight.detach().double().numpy()[None]
    return base + spline


def np_forward(layer: KANLinear, x: torch.Tensor) -> np.ndarray:
    out = np_edges(layer, x).sum(-1)
    if layer.bias is not None:
        out = out + layer.bias.detach().double().numpy()
    return out


def random_layer(basis: str, in_f=5, out_f=3, seed=0, **kwargs) -> KANLinear:
    torch.manual_seed(seed)
    layer = KANLinear(in_f, out_f, basis=basis, **kwargs).double()
    with torch.no_grad():
        layer.spline_weight.normal_()
        layer.base_weight.normal_()
        if layer.bias is not None:
            layer.bias.normal_()
    return layer


def inputs_around(layer: KANLinear, rows: int, seed: int, spread: float = 0.3) -> torch.Tensor:
    """Random inputs over each feature's basis range, ``spread`` beyond it on each side."""
    generator = torch.Generator().manual_seed(seed)
    low, high = (v.double() for v in layer.grid_bounds())
    width = high - low
    t = torch.rand(rows, layer.in_features, generator=generator, dtype=torch.float64)
    return (low - spread * width + (1 + 2 * spread) * width * t).to(layer.grid.dtype)


@pytest.fixture(params=KAN_BACKENDS)
def backend(request, monkeypatch):
    return use_kan_backend(request.param, monkeypatch)


# ------------------------------------------------- exact against numpy (float64)
@settings(max_examples=30, deadline=None)
@given(
    basis=st.sampled_from(OTHER),
    in_features=st.integers(1, 20),
    grid_size=st.integers(2, 9),
    low=st.floats(-3.0, 1.0),
    width=st.floats(0.2, 5.0),
    seed=st.integers(0, 2**16),
)
def test_basis_values_and_derivatives_equal_numpy(basis, in_features, grid_size, low, width, seed):
    """The torch reference (values and derivatives), the functional API and, when built,
    the fused block all give numpy's values on random inputs and grid ranges."""
    layer = KANLinear(
        in_features, 2, grid_size=grid_size, grid_range=(low, low + width), basis=basis
    )
    layer = layer.double()
    x = inputs_around(layer, 23, seed)
    want, want_slope = np_basis(basis, x.numpy(), layer.grid.numpy(), grid_size)
    got, slope = bases.other_basis_and_derivative(
        x, layer.grid, layer._basis_id, layer.num_bases, derivative=True
    )
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-12)
    scale = max(1.0, np.abs(want_slope).max())
    np.testing.assert_allclose(slope.numpy(), want_slope, rtol=0, atol=1e-12 * scale)
    functional = {
        "rbf": lambda: bases.rbf_basis(x, layer.grid),
        "chebyshev": lambda: bases.chebyshev_basis(x, layer.grid, grid_size),
        "fourier": lambda: bases.fourier_basis(x, layer.grid, grid_size),
    }[basis]()
    np.testing.assert_allclose(functional.numpy(), want, rtol=0, atol=1e-12)
    if _kernels.available():
        options = KernelSpec(
            0, True, False, basis=layer._basis_id, num_bases=layer.num_bases
        ).packed()
        block = torch.ops.graphkan.kan_features(x, layer.grid, False, options)
        planes = block.view(x.size(0), layer.num_bases, in_features).transpose(1, 2)
        np.testing.assert_allclose(planes.numpy(), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("basis", OTHER)
@pytest.mark.parametrize("out_of_grid", ["ignore", "clamp"])
def test_layer_forward_equals_numpy(backend, basis, out_of_grid):
    layer = random_layer(basis, 7, 4, grid_range=(-0.5, 2.5), out_of_grid=out_of_grid)
    x = inputs_around(layer, 41, seed=1)
    torch.testing.assert_close(layer(x), torch.from_numpy(np_forward(layer, x)), rtol=0, atol=1e-12)
    # After update_grid (rbf: unevenly spaced centres; others: the data's range).
    layer.update_grid(torch.randn(300, 7, dtype=torch.float64) * 0.8 + 1.0)
    x = inputs_around(layer, 41, seed=2)
    torch.testing.assert_close(layer(x), torch.from_numpy(np_forward(layer, x)), rtol=0, atol=1e-12)


def test_chebyshev_with_the_default_range_is_chebykan_and_fourier_is_fourierkan():
    """The peers' own definitions: ChebyKAN's cos(i arccos(tanh x)), FourierKAN's
    cos(kx) / sin(kx), FastKAN's exp(-((x - c) / h)^2) on linspace(-2, 2, 8), h = 4 / 7."""
    x = torch.linspace(-3, 3, 61, dtype=torch.float64).unsqueeze(1)
    grid = bases.make_basis_grid("chebyshev", 1, 4, dtype=torch.float64)
    theta = np.arccos(np.tanh(x.numpy()))
    want = np.cos(theta[..., None] * np.arange(5))
    np.testing.assert_allclose(bases.chebyshev_basis(x, grid, 4).numpy(), want, atol=1e-12)
    k = np.arange(1, 4)
    want = np.concatenate([np.cos(k * x.numpy()[..., None]), np.sin(k * x.numpy()[..., None])], -1)
    np.testing.assert_allclose(bases.fourier_basis(x, grid, 3).numpy(), want, atol=1e-12)
    centres = bases.make_basis_grid("rbf", 1, 8, (-2.0, 2.0), dtype=torch.float64)
    grid_np = np.linspace(-2, 2, 8)
    want = np.exp(-(((x.numpy()[..., None] - grid_np) / (4 / 7)) ** 2))
    np.testing.assert_allclose(bases.rbf_basis(x, centres).numpy(), want, atol=1e-12)


# --------------------------------------------- fused kernels == the torch path
def _tolerance(dtype: torch.dtype, basis: str, n: int) -> float:
    """Absolute tolerance of a basis value. float32 rounding of the basis argument is
    amplified by the basis' slope: n^2 for T_n (|T_n'| <= n^2 on [-1, 1]), the frequency
    for Fourier terms (the angle-addition recurrence), a small constant for Gaussians."""
    if dtype == torch.float64:
        return 1e-12
    return 2e-7 * {"rbf": 8, "chebyshev": n * n, "fourier": 4 * n}[basis]


KERNEL_CASES = [
    # (basis, in_features, grid_size)
    ("rbf", 1, 5),
    ("rbf", 7, 2),
    ("rbf", 8, 8),
    ("rbf", 17, 5),
    ("rbf", 33, 11),
    ("chebyshev", 1, 1),
    ("chebyshev", 9, 3),
    ("chebyshev", 16, 5),
    ("chebyshev", 21, 8),
    ("fourier", 1, 1),
    ("fourier", 7, 5),
    ("fourier", 8, 3),
    ("fourier", 33, 8),
]


def _awkward(grid: torch.Tensor, basis_id: int, rows: int, seed: int) -> torch.Tensor:
    """Inputs inside and outside the range, some exactly on its ends or on centres."""
    generator = torch.Generator().manual_seed(seed)
    low, high = bases.basis_range(grid, basis_id)
    width = high - low
    t = torch.rand(rows, grid.size(0), generator=generator, dtype=grid.dtype)
    x = low - 0.4 * width + 1.8 * width * t
    on = torch.rand(rows, grid.size(0), generator=generator) < 0.15
    pick = torch.randint(0, grid.size(1), (rows, grid.size(0)), generator=generator)
    x[on] = grid.gather(1, pick.t()).t()[on]
    return x


def _grid(basis: str, in_features: int, grid_size: int, dtype, seed: int) -> torch.Tensor:
    """A non-default grid: range (-0.7, 1.9), rbf centres unevenly moved."""
    grid = bases.make_basis_grid(basis, in_features, grid_size, (-0.7, 1.9), dtype=dtype)
    if basis == "rbf":
        generator = torch.Generator().manual_seed(seed)
        step = 2.6 / (grid_size - 1)
        grid = grid + 0.3 * step * torch.rand(grid.shape, generator=generator, dtype=dtype)
    return grid


def _kernel_pair(x, grid, basis_id, n, base, clamp, seed):
    spec = KernelSpec(0, True, clamp, base, basis_id, n)

    def options(write_block=False):
        return spec.packed(write_block=write_block)

    block = torch.ops.graphkan.kan_features(x, grid, base, options())
    generator = torch.Generator().manual_seed(seed)
    grad = torch.randn(block.shape, generator=generator, dtype=x.dtype)
    written = grad.clone()
    grad_x = torch.ops.graphkan.kan_features_grad_x(x, grid, written, base, options(True))
    only = torch.ops.graphkan.kan_features_grad_x(x, grid, grad.clone(), base, options())
    want_block = _kan_function.features(x, grid, spec)
    want_grad = _kan_function.features_grad_x(x, grid, grad, spec)
    return block, grad_x, written, only, want_block, want_grad


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("base", [True, False])
@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("case", KERNEL_CASES, ids=lambda c: "-".join(map(str, c)))
def test_block_and_input_gradient_match_the_torch_path(case, clamp, base, dtype):
    basis, in_features, grid_size = case
    basis_id, n = bases.basis_id(basis), bases.num_basis_functions(basis, grid_size)
    seed = hash(case) % 2**31
    grid = _grid(basis, in_features, grid_size, dtype, seed)
    x = _awkward(grid, basis_id, 37, seed)
    block, grad_x, written, only, want_block, want_grad = _kernel_pair(
        x, grid, basis_id, n, base, clamp, seed
    )
    eps = _tolerance(dtype, basis, n)
    torch.testing.assert_close(block, want_block, atol=eps, rtol=0)
    torch.testing.assert_close(written, want_block, atol=eps, rtol=0)
    scale = want_grad.abs().max().item()
    torch.testing.assert_close(grad_x, want_grad, atol=eps * scale, rtol=0)
    torch.testing.assert_close(only, want_grad, atol=eps * scale, rtol=0)


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("basis", OTHER)
def test_every_vector_variant_and_non_finite_inputs(isa, basis, dtype):
    """NaN inputs give NaN planes and gradients (as for B-splines); infinite ones give
    the basis' limit (rbf 0, chebyshev T_i(+-1)) or NaN (fourier), on both paths."""
    grid_size, in_features = 5, 21
    basis_id, n = bases.basis_id(basis), bases.num_basis_functions(basis, grid_size)
    grid = _grid(basis, in_features, grid_size, dtype, 3)
    x = _awkward(grid, basis_id, 9, 4)
    x[3, 5], x[4, 6], x[5, 20] = float("nan"), float("inf"), -float("inf")
    for clamp in (False, True):
        block, grad_x, written, only, want_block, want_grad = _kernel_pair(
            x, grid, basis_id, n, True, clamp, 5
        )
        eps = _tolerance(dtype, basis, n)
        for got, want, tol in (
            (block, want_block, eps),
            (written, want_block, eps),
            (grad_x, want_grad, eps * want_grad[torch.isfinite(want_grad)].abs().max().item()),
        ):
            assert torch.equal(torch.isnan(got), torch.isnan(want))
            torch.testing.assert_close(got.nan_to_num(), want.nan_to_num(), atol=tol, rtol=0)
        assert torch.isnan(block.view(9, n + 1, -1)[3, 1:, 5]).all() and torch.isnan(grad_x[3, 5])


def _layer_grads(layer: KANLinear, x: torch.Tensor):
    x = x.detach().clone().requires_grad_()
    out = layer(x)
    weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(7), dtype=out.dtype)
    params = [p for p in layer.parameters()]
    grads = torch.autograd.grad((out * weight).sum(), [x, *params])
    return [out, *grads]


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("basis", OTHER)
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"out_of_grid": "clamp", "spline_scaler": False},
        {"base_activation": torch.nn.GELU, "bias": False},
    ],
)
def test_layer_fused_equals_torch_path_forward_and_every_gradient(
    monkeypatch, basis, dtype, options
):
    layer = random_layer(basis, 19, 6, grid_range=(-1.2, 0.8), **options).to(dtype)
    x = inputs_around(layer, 150, seed=8)
    fused = _layer_grads(layer, x)
    monkeypatch.setattr(_kan_function, "_use_kernels", lambda x, order: False)
    plain = _layer_grads(layer, x)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    names = ["out", "x", *(name for name, _ in layer.named_parameters())]
    for name, got, want in zip(names, fused, plain, strict=True):
        scale = max(1.0, want.abs().max().item())
        torch.testing.assert_close(got, want, rtol=0, atol=tol * scale, msg=name)


# ------------------------------------------------------------------ gradcheck
@pytest.mark.parametrize("basis", OTHER)
@pytest.mark.parametrize("options", [{}, {"out_of_grid": "clamp"}])
def test_gradcheck_and_gradgradcheck_float64(backend, basis, options):
    layer = random_layer(basis, 3, 2, grid_size=4, grid_range=(-1.0, 1.5), **options)
    if basis == "rbf":  # unevenly spaced centres too
        layer.update_grid(torch.randn(200, 3, dtype=torch.float64) * 0.7)
    x = inputs_around(layer, 6, seed=9, spread=0.2).requires_grad_()
    params = list(layer.parameters())
    assert torch.autograd.gradcheck(lambda x, *p: layer(x), (x, *params))
    assert torch.autograd.gradgradcheck(lambda x, *p: layer(x), (x, *params))


# ------------------------------------------------------------------ update_grid
def _projection_np(design: np.ndarray, target: np.ndarray) -> np.ndarray:
    """numpy's least-squares fit of ``target`` by the columns of ``design``, its values."""
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    return design @ coef


def _spline_edges_np(layer: KANLinear, x: np.ndarray, grid: np.ndarray, weight: np.ndarray):
    """Per input, the spline sum_i c_qpi f_i(x_p) (scaler excluded): ``(in, rows, out)``."""
    n = weight.shape[-1]
    size = {"rbf": n, "chebyshev": n - 1, "fourier": n // 2}[layer.basis]
    values, _ = np_basis(layer.basis, x, grid, size)
    return np.einsum("rpi,qpi->prq", values, weight), values


@pytest.mark.parametrize("basis", OTHER)
def test_update_grid_moves_the_grid_to_the_data_and_refits_by_least_squares(basis):
    layer = random_layer(basis, 4, 3, grid_size=6, grid_range=(-1.0, 1.0))
    data = torch.randn(400, 4, dtype=torch.float64) * torch.tensor([0.5, 1.0, 2.0, 0.1]) + 0.4
    old_grid, old_weight = layer.grid.numpy().copy(), layer.spline_weight.detach().numpy().copy()
    margin = 0.05
    layer.update_grid(data, margin=margin)
    low, high = data.amin(0) - margin, data.amax(0) + margin
    if basis == "rbf":  # centres: quantiles mixed with a uniform grid by grid_eps
        ordered = data.sort(0).values
        quantiles = ordered[torch.linspace(0, 399, 6).round().long()].t()
        uniform = low[:, None] + (high - low)[:, None] * torch.linspace(
            0, 1, 6, dtype=torch.float64
        )
        want = layer.grid_eps * uniform + (1 - layer.grid_eps) * quantiles
    else:  # the rescaled range becomes the data's (widened) range
        want = torch.stack([low, high], 1)
    torch.testing.assert_close(layer.grid, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.stack(layer.grid_bounds(), 1), want[:, [0, -1]])
    # The coefficients are the least-squares refit of the old splines on the data.
    xs = data.numpy()
    old, _ = _spline_edges_np(layer, xs, old_grid, old_weight)
    new, design = _spline_edges_np(
        layer, xs, layer.grid.numpy(), layer.spline_weight.detach().numpy()
    )
    for p in range(4):
        want_fit = _projection_np(design[:, p], old[p])
        scale = np.abs(old[p]).max()
        np.testing.assert_allclose(new[p], want_fit, rtol=0, atol=1e-9 * scale)
        # Least squares: the residual is orthogonal to every new basis function.
        normal = design[:, p].T @ (old[p] - new[p])
        assert np.abs(normal).max() <= 1e-8 * scale * len(xs)


@pytest.mark.parametrize("basis", OTHER)
def test_update_grid_keeps_the_function_exactly_when_the_grid_does_not_change(basis):
    """Data spanning exactly the current range (rbf: grid_eps=1, first and last centre)
    leave the grid as it is: the refit then reproduces the function to rounding."""
    layer = random_layer(basis, 3, 2, grid_size=5, grid_range=(-1.0, 2.0), grid_eps=1.0)
    data = torch.rand(300, 3, dtype=torch.float64) * 3 - 1
    data[0], data[1] = -1.0, 2.0
    x = torch.rand(50, 3, dtype=torch.float64) * 3 - 1
    before, grid = layer(x), layer.grid.clone()
    layer.update_grid(data, margin=0.0)
    torch.testing.assert_close(layer.grid, grid, rtol=0, atol=1e-12)
    torch.testing.assert_close(layer(x), before, rtol=0, atol=1e-9)


def test_update_grid_of_a_constant_feature_keeps_a_positive_width():
    for basis in OTHER:
        layer = KANLinear(2, 2, basis=basis).double()
        data = torch.randn(50, 2, dtype=torch.float64)
        data[:, 1] = 3.0
        layer.update_grid(data)
        assert bool((layer.grid.diff(dim=1) > 0).all()) and torch.isfinite(layer(data)).all()


# ------------------------------------------------------------------ extend_grid
@pytest.mark.parametrize("basis", ["chebyshev", "fourier"])
def test_extend_grid_to_more_terms_is_exactly_the_same_function(backend, basis):
    layer = random_layer(basis, 4, 3, grid_size=3, grid_range=(-0.5, 1.5))
    x = inputs_around(layer, 60, seed=11, spread=1.0)  # also far outside the range
    before, grid = layer(x), layer.grid.clone()
    layer.extend_grid(7)
    assert layer.grid_size == 7 and layer.spline_weight.shape == (3, 4, layer.num_bases)
    assert layer.spline_weight.is_contiguous()
    torch.testing.assert_close(layer.grid, grid, rtol=0, atol=0)
    torch.testing.assert_close(layer(x), before, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.from_numpy(np_forward(layer, x)), before, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("basis", "old", "new"), [("rbf", 5, 9), ("rbf", 6, 4), ("chebyshev", 6, 3), ("fourier", 5, 2)]
)
def test_extend_grid_otherwise_is_the_least_squares_fit_on_the_range(basis, old, new):
    layer = random_layer(basis, 3, 2, grid_size=old, grid_range=(-1.0, 2.0))
    layer.update_grid(torch.randn(300, 3, dtype=torch.float64))
    old_grid, old_weight = layer.grid.numpy().copy(), layer.spline_weight.detach().numpy().copy()
    low, high = (v.numpy().copy() for v in layer.grid_bounds())
    layer.extend_grid(new)
    assert layer.grid_size == new and layer.num_bases == bases.num_basis_functions(basis, new)
    if basis == "rbf":  # new centres: evenly over the old first..last centre
        want = low[:, None] + (high - low)[:, None] * np.linspace(0, 1, new)
        np.testing.assert_allclose(layer.grid.numpy(), want, rtol=0, atol=1e-12)
    else:
        np.testing.assert_allclose(layer.grid.numpy(), old_grid, rtol=0, atol=0)
    # On points spread over the range, the new function is numpy's least-squares fit.
    t = np.linspace(0, 1, 8 * layer.num_bases + 1)
    xs = (low[:, None] + (high - low)[:, None] * t).T
    before, _ = _spline_edges_np(layer, xs, old_grid, old_weight)
    after, design = _spline_edges_np(
        layer, xs, layer.grid.numpy(), layer.spline_weight.detach().numpy()
    )
    for p in range(3):
        scale = np.abs(before[p]).max()
        np.testing.assert_allclose(
            after[p], _projection_np(design[:, p], before[p]), rtol=0, atol=1e-9 * scale
        )


def test_extend_grid_rejects_a_size_the_basis_cannot_take():
    with pytest.raises(ValueError, match="grid_size >= 2"):
        KANLinear(2, 2, basis="rbf").extend_grid(1)


# ---------------------------------------------------------------- state dicts
@pytest.mark.parametrize("basis", OTHER)
def test_state_dict_round_trip_records_the_basis(basis):
    layer = random_layer(basis, 4, 3, grid_size=4)
    layer.update_grid(torch.randn(100, 4, dtype=torch.float64))
    state = layer.state_dict()
    assert state["_extra_state"] == {"basis": basis}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    loaded_state = torch.load(buffer, weights_only=True)
    other = KANLinear(4, 3, grid_size=4, basis=basis).double()
    other.load_state_dict(loaded_state)
    x = torch.randn(10, 4, dtype=torch.float64)
    torch.testing.assert_close(other(x), layer(x), rtol=0, atol=0)
    # A lazy layer materialises from it.
    lazy = KANLinear(-1, 3, grid_size=4, basis=basis).double()
    lazy.load_state_dict(state)
    torch.testing.assert_close(lazy(x), layer(x), rtol=0, atol=0)


def test_a_state_dict_of_one_basis_never_loads_into_another():
    rbf = KANLinear(3, 2, grid_size=4, basis="rbf").state_dict()
    spline = KANLinear(3, 2, grid_size=4).state_dict()
    assert "_extra_state" not in spline  # B-spline state dicts keep their old format
    with pytest.raises(RuntimeError, match="basis='rbf'.*basis='chebyshev'"):
        KANLinear(3, 2, grid_size=4, basis="chebyshev").load_state_dict(rbf)
    with pytest.raises(RuntimeError, match="basis='bspline'.*basis='fourier'"):
        KANLinear(3, 2, grid_size=4, basis="fourier").load_state_dict(spline)
    with pytest.raises(RuntimeError, match="basis='rbf'.*basis='bspline'"):
        KANLinear(3, 2, grid_size=4).load_state_dict(rbf)
    bad = dict(rbf, grid=rbf["grid"].flip(1))
    with pytest.raises(RuntimeError, match="strictly increasing"):
        KANLinear(3, 2, grid_size=4, basis="rbf").load_state_dict(bad)


# ---------------------------------------------------------------- bad arguments
def test_bad_basis_name_and_grid_size_are_value_errors_naming_the_choices():
    with pytest.raises(
        ValueError,
        match=r"basis must be one of \('bspline', 'rbf', 'chebyshev', "
        r"'fourier'\), got 'spline'",
    ):
        KANLinear(3, 2, basis="spline")
    with pytest.raises(ValueError, match="basis must be one of"):
        KANLinear(3, 2, basis=None)
    with pytest.raises(ValueError, match="'rbf' needs grid_size >= 2"):
        KANLinear(3, 2, basis="rbf", grid_size=1)
    for basis in ("chebyshev", "fourier"):
        with pytest.raises(ValueError, match="grid_size must be an integer >= 1"):
            KANLinear(3, 2, basis=basis, grid_size=0)


def test_num_bases_grid_width_and_repr():
    for basis, n, width in (("rbf", 6, 6), ("chebyshev", 7, 2), ("fourier", 12, 2)):
        layer = KANLinear(3, 2, grid_size=6, basis=basis)
        assert layer.num_bases == n and layer.grid.shape == (3, width)
        assert layer.spline_weight.shape == (2, 3, n)
        assert f"basis='{basis}'" in repr(layer)
    assert "basis" not in repr(KANLinear(3, 2))


# ---------------------------------------------------------------- out_of_grid
@pytest.mark.parametrize("basis", OTHER)
def test_clamp_continues_each_basis_as_a_constant_beyond_its_range(backend, basis):
    layer = random_layer(basis, 3, 2, grid_range=(-1.0, 2.0), out_of_grid="clamp")
    x = torch.tensor([[-5.0, 3.0, 0.5], [9.0, -1.5, 2.5]], dtype=torch.float64)
    low, high = layer.grid_bounds()
    inside = torch.minimum(torch.maximum(x, low), high)

    def spline(v):
        return layer(v) - F.linear(F.silu(v), layer.base_weight, layer.bias)

    torch.testing.assert_close(spline(x), spline(inside), rtol=0, atol=1e-12)
    # Outside the range only the base branch has a slope.
    x = x.requires_grad_()
    (grad,) = torch.autograd.grad(layer(x).sum(), x)
    silu_slope = torch.func.vmap(torch.func.grad(F.silu))(x.detach().flatten()).view_as(x)
    want = silu_slope * layer.base_weight.sum(0)
    outside = (x < low) | (x > high)
    torch.testing.assert_close(grad[outside], want[outside], rtol=0, atol=1e-12)
    warn = KANLinear(3, 2, basis=basis, grid_range=(-1.0, 2.0), out_of_grid="warn").double()
    with pytest.warns(RuntimeWarning, match="5 of 6 inputs lie outside"):
        warn(x.detach())


# ---------------------------------------------------------------- interpretability
@pytest.mark.parametrize("basis", OTHER)
def test_edge_scores_and_exact_pruning_on_a_non_bspline_layer(basis):
    layer = random_layer(basis, 5, 4, seed=3)
    x = torch.rand(300, 5, dtype=torch.float64) * 2 - 1
    layer.update_grid(x)
    with torch.no_grad():
        for p in (1, 3):
            layer.base_weight[:, p] *= 1e-6
            layer.spline_weight[:, p] *= 1e-6
        layer.base_weight[2] *= 1e-6
        layer.spline_weight[2] *= 1e-6
    edges = np_edges(layer, x)
    scores = edge_scores(layer, x).detach()
    np.testing.assert_allclose(scores.numpy(), edges.std(0, ddof=1), rtol=1e-10, atol=1e-13)
    pruned, inputs, outputs = prune_layer(layer, x, 1e-2)
    assert inputs.tolist() == [0, 2, 4] and outputs.tolist() == [0, 1, 3]
    assert pruned.basis == basis and pruned.grid.shape == (3, layer.grid.size(1))
    mask = np.zeros((4, 5), dtype=bool)
    mask[np.ix_(outputs.numpy(), inputs.numpy())] = True
    want = (edges * mask).sum(-1)[:, outputs.numpy()] + layer.bias.detach().numpy()[outputs]
    np.testing.assert_allclose(pruned(x[:, inputs]).detach().numpy(), want, rtol=0, atol=1e-12)
    xs, ys = layer.activation_curves(num_points=11)
    np.testing.assert_allclose(xs[:, [0, -1]].numpy(), layer.grid[:, [0, -1]].numpy())
    np.testing.assert_allclose(ys.numpy(), np_edges(layer, xs.t()).transpose(1, 2, 0), atol=1e-12)


# ---------------------------------------------------------------- graph layers
def test_graph_layers_pass_the_basis_through(monkeypatch):
    torch.manual_seed(0)
    x = torch.randn(6, 4)
    edge_index = torch.tensor([[0, 1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 0]])
    conv = GraphKANConv(4, 3, basis="chebyshev")
    gin = GINKANConv(4, 3, basis="fourier")
    assert conv.kan.basis == "chebyshev"
    assert [m.basis for m in gin.modules() if isinstance(m, KANLinear)]
    assert all(m.basis == "fourier" for m in gin.modules() if isinstance(m, KANLinear))
    outputs = [conv(x, edge_index), gin(x, edge_index)]
    assert conv.state_dict()["kan._extra_state"] == {"basis": "chebyshev"}
    monkeypatch.setattr(_kan_function, "_use_kernels", lambda x, order: False)
    for got, module in zip(outputs, (conv, gin), strict=True):
        torch.testing.assert_close(got, module(x, edge_index), rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- benchmark
def test_kan_bases_benchmark_smoke(tmp_path):
    from benchmarks import kan_bases

    argv = ["--rows", "64", "--threads", "1", "2", "--reps", "2", "--warmup", "1"]
    argv += ["--min-sample-ms", "0.5", "--in-features", "16", "--out-features", "8"]
    payload = kan_bases.main([*argv, "--exact-rows", "16", "--out-dir", str(tmp_path)])
    results = payload["results"]
    assert [(r["basis"], r["threads"]) for r in results] == [
        (basis, t) for basis in bases.BASES for t in (1, 2)
    ]
    assert [r["width"] for r in results[::2]] == [9, 6, 7, 11]  # G = 5: n + the SiLU plane
    assert all(r["ratio"] > 0 and r["layer_ms"] > 0 for r in results)
    for r in results[::2]:
        assert r["exactness"]["y_fp32"] < 1e-5 and r["exactness"]["grad_x_fp32"] < 1e-5
    assert payload["goals"][0]["cells"] == 0  # the goal is judged at 1024 rows only
    text = (tmp_path / "kan_bases.md").read_text()
    assert "| chebyshev | 7 |" in text and "load average" in text


# ---------------------------------------------------------------- torch.compile
def test_compiled_layers_of_every_basis_equal_eager():
    """aot_eager with fullgraph=True traces the fused operators' fake (shape) functions
    and the custom autograd function of each basis: no graph break, eager's results."""
    torch._dynamo.reset()
    x = torch.rand(4, 5, 8, dtype=torch.float64) * 2 - 1
    for basis in OTHER:
        layer = random_layer(basis, 8, 3, grid_size=4)
        eager_x, compiled_x = x.clone().requires_grad_(), x.clone().requires_grad_()
        want = layer(eager_x)
        (want_grad,) = torch.autograd.grad(want.square().sum(), eager_x)
        compiled = torch.compile(layer, backend="aot_eager", fullgraph=True)
        got = compiled(compiled_x)
        (grad,) = torch.autograd.grad(got.square().sum(), compiled_x)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
        torch.testing.assert_close(grad, want_grad, rtol=0, atol=1e-12)


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fourier_kernels_equal_the_torch_path_far_outside_the_range(isa, dtype):
    # Far outside its range (|z| > 1e3 in float32, 1e6 in float64) a Fourier input gets
    # cos(k z) and sin(k z) of the rounded k z from the C library, as the torch reference
    # computes them (the recurrence gave those of the exact k z: at 1e30 the outputs were
    # 17 % apart, the gradients 3x), on every vector variant; inputs near the range in the
    # same chunk keep the recurrence.
    layer = KANLinear(3, 2, basis="fourier", grid_size=4).to(dtype)
    x = torch.tensor([[1e30, -3e12, 0.25], [7e6, 2e10, -1e20], [5e3, 0.5, -2e6]], dtype=dtype)
    spec = layer.kernel_spec._replace(silu=False)
    block = torch.ops.graphkan.kan_features(x, layer.grid, False, spec.packed())
    assert torch.isfinite(block).all()
    want = _kan_function.features(x, layer.grid, spec)
    eps = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(block, want, rtol=0, atol=eps)
    grad = torch.randn(block.shape, generator=torch.Generator().manual_seed(0), dtype=dtype)
    grad_x = torch.ops.graphkan.kan_features_grad_x(x, layer.grid, grad.clone(), False,
                                                    spec.packed())  # fmt: skip
    want_grad = _kan_function.features_grad_x(x, layer.grid, grad, spec)
    torch.testing.assert_close(grad_x, want_grad, rtol=0, atol=10 * eps)
    # the layer on its two routes, forward and input gradient
    for backward in (False, True):
        fused_x, torch_x = (x.clone().requires_grad_(backward) for _ in range(2))
        fused = layer(fused_x)
        reference = _kan_function.reference_kan_linear(
            torch_x, layer.grid, layer.base_weight, layer.spline_weight, layer.spline_scaler,
            layer.bias, layer.kernel_spec,
        )  # fmt: skip
        scale = reference.abs().max().item()
        torch.testing.assert_close(fused, reference, rtol=0, atol=10 * eps * scale)
        if backward:
            (got,) = torch.autograd.grad(fused.sum(), fused_x)
            (expected,) = torch.autograd.grad(reference.sum(), torch_x)
            scale = expected.abs().max().item()
            torch.testing.assert_close(got, expected, rtol=0, atol=10 * eps * scale)
    inf = torch.tensor([[float("inf"), 0.0, 0.0]], dtype=dtype)
    planes = torch.ops.graphkan.kan_features(inf, layer.grid, False, spec.packed()).view(8, 3)
    assert planes[:, 0].isnan().all()  # +-inf still gives NaN


@pytest.mark.parametrize("basis", OTHER)
def test_update_grid_in_float32_leaves_coefficients_float32_can_use(basis):
    # The refit is solved in float64 and stored in the layer's dtype. Directions the data
    # resolves below float32's precision are dropped: kept, a Fourier basis of 12
    # frequencies got coefficients of 6e8 whose float32 sums came out 600x off.
    torch.manual_seed(0)
    layer = KANLinear(4, 3, grid_size=12, basis=basis)
    x = torch.randn(500, 4) * 0.6
    before = layer(x).detach()
    layer.update_grid(x)
    after = layer(x).detach()
    exact = layer.double()(x.double()).detach()  # the same stored coefficients, in float64
    scale = before.abs().max()
    assert (after.double() - exact).abs().max() <= 1e-4 * scale
    assert (after - before).abs().max() <= 0.5 * scale  # still the layer's function

"""The B-spline basis against scipy, in float64 and float32, on uniform and random grids."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

from graphkan.functional import bspline_basis, bspline_basis_derivative, make_grid
from graphkan.functional.bspline import basis_and_derivative


def scipy_basis(t: np.ndarray, x: np.ndarray, k: int, nu: int = 0) -> np.ndarray:
    """Each basis element B_i (or its nu-th derivative) evaluated by scipy on its support."""
    n = len(t) - k - 1
    out = np.zeros((len(x), n))
    for i in range(n):
        c = np.zeros(n)
        c[i] = 1.0
        spline = BSpline(t, c, k, extrapolate=False)
        if nu:
            spline = spline.derivative(nu)
        out[:, i] = np.nan_to_num(spline(x))
    return out


def random_grid(rng: np.random.Generator, features: int, knots: int) -> torch.Tensor:
    steps = rng.uniform(0.05, 1.0, size=(features, knots - 1))
    start = rng.uniform(-2, 0, size=(features, 1))
    return torch.from_numpy(np.concatenate([start, start + steps.cumsum(1)], axis=1))


def evaluation_points(t: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Random points in the base interval [t_k, t_n], plus every knot inside it and its ends."""
    n = len(t) - k - 1
    inner = rng.uniform(t[k], t[n], size=400)
    return np.concatenate([inner, t[k : n + 1]])


@pytest.mark.parametrize("order", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("uniform", [True, False])
def test_basis_matches_scipy_float64(order, uniform):
    rng = np.random.default_rng(order)
    if uniform:
        grid = make_grid(3, 6, order, (-1.5, 2.0), dtype=torch.float64)
    else:
        grid = random_grid(rng, 3, 6 + 2 * order + 1)
    for p in range(3):
        t = grid[p].numpy()
        x = evaluation_points(t, order, rng)
        full = torch.zeros(len(x), 3, dtype=torch.float64)
        full[:, p] = torch.from_numpy(x)
        ours = bspline_basis(full, grid, order)[:, p].numpy()
        np.testing.assert_allclose(ours, scipy_basis(t, x, order), atol=1e-10, rtol=0)
        if order >= 1:  # the fast path used by KANLinear on uniform grids
            fast, _ = basis_and_derivative(full, grid, order, uniform=uniform)
            np.testing.assert_allclose(fast[:, p].numpy(), ours, atol=1e-12, rtol=0)


@pytest.mark.parametrize("order", [2, 3, 4])
@pytest.mark.parametrize("uniform", [True, False])
def test_derivative_matches_scipy(order, uniform):
    rng = np.random.default_rng(10 + order)
    grid = (
        make_grid(2, 5, order, dtype=torch.float64)
        if uniform
        else random_grid(rng, 2, 5 + 2 * order + 1)
    )
    t = grid[0].numpy()
    x = evaluation_points(t, order, rng)
    full = torch.from_numpy(np.stack([x, x], axis=1))
    ours = bspline_basis_derivative(full, grid, order)[:, 0].numpy()
    reference = scipy_basis(t, x, order, nu=1)
    np.testing.assert_allclose(ours, reference, atol=1e-9, rtol=0)
    _, fast = basis_and_derivative(full, grid, order, uniform=uniform, derivative=True)
    np.testing.assert_allclose(fast[:, 0].numpy(), reference, atol=1e-9, rtol=0)


def test_order_one_derivative_away_from_knots():
    grid = make_grid(1, 4, 1, dtype=torch.float64)
    t = grid[0].numpy()
    x = np.random.default_rng(0).uniform(t[1], t[-2], 300)
    ours = bspline_basis_derivative(torch.from_numpy(x)[:, None], grid, 1)[:, 0].numpy()
    np.testing.assert_allclose(ours, scipy_basis(t, x, 1, nu=1), atol=1e-10)


def test_outside_the_grid_everything_vanishes():
    grid = make_grid(1, 5, 3, dtype=torch.float64)
    x = torch.tensor(
        [[-10.0], [grid[0, 0] - 1e-9], [grid[0, -1] + 1e-9], [7.0]], dtype=torch.float64
    )
    assert bspline_basis(x, grid, 3).abs().max() == 0
    assert bspline_basis_derivative(x, grid, 3).abs().max() == 0
    for uniform in (True, False):
        dense, deriv = basis_and_derivative(x, grid, 3, uniform=uniform, derivative=True)
        assert dense.abs().max() == 0 and deriv.abs().max() == 0


def test_float32_close_to_float64():
    grid64 = make_grid(8, 5, 3, dtype=torch.float64)
    x64 = torch.rand(5000, 8, dtype=torch.float64) * 3 - 1.5
    for uniform in (True, False):
        b64, d64 = basis_and_derivative(x64, grid64, 3, uniform=uniform, derivative=True)
        b32, d32 = basis_and_derivative(
            x64.float(), grid64.float(), 3, uniform=uniform, derivative=True
        )
        assert (b32.double() - b64).abs().max() <= 1e-5 * b64.abs().max()
        assert (d32.double() - d64).abs().max() <= 1e-5 * d64.abs().max()


def test_leading_dimensions_and_shape():
    grid = make_grid(4, 5, 3)
    x = torch.rand(2, 3, 4)
    assert bspline_basis(x, grid, 3).shape == (2, 3, 4, 8)


@settings(max_examples=40, deadline=None)
@given(
    order=st.integers(0, 4),
    grid_size=st.integers(1, 8),
    seed=st.integers(0, 2**31 - 1),
)
def test_partition_of_unity_and_nonnegativity(order, grid_size, seed):
    rng = np.random.default_rng(seed)
    grid = random_grid(rng, 2, grid_size + 2 * order + 1)
    low, high = grid[:, order], grid[:, -order - 1]
    x = low + (high - low) * torch.from_numpy(rng.uniform(0, 1, size=(64, 2)))
    basis = bspline_basis(x, grid, order)
    assert basis.min() >= -1e-12
    torch.testing.assert_close(basis.sum(-1), torch.ones(64, 2, dtype=torch.float64))


def test_bad_grids_and_inputs():
    with pytest.raises(ValueError, match="grid_size"):
        make_grid(2, 0, 3)
    with pytest.raises(ValueError, match="spline_order"):
        make_grid(2, 5, -1)
    with pytest.raises(ValueError, match="low < high"):
        make_grid(2, 5, 3, (1.0, 1.0))
    grid = make_grid(2, 5, 3)
    with pytest.raises(ValueError, match="strictly increasing"):
        bspline_basis(torch.rand(3, 2), grid.flip(-1), 3)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        bspline_basis(torch.rand(3, 5), grid, 3)
    with pytest.raises(ValueError, match="at least"):
        bspline_basis(torch.rand(3, 2), grid[:, :4], 3)
    with pytest.raises(ValueError, match="non-finite"):
        bad = grid.clone()
        bad[0, 0] = float("nan")
        bspline_basis(torch.rand(3, 2), bad, 3)


def test_extend_knots_continues_the_spacing():
    from graphkan.functional import extend_knots

    grid = make_grid(3, 5, 3, (-1.0, 1.0), dtype=torch.float64)
    interior = grid[:, 3:-3]
    torch.testing.assert_close(extend_knots(interior, 3), grid)
    knots = torch.tensor([[0.0, 1.0, 3.0, 6.0]], dtype=torch.float64)
    assert extend_knots(knots, 2).tolist() == [[-2.0, -1.0, 0.0, 1.0, 3.0, 6.0, 9.0, 12.0]]
    steps = (torch.tensor([[0.5]], dtype=torch.float64), torch.tensor([[2.0]], dtype=torch.float64))
    assert extend_knots(knots, 1, *steps).tolist() == [[-0.5, 0.0, 1.0, 3.0, 6.0, 8.0]]
    assert extend_knots(knots, 0) is knots

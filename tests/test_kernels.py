"""The fused C++ kernels against the plain torch path and scipy, at every shape class.

The vectorised cubic path handles inputs in groups of 16 (AVX-512) or 8 lanes, with a
partial group at the end of each row, rows of fewer than 8 inputs go input by input, and
the general path covers other orders and non-uniform grids. Both must
give the torch implementation's block and input gradient for any row width, any grid size,
with and without the SiLU plane, clamped or not, at knots, outside the grid and for NaN/inf.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

from graphkan import _kernels
from graphkan._kernels import KernelSpec
from graphkan.functional import make_grid
from graphkan.functional.bases import _RBF_CLAMP, BASES
from graphkan.functional.bspline import is_uniform_grid
from graphkan.nn import KANLinear, _kan_function

pytestmark = pytest.mark.skipif(
    not _kernels.available(), reason=f"fused kernels unavailable: {_kernels.unavailable_reason()}"
)


def _options(order, uniform, clamp, write_block=False) -> tuple[int, ...]:
    return KernelSpec(order, uniform, clamp).packed(write_block=write_block)


def torch_features(x, grid, order, uniform, base, clamp):
    """The torch reference of the block (``_kan_function.features``)."""
    return _kan_function.features(x, grid, KernelSpec(order, uniform, clamp, base))


def torch_grad_x(x, grid, grad, order, uniform, base, clamp):
    """The torch reference of the input gradient (``_kan_function.features_grad_x``)."""
    return _kan_function.features_grad_x(x, grid, grad, KernelSpec(order, uniform, clamp, base))


def kernel_features(x, grid, order, uniform, base, clamp):
    """The C++ block pass; ``torch_features`` is the torch reference."""
    return torch.ops.graphkan.kan_features(x, grid, base, _options(order, uniform, clamp))


def kernel_grad_x(x, grid, grad, order, uniform, base, clamp, write_block=False):
    """The C++ backward pass: ``(dL/dx, the block written over grad or None)``."""
    grad = grad.contiguous()
    grad_x = torch.ops.graphkan.kan_features_grad_x(
        x, grid, grad, base, _options(order, uniform, clamp, write_block)
    )
    return grad_x, (grad if write_block else None)


def awkward_inputs(rows: int, in_features: int, grid: torch.Tensor, generator) -> torch.Tensor:
    """Random inputs inside and outside the grid, with some exactly on knots."""
    low, high = grid[:, 0], grid[:, -1]
    span = high - low
    x = low - 0.2 * span + 1.4 * span * torch.rand(rows, in_features, generator=generator)
    x = x.to(grid.dtype)
    knots = torch.randint(0, grid.size(1), (rows, in_features), generator=generator)
    on_knot = torch.rand(rows, in_features, generator=generator) < 0.15
    x[on_knot] = grid.gather(1, knots.t()).t()[on_knot]
    return x


CASES = [
    # (in_features, grid_size, order, uniform)
    (1, 5, 3, True),
    (7, 5, 3, True),
    (8, 5, 3, True),
    (9, 5, 3, True),
    (17, 3, 3, True),
    (24, 10, 3, True),
    (13, 5, 2, True),
    (3, 4, 2, True),
    (33, 10, 4, True),
    (6, 3, 4, True),
    (11, 5, 1, True),
    (10, 4, 3, False),
    (9, 6, 4, False),
    (17, 5, 1, False),
    (3, 8, 2, False),
    (21, 10, 3, False),
    (5, 40, 3, False),  # more knots than the vector path holds: the scalar scheme
    (6, 7, 0, False),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("base", [True, False])
@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("case", CASES)
def test_block_and_input_gradient_match_the_torch_path(case, clamp, base, dtype):
    in_features, grid_size, order, uniform = case
    generator = torch.Generator().manual_seed(hash(case) % 2**31)
    grid = make_grid(in_features, grid_size, order, (-1.0, 1.0), dtype=dtype)
    assert is_uniform_grid(grid)
    if not uniform:
        grid = grid + 0.05 * torch.rand(grid.shape, generator=generator, dtype=dtype)
        grid = grid.sort(dim=1).values
        assert not is_uniform_grid(grid)
    x = awkward_inputs(37, in_features, grid, generator)
    args = (x, grid, order, uniform, base, clamp)
    # Sums of products cancel: the absolute tolerance is relative to the result's scale.
    eps = 1e-12 if dtype == torch.float64 else 2e-6
    block = kernel_features(*args)
    expected_block = torch_features(*args)
    torch.testing.assert_close(block, expected_block, atol=eps, rtol=0)
    grad = torch.randn(block.shape, generator=generator, dtype=dtype)
    grad_x, written = kernel_grad_x(
        x, grid, grad.clone(), order, uniform, base, clamp, write_block=True
    )
    expected_grad_x = torch_grad_x(x, grid, grad, order, uniform, base, clamp)
    scale = expected_grad_x.abs().max().item()
    torch.testing.assert_close(grad_x, expected_grad_x, atol=eps * scale, rtol=0)
    torch.testing.assert_close(written, expected_block, atol=eps, rtol=0)
    only_grad, untouched = kernel_grad_x(x, grid, grad, order, uniform, base, clamp)
    torch.testing.assert_close(only_grad, expected_grad_x, atol=eps * scale, rtol=0)
    assert untouched is None


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(1, 5),
    in_features=st.integers(1, 33),
    grid_size=st.integers(1, 12),
    seed=st.integers(0, 2**16),
    order=st.integers(2, 4),
)
def test_uniform_fast_path_equals_scipy(rows, in_features, grid_size, seed, order):
    """float64 block of the vectorised path (orders 2-4) against scipy's B-splines, plane
    by plane."""
    generator = torch.Generator().manual_seed(seed)
    grid = make_grid(in_features, grid_size, order, (-2.0, 3.0), dtype=torch.float64)
    x = awkward_inputs(rows, in_features, grid, generator)
    block = kernel_features(x, grid, order, True, True, False)
    planes = block.view(rows, -1, in_features).numpy()
    xs = x.numpy()
    np.testing.assert_allclose(planes[:, 0], xs / (1 + np.exp(-xs)), rtol=1e-14, atol=1e-15)
    for p in range(in_features):
        t = grid[p].numpy()
        for i in range(t.size - order - 1):
            spline = BSpline.basis_element(t[i : i + order + 2], extrapolate=False)(xs[:, p])
            np.testing.assert_allclose(planes[:, 1 + i, p], np.nan_to_num(spline), atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(1, 21),
    in_features=st.integers(1, 33),
    grid_size=st.integers(1, 12),
    order=st.integers(1, 4),
    seed=st.integers(0, 2**16),
)
def test_knot_vector_path_equals_scipy(rows, in_features, grid_size, order, seed):
    """float64 block on random non-uniform grids (the knot-vector path) against scipy."""
    generator = torch.Generator().manual_seed(seed)
    grid = make_grid(in_features, grid_size, order, (-2.0, 3.0), dtype=torch.float64)
    grid = grid + 0.2 * torch.rand(grid.shape, generator=generator, dtype=torch.float64)
    grid = grid.sort(dim=1).values
    x = awkward_inputs(rows, in_features, grid, generator)
    block = kernel_features(x, grid, order, False, False, False)
    planes = block.view(rows, -1, in_features).numpy()
    xs = x.numpy()
    for p in range(in_features):
        t = grid[p].numpy()
        for i in range(t.size - order - 1):
            spline = BSpline.basis_element(t[i : i + order + 2], extrapolate=False)(xs[:, p])
            np.testing.assert_allclose(planes[:, i, p], np.nan_to_num(spline), atol=1e-12)


# (uniform, order, grid size): the uniform closed form, the knot-vector path (non-uniform
# grids, and order 1 on any grid) and the scalar scheme (more than 40 knots).
NON_FINITE_PATHS = [(True, 3, 5), (False, 3, 5), (True, 1, 5), (False, 1, 5), (False, 3, 40)]


@pytest.mark.parametrize("base", [True, False])
@pytest.mark.parametrize(("uniform", "order", "grid_size"), NON_FINITE_PATHS)
def test_non_finite_inputs_in_full_and_partial_groups(uniform, order, grid_size, base):
    # The same inputs in rows 0-2 and 9-11 (rows between them clean), each row's NaN and
    # infinities handled apart. Beyond the grid every B-spline is 0, at +-inf too, on
    # every path (the Cox-de Boor recursion used to meet inf * 0 there and give NaN).
    grid = make_grid(19, grid_size, order, (-1.0, 1.0))
    if not uniform:
        grid = grid + 0.1 * torch.rand(grid.shape, generator=torch.Generator().manual_seed(1))
        grid = grid.sort(dim=1).values
    x = torch.rand(12, 19) * 2 - 1
    for row in (0, 9):
        x[row, 2] = float("nan")  # in a full chunk of eight inputs
        x[row + 1, 17] = float("nan")  # in the partial chunk at the end of the row
        x[row + 2, 5] = float("inf")
        x[row + 2, 6] = -float("inf")
        x[row + 2, 18] = float("inf")  # partial chunk
    block = kernel_features(x, grid, order, uniform, base, False).view(12, -1, 19)
    expected = torch_features(x, grid, order, uniform, base, False).view(12, -1, 19)
    splines = block[:, 1:] if base else block
    nan = torch.isnan(x).unsqueeze(1).expand_as(block)
    torch.testing.assert_close(block[~nan], expected[~nan], equal_nan=True)  # silu(-inf) = nan
    for row in (0, 9):
        # A NaN input poisons its features on both paths (the kernels: every spline plane).
        assert torch.isnan(splines[row, :, 2]).all() and torch.isnan(splines[row + 1, :, 17]).all()
        assert torch.isnan(expected[row, :, 2]).any()
        assert torch.isnan(expected[row + 1, :, 17]).any()
        for column in (5, 6, 18):
            assert (splines[row + 2, :, column] == 0).all()  # beyond the grid, splines vanish
            assert (expected[row + 2, int(base) :, column] == 0).all()
    assert not torch.isnan(block[3:9]).any()  # the rows between are untouched
    grad = torch.randn(block.shape)
    grad_x, _ = kernel_grad_x(x, grid, grad.view(12, -1), order, uniform, base, False)
    reference = torch_grad_x(x, grid, grad.view(12, -1), order, uniform, base, False)
    finite = torch.isfinite(x)
    assert torch.isnan(grad_x[torch.isnan(x)]).all()
    assert torch.isfinite(grad_x[finite]).all()
    torch.testing.assert_close(grad_x[finite], reference[finite])
    infinite = torch.isinf(x)
    # At +-inf only the SiLU plane's term is left, NaN as torch's own silu backward gives
    # (s (1 + x (1 - s)) meets inf * 0); spline-only layers get 0.
    if base:
        assert torch.isnan(grad_x[infinite]).all() and torch.isnan(reference[infinite]).all()
    else:
        assert (grad_x[infinite] == 0).all() and (reference[infinite] == 0).all()


@pytest.mark.parametrize("order", [2, 3, 4])
@pytest.mark.parametrize("in_features", [5, 16, 21])
def test_gradcheck_on_the_fast_path(in_features, order):
    torch.manual_seed(in_features)
    layer = KANLinear(in_features, 3, grid_size=5, spline_order=order).double()
    with torch.no_grad():
        layer.spline_weight.normal_()
    x = (torch.rand(4, in_features, dtype=torch.float64) * 2.4 - 1.2).requires_grad_()
    params = (layer.base_weight, layer.spline_weight, layer.spline_scaler, layer.bias)
    assert torch.autograd.gradcheck(lambda x, *p: layer(x), (x, *params))


@pytest.mark.parametrize("order", [2, 3, 4])
def test_fast_path_float32_is_close_to_float64(order):
    torch.manual_seed(0)
    layer = KANLinear(240, 240, spline_order=order).double()
    x = torch.randn(64, 240, dtype=torch.float64) * 0.6
    exact = layer(x)
    approximate = layer.float()(x.float()).double()
    error = ((approximate - exact).abs().max() / exact.abs().max()).item()
    assert error < 1e-5


def test_workspace_is_kept_bounded_and_released():
    from graphkan.nn import release_workspace

    torch.manual_seed(0)
    layer = KANLinear(24, 5)
    x = torch.randn(300, 24, requires_grad=True)
    release_workspace()
    assert _kernels.workspace_bytes() == 0
    first = layer(x)
    first.sum().backward()
    kept = _kernels.workspace_bytes()
    block_bytes = 300 * 9 * 24 * 4  # one tile: all rows fit
    weight_bytes = 5 * 9 * 24 * 4
    assert kept == block_bytes + weight_bytes
    release_workspace()
    assert _kernels.workspace_bytes() == 0
    torch.testing.assert_close(layer(x), first, rtol=0, atol=0)


@pytest.mark.parametrize(("rows", "threads", "tile"), [(1000, 1, 50), (1000, 2, 100), (150, 2, 75)])
def test_tiles_hold_the_element_budget_per_thread(monkeypatch, rows, threads, tile):
    """The kernels' tile (seen as the kept block buffer) follows its rule: about
    TILE_ELEMENTS block values per thread, so two threads get tiles twice as tall (each
    thread's share of a tile stays the size that one thread's tile has), but beyond one
    thread's budget never more than half the block (150 rows: two tiles of 75, not one of
    150), which keeps the peak memory below the floor's."""
    from graphkan.nn import release_workspace

    monkeypatch.setattr(_kernels, "TILE_ELEMENTS", 9 * 24 * 50)  # 50 rows per thread
    monkeypatch.setattr(_kernels, "MIN_TILE_ROWS", 1)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        layer, x = KANLinear(24, 5), torch.randn(rows, 24)
        release_workspace()
        with torch.no_grad():
            layer(x)
        kept_block = _kernels.workspace_bytes() - 5 * 9 * 24 * 4  # less the packed weight
    finally:
        torch.set_num_threads(before)
        release_workspace()
    assert kept_block == tile * 9 * 24 * 4


def test_threads_do_not_share_scratch_buffers():
    """Each thread has its own buffers: concurrent calls give the serial results."""
    import threading

    torch.manual_seed(0)
    layer = KANLinear(32, 16)
    inputs = [torch.randn(400, 32) for _ in range(4)]
    with torch.no_grad():
        expected = [layer(x) for x in inputs]
    results = [None] * len(inputs)

    def work(index):
        with torch.no_grad():
            for _ in range(20):
                results[index] = layer(inputs[index])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(inputs))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for got, want in zip(results, expected, strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("in_features", [8, 21, 40])
@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("uniform", [True, False])
def test_every_vector_variant_matches_the_torch_path(isa, in_features, dtype, order, uniform):
    generator = torch.Generator().manual_seed(in_features)
    grid = make_grid(in_features, 5, order, (-1.0, 1.0), dtype=dtype)
    if not uniform:  # the knot-vector path
        grid = grid + 0.05 * torch.rand(grid.shape, generator=generator, dtype=dtype)
        grid = grid.sort(dim=1).values
    width = 5 + order + 1  # the SiLU plane and G + k bases
    x = awkward_inputs(9, in_features, grid, generator)
    x[3, 5] = float("nan")
    eps = 1e-12 if dtype == torch.float64 else 2e-6
    for clamp in (False, True):
        args = (x, grid, order, uniform, True, clamp)
        block = kernel_features(*args)
        expected = torch_features(*args)
        nan = torch.isnan(x).repeat(1, width)
        torch.testing.assert_close(block[~nan], expected[~nan], atol=eps, rtol=0)
        grad = torch.randn(block.shape, generator=generator, dtype=dtype)
        grad_x, written = kernel_grad_x(
            x, grid, grad.clone(), order, uniform, True, clamp, write_block=True
        )
        expected_grad_x = torch_grad_x(x, grid, grad, order, uniform, True, clamp)
        finite = ~torch.isnan(x)
        scale = expected_grad_x[finite].abs().max().item()
        torch.testing.assert_close(
            grad_x[finite], expected_grad_x[finite], atol=eps * scale, rtol=0
        )
        assert torch.isnan(grad_x[3, 5]) and torch.isnan(written.view(9, width, -1)[3, 1:, 5]).all()
        torch.testing.assert_close(written[~nan], expected[~nan], atol=eps, rtol=0)


@pytest.mark.parametrize("uniform", [True, False])
def test_order_0_gives_nan_at_nan_on_both_paths(uniform):
    """A NaN input makes every B-spline of order 0 and the input gradient NaN on the torch
    path as in the kernels (the torch path gave 0 for the last B-spline and a finite
    gradient)."""
    grid = make_grid(3, 4, 0, dtype=torch.float64)
    x = torch.tensor([[0.3, float("nan"), -0.2], [float("nan"), 1.0, 0.9]], dtype=torch.float64)
    for base in (False, True):
        block = kernel_features(x, grid, 0, uniform, base, False)
        expected = torch_features(x, grid, 0, uniform, base, False)
        torch.testing.assert_close(expected, block, rtol=0, atol=0, equal_nan=True)
        grad = torch.ones_like(block)
        grad_x, _ = kernel_grad_x(x, grid, grad, 0, uniform, base, False)
        expected_grad_x = torch_grad_x(x, grid, grad, 0, uniform, base, False)
        torch.testing.assert_close(expected_grad_x, grad_x, rtol=0, atol=0, equal_nan=True)
        assert torch.isnan(expected_grad_x[torch.isnan(x)]).all()


def test_the_options_are_refused_when_the_tile_rule_cannot_use_them():
    """tile_elements or min_tile_rows of 0 ended the process with SIGFPE in tile_rows;
    the operator refuses them with one line."""
    layer, x = KANLinear(4, 3), torch.randn(5, 4)
    args = (x, layer.grid, layer.base_weight, layer.spline_weight, None, None)
    for bad in ({"tile_elements": 1, "min_tile_rows": 0}, {"tile_elements": 0}):
        options = _kernels.KernelOptions(*layer.kernel_spec.packed())._replace(**bad)
        with pytest.raises(RuntimeError, match="tile_elements and min_tile_rows must be >= 1"):
            torch.ops.graphkan.kan_linear_forward(*args, list(options))


def test_every_twin_of_python_and_cpp_agrees():
    """The values Python and kan_features.cpp both hold (graphkan/_kernels/README.md lists
    them): KernelOptions is the C++ Options, field by field; the basis names by id, the
    rbf clamp and the ISA names are the library's; the highest order is read from it."""
    names = torch.ops.graphkan.option_names().split(",")
    assert names == list(_kernels.KernelOptions._fields)
    constants = _kernels.kernel_constants()
    assert constants["bases"].split("|") == list(BASES)
    assert float(constants["rbf_clamp"]) == _RBF_CLAMP
    assert constants["isa"].split("|") == [_kernels.ISA_NAMES[i] for i in range(3)]
    assert _kernels.max_order() == int(constants["max_order"])
    # CASES reach the scalar scheme beyond the knot-vector path's grids
    assert max(g + 2 * k + 1 for _, g, k, _ in CASES) > int(constants["max_vector_knots"])


def test_orders_above_the_kernels_run_on_the_torch_path():
    order = _kernels.max_order() + 1
    layer = KANLinear(3, 2, spline_order=order).double()
    x = torch.rand(4, 3, dtype=torch.float64, requires_grad=True) * 2 - 1
    expected = _kan_function.reference_kan_linear(
        x, layer.grid, layer.base_weight, layer.spline_weight, layer.spline_scaler,
        layer.bias, layer.kernel_spec,
    )  # fmt: skip
    torch.testing.assert_close(layer(x), expected, rtol=0, atol=0)
    with pytest.raises(RuntimeError, match=f"order must be in \\[0, {order - 1}\\]"):
        torch.ops.graphkan.kan_features(x.detach(), layer.grid, False, _options(order, True, False))
    with pytest.raises(RuntimeError, match="kernel options expected"):
        torch.ops.graphkan.kan_features(torch.zeros(2, 3), make_grid(3, 5, 3), False, [3, 1])


def test_optional_tensors_are_none():
    """The operators take None for an absent base weight, scaler or bias (no empty tensors
    standing in for them), and give what the torch path gives."""
    torch.manual_seed(0)
    x, grid = torch.randn(5, 4, dtype=torch.float64), make_grid(4, 5, 3, dtype=torch.float64)
    spline = torch.randn(3, 4, 8, dtype=torch.float64)
    options = _options(3, True, False)
    out = torch.ops.graphkan.kan_linear_forward(x, grid, None, spline, None, None, options)
    spec = KernelSpec(3, True, False)
    expected = _kan_function.reference_kan_linear(x, grid, None, spline, None, None, spec)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("basis", ["bspline", "fourier"])
@pytest.mark.parametrize("base_activation", [torch.nn.SiLU, torch.nn.Tanh])
def test_flop_counter_counts_the_fused_layer_as_its_floor(basis, base_activation):
    # FlopCounterMode knows only registered operators: the fused layer must count what
    # its floor, nn.Linear(width * in, out) on the feature block, counts, forward and
    # backward (input and weight gradients). SiLU's base branch is fused into the C++
    # operator; another base activation runs as its own nn.functional.linear beside it.
    from torch.utils.flop_counter import FlopCounterMode

    rows, in_features, out_features = 37, 6, 5
    layer = KANLinear(in_features, out_features, basis=basis, base_activation=base_activation)
    width = layer.num_bases + 1  # the functions of each input and its base branch
    floor = torch.nn.Linear(width * in_features, out_features)
    block = torch.randn(rows, width * in_features, requires_grad=True)
    x = (torch.rand(rows, in_features) * 2 - 1).requires_grad_()

    def count(module, leaf):
        inputs = leaf * 1  # FlopCounterMode's module tracker fails on leaves (torch 2.13)
        with FlopCounterMode(display=False) as counter:
            module(inputs).sum().backward()
        return counter.get_total_flops()

    assert count(layer, x) == count(floor, block) > 0
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        layer(x.detach())
    assert counter.get_total_flops() == 2 * rows * out_features * width * in_features


def test_a_flop_counter_entered_before_the_kernels_load_counts_them():
    # The kernels load on the first forward, inside the counter, which copied the formulas
    # it knows when it was created: a fresh process, as a user counting the FLOPs of a
    # freshly built model has. (The operators and their formulas are defined at import.)
    code = (
        "import torch\n"
        "from torch.utils.flop_counter import FlopCounterMode\n"
        "from graphkan import _kernels\n"
        "from graphkan.nn import KANLinear\n"
        "layer = KANLinear(6, 5)\n"
        "assert _kernels._origin is None  # not loaded yet\n"
        "with torch.no_grad(), FlopCounterMode(display=False) as counter:\n"
        "    layer(torch.rand(37, 6))\n"
        "assert _kernels._origin is not None\n"
        "print(counter.get_total_flops())\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr
    width = 5 + 3 + 1  # G + k B-splines and the SiLU plane
    assert int(result.stdout.split()[-1]) == 2 * 37 * 5 * width * 6


def test_the_operators_and_their_fakes_exist_before_the_kernels_load():
    # What torch.compile traces with (fake tensors) needs no compiled library: a fresh
    # process with the kernels disabled still has the operators' schemas and fake kernels.
    code = (
        "import torch\n"
        "from torch._subclasses.fake_tensor import FakeTensorMode\n"
        "from graphkan import _kernels\n"
        "assert not _kernels.available()\n"
        "with FakeTensorMode():\n"
        "    x, grid = torch.empty(7, 3), torch.empty(3, 12)\n"
        "    spline = torch.empty(4, 3, 8)\n"
        "    options = _kernels.KernelSpec(3, True, False).packed()\n"
        "    forward = torch.ops.graphkan.kan_linear_forward\n"
        "    y = forward(x, grid, None, spline, None, None, options)\n"
        "print(y.shape[0], y.shape[1])\n"
    )
    env = {**os.environ, "GRAPHKAN_DISABLE_KERNELS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[-2:] == ["7", "4"]


def test_instruction_set_names_the_variant_in_use(isa):
    # Follows set_isa (the fixture lowers it), not only what the CPU supports.
    assert _kernels.instruction_set() == _kernels.ISA_NAMES[isa]


@pytest.mark.parametrize("outs", [15, 16, 55])
@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("swapped", [0, 1])
def test_the_output_product_swapped_or_not_is_the_reference(outs, bias, swapped):
    """The layer's output product y = block @ W^T + b, computed directly or with the
    operands swapped (y^T = W @ block^T, chosen on AMD processors at widths that are not a
    multiple of 16; `set_swapped_products` forces either way): both equal the torch
    reference, on the dense route (one tile and several) and the local route's SiLU branch."""
    if not _kernels.available():
        pytest.skip(f"fused kernels unavailable: {_kernels.unavailable_reason()}")
    ops = torch.ops.graphkan
    before = ops.set_swapped_products(swapped)
    try:
        torch.manual_seed(outs)
        for grid_size, rows in ((5, 37), (5, 5000), (30, 37)):  # dense x2, then local
            layer = KANLinear(9, outs, grid_size=grid_size, bias=bias).double()
            if bias:
                with torch.no_grad():
                    layer.bias.normal_()  # zero at initialisation
            x = torch.rand(rows, 9, dtype=torch.float64) * 2 - 1
            spec = layer.kernel_spec
            base = layer.base_weight if spec.silu else None
            args = (x, layer.grid, base, layer.spline_weight, layer.spline_scaler,
                    layer.bias if bias else None)  # fmt: skip
            got = ops.kan_linear_forward(*args, spec.packed())
            want = _kan_function.reference_kan_linear(*args, spec._replace(local=False))
            torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
            assert got.is_contiguous()
    finally:
        ops.set_swapped_products(before)

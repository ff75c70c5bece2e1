"""``graphkan::pattern_product``: SpectralModulation's dense product over P's non-zeros.

The kernel against a float64 numpy product on every vector variant and row width (full
4-vector groups, single vectors, the scalar tail), its NaN reach (only the rows that the
matrix links a value to), its refusals; and the dense method's two routes (the kernel and
torch.matmul with its no-mixing check) against each other, with gradients of first and
second order in float64.
"""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from graphkan import _kernels
from graphkan.nn import SpectralModulation
from graphkan.nn import spectral_modulation as sm

pytestmark = pytest.mark.skipif(
    not _kernels.available(), reason=f"fused kernels unavailable: {_kernels.unavailable_reason()}"
)


def random_sparse(n: int, fill: float, dtype: torch.dtype, generator) -> torch.Tensor:
    values = torch.randn(n, n, generator=generator, dtype=torch.float64)
    keep = torch.rand(n, n, generator=generator) < fill
    return torch.where(keep, values, 0.0).to(dtype)


def csr(matrix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The kernel's operands, built independently of the layer's helper: by rows in Python."""
    start, column, value = [0], [], []
    for i in range(matrix.size(0)):
        for j in range(matrix.size(1)):
            if matrix[i, j] != 0:
                column.append(j)
                value.append(matrix[i, j].item())
        start.append(len(column))
    return (
        torch.tensor(start, dtype=torch.long),
        torch.tensor(column, dtype=torch.long),
        torch.tensor(value, dtype=matrix.dtype),
    )


def reference(matrix: torch.Tensor, x: torch.Tensor) -> np.ndarray:
    return np.einsum("ij,...jf->...if", matrix.double().numpy(), x.double().numpy())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("features", [1, 7, 16, 37, 64, 240])
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_the_kernel_is_the_product_on_every_vector_variant(isa, features, batch, dtype):
    generator = torch.Generator().manual_seed(features)
    matrix = random_sparse(11, 0.3, dtype, generator)
    x = torch.randn(*batch, 11, features, generator=generator, dtype=dtype)
    out = torch.ops.graphkan.pattern_product(*csr(matrix), x)
    assert out.shape == x.shape and out.dtype == dtype
    tolerance = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(out.numpy(), reference(matrix, x), rtol=tolerance, atol=tolerance)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 30),
    features=st.integers(1, 80),
    batch=st.integers(1, 4),
    fill=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_the_kernel_is_the_product_for_any_matrix(n, features, batch, fill, seed):
    generator = torch.Generator().manual_seed(seed)
    matrix = random_sparse(n, fill, torch.float64, generator)
    x = torch.randn(batch, n, features, generator=generator, dtype=torch.float64)
    out = torch.ops.graphkan.pattern_product(*csr(matrix), x)
    np.testing.assert_allclose(out.numpy(), reference(matrix, x), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_a_non_finite_value_reaches_only_the_rows_the_matrix_links_it_to(isa, bad):
    generator = torch.Generator().manual_seed(3)
    matrix = random_sparse(9, 0.3, torch.float32, generator)
    matrix[:, 4] = 0.0
    matrix[[0, 5], 4] = 0.7  # column 4 reaches rows 0 and 5 only
    x = torch.randn(2, 9, 70, generator=generator)
    x[1, 4, 33] = bad
    out = torch.ops.graphkan.pattern_product(*csr(matrix), x)
    reached = ~torch.isfinite(out)
    expected = torch.zeros_like(reached)
    expected[1, [0, 5], 33] = True
    assert torch.equal(reached, expected)


def test_a_strided_x_is_read_as_its_values():
    generator = torch.Generator().manual_seed(5)
    matrix = random_sparse(6, 0.4, torch.float64, generator)
    base = torch.randn(6, 4, 9, generator=generator, dtype=torch.float64)
    x = base.transpose(0, 1)[:, :, ::2]  # [4, 6, 5], no unit stride anywhere
    assert not x.is_contiguous()
    out = torch.ops.graphkan.pattern_product(*csr(matrix), x)
    np.testing.assert_allclose(out.numpy(), reference(matrix, x), rtol=1e-12, atol=1e-12)


def test_empty_shapes():
    matrix = torch.eye(3)
    for x in (torch.randn(3, 0), torch.randn(0, 3, 5)):
        assert torch.ops.graphkan.pattern_product(*csr(matrix), x).shape == x.shape
    empty = (torch.zeros(1, dtype=torch.long), torch.zeros(0, dtype=torch.long), torch.zeros(0))
    assert torch.ops.graphkan.pattern_product(*empty, torch.randn(2, 0, 4)).shape == (2, 0, 4)


def test_the_kernel_refuses_what_it_cannot_read():
    start, column, value = csr(torch.eye(3))
    x = torch.randn(3, 4)
    product = torch.ops.graphkan.pattern_product
    cases = [
        ((start, torch.tensor([0, 1, 3]), value, x), r"column 3 out of \[0, 3\)"),
        ((start, torch.tensor([0, -1, 2]), value, x), r"column -1 out of"),
        ((torch.tensor([0, 2, 1, 3]), column, value, x), "must not decrease"),
        ((torch.tensor([0, 1, 2, 4]), column, value, x), "run from 0 to 3"),
        ((start, column, value.double(), x), "one dtype"),
        ((start, column, value, torch.randn(4, 4)), r"x must be \[\.\.\., 3, F\]"),
        ((start.int(), column, value, x), "start must be an int64 vector"),
        ((start, column, value.half(), x.half()), "float32 or float64"),
        ((start, column[:2], value, x), "one length"),
    ]
    for args, message in cases:
        with pytest.raises(RuntimeError, match=message):
            product(*args)


def test_two_threads_give_the_one_thread_result():
    generator = torch.Generator().manual_seed(0)
    matrix = random_sparse(16, 0.3, torch.float32, generator)
    x = torch.randn(256, 16, 48, generator=generator)
    operands = csr(matrix)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = torch.ops.graphkan.pattern_product(*operands, x)
        torch.set_num_threads(2)
        two = torch.ops.graphkan.pattern_product(*operands, x)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one, two)


# ------------------------------------------------------------------ the layer's routes
def chain(n: int) -> torch.Tensor:
    src = torch.arange(n - 1)
    return torch.stack([torch.cat([src, src + 1]), torch.cat([src + 1, src])])


def test_the_layer_builds_the_operands_of_its_own_matrix():
    module = SpectralModulation(s=0.3, method="dense")
    x = torch.randn(16, 4)
    dense, _, pattern = module._operator(x, chain(16), None, None)[1]
    assert pattern is not None
    for got, expected in zip(pattern.forward, csr(dense), strict=True):
        assert torch.equal(got, expected)
    for got, expected in zip(pattern.transposed, csr(dense.mT.contiguous()), strict=True):
        assert torch.equal(got, expected)


def test_the_route_follows_the_fill_threshold(monkeypatch):
    x = torch.randn(16, 4)
    fill = (SpectralModulation(s=0.3).propagation_matrix(x, chain(16)) != 0).float().mean()
    for threshold, taken in ((fill.item(), True), (fill.item() * 0.99, False)):
        monkeypatch.setattr(sm, "PATTERN_MAX_FILL", threshold)
        pattern = SpectralModulation(s=0.3, method="dense")._operator(x, chain(16), None, None)
        assert (pattern[1][2] is not None) == taken
    half = SpectralModulation(s=0.3, method="dense")._operator(x.half(), chain(16), None, None)
    assert half[1][2] is None  # no half-precision kernel: torch.matmul


@pytest.mark.parametrize("learnable", [False, True])
def test_both_routes_give_the_same_values_and_gradients(learnable, monkeypatch):
    edge_index = chain(16)
    x = torch.randn(5, 16, 24)
    weight = torch.rand(edge_index.size(1)) + 0.5
    grad = torch.randn(5, 16, 24)
    results = {}
    for name, threshold in (("pattern", 1.0), ("matmul", -1.0)):
        monkeypatch.setattr(sm, "PATTERN_MAX_FILL", threshold)
        leaf = x.clone().requires_grad_()
        w = weight.clone().requires_grad_(learnable)
        out = SpectralModulation(s=0.3, method="dense")(leaf, edge_index, w)
        out.backward(grad)
        results[name] = (out, leaf.grad, w.grad)
    for got, expected in zip(results["pattern"], results["matmul"], strict=True):
        if expected is None:
            assert got is None
        else:
            torch.testing.assert_close(got, expected)


@pytest.mark.parametrize("learnable", [False, True])
def test_gradients_of_both_orders_on_both_routes(learnable, dense_route):
    edge_index = chain(9)
    module = SpectralModulation(s=0.3, method="dense").double()
    x = torch.randn(2, 9, 3, dtype=torch.float64, requires_grad=True)
    weight = torch.rand(edge_index.size(1), dtype=torch.float64) + 0.5
    weight.requires_grad_(learnable)
    assert (module._operator(x.detach(), edge_index, None, None)[1][2] is not None) == (
        dense_route == "pattern"
    )
    inputs = (x, weight) if learnable else (x,)

    def function(x, *w):
        return module(x, edge_index, w[0] if w else weight)

    assert torch.autograd.gradcheck(function, inputs)
    assert torch.autograd.gradgradcheck(function, inputs)

"""KANLinear's forward and backward as one autograd function over a feature block.

Per input the layer's features are ``[b(x), B_0(x), ..., B_{n-1}(x)]`` (the base slot
only when the base activation is SiLU and is fused here) and the layer is one matrix
product of that block with the weights, the same product as ``nn.Linear(9 * in, out)``
at grid 5, order 3. Forward builds the block, multiplies and frees it: only ``x`` is
saved. Backward rebuilds the block for the weight gradient, frees it, and maps the
feature gradient back to ``x`` through the basis derivative. The block comes from the
fused C++ kernels when they are built (:mod:`graphkan._kernels`), else from torch ops.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from graphkan import _kernels
from graphkan.functional.bspline import basis_and_derivative


def _use_kernels(x: Tensor, order: int) -> bool:
    return x.device.type == "cpu" and order <= 7 and _kernels.available()


def _clamped(x: Tensor, grid: Tensor, order: int) -> Tensor:
    return torch.minimum(torch.maximum(x, grid[:, order]), grid[:, -order - 1])


def _silu_grad(x: Tensor) -> Tensor:
    sigmoid = torch.sigmoid(x)
    return sigmoid * (1 + x * (1 - sigmoid))


def features(x: Tensor, grid: Tensor, order: int, uniform: bool, base: bool, clamp: bool) -> Tensor:
    """The feature block of ``x`` (rows, in) as ``(rows, in * (n + base))``."""
    if _use_kernels(x, order):
        base_values = F.silu(x) if base else x.new_empty(0)  # vectorised by torch
        return _kernels.kan_features(x, grid, base_values, order, uniform, clamp)
    spline_in = _clamped(x, grid, order) if clamp else x
    basis, _ = basis_and_derivative(spline_in, grid, order, uniform=uniform)
    if base:
        basis = torch.cat([F.silu(x).unsqueeze(-1), basis], dim=-1)
    return basis.reshape(x.size(0), x.size(1) * basis.size(-1))


def features_grad_x(
    x: Tensor, grid: Tensor, grad: Tensor, order: int, uniform: bool, base: bool, clamp: bool
) -> Tensor:
    """``dL/dx`` from ``dL/dfeatures`` (rows, in * (n + base))."""
    if _use_kernels(x, order):
        base_grad = _silu_grad(x) if base else x.new_empty(0)
        return _kernels.kan_features_grad_x(x, grid, grad, base_grad, order, uniform, clamp)
    rows, in_features = x.shape
    grad = grad.view(rows, in_features, -1)
    spline_in = _clamped(x, grid, order) if clamp else x
    _, deriv = basis_and_derivative(
        spline_in, grid, order, uniform=uniform, values=False, derivative=True
    )
    if clamp:  # the clamp's derivative is 0 outside the grid range
        deriv = deriv * (spline_in == x).unsqueeze(-1)
    if not base:
        return torch.linalg.vecdot(grad, deriv)
    return grad[..., 0] * _silu_grad(x) + torch.linalg.vecdot(grad[..., 1:], deriv)


class KANFunction(torch.autograd.Function):
    """``y = features(x) @ weight.T`` for ``x`` (rows, in), ``weight`` (out, in*width)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        x: Tensor,
        grid: Tensor,
        weight: Tensor,
        order: int,
        uniform: bool,
        base: bool,
        clamp: bool,
    ) -> Tensor:
        block = features(x, grid, order, uniform, base, clamp)
        ctx.save_for_backward(x, grid, weight)
        ctx.options = (order, uniform, base, clamp)
        return block @ weight.t()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:
        x, grid, weight = ctx.saved_tensors
        need_x, _, need_weight = ctx.needs_input_grad[:3]
        grad_x = grad_weight = None
        if need_weight:
            block = features(x, grid, *ctx.options)
            grad_weight = grad_out.t() @ block
            del block  # free it before the next (rows, in * width) product: lower peak
        if need_x:
            grad_block = grad_out @ weight
            grad_x = features_grad_x(x, grid, grad_block, *ctx.options)
        return grad_x, None, grad_weight, None, None, None, None


def kan_linear(
    x: Tensor, grid: Tensor, weight: Tensor, order: int, uniform: bool, base: bool, clamp: bool
) -> Tensor:
    """Apply :class:`KANFunction` (see there for the shapes)."""
    return KANFunction.apply(x, grid, weight, order, uniform, base, clamp)

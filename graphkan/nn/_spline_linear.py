"""The spline branch of :class:`~graphkan.nn.KANLinear` as one fused autograd function.

Forward builds the dense basis without recording the de Boor scheme, multiplies it by
the (scaled) coefficients and lets it go: only ``x`` is saved. Backward recomputes the
basis and its derivative from ``x``; that is a few element-wise passes, where keeping
the recursion's intermediates for autograd would cost about ten times the basis itself.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from graphkan.functional.bspline import basis_and_derivative


class SplineLinearFunction(torch.autograd.Function):
    """``y = B(x) @ weight.T`` with ``B`` the dense B-spline basis of ``x``."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: Tensor, grid: Tensor, weight: Tensor, order: int, uniform: bool
    ) -> Tensor:
        basis, _ = basis_and_derivative(x, grid, order, uniform=uniform)
        ctx.save_for_backward(x, grid, weight)
        ctx.order, ctx.uniform = order, uniform
        return basis.reshape(x.size(0), weight.size(1)) @ weight.t()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:
        x, grid, weight = ctx.saved_tensors
        rows, in_features = x.shape
        need_x, _, need_weight, _, _ = ctx.needs_input_grad
        basis, deriv = basis_and_derivative(
            x, grid, ctx.order, uniform=ctx.uniform, values=need_weight, derivative=need_x
        )
        grad_weight = grad_x = None
        if basis is not None:
            grad_weight = grad_out.t() @ basis.reshape(rows, weight.size(1))
            del basis  # free it before the next (rows, in * n) product: lower peak memory
        if deriv is not None:
            grad_basis = (grad_out @ weight).view(rows, in_features, weight.size(1) // in_features)
            grad_x = torch.linalg.vecdot(grad_basis, deriv)
        return grad_x, None, grad_weight, None, None


def spline_linear(x: Tensor, grid: Tensor, weight: Tensor, order: int, uniform: bool) -> Tensor:
    """Apply :class:`SplineLinearFunction` (``x``: (rows, in); ``weight``: (out, in*n))."""
    return SplineLinearFunction.apply(x, grid, weight, order, uniform)

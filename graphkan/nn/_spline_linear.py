"""The spline branch of :class:`~graphkan.nn.KANLinear` as one fused autograd function.

Forward builds the dense basis without recording the de Boor recursion, multiplies it
by the (scaled) coefficients and lets it go: only ``x`` is saved. Backward recomputes
the local basis and its derivative from ``x``, which costs a few element-wise passes
over ``(rows, in_features, k + 1)`` values instead of keeping ``(rows, in, G + k)``
tensors for every level of the recursion alive between forward and backward.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from graphkan.functional.bspline import local_basis, scatter_dense


class SplineLinearFunction(torch.autograd.Function):
    """``y = B(x) @ weight.T`` with ``B`` the dense B-spline basis of ``x``."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: Tensor, padded_grid: Tensor, weight: Tensor, order: int
    ) -> Tensor:
        num_bases = weight.size(1) // x.size(1)
        first, values, _, inside = local_basis(x, padded_grid, order)
        basis = scatter_dense(first, values, inside, num_bases).reshape(x.size(0), -1)
        ctx.save_for_backward(x, padded_grid, weight)
        ctx.order = order
        return basis @ weight.t()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, None, Tensor | None, None]:
        x, padded_grid, weight = ctx.saved_tensors
        order: int = ctx.order
        rows, in_features = x.shape
        num_bases = weight.size(1) // in_features
        need_x, _, need_weight, _ = ctx.needs_input_grad
        first, values, deriv, inside = local_basis(x, padded_grid, order, derivative=need_x)

        grad_weight = None
        if need_weight:
            basis = scatter_dense(first, values, inside, num_bases).reshape(rows, -1)
            grad_weight = grad_out.t() @ basis

        grad_x = None
        if need_x:
            assert deriv is not None
            grad_basis = (grad_out @ weight).reshape(rows, in_features, num_bases)
            index = first.unsqueeze(-1) + torch.arange(order + 1, device=x.device)
            valid = (index >= 0) & (index < num_bases) & inside.unsqueeze(-1)
            picked = grad_basis.gather(-1, index.clamp(0, num_bases - 1))
            zero = torch.zeros((), dtype=x.dtype, device=x.device)
            grad_x = torch.where(valid, picked * deriv, zero).sum(-1)
        return grad_x, None, grad_weight, None


def spline_linear(x: Tensor, padded_grid: Tensor, weight: Tensor, order: int) -> Tensor:
    """Apply :class:`SplineLinearFunction` (``x``: (rows, in); ``weight``: (out, in*n))."""
    return SplineLinearFunction.apply(x, padded_grid, weight, order)

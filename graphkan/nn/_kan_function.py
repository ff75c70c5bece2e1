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


def _packed_weight(
    base_weight: Tensor | None, spline_weight: Tensor, spline_scaler: Tensor | None
) -> Tensor:
    """``[w_b | w_s c]`` as ``(out, in * width)``, the layout of the feature block."""
    weight = spline_weight if spline_scaler is None else spline_weight * spline_scaler[..., None]
    if base_weight is not None:
        weight = torch.cat([base_weight.unsqueeze(-1), weight], dim=-1)
    return weight.reshape(spline_weight.size(0), -1)


class KANFunction(torch.autograd.Function):
    """``y = features(x) @ W.T`` with ``W = [w_b | w_s c]`` packed from the parameters.

    The packed weight is rebuilt in backward instead of being kept, and the gradients of
    the three parameters are unpacked here: autograd would otherwise keep the packed copy
    (and its scaler product) alive between forward and backward.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        x: Tensor,
        grid: Tensor,
        base_weight: Tensor | None,
        spline_weight: Tensor,
        spline_scaler: Tensor | None,
        order: int,
        uniform: bool,
        clamp: bool,
    ) -> Tensor:
        base = base_weight is not None
        block = features(x, grid, order, uniform, base, clamp)
        weight = _packed_weight(base_weight, spline_weight, spline_scaler)
        ctx.save_for_backward(x, grid, base_weight, spline_weight, spline_scaler)
        ctx.options = (order, uniform, base, clamp)
        return block @ weight.t()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:
        x, grid, base_weight, spline_weight, spline_scaler = ctx.saved_tensors
        need_x, _, need_base, need_spline, need_scaler = ctx.needs_input_grad[:5]
        grad_x = grad_base = grad_spline = grad_scaler = None
        # Input gradient first, weight gradient second: each (rows, in * width) temporary
        # is freed before the next one exists, which keeps the peak at one of them.
        if need_x:
            weight = _packed_weight(base_weight, spline_weight, spline_scaler)
            grad_block = grad_out @ weight
            del weight
            grad_x = features_grad_x(x, grid, grad_block, *ctx.options)
            del grad_block
        if need_base or need_spline or need_scaler:
            block = features(x, grid, *ctx.options)
            grad_weight = (grad_out.t() @ block).view(*spline_weight.shape[:2], -1)
            del block
            if base_weight is not None:
                grad_base = grad_weight[..., 0] if need_base else None
                grad_weight = grad_weight[..., 1:]
            if spline_scaler is None:
                grad_spline = grad_weight
            else:
                if need_spline:
                    grad_spline = grad_weight * spline_scaler[..., None]
                if need_scaler:
                    grad_scaler = torch.linalg.vecdot(grad_weight, spline_weight)
        return grad_x, None, grad_base, grad_spline, grad_scaler, None, None, None


def kan_linear(
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    order: int,
    uniform: bool,
    clamp: bool,
) -> Tensor:
    """Apply :class:`KANFunction`: ``x`` (rows, in) -> (rows, out); ``base_weight`` is
    given only when the base activation (SiLU) is fused into the feature block."""
    return KANFunction.apply(
        x, grid, base_weight, spline_weight, spline_scaler, order, uniform, clamp
    )

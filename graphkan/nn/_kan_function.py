"""KANLinear's forward and backward as one autograd function over a feature block.

Per input the layer's features are ``[b(x), B_0(x), ..., B_{n-1}(x)]`` (the base slot
only when the base activation is SiLU and is fused here) and the layer is one matrix
product of that block with the weights, the same product as ``nn.Linear(9 * in, out)``
at grid 5, order 3. Forward builds the block, multiplies and frees it: only ``x`` is
saved. Backward maps the block's gradient back to ``x`` through the basis derivative and
rebuilds the block over that gradient for the weight gradient.

Every function here takes the layer's one :class:`~graphkan._kernels.KernelSpec` (order,
grid kind, clamp, base branch, basis, functions per input) whole. Two routes compute the
same values:

- **the fused C++ operators** (``graphkan::kan_linear_forward`` / ``kan_linear_backward``,
  :mod:`graphkan._kernels`) on CPU float32 / float64 when they are built: the production
  route, which builds the block in tiles of rows through a kept buffer;
- **the torch reference** (:func:`features`, :func:`features_grad_x` and
  :func:`reference_kan_linear`): the specification the kernels are tested against, and
  the route of every other device, of half precision, of ``torch.func``, autocast and
  ``backward(create_graph=True)``. It builds the block whole: on a GPU one tensor is one
  graph of a few large operations instead of thousands of small launches, and on a CPU
  it runs only where the kernels cannot.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from graphkan import _kernels
from graphkan._kernels import KernelOptions, KernelSpec
from graphkan.functional.bases import BSPLINE, basis_range, other_basis_and_derivative
from graphkan.functional.bspline import basis_and_derivative


def _use_kernels(x: Tensor, spec: KernelSpec) -> bool:
    return _kernels.computes_for(x) and spec.order <= _kernels.max_order()


def _clamped(x: Tensor, grid: Tensor, spec: KernelSpec) -> Tensor:
    low, high = basis_range(grid, spec.basis, spec.order)
    return torch.minimum(torch.maximum(x, low), high)


def _silu_grad(x: Tensor) -> Tensor:
    sigmoid = torch.sigmoid(x)
    return sigmoid * (1 + x * (1 - sigmoid))


def _basis(
    x: Tensor, grid: Tensor, spec: KernelSpec, values: bool, derivative: bool
) -> tuple[Tensor | None, Tensor | None]:
    """The dense basis and / or its derivative ``(rows, in, n)`` of the spec's family."""
    if spec.basis == BSPLINE:
        return basis_and_derivative(
            x, grid, spec.order, uniform=spec.uniform, values=values, derivative=derivative
        )
    return other_basis_and_derivative(
        x, grid, spec.basis, spec.num_bases, values=values, derivative=derivative
    )


def features(x: Tensor, grid: Tensor, spec: KernelSpec) -> Tensor:
    """The planar feature block of ``x`` (rows, in) as ``(rows, width * in)``: plane 0 is
    ``silu(x)`` when ``spec.silu``, the next ``n`` planes are ``B_0(x), ..., B_{n-1}(x)``
    (or the functions of another basis, ``spec.basis`` of
    :data:`graphkan.functional.bases.BASES`)."""
    spline_in = _clamped(x, grid, spec) if spec.clamp else x
    basis, _ = _basis(spline_in, grid, spec, values=True, derivative=False)
    planes = basis.transpose(1, 2)  # (rows, n, in)
    if spec.silu:
        planes = torch.cat([F.silu(x).unsqueeze(1), planes], dim=1)
    return planes.reshape(x.size(0), planes.size(1) * x.size(1))


def features_grad_x(x: Tensor, grid: Tensor, grad: Tensor, spec: KernelSpec) -> Tensor:
    """``dL/dx`` from ``dL/dblock`` (rows, width * in)."""
    rows, in_features = x.shape
    # The width spelled out: view(rows, -1, in) cannot infer it for an empty batch.
    planes = grad.view(rows, grad.size(1) // in_features, in_features)
    spline_in = _clamped(x, grid, spec) if spec.clamp else x
    _, deriv = _basis(spline_in, grid, spec, values=False, derivative=True)
    if spec.clamp:  # the clamp's derivative is 0 outside the grid range
        deriv = deriv * (spline_in == x).unsqueeze(-1)
    deriv = deriv.transpose(1, 2)  # (rows, n, in), the block's layout
    if spec.silu:
        return planes[:, 0] * _silu_grad(x) + (planes[:, 1:] * deriv).sum(1)
    return (planes * deriv).sum(1)


def _packed_weight(
    base_weight: Tensor | None, spline_weight: Tensor, spline_scaler: Tensor | None
) -> Tensor:
    """``[w_b | w_s c]`` in the planar layout of the block, as ``(out, width * in)``."""
    splines = spline_weight if spline_scaler is None else spline_weight * spline_scaler[..., None]
    planes = splines.transpose(1, 2)  # (out, n, in)
    if base_weight is not None:
        planes = torch.cat([base_weight.unsqueeze(1), planes], dim=1)
    return planes.reshape(spline_weight.size(0), -1)


def _unpacked_grad(
    grad_weight: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
) -> tuple[Tensor | None, Tensor, Tensor | None]:
    """The gradients of ``(w_b, w_s, c)`` from that of ``[w_b | w_s c]`` (out, width * in)."""
    has_base = base_weight is not None
    out_features, in_features, _ = spline_weight.shape
    grad_weight = grad_weight.view(out_features, -1, in_features)
    grad_base = grad_weight[:, 0] if has_base else None
    grad_splines = grad_weight[:, int(has_base) :].transpose(1, 2)  # (out, in, n), strided
    if spline_scaler is None:
        return grad_base, grad_splines.contiguous(), None
    grad_spline = torch.mul(grad_splines, spline_scaler.unsqueeze(-1))
    return grad_base, grad_spline, torch.linalg.vecdot(grad_splines, spline_weight)


def _linear(block: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    if bias is None:
        return torch.mm(block, weight.t())
    return torch.addmm(bias, block, weight.t())


def reference_kan_linear(
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    bias: Tensor | None,
    spec: KernelSpec,
) -> Tensor:
    """:class:`KANFunction`'s forward as plain torch operations, differentiated by autograd
    itself: the layer's specification, and what torch.func transforms (vmap, grad,
    jacrev, jvp, ...) and autocast run. It holds the whole block and the basis
    intermediates for backward, so it costs more memory than the custom function."""
    weight = _packed_weight(base_weight, spline_weight, spline_scaler)
    return _linear(features(x, grid, spec), weight, bias)


def reference_backward(
    grad_out: Tensor,
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    spec: KernelSpec,
    need_x: bool = True,
    need_weight: bool = True,
) -> tuple[Tensor | None, Tensor | None, Tensor | None, Tensor | None, Tensor]:
    """The gradients ``(x, w_b, w_s, c, bias)`` of :func:`reference_kan_linear` in closed
    form, as torch operations: recorded by autograd under ``backward(create_graph=True)``
    (second order is exact: the basis derivative is itself a polynomial in ``x``), and the
    first-order backward of the torch route. ``kan_linear_backward`` computes the same.
    ``None`` for the input gradient without ``need_x``, for the weights' without
    ``need_weight``."""
    grad_x = grad_base = grad_spline = grad_scaler = None
    if need_x:
        weight = _packed_weight(base_weight, spline_weight, spline_scaler)
        grad_x = features_grad_x(x, grid, grad_out @ weight, spec)
        del weight  # freed before the block of the weight gradient exists
    if need_weight:
        grad_weight = grad_out.t() @ features(x, grid, spec)
        grad_base, grad_spline, grad_scaler = _unpacked_grad(
            grad_weight, base_weight, spline_weight, spline_scaler
        )
    return grad_x, grad_base, grad_spline, grad_scaler, grad_out.sum(0)


def _reference_backward_operator(
    grad_out: Tensor,
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    options: list[int],
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """``graphkan::kan_linear_backward_reference``: :func:`reference_backward` for the
    C++ autograd of ``kan_linear_forward`` under ``backward(create_graph=True)``, the spec
    read back from the operators' options (an empty tensor for each gradient not asked
    for, as ``kan_linear_backward`` returns)."""
    o = KernelOptions(*options)
    spec = KernelSpec.from_options(options, silu=base_weight is not None)
    grads = reference_backward(
        grad_out, x, grid, base_weight, spline_weight, spline_scaler, spec, bool(o.need_x),
        bool(o.need_base or o.need_spline or o.need_scaler),
    )  # fmt: skip
    empty = x.new_empty(0)
    return tuple(empty if grad is None else grad for grad in grads)  # type: ignore[return-value]


_kernels._LIBRARY.impl(
    "kan_linear_backward_reference", _reference_backward_operator, "CompositeImplicitAutograd"
)


class KANFunction(torch.autograd.Function):
    """``y = features(x) @ W.T + bias`` with ``W = [w_b | w_s c]`` packed from the
    parameters, saving only the inputs: the block is rebuilt in backward, by the kernels
    (``kan_linear_backward``) or by :func:`reference_backward`.

    The packed weight is rebuilt in backward instead of being kept, and the gradients of
    the parameters are unpacked here: autograd would otherwise keep the packed copy (and
    its scaler product) alive between forward and backward.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        x: Tensor,
        grid: Tensor,
        base_weight: Tensor | None,
        spline_weight: Tensor,
        spline_scaler: Tensor | None,
        bias: Tensor | None,
        spec: KernelSpec,
    ) -> Tensor:
        ctx.save_for_backward(x, grid, base_weight, spline_weight, spline_scaler)
        ctx.spec = spec
        ctx.use_kernels = _use_kernels(x, spec)
        tensors = (x, grid, base_weight, spline_weight, spline_scaler, bias)
        if ctx.use_kernels:
            return torch.ops.graphkan.kan_linear_forward(*tensors, spec.packed())
        return reference_kan_linear(*tensors, spec)

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:
        x, grid, base_weight, spline_weight, spline_scaler = ctx.saved_tensors
        need_x, _, need_base, need_spline, need_scaler, need_bias = ctx.needs_input_grad[:6]
        wanted = (need_x, need_base, need_spline, need_scaler, need_bias)
        # backward(create_graph=True), e.g. a gradient penalty, needs gradients that are
        # themselves differentiable: torch operations that autograd records (the kernels
        # are first order only).
        if ctx.use_kernels and not torch.is_grad_enabled():
            grads = torch.ops.graphkan.kan_linear_backward(
                grad_out, x, grid, base_weight, spline_weight, spline_scaler,
                ctx.spec.packed(wanted),
            )  # fmt: skip
        else:
            grads = reference_backward(
                grad_out, x, grid, base_weight, spline_weight, spline_scaler, ctx.spec,
                need_x, need_base or need_spline or need_scaler,
            )  # fmt: skip
        grad_x, grad_base, grad_spline, grad_scaler, grad_bias = (
            grad if need else None for grad, need in zip(grads, wanted, strict=True)
        )
        return (grad_x, None, grad_base, grad_spline, grad_scaler, grad_bias, None)


def kan_linear(
    x: Tensor,
    grid: Tensor,
    base_weight: Tensor | None,
    spline_weight: Tensor,
    spline_scaler: Tensor | None,
    bias: Tensor | None,
    spec: KernelSpec,
) -> Tensor:
    """Apply :class:`KANFunction`: ``x`` (rows, in) -> (rows, out); ``base_weight`` is
    given only when the base activation (SiLU) is fused into the feature block
    (``spec.silu``).

    Under a torch.func transform the plain-torch forward runs instead, which every
    transform can trace; in eager code with the kernels built, their forward operator,
    whose autograd is the C++ twin of :class:`KANFunction` (the same saved tensors and
    routes); everything else (compiled code, other devices, half precision, no kernels)
    goes through :class:`KANFunction`."""
    tensors = (x, grid, base_weight, spline_weight, spline_scaler, bias)
    if torch._C._are_functorch_transforms_active():
        return reference_kan_linear(*tensors, spec)
    if torch.compiler.is_exporting() or torch.jit.is_tracing():
        # An exported (or traced) forward: the fused operator (graphkan.export decomposes it
        # for ONNX), else the untiled torch path, whose graph holds for any number of rows.
        if _use_kernels(x, spec):
            return torch.ops.graphkan.kan_linear_forward(*tensors, spec.packed())
        return reference_kan_linear(*tensors, spec)
    if not torch.compiler.is_compiling() and _use_kernels(x, spec):
        # Eager code on the kernels calls the operator itself: its autograd is C++
        # (KANLinearFunction in kan_features.cpp), which records the node when there is a
        # graph to record and nothing when there is none (no_grad, inference_mode). The
        # Python Function cost a small layer more than its maths (a 128 x 16 -> 16 call:
        # 100 us in the operators, about 200 us more through apply and its Python
        # backward). Compiled code keeps KANFunction, which dynamo traces whole.
        return torch.ops.graphkan.kan_linear_forward(*tensors, spec.packed())
    return KANFunction.apply(*tensors, spec)

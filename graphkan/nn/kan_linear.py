from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import Parameter
from torch.nn.parameter import UninitializedParameter

from graphkan import _kernels
from graphkan._deploy import refuse_torchscript
from graphkan._kernels import KernelSpec
from graphkan.functional import bases as _bases
from graphkan.functional.bspline import (
    bspline_basis,
    extend_knots,
    grid_problem,
    is_uniform_grid,
    make_grid,
)
from graphkan.nn._kan_function import kan_linear, reference_kan_linear
from graphkan.nn._lazy import UninitializedGrid

_OUT_OF_GRID = ("warn_once", "ignore", "warn", "clamp")

# The functions behind KANLinear's interpretation methods (edge_scores, prune,
# fit_symbolic, symbolic_formula, plot_edges), by method name. graphkan.interpret depends
# on this module and fills this table when it is imported (graphkan/__init__.py imports
# it); this module never imports it: the dependency runs one way, interpret -> nn.
INTERPRETATION: dict[str, Callable[..., Any]] = {}


def _interpretation(name: str) -> Callable[..., Any]:
    try:
        return INTERPRETATION[name]
    except KeyError:
        raise RuntimeError(
            f"KANLinear.{name} is provided by graphkan.interpret: import graphkan.interpret"
        ) from None


class KANLinear(torch.nn.Module):
    r"""The B-spline Kolmogorov--Arnold layer from the `"KAN: Kolmogorov-Arnold
    Networks" <https://arxiv.org/abs/2404.19756>`_ paper.

    Every input :math:`p` and output :math:`q` are joined by a learnable function

    .. math::
        \phi_{q,p}(x) = w^{b}_{q,p}\, b(x)
            + w^{s}_{q,p} \sum_{i=0}^{G+k-1} c_{q,p,i} B_i(x),
        \qquad
        y_q = \sum_{p} \phi_{q,p}(x_p) + \beta_q,

    with :math:`b` the base activation (SiLU by default), :math:`B_i` the
    :math:`G + k` B-splines of order :math:`k` on the feature's knot grid, :math:`c`
    the spline coefficients and :math:`w^{s}` a per-edge spline scaler. With the SiLU
    base, the forward pass is one matrix product of the feature block
    :math:`[b(x), B_0(x), \dots, B_{G+k-1}(x)]` with :math:`[W_b \mid w^s c]`, the same
    product as ``nn.Linear((G + k + 1) * in, out)``; other base activations add a second,
    small product. The basis comes from an exact local Cox--de Boor scheme (fused C++
    kernels, built on first use, or torch operations, see :mod:`graphkan._kernels`) and
    is rebuilt in the backward pass, so only :math:`x` is kept for it. On the CPU the
    block is built in tiles of rows through a per-thread scratch buffer that the next
    call reuses (see :func:`graphkan.nn.release_workspace`). Fine B-spline grids
    (:math:`G + k \ge` ``graphkan._kernels.LOCAL_MIN_FUNCTIONS``, 18) take the kernels'
    local route instead: only the :math:`k + 1` splines that are non-zero at each input
    are multiplied, so the cost grows far slower than :math:`G` (about 3x the
    :math:`G = 5` step at :math:`G = 100` on one thread, where the block costs 15x; see
    :func:`graphkan._kernels.local_route` and ``docs/benchmarks.md``).

    Parameters (the layout of efficient-kan and its descendants): ``base_weight``
    :math:`(out, in)`, ``spline_weight`` :math:`c` :math:`(out, in, G + k)`,
    ``spline_scaler`` :math:`w^s` :math:`(out, in)` and ``bias`` :math:`(out,)`; buffer
    ``grid`` :math:`(in, G + 2k + 1)`. With the scaler this is
    :math:`in \cdot out \cdot (G + k + 2) + out` parameters.

    Other bases (``basis="rbf"``, ``"chebyshev"``, ``"fourier"``) replace the
    :math:`B_i` by :attr:`num_bases` other functions :math:`f_i` in the same formula:
    Gaussians :math:`\exp(-((x - c_i)/h)^2)` on ``grid_size`` centres,
    :math:`T_0..T_G` of :math:`\tanh z` or :math:`\cos kz, \sin kz` (:math:`k = 1..G`),
    with :math:`z = (2x - a - b)/(b - a)` rescaling the range :math:`[a, b]`. ``grid`` then
    holds the centres, shape :math:`(in, G)`, or the range, :math:`(in, 2)`;
    ``spline_weight`` is :math:`(out, in, n)`. The "Bases" page of the docs gives each
    one's ``grid_size``, range, :meth:`update_grid` and :meth:`extend_grid`.

    Initialisation: ``base_weight`` and ``spline_scaler`` are uniform in
    :math:`\pm\,\text{scale}/\sqrt{in}` (``scale_base``, ``scale_spline``; the bound
    ``nn.Linear`` uses, scaled), ``spline_weight`` uniform in :math:`\pm` ``scale_noise``
    (times ``scale_spline / sqrt(in)`` when there is no scaler), ``bias`` zero. A larger
    scale always means larger weights. At init the layer is close to
    ``Linear(in, out)`` applied to :math:`b(x)`, with a small spline perturbation.

    Inputs outside the grid: every B-spline vanishes beyond the extended grid and the
    partition of unity :math:`\sum_i B_i = 1` holds only inside ``grid_range``, so far
    outside it only the base branch remains. ``out_of_grid`` chooses what happens:
    ``"warn_once"`` (the default: the layer's first call checks its inputs and, if some lie
    outside, gives one :class:`RuntimeWarning` naming how many, their share and the fixes;
    later calls cost nothing), ``"warn"`` (the same check on every call; costs a host
    sync), ``"ignore"`` (the plain KAN, silent) or ``"clamp"`` (the spline sees its input
    clamped to ``grid_range``, so each spline is continued as a constant). Use
    :meth:`update_grid` to move the grid to the data instead. Non-finite inputs are
    never hidden: a NaN or infinite input makes its output row NaN/inf (through the base
    branch; the B-splines themselves are 0 at :math:`\pm\infty` and NaN at NaN, on every
    grid and code path).

    Mixed precision: under :func:`torch.autocast` (CPU or CUDA) the layer behaves like
    ``nn.Linear``: its matrix product runs in the autocast dtype (float16 or bfloat16) and
    so does its output, while the B-spline basis is always evaluated in float32 (knot
    arithmetic in 16 bits would move the basis by up to 1e-2). Parameters stay in their
    own dtype and receive float32 gradients. Inputs of any floating dtype are accepted
    there (a float64 input is not autocast, as for every torch operation). This route is
    plain torch operations differentiated by autograd, not the fused kernels.

    Higher order and transforms: ``backward(create_graph=True)`` gives exact, differentiable
    gradients (a gradient penalty works; second order is exact), and the layer works
    under :mod:`torch.func` (``vmap``, ``grad``, ``jacrev``, ``jvp``, ``functional_call``),
    which trace the same plain-torch route. Only first-order backward uses the kernels.

    Lazy initialisation: ``in_features=-1`` defers the input size to the first call (as
    PyG's :class:`~torch_geometric.nn.dense.Linear`), which creates the grid and the
    parameters and calls :meth:`reset_parameters`; loading a state dict into a lazy
    layer materialises it from the stored shapes. Build the optimiser after that.

    Args:
        in_features (int): Size of each input sample, or ``-1`` to infer it from the
            first input.
        out_features (int): Size of each output sample.
        grid_size (int, optional): Number of grid intervals :math:`G` (default: ``5``).
        spline_order (int, optional): Order :math:`k` of the B-splines (default: ``3``).
        grid_range (tuple[float, float], optional): Range covered by the initial grid
            (default: ``(-1.0, 1.0)``).
        base_activation (type or callable, optional): The base function :math:`b`, a
            module class (instantiated without arguments) or a callable
            (default: :class:`torch.nn.SiLU`).
        bias (bool, optional): Learn an additive bias (default: ``True``).
        scale_noise (float, optional): Amplitude of the initial spline coefficients
            (default: ``0.1``).
        scale_base (float, optional): Scale of the initial base weights
            (default: ``1.0``).
        scale_spline (float, optional): Scale of the initial spline scaler
            (default: ``1.0``).
        spline_scaler (bool, optional): Learn the per-edge scaler :math:`w^s`
            (default: ``True``).
        grid_eps (float, optional): In :meth:`update_grid`, the weight of the uniform
            grid mixed with the data quantiles; ``1`` gives a uniform grid
            (default: ``0.02``).
        out_of_grid (str, optional): ``"warn_once"``, ``"warn"``, ``"ignore"`` or
            ``"clamp"``, see above (default: ``"warn_once"``).
        device (torch.device, optional): Device of the parameters and the grid.
        dtype (torch.dtype, optional): Floating dtype of the parameters and the grid.
        basis (str, optional): The family of functions on each edge: ``"bspline"`` (the
            above), ``"rbf"`` (FastKAN's Gaussians on ``grid_size`` centres),
            ``"chebyshev"`` (ChebyKAN's :math:`T_0..T_G` of :math:`\tanh`), or
            ``"fourier"`` (FourierKAN's :math:`\cos kx, \sin kx`, :math:`k = 1..G`); see
            the "Bases" page of the docs for each one's grid, ``grid_size`` and
            ``update_grid`` (default: ``"bspline"``). ``spline_order`` is used by
            B-splines only.

    Shapes:
        - **input:** :math:`(*, in)`
        - **output:** :math:`(*, out)`
    """

    __prepare_scriptable__ = refuse_torchscript  # one sentence: use torch.export

    def __init__(
        self,
        in_features: int,
        out_features: int,
        grid_size: int = 5,
        spline_order: int = 3,
        grid_range: tuple[float, float] = (-1.0, 1.0),
        base_activation: type[torch.nn.Module] | Callable[[Tensor], Tensor] = torch.nn.SiLU,
        bias: bool = True,
        scale_noise: float = 0.1,
        scale_base: float = 1.0,
        scale_spline: float = 1.0,
        spline_scaler: bool = True,
        grid_eps: float = 0.02,
        out_of_grid: str = "warn_once",
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        basis: str = "bspline",
    ) -> None:
        super().__init__()
        self._basis_id = _bases.basis_id(basis)  # ValueError naming the choices
        self.basis = basis
        if not _is_int(in_features) or not (in_features >= 1 or in_features == -1):
            raise ValueError(
                f"in_features must be a positive integer (or -1 for lazy), got {in_features!r}"
            )
        if not _is_int(out_features) or out_features < 1:
            raise ValueError(f"out_features must be a positive integer, got {out_features!r}")
        if not _is_int(grid_size) or grid_size < 1:
            raise ValueError(f"grid_size must be an integer >= 1, got {grid_size!r}")
        if not _is_int(spline_order) or spline_order < 0:
            raise ValueError(f"spline_order must be an integer >= 0, got {spline_order!r}")
        if dtype is not None and not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating-point dtype, got {dtype}")
        low, high = (float(v) for v in grid_range)
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(
                f"grid_range must be finite (low, high) with low < high, got {grid_range!r}"
            )
        if out_of_grid not in _OUT_OF_GRID:
            raise ValueError(f"out_of_grid must be one of {_OUT_OF_GRID}, got {out_of_grid!r}")
        if not 0.0 <= grid_eps <= 1.0:
            raise ValueError(f"grid_eps must lie in [0, 1], got {grid_eps!r}")
        _bases._check_size(basis, grid_size)
        self.in_features = in_features
        self.out_features = out_features
        self.grid_size = grid_size
        self.spline_order = spline_order
        self.grid_range = (low, high)
        self.scale_noise = scale_noise
        self.scale_base = scale_base
        self.scale_spline = scale_spline
        self.grid_eps = grid_eps
        self.out_of_grid = out_of_grid
        self._grid_checked = False  # out_of_grid="warn_once": the first call checks
        if isinstance(base_activation, type):
            base_activation = base_activation()
        self.base_activation = base_activation

        factory = {"device": device, "dtype": dtype}
        lazy = in_features == -1  # shapes come with the first input or a state dict

        def parameter(*shape: int) -> Parameter:
            if lazy:
                return UninitializedParameter(**factory)
            return Parameter(torch.empty(*shape, **factory))

        if lazy:
            self.register_buffer("grid", UninitializedGrid(**factory))
        else:
            self.register_buffer("grid", self._initial_grid(in_features, **factory))
        self.base_weight = parameter(out_features, in_features)
        self.spline_weight = parameter(out_features, in_features, self.num_bases)
        if spline_scaler:
            self.spline_scaler = parameter(out_features, in_features)
        else:
            self.register_parameter("spline_scaler", None)
        if bias:
            self.bias = Parameter(torch.empty(out_features, **factory))
        else:
            self.register_parameter("bias", None)
        # The kernel spec (see kernel_spec) and what it was built from: set by
        # reset_parameters, _replace, loading and _apply, checked at every eager call.
        self._spec: KernelSpec | None = None
        self._spec_source: tuple | None = None
        if not self.is_lazy:
            self.reset_parameters()

    @property
    def is_lazy(self) -> bool:
        """Whether the input size is still unknown (``in_features=-1`` before the first call)."""
        return isinstance(self.spline_weight, UninitializedParameter)

    def _materialize(self, in_features: int) -> None:
        """Give a lazy layer its input size: create the grid and parameters, initialise."""
        # Parameters made inside torch.inference_mode() would be inference tensors, which
        # a later training step could not update: create normal tensors in any mode.
        with torch.inference_mode(False), torch.no_grad():
            self.in_features = in_features
            shape = (self.out_features, in_features)
            self.base_weight.materialize(shape)
            self.spline_weight.materialize((*shape, self.num_bases))
            if self.spline_scaler is not None:
                self.spline_scaler.materialize(shape)
            self.grid.materialize((in_features, self._grid_width()))
            self.reset_parameters()

    @property
    def num_bases(self) -> int:
        """Number of functions per input: :math:`G + k` B-splines, :math:`G` Gaussians,
        :math:`G + 1` Chebyshev polynomials or :math:`2G` Fourier terms."""
        return _bases.num_basis_functions(self.basis, self.grid_size, self.spline_order)

    def _grid_width(self) -> int:
        return _bases.grid_width(self.basis, self.grid_size, self.spline_order)

    def _initial_grid(self, in_features: int, dtype=None, device=None) -> Tensor:
        if self._basis_id == _bases.BSPLINE:
            return make_grid(
                in_features,
                self.grid_size,
                self.spline_order,
                self.grid_range,
                dtype=dtype,
                device=device,
            )
        return _bases.make_basis_grid(
            self.basis, in_features, self.grid_size, self.grid_range, dtype=dtype, device=device
        )

    @property
    def kernel_spec(self) -> KernelSpec:
        """What the forward and backward compute, as one immutable
        :class:`~graphkan._kernels.KernelSpec` (order, uniform or knot grid, clamp, fused
        SiLU branch, basis, functions per input), handed whole to the operators.

        Built once and kept; rebuilt when what it depends on changes: the grid (a new
        tensor from :meth:`update_grid`, :meth:`extend_grid`, loading or a dtype / device
        move, or an in-place edit of ``layer.grid``, seen by its version counter: an edited
        grid that is no longer uniform leaves the uniform route), ``out_of_grid`` and
        ``base_activation``. Compiled graphs and ``torch.func`` transforms use the spec as
        it stands (compile guards on it; a transform cannot test grid values)."""
        source = self._spec_source
        if (
            source is None
            or torch.compiler.is_compiling()
            or torch._C._are_functorch_transforms_active()
        ):
            return self._spec  # type: ignore[return-value]  # None only while lazy
        grid = self.grid
        if (
            source[0] is not grid
            or source[1] != _version(grid)
            or source[2] != self.out_of_grid
            or source[3] is not self.base_activation
        ):
            self._set_spec()
        return self._spec  # type: ignore[return-value]

    def _set_spec(self, uniform: bool | None = None) -> None:
        """Build the kernel spec from the layer as it is; ``uniform`` when the caller knows
        the grid's kind (a grid just made uniform), else it is measured."""
        grid = self.grid
        if uniform is None:
            uniform = self._grid_is_uniform()
        bspline = self._basis_id == _bases.BSPLINE
        self._spec = KernelSpec(
            order=self.spline_order if bspline else 0,  # the order matters to B-splines only
            uniform=uniform,
            clamp=self.out_of_grid == "clamp",
            # SiLU is fused into the feature block: one product with [w_b | w_s c]; another
            # base activation is a separate linear branch beside a spline-only product.
            silu=isinstance(self.base_activation, torch.nn.SiLU),
            basis=self._basis_id,
            num_bases=self.num_bases,
            # G + k B-splines per input: the local route from the measured threshold on
            local=bspline
            and _kernels.local_route(self.spline_order, grid.size(1) - self.spline_order - 1),
        )
        self._spec_source = (grid, _version(grid), self.out_of_grid, self.base_activation)

    def grid_bounds(self, grid: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Per input, the range the basis covers (``out_of_grid`` clamps to it, and
        :meth:`activation_curves` samples it): for B-splines ``[t_k, t_{m-k-1}]``, for
        rbf the first and last centre, for chebyshev / fourier the rescaled range."""
        grid = self.grid if grid is None else grid
        return _bases.basis_range(grid, self._basis_id, self.spline_order)

    def basis_values(
        self, x: Tensor, grid: Tensor | None = None, num_bases: int | None = None
    ) -> Tensor:
        """The basis of every input, ``(rows, in, num_bases)`` for ``x`` of shape
        ``(rows, in)``, on ``grid`` (default: the layer's), without autograd."""
        grid = self.grid if grid is None else grid
        if self._basis_id == _bases.BSPLINE:
            return bspline_basis(x, grid, self.spline_order, check=False)
        if num_bases is None:
            num_bases = grid.size(1) if self._basis_id == _bases.RBF else self.num_bases
        with torch.no_grad():
            dense, _ = _bases.other_basis_and_derivative(
                x.detach(), grid, self._basis_id, num_bases
            )
        return dense

    def reset_parameters(self) -> None:
        r"""Re-initialise all parameters and reset the grid to ``grid_range``."""
        if self.is_lazy:
            return  # initialised when the input size is known
        with torch.no_grad():
            self.grid.copy_(
                self._initial_grid(self.in_features, dtype=self.grid.dtype, device=self.grid.device)
            )
        self._set_spec(uniform=True)
        bound = 1.0 / math.sqrt(self.in_features)
        torch.nn.init.uniform_(self.base_weight, -self.scale_base * bound, self.scale_base * bound)
        if self.spline_scaler is not None:
            torch.nn.init.uniform_(
                self.spline_scaler, -self.scale_spline * bound, self.scale_spline * bound
            )
            noise = self.scale_noise
        else:
            noise = self.scale_noise * self.scale_spline * bound
        torch.nn.init.uniform_(self.spline_weight, -noise, noise)
        if self.bias is not None:
            torch.nn.init.zeros_(self.bias)

    def scaled_spline_weight(self) -> Tensor:
        r"""The effective coefficients :math:`w^s_{q,p} c_{q,p,i}`, shape ``(out, in, G+k)``."""
        if self.spline_scaler is None:
            return self.spline_weight
        return self.spline_weight * self.spline_scaler.unsqueeze(-1)

    def _check_input(self, x: Tensor, autocast: bool = False) -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"KANLinear expects a torch.Tensor, got {type(x).__name__}")
        if x.dim() < 1 or x.size(-1) != self.in_features:
            # A lazy layer (in_features == -1 until now) takes its size from this input.
            if self.is_lazy and x.dim() >= 1 and x.size(-1) >= 1:
                self._materialize(x.size(-1))
            else:
                raise ValueError(
                    f"KANLinear expects inputs of shape (..., {self.in_features}), "
                    f"got {tuple(x.shape)}"
                )
        if not x.is_floating_point():
            raise TypeError(f"KANLinear expects a floating-point input, got {x.dtype}")
        if x.device != self.spline_weight.device:
            raise ValueError(
                f"KANLinear's parameters are on {self.spline_weight.device} but the input is "
                f"on {x.device}: move one to the other (e.g. layer.to(x.device))"
            )
        if not autocast and x.dtype != self.spline_weight.dtype:
            raise TypeError(
                f"KANLinear has {self.spline_weight.dtype} parameters but got a {x.dtype} "
                "input: convert one to the other (e.g. layer.to(x.dtype))"
            )

    def forward(self, x: Tensor) -> Tensor:
        """Apply the layer.

        Args:
            x (torch.Tensor): Inputs of shape ``(..., in_features)``.
        """
        autocast = _autocast_dtype(x) is not None
        self._check_input(x, autocast=autocast)
        shape = x.shape
        if x.dim() != 2:
            x = x.reshape(-1, self.in_features)
        grid, function = self.grid, kan_linear
        if autocast:
            # The basis in float32 (at least), through the plain-torch route: its products
            # (addmm, mm) are on autocast's lower-precision list, so they run in the
            # autocast dtype while the elementwise basis arithmetic stays in float32.
            dtype = torch.promote_types(self.spline_weight.dtype, torch.float32)
            x, grid, function = x.to(dtype), grid.to(dtype), reference_kan_linear
        elif (
            self.out_of_grid == "warn"
            or (self.out_of_grid == "warn_once" and not self._grid_checked)
        ) and not torch.compiler.is_compiling():
            self._warn_out_of_grid(x)
        spec = self.kernel_spec
        fused = spec.silu
        out = function(
            x,
            grid,
            self.base_weight if fused else None,
            self.spline_weight,
            self.spline_scaler,
            self.bias if fused else None,
            spec,
        )
        if not fused:
            out = F.linear(self.base_activation(x), self.base_weight, self.bias) + out
        return out if len(shape) == 2 else out.reshape(*shape[:-1], self.out_features)

    def _warn_out_of_grid(self, x: Tensor) -> None:
        self._grid_checked = True
        if x.device.type == "meta":
            return  # no values to compare
        low, high = self.grid_bounds()
        outside = int(((x < low) | (x > high)).sum())
        if outside:
            # Outside the range B-splines lose their partition of unity; the other bases
            # decay (rbf), saturate (chebyshev) or repeat (fourier).
            what = (
                "the splines no longer sum to one"
                if self.basis == "bspline"
                else f"the {self.basis} functions are used beyond their range"
            )
            once = self.out_of_grid == "warn_once"
            warnings.warn(
                f"KANLinear({self.in_features}, {self.out_features}): {outside} of "
                f"{x.numel()} inputs lie outside the grid range "
                f"({100 * outside / x.numel():.0f} %){' in its first call' if once else ''}; "
                f"there {what}. Normalise the features (a LayerNorm or tanh before the "
                "layer), widen grid_range, or call update_grid on representative inputs; "
                "out_of_grid='clamp' continues the splines as constants"
                + (", 'ignore' silences this one-time check" if once else ""),
                RuntimeWarning,
                stacklevel=3,
            )

    # ------------------------------------------------------------------ grids
    def _spline_values(self, x: Tensor, grid: Tensor, coefficients: Tensor) -> Tensor:
        """Per-edge spline values ``sum_i c[o,p,i] B_i(x[r,p])`` as ``(in, rows, out)``."""
        basis = self.basis_values(x, grid)  # (rows, in, n)
        return torch.einsum("rpi,opi->pro", basis, coefficients)

    def _refit(self, points: Tensor, new_grid: Tensor, num_bases: int | None = None) -> Tensor:
        """Least-squares coefficients on ``new_grid`` reproducing the splines at ``points``."""
        old = self._spline_values(points, self.grid.double(), self.spline_weight.double())
        basis = self.basis_values(points, new_grid, num_bases)
        design = basis.permute(1, 0, 2)  # (in, rows, n)
        # Solved in float64, stored in the layer's dtype: directions the data pins down
        # less precisely than that dtype resolves are dropped (see _min_norm_lstsq).
        precision = torch.finfo(self.spline_weight.dtype).eps
        return _min_norm_lstsq(design, old, precision).permute(2, 0, 1)  # (out, in, n)

    @torch.no_grad()
    def update_grid(self, x: Tensor, margin: float = 0.01) -> None:
        r"""Move the grid to the data, keeping the layer's function on that data.

        The interior knots become a mix of the data's quantiles (weight
        :math:`1 - \epsilon`) and a uniform grid over the data's range widened by
        ``margin`` (weight :math:`\epsilon` = ``grid_eps``); the spline coefficients are
        then refitted by least squares to the old spline values on ``x``, the spline
        scaler and base branch are untouched. Knot spans never have zero width, even
        for a feature that is constant in ``x``.

        When the new grid can represent the old splines on the data (always for
        polynomial pieces of degree :math:`\le k`, e.g. after training into smooth
        curves, or for a refinement of the old knots) the function on ``x`` is kept to
        rounding. Otherwise no spline on :math:`G` new intervals equals the old one, and
        the refit is its least-squares projection on ``x``: the best the new grid can do,
        but not exact (for splines of random coefficients it moves the output by a few
        per cent of its scale).

        Other bases: rbf centres become ``grid_eps`` x an even spread over the widened
        data range plus ``1 - grid_eps`` x the data's quantiles; the Chebyshev / Fourier
        range :math:`[a, b]` becomes the widened data range; the coefficients are refitted
        by least squares in the same way.

        The fit is solved in float64 and keeps only the directions that the data resolve
        to the layer's own precision (singular values below its dtype's epsilon times the
        largest, times the design's size, count as zero), so that the stored coefficients
        do not rely on cancellations their dtype cannot carry (ill-conditioned Fourier
        fits reached coefficients of 1e8).

        Args:
            x (torch.Tensor): Data of shape ``(..., in_features)``.
            margin (float, optional): Widening of the data range (default: ``0.01``).
        """
        self._check_input(x)
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        points = x.detach().reshape(-1, self.in_features).double()
        if points.size(0) < 2:
            raise ValueError(f"update_grid needs at least 2 samples, got {points.size(0)}")
        if points.device.type != "meta" and not bool(torch.isfinite(points).all()):
            raise ValueError("update_grid got non-finite inputs")
        g, k = self.grid_size, self.spline_order
        if self._basis_id != _bases.BSPLINE:
            self._update_other_grid(points, margin)
            return
        ordered = points.sort(dim=0).values
        device = points.device
        quantile_index = torch.linspace(0, points.size(0) - 1, g + 1, device=device).round().long()
        adaptive = ordered[quantile_index].t()  # (in, G + 1)
        low, high = ordered[0] - margin, ordered[-1] + margin
        # A constant feature still needs a grid of positive width.
        min_width = 1e-3 * (1.0 + torch.maximum(low.abs(), high.abs()))
        centre, half = (low + high) / 2, torch.maximum(high - low, min_width) / 2
        low, high = centre - half, centre + half
        step = ((high - low) / g).unsqueeze(1)
        uniform = low.unsqueeze(1) + step * torch.arange(g + 1, dtype=torch.float64, device=device)
        interior = self.grid_eps * uniform + (1 - self.grid_eps) * adaptive
        # Enforce strictly increasing knots (ties in the quantiles when grid_eps == 0).
        gap = 1e-3 * step
        offsets = gap * torch.arange(g + 1, dtype=torch.float64, device=device)
        interior = torch.cummax(interior - offsets, dim=1).values + offsets
        new_grid = extend_knots(interior, k, step, step)
        self._replace(new_grid, self._refit(points, new_grid))

    @torch.no_grad()
    def extend_grid(self, new_grid_size: int) -> None:
        r"""Re-express the layer on a grid of ``new_grid_size`` intervals.

        The new interior knots interpolate the old ones piecewise linearly, so when
        ``new_grid_size`` is a multiple of ``grid_size`` the new grid refines the old one
        and the function on the grid range is reproduced exactly (up to rounding);
        otherwise it is the least-squares best fit on that range. ``spline_weight``
        becomes a new :class:`~torch.nn.Parameter`: build the optimiser afterwards.

        Other bases: Chebyshev / Fourier with :math:`G' \ge G` give exactly the same
        function (the new terms get zero coefficients, the range stays); a smaller
        :math:`G'`, and rbf (:math:`G'` centres evenly over the first..last centre), the
        least-squares fit on :math:`8n' + 1` evenly spaced points of the range.

        Args:
            new_grid_size (int): The new number of intervals :math:`G'` (rbf: centres,
                chebyshev: degree, fourier: frequencies).
        """
        if not isinstance(new_grid_size, int) or new_grid_size < 1:
            raise ValueError(f"new_grid_size must be an integer >= 1, got {new_grid_size!r}")
        if self.is_lazy:
            raise RuntimeError("extend_grid needs the input size: call the layer once first")
        if self._basis_id != _bases.BSPLINE:
            self._extend_other_grid(new_grid_size)
            return
        g, k = self.grid_size, self.spline_order
        old_interior = self.grid[:, k : k + g + 1].double()
        device = old_interior.device
        position = torch.linspace(0, g, new_grid_size + 1, dtype=torch.float64, device=device)
        left = position.floor().long().clamp(max=g - 1)
        frac = position - left
        interior = old_interior[:, left] * (1 - frac) + old_interior[:, left + 1] * frac
        new_grid = extend_knots(interior, k)  # the edge spacings continued
        samples = 8 * (new_grid_size + k) + 1
        t = torch.linspace(0, 1, samples, dtype=torch.float64, device=device).unsqueeze(0)
        points = (old_interior[:, :1] + t * (old_interior[:, -1:] - old_interior[:, :1])).t()
        coefficients = self._refit(points.contiguous(), new_grid)
        self.grid_size = new_grid_size
        self._replace(new_grid, coefficients)

    def _data_range(self, points: Tensor, margin: float) -> tuple[Tensor, Tensor]:
        """The data's range per feature widened by ``margin``, of positive width."""
        low, high = points.amin(0) - margin, points.amax(0) + margin
        min_width = 1e-3 * (1.0 + torch.maximum(low.abs(), high.abs()))
        centre, half = (low + high) / 2, torch.maximum(high - low, min_width) / 2
        return centre - half, centre + half

    def _update_other_grid(self, points: Tensor, margin: float) -> None:
        # rbf: the centres as B-spline interior knots (quantiles mixed with a uniform grid
        # by grid_eps, strictly increasing); chebyshev / fourier: the rescaled range
        # becomes the data's range. Then the coefficients are refitted by least squares.
        low, high = self._data_range(points, margin)
        if self._basis_id == _bases.RBF:
            g = self.grid_size
            device = points.device
            ordered = points.sort(dim=0).values
            index = torch.linspace(0, points.size(0) - 1, g, device=device).round().long()
            adaptive = ordered[index].t()  # (in, G)
            step = ((high - low) / (g - 1)).unsqueeze(1)
            ramp = torch.arange(g, dtype=torch.float64, device=device)
            uniform = low.unsqueeze(1) + step * ramp
            centres = self.grid_eps * uniform + (1 - self.grid_eps) * adaptive
            offsets = 1e-3 * step * ramp
            new_grid = torch.cummax(centres - offsets, dim=1).values + offsets
        else:
            new_grid = torch.stack([low, high], dim=1)
        self._replace(new_grid, self._refit(points, new_grid))

    def _extend_other_grid(self, new_grid_size: int) -> None:
        _bases._check_size(self.basis, new_grid_size)
        old = self.spline_weight.detach()
        low, high = (v.double() for v in self.grid_bounds())
        if self._basis_id != _bases.RBF and new_grid_size >= self.grid_size:
            # Chebyshev polynomials of higher degree and Fourier terms of higher frequency
            # contain the old ones: the same function, exactly, with zero new coefficients.
            g, zeros = self.grid_size, old.new_zeros(*old.shape[:2], new_grid_size - self.grid_size)
            if self._basis_id == _bases.FOURIER:  # cosines then sines: each block grows
                parts = [old[..., :g], zeros, old[..., g:], zeros]
            else:
                parts = [old, zeros]
            self.grid_size = new_grid_size
            self._replace(self.grid.clone(), torch.cat(parts, dim=-1))
            return
        if self._basis_id == _bases.RBF:
            t = torch.linspace(0, 1, new_grid_size, dtype=torch.float64, device=low.device)
            new_grid = low.unsqueeze(1) + t * (high - low).unsqueeze(1)
        else:
            new_grid = self.grid.double()
        count = _bases.num_basis_functions(self.basis, new_grid_size)
        t = torch.linspace(0, 1, 8 * count + 1, dtype=torch.float64, device=low.device)
        points = (low.unsqueeze(1) + t * (high - low).unsqueeze(1)).t().contiguous()
        coefficients = self._refit(points, new_grid, count)
        self.grid_size = new_grid_size
        self._replace(new_grid, coefficients)

    def _apply(self, fn, recurse=True):  # type: ignore[override]
        spec = self.kernel_spec if getattr(self, "_spec_source", None) is not None else None
        super()._apply(fn, recurse)
        if spec is None or self.is_lazy:
            return self
        if spec.uniform:
            # A cast (float32 -> float64, say) keeps the float32-rounded knots, which are
            # no longer equally spaced in the new dtype: re-space them exactly, so the
            # uniform and the general basis keep agreeing to rounding.
            with torch.no_grad():
                grid = self.grid
                first = grid[:, :1].double()
                step = (grid[:, -1:].double() - first) / (grid.size(1) - 1)
                index = torch.arange(grid.size(1), dtype=torch.float64, device=grid.device)
                grid.copy_(first + step * index)
        self._set_spec(uniform=spec.uniform)
        return self

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        # The basis is recorded (for every basis but B-splines, whose state dicts stay as
        # they were): a state dict of one basis never loads into a layer of another.
        extra = state_dict.get(prefix + "_extra_state")
        stored = extra.get("basis") if isinstance(extra, dict) else "bspline"
        if stored != self.basis:
            error_msgs.append(
                f"{prefix}: the state dict is of a KANLinear with basis={stored!r}, this "
                f"layer has basis={self.basis!r}: build the layer with basis={stored!r}"
            )
            return
        grid = state_dict.get(prefix + "grid")
        if isinstance(grid, Tensor):
            if self.is_lazy and grid.dim() == 2:
                self._materialize(grid.size(0))
            # A grid with a NaN or unordered knots would give finite nonsense: refuse it.
            if self._basis_id == _bases.BSPLINE:
                problem = grid_problem(grid, self.spline_order, self.grid_size)
            else:
                problem = _bases.basis_grid_problem(grid, self.basis, self.grid_size)
            if problem is not None:
                error_msgs.append(f"{prefix}grid: {problem}")
                return
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        if prefix + "_extra_state" in missing_keys:  # a B-spline state dict records no basis
            missing_keys.remove(prefix + "_extra_state")
        # A loaded grid may come from update_grid: re-detect which basis path applies.
        if not self.is_lazy:
            self._set_spec()

    def _save_to_state_dict(self, destination, prefix, keep_vars) -> None:
        super()._save_to_state_dict(destination, prefix, keep_vars)
        if self._basis_id != _bases.BSPLINE:
            destination[prefix + "_extra_state"] = {"basis": self.basis}

    def set_extra_state(self, state) -> None:
        """The recorded basis, already compared with this layer's in loading."""

    def _grid_is_uniform(self) -> bool:
        # A meta grid has no values to compare: take the general basis there.
        return self.grid.device.type != "meta" and is_uniform_grid(self.grid)

    def _replace(self, grid: Tensor, coefficients: Tensor) -> None:
        like = self.spline_weight
        # Under torch.inference_mode() new tensors would be inference tensors, which a later
        # training step could neither save for backward nor update: make normal ones.
        with torch.inference_mode(False):
            self.grid = grid.to(dtype=self.grid.dtype, device=self.grid.device).clone()
            # Contiguous: the refit's coefficients come out permuted, and a strided
            # Parameter breaks optimisers that view it flat (LBFGS) and costs a copy per call.
            coefficients = coefficients.to(dtype=like.dtype, device=like.device)
            coefficients = coefficients.clone(memory_format=torch.contiguous_format)
        if coefficients.shape == like.shape:
            like.copy_(coefficients)
        else:
            self.spline_weight = Parameter(coefficients, requires_grad=like.requires_grad)
        self._set_spec()  # a new grid (uniform or not), perhaps a new number of functions

    # --------------------------------------------------------- introspection
    def regularization_loss(
        self, regularize_activation: float = 1.0, regularize_entropy: float = 1.0
    ) -> Tensor:
        r"""The KAN sparsity regulariser, :math:`\lambda_1 |\Phi|_1 + \lambda_e S(\Phi)`.

        The magnitude of each edge is the mean absolute *effective* coefficient
        :math:`|w^s_{q,p}| \cdot \overline{|c_{q,p}|}` (so the scaler counts), the
        :math:`L_1` term their sum, and the entropy that of the magnitudes normalised to a
        distribution. It is finite, with finite gradients, even when all weights are 0.

        Args:
            regularize_activation (float, optional): :math:`\lambda_1` (default: ``1.0``).
            regularize_entropy (float, optional): :math:`\lambda_e` (default: ``1.0``).
        """
        magnitude = self.scaled_spline_weight().abs().mean(-1)
        l1 = magnitude.sum()
        # The small constants keep value and gradient finite when every weight is 0 (a
        # clamp at finfo.tiny would overflow 1/tiny^2 in the gradient).
        p = magnitude / (l1 + 1e-12)
        entropy = -(p * p.clamp_min(1e-12).log()).sum()
        return regularize_activation * l1 + regularize_entropy * entropy

    @torch.no_grad()
    def activation_curves(
        self, num_points: int = 101, x_range: tuple[float, float] | None = None
    ) -> tuple[Tensor, Tensor]:
        r"""Sample every learned function :math:`\phi_{q,p}` (bias excluded).

        Args:
            num_points (int, optional): Samples per input feature (default: ``101``).
            x_range (tuple[float, float], optional): Sampled interval; by default each
                feature's own grid range.

        Returns:
            ``(xs, ys)`` with ``xs`` of shape ``(in, num_points)`` and ``ys`` of shape
            ``(out, in, num_points)``: ``ys[q, p]`` is :math:`\phi_{q,p}` at ``xs[p]``.
        """
        if num_points < 2:
            raise ValueError(f"num_points must be >= 2, got {num_points}")
        t = torch.linspace(0, 1, num_points, dtype=self.grid.dtype, device=self.grid.device)
        if x_range is None:
            low, high = (v.unsqueeze(1) for v in self.grid_bounds())
        else:
            low = torch.full_like(self.grid[:, :1], float(x_range[0]))
            high = torch.full_like(self.grid[:, :1], float(x_range[1]))
        xs = low + t * (high - low)  # (in, P)
        basis = self.basis_values(xs.t())  # (P, in, n)
        spline = torch.einsum("rpi,opi->opr", basis, self.scaled_spline_weight())
        base = self.base_weight.unsqueeze(-1) * self.base_activation(xs).unsqueeze(0)
        return xs, base + spline

    def __repr__(self) -> str:
        extras = ""
        if self.basis != "bspline":
            extras += f", basis={self.basis!r}"
        if self.grid_range != (-1.0, 1.0):
            extras += f", grid_range={self.grid_range}"
        if not isinstance(self.base_activation, torch.nn.SiLU):
            extras += f", base_activation={self.base_activation!r}"
        if self.out_of_grid != "warn_once":
            extras += f", out_of_grid={self.out_of_grid!r}"
        if self.bias is None:
            extras += ", bias=False"
        return (
            f"{self.__class__.__name__}({self.in_features}, {self.out_features}, "
            f"grid_size={self.grid_size}, spline_order={self.spline_order}{extras})"
        )

    # ------------------------------------------------------- interpretability
    # Thin delegations to graphkan.interpret (through INTERPRETATION above, which it
    # fills), which computes through the public parameters (never the fused path): see
    # docs/interpretability.md.
    def edge_scores(self, x: Tensor, reduction: str = "std") -> Tensor:
        r"""The importance of every edge on the data ``x``, shape ``(out, in)``: by default
        the standard deviation of :math:`\phi_{q,p}(x_p)` over the samples, base branch
        and spline scaler included (pykan's per-edge score). See
        :func:`graphkan.interpret.edge_scores`."""
        return _interpretation("edge_scores")(self, x, reduction)

    def prune(
        self,
        x: Tensor,
        threshold: float | None = 1e-2,
        *,
        keep_inputs: int | None = None,
        keep_outputs: int | None = None,
        prune_edges: bool = False,
    ):
        """A smaller layer without the inputs / outputs whose edges all score below
        ``threshold`` on ``x`` (or beyond the best ``keep_inputs`` / ``keep_outputs``),
        with the kept indices: ``(layer, inputs, outputs)``. Exact: the result computes
        what this layer computes with the removed edges' activations set to zero. See
        :func:`graphkan.interpret.prune_layer` (and ``prune_network`` for a Sequential)."""
        return _interpretation("prune")(
            self,
            x,
            threshold,
            keep_inputs=keep_inputs,
            keep_outputs=keep_outputs,
            prune_edges=prune_edges,
        )

    def fit_symbolic(self, x: Tensor, library=None, **kwargs):
        r"""Fit every edge to :math:`c\,f(a x + b) + d` on ``x`` for :math:`f` in
        ``library`` (names of :data:`graphkan.interpret.LIBRARY`); returns the
        :class:`~graphkan.interpret.SymbolicLayer` (also kept as ``symbolic_fit``), whose
        ``r2`` holds each edge's :math:`r^2`. See :func:`graphkan.interpret.fit_layer`."""
        return _interpretation("fit_symbolic")(self, x, library, **kwargs)

    def symbolic_formula(self, variables=None, digits: int = 4) -> list:
        """The layer's formula from :meth:`fit_symbolic`, one sympy expression per output
        (sympy needed). See :func:`graphkan.interpret.symbolic_formula`."""
        return _interpretation("symbolic_formula")(self, variables, digits)

    def plot_edges(self, x: Tensor | None = None, **kwargs):
        """Draw every edge (with its symbolic fit, if any) with matplotlib; returns the
        figure. See :func:`graphkan.interpret.plot_edges`."""
        return _interpretation("plot_edges")(self, x, **kwargs)


def _version(tensor: Tensor) -> int:
    """The version counter of ``tensor`` (bumped by every in-place change); -1 for an
    inference tensor (made under ``torch.inference_mode``), which keeps none."""
    try:
        return tensor._version
    except RuntimeError:
        return -1


def _is_int(value: object) -> bool:
    # bool is an int subclass: grid_size=True must not pass as 1.
    return isinstance(value, int) and not isinstance(value, bool)


def _autocast_dtype(x: Tensor) -> torch.dtype | None:
    """The autocast dtype in force for ``x``'s device, or ``None`` (float64 is never cast)."""
    if not isinstance(x, Tensor):
        return None  # _check_input names the problem
    device_type = x.device.type
    if device_type not in ("cpu", "cuda", "xpu", "mps") or x.dtype == torch.float64:
        return None
    if not torch.is_autocast_enabled(device_type):
        return None
    return torch.get_autocast_dtype(device_type)


def _min_norm_lstsq(design: Tensor, target: Tensor, precision: float | None = None) -> Tensor:
    """The minimum-norm least-squares solution of ``design @ X = target`` (batched), by SVD.

    Rank-revealing like LAPACK's gelsd (spans without data get a zero fit instead of
    noise), and it runs on every device: torch's CUDA lstsq offers only the QR driver,
    which assumes full rank. Singular values below ``precision`` (default: the design's
    own epsilon) times the largest times ``max(rows, n)`` count as zero. A solution that
    will be stored in float32 needs float32's epsilon there: a Fourier basis of 12
    frequencies refitted to 500 points kept directions at 1e-10 of the largest, whose
    coefficients (6e8) cancel in float64 but left float32 outputs 600x off.
    """
    u, sigma, vh = torch.linalg.svd(design, full_matrices=False)
    finfo = torch.finfo(sigma.dtype)
    relative = finfo.eps if precision is None else max(precision, finfo.eps)
    cutoff = sigma.amax(dim=-1, keepdim=True) * relative * max(design.shape[-2:])
    inverse = torch.where(sigma > cutoff, 1.0 / sigma.clamp_min(finfo.tiny), 0.0)
    return vh.mT @ (inverse.unsqueeze(-1) * (u.mT @ target))

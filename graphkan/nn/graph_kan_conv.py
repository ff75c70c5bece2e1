from __future__ import annotations

import torch
from torch import Tensor
from torch.nn.parameter import Parameter, UninitializedParameter

from graphkan.nn.kan_linear import KANLinear
from graphkan.nn.spectral_modulation import SpectralModulation

_RESIDUALS = ("input", "separate", None)


class GraphKANConv(torch.nn.Module):
    r"""The PoseKAN layer from the `"PoseKAN: Adaptive Graph Kolmogorov-Arnold Networks
    for 3D Human Pose Estimation"` paper (3DV 2026, eq. 12): multi-hop propagation
    followed by a KAN,

    .. math::
        \mathbf{H}' = \mathrm{KAN}\big(\mathbf{P}\mathbf{H} + \mathbf{X}\big), \qquad
        \mathbf{P} = (1 - s)\hat{\mathbf{A}} + s\hat{\mathbf{A}}^2,

    where :math:`\mathbf{X}` is the *initial residual* ``x0`` (the network's initial
    node features; ``x`` itself if not given), :math:`\mathrm{KAN}` a
    :class:`~graphkan.nn.KANLinear` shared by all nodes, and :math:`\mathbf{P}` a
    :class:`~graphkan.nn.SpectralModulation`. ``residual="separate"`` gives
    :math:`\mathrm{KAN}(\mathbf{P}\mathbf{H}) + \mathrm{KAN}(\mathbf{X})` with the *same*
    KAN on both terms, as the authors' released code does, and ``residual=None``
    :math:`\mathrm{KAN}(\mathbf{P}\mathbf{H})` (the paper's ablation without the initial
    residual).

    With ``learnable_modulation=True`` every edge gets a learnable weight
    :math:`m_e` added to its normalised weight, :math:`\hat{A}_e + m_e`, initialised to 0
    so the layer starts as the plain one (the "learnable modulation matrix" the paper's
    discussion mentions, restricted to the given edges). The parameter has one entry per
    column of ``edge_index`` and is created on the first call unless ``num_edges`` is
    given (build the optimiser after that call, as for PyG's lazy modules).

    Args:
        in_channels (int): Size of each input sample.
        out_channels (int): Size of each output sample.
        s (float, optional): The modulation :math:`s \in [0, 1]` (default: ``0.2``).
        grid_size (int, optional): KAN grid intervals (default: ``5``).
        spline_order (int, optional): KAN spline order (default: ``3``).
        residual (str or None, optional): ``"input"``, ``"separate"`` or ``None``
            (default: ``"input"``).
        learnable_modulation (bool, optional): Learn a weight per edge
            (default: ``False``).
        num_edges (int, optional): Number of edges, to create the modulation eagerly
            (default: ``None``).
        normalize (bool, optional): Symmetric normalisation of the adjacency
            (default: ``True``).
        add_self_loops (bool, optional): Add missing self-loops (default: ``False``).
        cached (bool, optional): Reuse the first graph's operator (default: ``False``).
        method (str, optional): Propagation method of
            :class:`~graphkan.nn.SpectralModulation` (default: ``"auto"``).
        **kan_kwargs: Further arguments of :class:`~graphkan.nn.KANLinear`
            (``grid_range``, ``base_activation``, ``bias``, ``scale_noise``, ...).

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F_{in})` or
          :math:`(B, |\mathcal{V}|, F_{in})`, edge indices :math:`(2, |\mathcal{E}|)` or a
          sparse adjacency, edge weights :math:`(|\mathcal{E}|)` *(optional)*, initial
          residual ``x0`` of the shape of the node features *(optional)*
        - **output:** node features :math:`(|\mathcal{V}|, F_{out})` or
          :math:`(B, |\mathcal{V}|, F_{out})`
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        s: float = 0.2,
        grid_size: int = 5,
        spline_order: int = 3,
        residual: str | None = "input",
        learnable_modulation: bool = False,
        num_edges: int | None = None,
        normalize: bool = True,
        add_self_loops: bool = False,
        cached: bool = False,
        method: str = "auto",
        **kan_kwargs,
    ) -> None:
        super().__init__()
        if residual not in _RESIDUALS:
            raise ValueError(f"residual must be one of {_RESIDUALS}, got {residual!r}")
        if num_edges is not None and (not isinstance(num_edges, int) or num_edges < 0):
            raise ValueError(f"num_edges must be a non-negative integer, got {num_edges!r}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.residual = residual
        self.learnable_modulation = learnable_modulation
        self.propagation = SpectralModulation(
            s=s, normalize=normalize, add_self_loops=add_self_loops, cached=cached, method=method
        )
        self.kan = KANLinear(
            in_channels, out_channels, grid_size=grid_size, spline_order=spline_order, **kan_kwargs
        )
        if not learnable_modulation:
            self.register_parameter("modulation", None)
        elif num_edges is None:
            self.modulation = UninitializedParameter()
        else:
            self.modulation = Parameter(torch.empty(num_edges))
        self.reset_parameters()

    @property
    def s(self) -> float:
        return self.propagation.s

    def reset_parameters(self) -> None:
        self.propagation.reset_parameters()
        self.kan.reset_parameters()
        if isinstance(self.modulation, Parameter) and not isinstance(
            self.modulation, UninitializedParameter
        ):
            torch.nn.init.zeros_(self.modulation)

    def _edge_modulation(self, edge_index, x: Tensor) -> Tensor | None:
        if self.modulation is None:
            return None
        if not isinstance(edge_index, Tensor) or edge_index.layout != torch.strided:
            raise ValueError("learnable_modulation needs the graph as an edge_index tensor")
        num_edges = edge_index.size(-1)
        if isinstance(self.modulation, UninitializedParameter):
            self.modulation.materialize((num_edges,), dtype=x.dtype, device=x.device)
            torch.nn.init.zeros_(self.modulation)
        if self.modulation.numel() != num_edges:
            raise ValueError(
                f"learnable_modulation holds {self.modulation.numel()} edge weights, "
                f"but edge_index has {num_edges} edges"
            )
        # Added after normalisation (a modulation of Â, not of A): the layer is exactly
        # the plain one while the modulation is zero.
        return self.modulation

    def forward(
        self,
        x: Tensor,
        edge_index,
        edge_weight: Tensor | None = None,
        x0: Tensor | None = None,
    ) -> Tensor:
        """Apply the layer.

        Args:
            x (torch.Tensor): Node features ``[N, in]`` or ``[B, N, in]``.
            edge_index (torch.Tensor or SparseTensor): The graph.
            edge_weight (torch.Tensor, optional): One weight per edge.
            x0 (torch.Tensor, optional): The initial residual, shaped like ``x``
                (default: ``x`` itself).
        """
        if not isinstance(x, Tensor) or x.dim() not in (2, 3) or x.size(-1) != self.in_channels:
            got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(
                f"GraphKANConv expects x of shape [N, {self.in_channels}] or "
                f"[B, N, {self.in_channels}], got {got}"
            )
        if x0 is not None and (not isinstance(x0, Tensor) or x0.shape != x.shape):
            got = tuple(x0.shape) if isinstance(x0, Tensor) else type(x0).__name__
            raise ValueError(
                f"x0 (the initial residual) must have the shape of x, {tuple(x.shape)}, got {got}"
            )
        modulation = self._edge_modulation(edge_index, x)
        h = self.propagation(x, edge_index, edge_weight, edge_modulation=modulation)
        if self.residual is None:
            return self.kan(h)
        x0 = x if x0 is None else x0
        if self.residual == "input":
            return self.kan(h + x0)
        return self.kan(h) + self.kan(x0)

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, "
            f"s={self.s}, residual={self.residual!r})"
        )

"""PoseGCN: the PoseKAN network with linear layers instead of KANs.

The direct test of the paper's claim that learnable activations on the edges beat fixed
activations with linear weights: :class:`PoseGCNLayer` is :class:`graphkan.nn.GraphKANConv`
with its :class:`~graphkan.nn.KANLinear` replaced by ``nn.Linear`` after the same
activation, i.e. the KAN's base branch ``W·silu(x) + b`` alone (no B-spline term), and
everything else identical: the same propagation ``P = (1-s)Â + sÂ²``
(:class:`graphkan.nn.SpectralModulation`), the same initial residual ``P H + X``, the same
optional learnable weight per edge. :func:`examples.pose3d.model.build_model` puts it into
the unchanged :class:`~examples.pose3d.model.PoseKAN` network (start layer, residual
blocks with LayerNorm and GELU, GRN, end layer, dropout), so only the layers differ.

Budget: ``compare`` trains it at PoseKAN's width (``posegcn``; about 1/10 of the
parameters at grid 5, order 3) and at the width whose parameter count is closest to
PoseKAN's (``posegcn_wide``, computed by :func:`examples.pose3d.model.width_for_params`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from graphkan.nn import SpectralModulation

__all__ = ["PoseGCNLayer"]


class PoseGCNLayer(nn.Module):
    r"""``H' = W·act(P H + X) + b``: a GraphKANConv whose KAN is its base branch only.

    Args:
        in_channels: input features.
        out_channels: output features.
        s: modulation scale of ``P`` (default: 0.2).
        residual: ``"input"`` (``P H + X``) or ``None`` (``P H``) (default: ``"input"``).
        learnable_modulation: a learnable weight per edge added to Â, zero-initialised
            (default: False).
        num_edges: number of edges (needed with ``learnable_modulation``).
        activation: the activation before the linear map (default: SiLU, the base
            activation of :class:`~graphkan.nn.KANLinear`).

    Shapes:
        - x: ``(B, J, in)``, x0: like x -> ``(B, J, out)``
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        s: float = 0.2,
        residual: str | None = "input",
        learnable_modulation: bool = False,
        num_edges: int | None = None,
        activation: type[nn.Module] = nn.SiLU,
    ) -> None:
        super().__init__()
        if residual not in ("input", None):
            raise ValueError(f"residual must be 'input' or None, got {residual!r}")
        if learnable_modulation and num_edges is None:
            raise ValueError("learnable_modulation needs num_edges")
        self.residual = residual
        self.propagation = SpectralModulation(s=s)
        self.act = activation()
        self.linear = nn.Linear(in_channels, out_channels)
        if learnable_modulation:
            self.modulation = nn.Parameter(torch.zeros(int(num_edges)))
        else:
            self.register_parameter("modulation", None)

    def forward(self, x: Tensor, edge_index: Tensor, x0: Tensor | None = None) -> Tensor:
        h = self.propagation(x, edge_index, edge_modulation=self.modulation)
        if self.residual == "input":
            h = h + (x if x0 is None else x0)
        return self.linear(self.act(h))

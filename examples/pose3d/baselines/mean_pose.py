"""MeanPose: one constant root-relative 3D pose, the floor of "learned nothing".

It ignores its input and returns a learnable ``(J, 3)`` pose, zero-initialised and trained
by the same loop as every other model: the loss ``(1-α)·MSE + α·MAE`` is minimised by
(almost exactly, α = 0.03) the training set's mean root-relative pose, which a few hundred
Adam steps reach. With flip averaging at test time it predicts the left/right-symmetrised
mean. Written for this comparison; no paper.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["MeanPose"]


class MeanPose(nn.Module):
    """A learnable constant pose.

    Args:
        num_joints: J.

    Shapes:
        - x: ``(B, J, 2)`` -> ``(B, J, 3)``
    """

    def __init__(self, num_joints: int) -> None:
        super().__init__()
        self.num_joints = num_joints
        self.pose = nn.Parameter(torch.zeros(num_joints, 3))

    def forward(self, x: Tensor) -> Tensor:
        # x * 0 keeps the batch's dtype/device and the autograd graph's shape.
        return self.pose.unsqueeze(0).expand(x.shape[0], -1, -1) + x[..., :1] * 0

"""Martinez et al.'s MLP lifter, written from "A simple yet effective baseline for 3d human
pose estimation", ICCV 2017.

Kept from the paper: the flattened 2D pose in, the flattened 3D pose out; a linear layer to
the width, then residual blocks of two (linear, BatchNorm, ReLU, dropout) with a skip
connection around each block, then a linear layer out (the paper: width 1024, 2 blocks,
dropout 0.5, about 4-5M parameters).

Scaled to this budget: the width is ``hidden`` of the run's config, and ``compare`` sets it
to the width whose parameter count is closest to PoseKAN's at the same budget
(:func:`examples.pose3d.model.width_for_params`; e.g. about 130 instead of 1024 for the
quick preset's 64k-parameter PoseKAN); ``num_blocks`` and ``dropout`` come from the
config (the quick preset: 2 blocks, as the paper, and dropout 0.1); no max-norm
constraint; the same loop, loss, optimiser and epochs as PoseKAN.
"""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["MartinezMLP"]


def _unit(i: int, o: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, o), nn.BatchNorm1d(o), nn.ReLU(), nn.Dropout(dropout))


class MartinezMLP(nn.Module):
    """The Martinez et al. (2017) residual MLP (see the module docstring).

    Args:
        num_joints: J.
        hidden: width (default: 1024, the paper's).
        num_blocks: residual blocks (default: 2, the paper's).
        dropout: dropout probability (default: 0.5, the paper's).
        center_input: subtract the root's 2D position from the input (default: False).

    Shapes:
        - x: ``(B, J, 2)`` -> ``(B, J, 3)``
    """

    def __init__(
        self,
        num_joints: int,
        hidden: int = 1024,
        num_blocks: int = 2,
        dropout: float = 0.5,
        center_input: bool = False,
    ) -> None:
        super().__init__()
        self.num_joints = num_joints
        self.center_input = bool(center_input)
        self.hidden = hidden
        self.start = _unit(2 * num_joints, hidden, dropout)
        self.blocks = nn.ModuleList(
            nn.Sequential(_unit(hidden, hidden, dropout), _unit(hidden, hidden, dropout))
            for _ in range(num_blocks)
        )
        self.end = nn.Linear(hidden, 3 * num_joints)

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 3 or x.shape[1] != self.num_joints or x.shape[2] != 2:
            raise ValueError(
                f"expected input of shape (B, {self.num_joints}, 2), got {tuple(x.shape)}"
            )
        if self.center_input:
            x = x - x[:, :1]
        h = self.start(x.reshape(x.shape[0], -1))
        for block in self.blocks:
            h = h + block(h)
        return self.end(h).reshape(x.shape[0], self.num_joints, 3)

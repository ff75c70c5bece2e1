"""Human3.6M skeletons (17 joints and the 16-joint subset) as graphs for graphkan.

The 17-joint layout is the one the field derives from the 32-joint Human3.6M mocap
skeleton; the 16-joint layout drops joint 9 (Neck/Nose), as in the SemGCN line of work.
Parents, left/right lists and names follow ``shared/brief/data-formats.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = [
    "Skeleton", "H36M_17", "H36M_16", "H36M_16_FROM_17", "get_skeleton", "reduce_to",
    "H36M_17_NAMES",
]  # fmt: skip

#: numpy arrays and torch tensors are both accepted where this is used.
ArrayLike = np.ndarray | torch.Tensor


@dataclass(frozen=True)
class Skeleton:
    """A kinematic tree: joint names, parent of each joint (-1 for the root), sides.

    Args:
        names: Joint names, one per joint.
        parents: Parent index of each joint; exactly one ``-1`` (the root, joint 0).
        joints_left: Indices of the joints on the subject's left side.
        joints_right: Indices of the mirrored joints on the right, in matching order.
    """

    names: list[str]
    parents: list[int]
    joints_left: list[int] = field(default_factory=list)
    joints_right: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.parents):
            raise ValueError(
                f"Skeleton needs one name per joint: got {len(self.names)} names for "
                f"{len(self.parents)} parents"
            )
        if self.parents[0] != -1 or self.parents.count(-1) != 1:
            raise ValueError(f"joint 0 must be the only root (-1); got parents {self.parents}")
        for j, p in enumerate(self.parents[1:], start=1):
            # Parents before children keeps forward kinematics a single pass.
            if not 0 <= p < j:
                raise ValueError(f"parent of joint {j} must be in [0, {j}); got {p}")
        if len(self.joints_left) != len(self.joints_right):
            raise ValueError(
                f"joints_left and joints_right must pair up: got {len(self.joints_left)} "
                f"and {len(self.joints_right)}"
            )

    @property
    def num_joints(self) -> int:
        """Number of joints J."""
        return len(self.parents)

    def edges(self) -> list[tuple[int, int]]:
        """Bones as ``(child, parent)`` pairs, one per non-root joint."""
        return [(j, p) for j, p in enumerate(self.parents) if p >= 0]

    def edge_index(self) -> torch.Tensor:
        """Undirected bone graph in PyTorch Geometric's format.

        Returns:
            LongTensor ``[2, 2 * (J - 1)]``: every bone in both directions
            (child->parent edges first, then parent->child).
        """
        pairs = self.edges()
        src = [c for c, _ in pairs] + [p for _, p in pairs]
        dst = [p for _, p in pairs] + [c for c, _ in pairs]
        return torch.tensor([src, dst], dtype=torch.long)

    def flip_permutation(self) -> list[int]:
        """Joint permutation for a horizontal flip: swaps each left joint with its right twin.

        Returns:
            ``perm`` such that ``flipped[:, j] = pose[:, perm[j]]`` (then negate x).
        """
        perm = list(range(self.num_joints))
        for left, right in zip(self.joints_left, self.joints_right, strict=True):
            perm[left], perm[right] = right, left
        return perm

    def bone_lengths(self, poses: ArrayLike) -> ArrayLike:
        """Length of every bone.

        Args:
            poses: Array or tensor ``(..., J, 3)``.

        Returns:
            ``(..., J - 1)`` lengths in the order of :meth:`edges`.
        """
        child = [c for c, _ in self.edges()]
        parent = [p for _, p in self.edges()]
        diff = poses[..., child, :] - poses[..., parent, :]
        return (diff**2).sum(-1) ** 0.5


H36M_17_NAMES = [
    "Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax",
    "Neck/Nose", "Head", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
]  # fmt: skip

H36M_17 = Skeleton(
    names=list(H36M_17_NAMES),
    parents=[-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15],
    joints_left=[4, 5, 6, 11, 12, 13],
    joints_right=[1, 2, 3, 14, 15, 16],
)

#: Indices of the 17-joint layout kept by the 16-joint one (Neck/Nose, joint 9, removed).
H36M_16_FROM_17 = [0, 1, 2, 3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 14, 15, 16]

H36M_16 = Skeleton(
    names=[H36M_17_NAMES[i] for i in H36M_16_FROM_17],
    parents=[-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 8, 10, 11, 8, 13, 14],
    joints_left=[4, 5, 6, 10, 11, 12],
    joints_right=[1, 2, 3, 13, 14, 15],
)


def get_skeleton(num_joints: int) -> Skeleton:
    """The Human3.6M skeleton with ``num_joints`` joints (16 or 17).

    Raises:
        ValueError: For any other joint count.
    """
    if num_joints == 17:
        return H36M_17
    if num_joints == 16:
        return H36M_16
    raise ValueError(f"num_joints must be 16 or 17 (Human3.6M layouts); got {num_joints!r}")


def reduce_to(poses: ArrayLike, num_joints: int) -> ArrayLike:
    """Select the ``num_joints`` layout from 17-joint poses (identity for 17).

    Args:
        poses: ``(..., 17, C)`` array or tensor in the :data:`H36M_17` order.
        num_joints: 16 or 17.

    Returns:
        ``(..., num_joints, C)``.
    """
    get_skeleton(num_joints)
    if poses.shape[-2] != 17:
        raise ValueError(f"expected 17 joints on axis -2; got shape {tuple(poses.shape)}")
    return poses if num_joints == 17 else poses[..., H36M_16_FROM_17, :]

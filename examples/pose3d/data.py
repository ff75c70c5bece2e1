"""A frame-level torch ``Dataset`` over :class:`~examples.pose3d.datasets.Sequence` lists.

The lifter works on single frames: every frame of every sequence becomes one sample
``(x2d (J, 2), y3d (J, 3))``; the labels (action, sequence name) travel alongside for
per-action averaging.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from examples.pose3d.datasets import Sequence, validate_sequence
from examples.pose3d.skeleton import Skeleton, get_skeleton

__all__ = ["PoseFrames"]


class PoseFrames(Dataset):
    """Frames of several sequences, flattened.

    Args:
        sequences: Sequences with the same joint count (validated again here).

    Attributes:
        inputs: float32 ``(N, J, 2)`` screen-normalised 2D keypoints.
        targets: float32 ``(N, J, 3)`` root-relative 3D in mm, or ``None`` when some
            sequence has no ground truth.
        actions: ``(N,)`` str array, the action of each frame.
        sequence_names: ``(N,)`` str array, the sequence of each frame.
        frame_index: ``(N,)`` int array, the frame number within its sequence.
        skeleton: The Human3.6M :class:`~examples.pose3d.skeleton.Skeleton` for J.

    Shapes:
        ``dataset[i]`` -> ``(x2d (J, 2), y3d (J, 3))`` float32 tensors; ``y3d`` is NaN
        when there is no ground truth.
    """

    def __init__(self, sequences: list[Sequence]) -> None:
        if not sequences:
            raise ValueError("PoseFrames needs at least one sequence; got an empty list")
        joints = {s.num_joints for s in sequences}
        if len(joints) != 1:
            raise ValueError(f"all sequences must have the same joint count; got {sorted(joints)}")
        num_joints = joints.pop()
        for s in sequences:
            validate_sequence(s, num_joints)
        self.skeleton: Skeleton = get_skeleton(num_joints)
        self.inputs = np.ascontiguousarray(
            np.concatenate([s.keypoints_2d for s in sequences]), dtype=np.float32
        )
        has_3d = all(s.poses_3d is not None for s in sequences)
        self.targets = (
            np.ascontiguousarray(np.concatenate([s.poses_3d for s in sequences]), dtype=np.float32)
            if has_3d
            else None
        )
        lengths = [s.num_frames for s in sequences]
        self.actions = np.repeat(np.array([s.action for s in sequences]), lengths)
        self.sequence_names = np.repeat(np.array([s.name for s in sequences]), lengths)
        self.frame_index = np.concatenate([np.arange(n) for n in lengths])
        self._inputs_t = torch.from_numpy(self.inputs)
        self._targets_t = (
            torch.from_numpy(self.targets)
            if self.targets is not None
            else torch.full((1, num_joints, 3), float("nan")).expand(len(self.inputs), -1, -1)
        )

    def __len__(self) -> int:
        return int(self.inputs.shape[0])

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self._inputs_t[index], self._targets_t[index]

    @property
    def num_joints(self) -> int:
        """Number of joints J."""
        return self.skeleton.num_joints

    def loader(
        self, batch_size: int = 256, shuffle: bool = False, seed: int = 0, **kwargs: object
    ) -> DataLoader:
        """A ``DataLoader`` over the frames; shuffling is seeded for reproducibility."""
        generator = torch.Generator().manual_seed(seed) if shuffle else None
        return DataLoader(self, batch_size=batch_size, shuffle=shuffle, generator=generator,
                          **kwargs)  # fmt: skip

"""Baselines of the PoseKAN comparison (issue 11), each trained by the same loop.

Every module here is written from its paper's description (no code of the authors'
repositories), scaled to the budget of this example; each class docstring says what was
changed. All models map screen-normalised 2D keypoints ``(B, J, 2)`` to root-relative 3D
``(B, J, 3)`` in metres and have a ``num_joints`` attribute, as :class:`PoseKAN` does, so
:func:`examples.pose3d.model.build_model`, the trainer, ``predict``, ``evaluate`` and
``infer`` treat them alike.

- :class:`~examples.pose3d.baselines.posegcn.PoseGCNLayer`: PoseKAN with every KANLinear
  replaced by ``nn.Linear`` after the same activation (the KAN's base branch alone).
- :class:`~examples.pose3d.baselines.semgcn.SemGCN`: Zhao et al., CVPR 2019.
- :class:`~examples.pose3d.baselines.modulated_gcn.ModulatedGCN`: Zou & Tang, ICCV 2021.
- :class:`~examples.pose3d.baselines.martinez.MartinezMLP`: Martinez et al., ICCV 2017.
- :class:`~examples.pose3d.baselines.mean_pose.MeanPose`: a constant pose.
"""

from examples.pose3d.baselines.martinez import MartinezMLP
from examples.pose3d.baselines.mean_pose import MeanPose
from examples.pose3d.baselines.modulated_gcn import ModulatedGCN, ModulatedGraphConv
from examples.pose3d.baselines.posegcn import PoseGCNLayer
from examples.pose3d.baselines.semgcn import SemGCN, SemGraphConv

__all__ = [
    "MartinezMLP",
    "MeanPose",
    "ModulatedGCN",
    "ModulatedGraphConv",
    "PoseGCNLayer",
    "SemGCN",
    "SemGraphConv",
]

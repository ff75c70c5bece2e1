"""COCO-17 keypoints (the layout of most 2D detectors) mapped to the Human3.6M joints.

COCO order: 0 nose, 1 left eye, 2 right eye, 3 left ear, 4 right ear, 5 left shoulder,
6 right shoulder, 7 left elbow, 8 right elbow, 9 left wrist, 10 right wrist, 11 left
hip, 12 right hip, 13 left knee, 14 right knee, 15 left ankle, 16 right ankle.

Human3.6M has joints COCO lacks; they are built from COCO ones:

* Hip (pelvis) = midpoint of the hips; Thorax = midpoint of the shoulders;
* Spine = midpoint of Hip and Thorax;
* Neck/Nose = the nose;
* Head (crown) = the midpoint of the ears moved away from the thorax by half the
  thorax-to-ears distance (the crown sits above the ears; COCO has no crown point).

Limbs map one to one (COCO's ankles are Human3.6M's "Foot" joints).
"""

from __future__ import annotations

import numpy as np

from examples.pose3d.errors import InputError
from examples.pose3d.skeleton import reduce_to

__all__ = ["COCO_NAMES", "COCO_TO_H36M_DIRECT", "coco_to_h36m"]

COCO_NAMES = [
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
]  # fmt: skip

#: Human3.6M-17 index -> COCO index for the joints both layouts have.
COCO_TO_H36M_DIRECT = {
    1: 12, 2: 14, 3: 16,  # right hip, knee, ankle
    4: 11, 5: 13, 6: 15,  # left hip, knee, ankle
    9: 0,  # nose
    11: 5, 12: 7, 13: 9,  # left shoulder, elbow, wrist
    14: 6, 15: 8, 16: 10,  # right shoulder, elbow, wrist
}  # fmt: skip


def coco_to_h36m(keypoints: np.ndarray, num_joints: int = 17) -> np.ndarray:
    """Convert COCO-17 keypoints to the Human3.6M layout.

    Args:
        keypoints: ``(..., 17, C)`` COCO keypoints (C = 2 or 3 coordinates; pixels or mm).
        num_joints: 17, or 16 to drop Neck/Nose afterwards.

    Returns:
        ``(..., num_joints, C)`` in the Human3.6M order. A missing (NaN) COCO joint makes
        every Human3.6M joint built from it NaN.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim < 2 or kp.shape[-2] != 17:
        raise InputError(f"COCO keypoints must be (..., 17, C); got shape {kp.shape}")
    out = np.empty(kp.shape[:-2] + (17, kp.shape[-1]))
    for h, c in COCO_TO_H36M_DIRECT.items():
        out[..., h, :] = kp[..., c, :]
    hip = 0.5 * (kp[..., 11, :] + kp[..., 12, :])
    thorax = 0.5 * (kp[..., 5, :] + kp[..., 6, :])
    ears = 0.5 * (kp[..., 3, :] + kp[..., 4, :])
    out[..., 0, :] = hip
    out[..., 8, :] = thorax
    out[..., 7, :] = 0.5 * (hip + thorax)
    out[..., 10, :] = ears + 0.5 * (ears - thorax)
    return reduce_to(out, num_joints)

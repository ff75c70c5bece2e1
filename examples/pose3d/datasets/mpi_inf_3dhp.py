"""MPI-INF-3DHP test set in the PoseAug layout (``test_3dhp.npz``), for PCK / AUC.

The file holds ``pose3d`` ``(N, 16, 3)`` (millimetres) and ``pose2d`` ``(N, 16, 2)``
(already screen-normalised: w = h = 2048 for TS1-4, 1920 x 1080 for TS5-6), with the
joints reordered to the 16-joint Human3.6M layout. Only the 16-joint layout and the
``"test"`` split exist. If the file also has a per-frame sequence label (``seq``,
``sequence`` or ``seqname``), one :class:`Sequence` per label is made; otherwise one
sequence holds all frames.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from examples.pose3d.camera import normalize_screen_coordinates
from examples.pose3d.datasets.safe_npz import read_plain_npz
from examples.pose3d.errors import InputError

__all__ = ["load_3dhp", "FILE", "DEFAULT_ROOT"]

FILE = "test_3dhp.npz"
DEFAULT_ROOT = "data/3dhp"
_SEQ_KEYS = ("seq", "sequence", "seqname")


def load_3dhp(
    split: str,
    num_joints: int = 16,
    root: str | None = None,
    image_size: tuple[int, int] | None = None,
) -> list:
    """Load the MPI-INF-3DHP test file.

    Args:
        split: Must be ``"test"``.
        num_joints: Must be 16 (the file's layout).
        root: Directory holding ``test_3dhp.npz``, or the file itself (default
            ``$POSE3D_3DHP_ROOT`` or ``data/3dhp``).
        image_size: Give ``(w, h)`` only if ``pose2d`` is in pixels; it is then normalised.

    Returns:
        Sequences with 16 joints; ``poses_3d`` root-relative in mm.
    """
    from examples.pose3d.datasets import Sequence

    if split != "test":
        raise InputError(f"MPI-INF-3DHP has only the 'test' split here; got {split!r}")
    if num_joints != 16:
        raise InputError(f"test_3dhp.npz has 16 joints; got num_joints={num_joints}")
    path = Path(root or os.environ.get("POSE3D_3DHP_ROOT", DEFAULT_ROOT))
    if path.is_dir() or not path.suffix:
        path = path / FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"MPI-INF-3DHP test file {path} not found. Download the test set from "
            "https://vcai.mpi-inf.mpg.de/3dhp-dataset/ (licence of the MPI) and convert it to "
            "the PoseAug layout (test_3dhp.npz with pose3d (N,16,3) mm and pose2d (N,16,2) "
            "normalised), as described in PoseAug's DATA.md; see docs/pose3d_data.md."
        )
    data = read_plain_npz(path, "MPI-INF-3DHP file")  # pickled objects are refused
    missing = [k for k in ("pose3d", "pose2d") if k not in data]
    if missing:
        raise InputError(f"{path}: missing {missing}; has {sorted(data)}")
    try:
        pose3d = np.asarray(data["pose3d"], dtype=np.float64)
        pose2d = np.asarray(data["pose2d"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: pose3d and pose2d must be numbers") from None
    seq_key = next((k for k in _SEQ_KEYS if k in data), None)
    labels = np.asarray(data[seq_key]).astype(str) if seq_key else None
    if pose3d.ndim != 3 or pose3d.shape[1:] != (16, 3):
        raise InputError(f"{path}: pose3d must be (N, 16, 3); got {pose3d.shape}")
    if pose2d.shape != pose3d.shape[:2] + (2,):
        raise InputError(f"{path}: pose2d must be {pose3d.shape[:2] + (2,)}; got {pose2d.shape}")
    if image_size is not None:
        pose2d = normalize_screen_coordinates(pose2d, *image_size)
    elif np.nanmax(np.abs(pose2d)) > 4.0:
        raise InputError(
            f"{path}: pose2d looks like pixels (max |x| = {np.nanmax(np.abs(pose2d)):.0f}); "
            "pass image_size=(w, h) to normalise it"
        )
    rel = pose3d - pose3d[:, :1]
    thigh = float(np.nanmedian(np.linalg.norm(rel[:, 2] - rel[:, 1], axis=-1)))
    if thigh < 5.0:  # a thigh is ~400 mm: this file is in metres
        warnings.warn(f"{path}: pose3d looks like metres (thigh {thigh:.2f}); scaled to mm",
                      stacklevel=3)  # fmt: skip
        rel = rel * 1000.0
    size = tuple(image_size) if image_size is not None else (2048, 2048)
    if labels is None:
        groups = [("all", np.arange(len(rel)))]
    else:
        groups = [(str(u), np.flatnonzero(labels == u)) for u in dict.fromkeys(labels)]
    return [
        Sequence(
            name=f"3dhp/{label}",
            subject="3dhp",
            action=label,
            camera=0,
            keypoints_2d=pose2d[idx].astype(np.float32),
            poses_3d=rel[idx].astype(np.float32),
            image_size=(int(size[0]), int(size[1])),
            fps=float("nan"),
        )
        for label, idx in groups
    ]

"""Pose-lifting metrics, vectorised over frames (numpy; 100k frames take well under a second).

- MPJPE (Protocol #1): mean Euclidean joint error, in the unit of the inputs (mm here).
- PA-MPJPE (Protocol #2): MPJPE after a per-frame similarity Procrustes alignment
  (scale, rotation with the reflection fix, translation) of the prediction to the truth.
- Aggregation: frame-weighted within each action, then the unweighted mean over actions.
- PCK: percentage of joints with error below 150 mm; AUC: mean PCK over the 31 thresholds
  ``linspace(0, 150, 31)`` mm (the PoseAug / 3DHP-test convention).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

PCK_THRESHOLD_MM = 150.0
AUC_THRESHOLDS_MM = np.linspace(0.0, 150.0, 31)


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(
            f"pred and gt must both have shape (N, J, 3), got {pred.shape} and {gt.shape}"
        )
    return pred, gt


def joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-joint Euclidean errors.

    Shapes:
        - pred, gt: ``(N, J, 3)`` -> ``(N, J)``
    """
    pred, gt = _check_pair(pred, gt)
    return np.linalg.norm(pred - gt, axis=-1)


def mpjpe_per_frame(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Mean per-joint position error of each frame. Shapes: ``(N, J, 3)`` -> ``(N,)``."""
    return joint_errors(pred, gt).mean(axis=-1)


def procrustes_align(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Align each predicted frame to its ground truth by the best similarity transform.

    Solves ``min_{c, R, t} ||c R p + t - g||²`` per frame with ``R`` a proper rotation
    (``det R = +1``: the reflection fix of Umeyama 1991), in closed form from one batched SVD.

    Shapes:
        - pred, gt: ``(N, J, 3)`` -> ``(N, J, 3)``
    """
    pred, gt = _check_pair(pred, gt)
    mu_p = pred.mean(axis=1, keepdims=True)
    mu_g = gt.mean(axis=1, keepdims=True)
    p0 = pred - mu_p
    g0 = gt - mu_g
    cov = np.einsum("nji,njk->nik", g0, p0)  # sum_j g_j p_j^T, (N, 3, 3)
    u, sig, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    d[d == 0] = 1.0
    fix = np.ones_like(sig)
    fix[:, -1] = d
    rot = (u * fix[:, None, :]) @ vt  # R = U diag(1, 1, d) V^T maps p0 onto g0
    var_p = (p0**2).sum(axis=(1, 2))
    scale = (sig * fix).sum(axis=1) / np.maximum(var_p, 1e-12)
    return scale[:, None, None] * np.einsum("nik,njk->nji", rot, p0) + mu_g


def pa_mpjpe_per_frame(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """PA-MPJPE of each frame. Shapes: ``(N, J, 3)`` -> ``(N,)``."""
    return mpjpe_per_frame(procrustes_align(pred, gt), gt)


def pck(pred: np.ndarray, gt: np.ndarray, threshold: float = PCK_THRESHOLD_MM) -> float:
    """Percentage (0-100) of joints whose error is below ``threshold`` (same unit as input)."""
    return float((joint_errors(pred, gt) < threshold).mean() * 100.0)


def auc(
    pred: np.ndarray, gt: np.ndarray, thresholds: np.ndarray | Sequence[float] = AUC_THRESHOLDS_MM
) -> float:
    """Mean PCK (0-100) over ``thresholds`` (default: 31 thresholds over 0-150 mm)."""
    err = joint_errors(pred, gt).ravel()
    thresholds = np.asarray(thresholds, dtype=np.float64)
    # Sorting once makes every threshold a binary search: O((N J + T) log(N J)).
    err.sort()
    counts = np.searchsorted(err, thresholds, side="left")
    return float((counts / max(err.size, 1)).mean() * 100.0)


def group_means(values: np.ndarray, groups: Sequence[str] | np.ndarray) -> dict[str, float]:
    """Frame-weighted mean of ``values`` within each group label (insertion order kept)."""
    values = np.asarray(values, dtype=np.float64)
    groups = np.asarray(groups)
    if groups.shape != values.shape:
        raise ValueError(f"groups must have shape {values.shape}, got {groups.shape}")
    labels, first, inverse = np.unique(groups, return_index=True, return_inverse=True)
    sums = np.bincount(inverse, weights=values, minlength=len(labels))
    counts = np.bincount(inverse, minlength=len(labels))
    order = np.argsort(first)
    return {str(labels[i]): float(sums[i] / counts[i]) for i in order}


def evaluate_poses(
    pred: np.ndarray,
    gt: np.ndarray,
    actions: Sequence[str] | np.ndarray,
    clips: Sequence[str] | np.ndarray | None = None,
) -> dict[str, Any]:
    """All metrics of a prediction set (inputs in mm).

    Returns:
        dict with ``num_frames``, ``mpjpe`` and ``pa_mpjpe`` (means over actions of the
        frame-weighted per-action means), ``per_action`` {action: {mpjpe, pa_mpjpe, frames}},
        ``pck``, ``auc`` (over all joints of all frames), ``mpjpe_frames`` (plain frame mean)
        and, when ``clips`` is given, ``per_clip`` like ``per_action``.
    """
    e1 = mpjpe_per_frame(pred, gt)
    e2 = pa_mpjpe_per_frame(pred, gt)
    actions = np.asarray(actions).astype(str)

    def table(labels: np.ndarray) -> dict[str, dict[str, float]]:
        m1, m2 = group_means(e1, labels), group_means(e2, labels)
        n = {k: int(v) for k, v in zip(*np.unique(labels, return_counts=True), strict=True)}
        return {k: {"mpjpe": m1[k], "pa_mpjpe": m2[k], "frames": n[k]} for k in m1}

    per_action = table(actions)
    out: dict[str, Any] = {
        "num_frames": int(e1.size),
        "mpjpe": float(np.mean([v["mpjpe"] for v in per_action.values()])),
        "pa_mpjpe": float(np.mean([v["pa_mpjpe"] for v in per_action.values()])),
        "mpjpe_frames": float(e1.mean()),
        "pa_mpjpe_frames": float(e2.mean()),
        "pck": pck(pred, gt),
        "auc": auc(pred, gt),
        "per_action": per_action,
    }
    if clips is not None:
        out["per_clip"] = table(np.asarray(clips).astype(str))
    return out

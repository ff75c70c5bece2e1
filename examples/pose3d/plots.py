"""Pictures of the lifter (matplotlib, headless Agg backend).

3D poses are in camera coordinates (x right, y down, z forward, mm); they are drawn with
z as depth and -y as up so that people stand upright.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LEFT, RIGHT, CENTRE = "tab:blue", "tab:red", "0.3"


def _bone_colour(skeleton: Any, child: int) -> str:
    if child in skeleton.joints_left:
        return LEFT
    if child in skeleton.joints_right:
        return RIGHT
    return CENTRE


def draw_pose_2d(ax: Any, keypoints: np.ndarray, skeleton: Any, alpha: float = 1.0) -> None:
    """Draw 2D keypoints ``(J, 2)`` (screen-normalised or pixels; y points down)."""
    for child, parent in skeleton.edges():
        ax.plot(
            *keypoints[[child, parent]].T, color=_bone_colour(skeleton, child), lw=2, alpha=alpha
        )
    ax.scatter(*keypoints.T, s=8, color="k", alpha=alpha)
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xticks([])
    ax.set_yticks([])


def draw_pose_3d(
    ax: Any,
    pose: np.ndarray,
    skeleton: Any,
    linestyle: str = "-",
    alpha: float = 1.0,
    radius: float = 1000.0,
) -> None:
    """Draw a root-relative 3D pose ``(J, 3)`` in mm on a 3D axis."""
    x, y, z = pose[:, 0], pose[:, 2], -pose[:, 1]
    for child, parent in skeleton.edges():
        ax.plot(
            x[[child, parent]],
            y[[child, parent]],
            z[[child, parent]],
            linestyle,
            color=_bone_colour(skeleton, child),
            lw=2,
            alpha=alpha,
        )
    ax.set_xlim(-radius, radius)
    ax.set_ylim(-radius, radius)
    ax.set_zlim(-radius, radius)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=15.0, azim=-70.0)
    ax.set_xticklabels([])
    ax.set_yticklabels([])
    ax.set_zticklabels([])


def sample_grid(
    inputs: np.ndarray,
    targets: np.ndarray,
    preds: np.ndarray,
    skeleton: Any,
    path: str | Path,
    titles: Sequence[str] | None = None,
) -> Path:
    """Rows of (2D input, ground-truth 3D, predicted 3D) with the per-sample MPJPE."""
    n = len(inputs)
    fig = plt.figure(figsize=(9, 3 * n))
    for i in range(n):
        err = float(np.linalg.norm(preds[i] - targets[i], axis=-1).mean())
        ax = fig.add_subplot(n, 3, 3 * i + 1)
        draw_pose_2d(ax, inputs[i], skeleton)
        ax.set_title(titles[i] if titles else f"sample {i}: 2D input", fontsize=8)
        ax = fig.add_subplot(n, 3, 3 * i + 2, projection="3d")
        draw_pose_3d(ax, targets[i], skeleton)
        ax.set_title("ground truth 3D", fontsize=8)
        ax = fig.add_subplot(n, 3, 3 * i + 3, projection="3d")
        draw_pose_3d(ax, targets[i], skeleton, linestyle=":", alpha=0.35)
        draw_pose_3d(ax, preds[i], skeleton)
        ax.set_title(f"prediction (MPJPE {err:.1f} mm)", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def pose_figure(
    keypoints: np.ndarray, pose: np.ndarray, skeleton: Any, path: str | Path, title: str = ""
) -> Path:
    """One inferred frame: the 2D input next to the lifted 3D pose."""
    fig = plt.figure(figsize=(7, 3.5))
    ax = fig.add_subplot(1, 2, 1)
    draw_pose_2d(ax, keypoints, skeleton)
    ax.set_title(f"{title} 2D input".strip(), fontsize=9)
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    draw_pose_3d(ax, pose, skeleton)
    ax.set_title("lifted 3D (mm, root-relative)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def training_curves(history: list[dict[str, Any]], path: str | Path) -> Path:
    """Training loss and validation MPJPE / PA-MPJPE per epoch."""
    epochs = [r["epoch"] for r in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.plot(epochs, [float(r["train_loss"]) for r in history], marker="o")
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_ylabel("training loss (m², m)")
    a.set_title("training loss")
    b.plot(epochs, [float(r["val_mpjpe"]) for r in history], marker="o", label="MPJPE")
    b.plot(epochs, [float(r["val_pa_mpjpe"]) for r in history], marker="s", label="PA-MPJPE")
    b.set_xlabel("epoch")
    b.set_ylabel("mm")
    b.set_title("validation error")
    b.legend()
    fig.tight_layout()
    return _save(fig, path)


def activation_curves(
    xs: np.ndarray,
    ys: np.ndarray,
    path: str | Path,
    title: str = "",
    max_inputs: int = 4,
    max_outputs: int = 4,
) -> Path:
    """Learned univariate functions φ_{q,p} of a KAN layer: xs ``(in, P)``, ys ``(out, in, P)``."""
    n_in, n_out = min(max_inputs, xs.shape[0]), min(max_outputs, ys.shape[0])
    fig, axes = plt.subplots(n_out, n_in, figsize=(2.2 * n_in, 1.8 * n_out), squeeze=False)
    for q in range(n_out):
        for p in range(n_in):
            ax = axes[q][p]
            ax.plot(xs[p], ys[q, p], lw=1.5)
            ax.tick_params(labelsize=6)
            if q == 0:
                ax.set_title(f"input {p}", fontsize=7)
            if p == 0:
                ax.set_ylabel(f"output {q}", fontsize=7)
    fig.suptitle(title or "learned activation functions", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def filter_response(
    lam: np.ndarray,
    filters: dict[str, np.ndarray],
    propagation: dict[str, np.ndarray],
    path: str | Path,
    title: str = "",
) -> Path:
    """Left: the paper's filter h_s(λ) (log scale); right: the response of P = (1-s)Â + sÂ².

    Args:
        lam: eigenvalues of the normalised Laplacian, in (0, 2].
        filters: label -> h_s(lam).
        propagation: label -> (1 - s λ)(1 - λ), the eigenvalues of the propagation matrix.
        path: PNG to write.
        title: figure title.
    """
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    for label, values in filters.items():
        a.plot(lam, values, label=label)
    a.set_yscale("log")
    a.set_xlabel("eigenvalue λ of the normalised Laplacian")
    a.set_title("paper's filter h_s(λ) = 1 / ((1+s)λ - sλ²)", fontsize=8)
    a.legend(fontsize=7)
    for label, values in propagation.items():
        b.plot(lam, values, label=label)
    b.axhline(0.0, color="0.7", lw=0.8)
    b.set_xlabel("eigenvalue λ of the normalised Laplacian")
    b.set_title("propagation response (1 - sλ)(1 - λ)", fontsize=8)
    b.legend(fontsize=7)
    fig.suptitle(title or "spectral modulation", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: Any, path: str | Path) -> Path:
    # Atomically (temporary file + rename): a reader never sees a half-written picture.
    from examples.pose3d.fileio import atomic_write

    path = Path(path)
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, dpi=110, format=path.suffix[1:] or "png"))
    finally:
        plt.close(fig)
    return path

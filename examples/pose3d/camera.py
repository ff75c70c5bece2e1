"""Camera geometry: screen normalisation, world <-> camera transforms, projection.

Conventions (those of the Human3.6M tooling the field uses):

* A camera has an orientation quaternion ``R = (w, x, y, z)`` that rotates camera axes
  into world axes, and a translation ``t`` that is the camera centre in world
  coordinates. So ``X_cam = R^-1 (X_world - t)`` and ``X_world = R X_cam + t``.
* Camera axes: x right, y down, z forward (the optical axis), as OpenCV.
* Screen normalisation ``x / w * 2 - [1, h / w]`` maps ``[0, w]`` to ``[-1, 1]`` and keeps
  the aspect ratio.

Every function accepts numpy arrays or torch tensors and returns the same kind.
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC

import numpy as np
import torch

__all__ = [
    "normalize_screen_coordinates",
    "image_coordinates",
    "qrot",
    "qinverse",
    "world_to_camera",
    "camera_to_world",
    "project_to_2d",
    "look_at_quaternion",
]

ArrayLike = np.ndarray | torch.Tensor


def _check_last_dim(x: ArrayLike, size: int, name: str) -> None:
    if x.shape[-1] != size:
        raise ValueError(f"{name} must have last dimension {size}; got shape {tuple(x.shape)}")


def _like(value: object, ref: ArrayLike) -> ArrayLike:
    """Convert ``value`` to the array kind, dtype (and device) of ``ref``."""
    if isinstance(ref, torch.Tensor):
        return torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
    return np.asarray(value, dtype=ref.dtype)


def normalize_screen_coordinates(x: ArrayLike, w: float, h: float) -> ArrayLike:
    """Pixels to screen-normalised coordinates: ``x / w * 2 - [1, h / w]``.

    Args:
        x: ``(..., 2)`` pixel coordinates.
        w: Image width in pixels.
        h: Image height in pixels.

    Returns:
        ``(..., 2)``; x in ``[-1, 1]`` over the image, y scaled by the same factor.
    """
    _check_last_dim(x, 2, "x")
    if w <= 0 or h <= 0:
        raise ValueError(f"image size must be positive; got w={w}, h={h}")
    return x / w * 2 - _like([1.0, h / w], x)


def image_coordinates(x: ArrayLike, w: float, h: float) -> ArrayLike:
    """Inverse of :func:`normalize_screen_coordinates` (back to pixels)."""
    _check_last_dim(x, 2, "x")
    if w <= 0 or h <= 0:
        raise ValueError(f"image size must be positive; got w={w}, h={h}")
    return (x + _like([1.0, h / w], x)) * w / 2


def _cross(a: ArrayLike, b: ArrayLike) -> ArrayLike:
    if isinstance(a, torch.Tensor):
        return torch.cross(a, b, dim=-1)
    return np.cross(a, b)


def qinverse(q: ArrayLike) -> ArrayLike:
    """Inverse (conjugate) of unit quaternions ``(..., 4)`` in ``(w, x, y, z)`` order."""
    _check_last_dim(q, 4, "q")
    return q * _like([1.0, -1.0, -1.0, -1.0], q)


def qrot(q: ArrayLike, v: ArrayLike) -> ArrayLike:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (broadcasting)."""
    _check_last_dim(q, 4, "q")
    _check_last_dim(v, 3, "v")
    q = _like(q, v)
    shape = np.broadcast_shapes(tuple(q.shape[:-1]), tuple(v.shape[:-1]))
    if isinstance(v, torch.Tensor):
        q = q.expand(*shape, 4)
        v = v.expand(*shape, 3)
    else:
        q = np.broadcast_to(q, (*shape, 4))
        v = np.broadcast_to(v, (*shape, 3))
    w, u = q[..., :1], q[..., 1:]
    uv = _cross(u, v)
    return v + 2 * (w * uv + _cross(u, uv))


def world_to_camera(x: ArrayLike, r_quat: ArrayLike, t: ArrayLike) -> ArrayLike:
    """World to camera coordinates: ``R^-1 (X - t)``.

    Args:
        x: ``(..., 3)`` world points.
        r_quat: ``(4,)`` camera orientation quaternion ``(w, x, y, z)``.
        t: ``(3,)`` camera centre in world coordinates (same unit as ``x``).

    Returns:
        ``(..., 3)`` points in camera coordinates.
    """
    _check_last_dim(x, 3, "x")
    r_quat, t = _like(r_quat, x), _like(t, x)
    return qrot(qinverse(r_quat), x - t)


def camera_to_world(x: ArrayLike, r_quat: ArrayLike, t: ArrayLike) -> ArrayLike:
    """Camera to world coordinates: ``R X + t`` (inverse of :func:`world_to_camera`)."""
    _check_last_dim(x, 3, "x")
    r_quat, t = _like(r_quat, x), _like(t, x)
    return qrot(r_quat, x) + t


def _sum_last(x: ArrayLike) -> ArrayLike:
    if isinstance(x, torch.Tensor):
        return x.sum(-1, keepdim=True)
    return x.sum(-1, keepdims=True)


def project_to_2d(x_cam: ArrayLike, intrinsics: ArrayLike | SequenceABC[float]) -> ArrayLike:
    """Project camera-space points with a pinhole model, optionally with lens distortion.

    Args:
        x_cam: ``(..., 3)`` points in camera coordinates, ``z > 0`` in front.
        intrinsics: ``(fx, fy, cx, cy)`` or ``(fx, fy, cx, cy, k1, k2, k3, p1, p2)``
            (radial ``k``, tangential ``p``, in the form of the Human3.6M calibration:
            ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6 + p . x) + p r^2`` on ``x = X/Z``),
            in the unit wanted for the output
            (pixels, or screen-normalised if focal and centre were normalised).

    Returns:
        ``(..., 2)`` image coordinates.
    """
    _check_last_dim(x_cam, 3, "x_cam")
    k = _like(intrinsics, x_cam)
    if k.shape[-1] not in (4, 9):
        raise ValueError(f"intrinsics must have 4 or 9 values; got shape {tuple(k.shape)}")
    z = x_cam[..., 2:3]
    # Clamping keeps points behind the camera finite; callers check depth if it matters.
    z = z.clamp(min=1e-6) if isinstance(z, torch.Tensor) else np.clip(z, 1e-6, None)
    xy = x_cam[..., :2] / z
    if k.shape[-1] == 9:
        # The Human3.6M calibration's model: x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6 + p.x) + p r^2.
        r2 = _sum_last(xy**2)
        radial = 1 + k[..., 4:5] * r2 + k[..., 5:6] * r2**2 + k[..., 6:7] * r2**3
        p = k[..., 7:9]
        xy = xy * (radial + _sum_last(xy * p)) + p * r2
    return k[..., :2] * xy + k[..., 2:4]


def look_at_quaternion(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Orientation quaternion of a camera at ``eye`` whose optical axis points at ``target``.

    Args:
        eye: ``(3,)`` camera centre (world).
        target: ``(3,)`` point to look at (world).
        up: ``(3,)`` world up direction; the image's y axis (down) is opposite to it.

    Returns:
        ``(4,)`` float64 quaternion ``(w, x, y, z)`` rotating camera axes into world axes.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("the viewing direction must not be parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return matrix_to_quaternion(np.stack([x, y, z], axis=1))


def matrix_to_quaternion(m: np.ndarray) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` (w >= 0) of a 3x3 rotation matrix (numpy, float64)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"expected a 3x3 rotation matrix; got shape {m.shape}")
    tr = np.trace(m)
    # Branch on the largest diagonal term for numerical stability (Shepperd's method).
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q

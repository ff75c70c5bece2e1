"""``infer``: lift 2D keypoints in pixels (COCO-17 or Human3.6M order) to 3D poses."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

HELP = "Lift 2D keypoints (npz/JSON, pixels, COCO-17 or Human3.6M order) to 3D (npz/JSON/PNG)."

COCO17_NAMES = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip


def coco17_to_h36m17(kp: np.ndarray) -> np.ndarray:
    """Map COCO-17 keypoints ``(..., 17, 2)`` to the 17-joint Human3.6M layout.

    Joints COCO lacks are derived: Hip = mid-hips, Thorax = mid-shoulders, Spine = midway
    between them, Neck/Nose = nose, Head = the centre of eyes and ears (an approximation:
    Human3.6M's head joint sits a little higher).
    """
    kp = np.asarray(kp, dtype=np.float32)
    if kp.shape[-2:] != (17, 2):
        raise ValueError(f"COCO-17 keypoints must have shape (..., 17, 2), got {kp.shape}")
    hip = 0.5 * (kp[..., 11, :] + kp[..., 12, :])
    thorax = 0.5 * (kp[..., 5, :] + kp[..., 6, :])
    head = kp[..., 1:5, :].mean(axis=-2)
    joints = [
        hip,
        kp[..., 12, :],
        kp[..., 14, :],
        kp[..., 16, :],
        kp[..., 11, :],
        kp[..., 13, :],
        kp[..., 15, :],
        0.5 * (hip + thorax),
        thorax,
        kp[..., 0, :],
        head,
        kp[..., 5, :],
        kp[..., 7, :],
        kp[..., 9, :],
        kp[..., 6, :],
        kp[..., 8, :],
        kp[..., 10, :],
    ]
    return np.stack(joints, axis=-2)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        required=True,
        metavar="PATH",
        help="checkpoint file or run folder (best.pt)",
    )
    parser.add_argument(
        "--input",
        required=True,
        metavar="FILE",
        help="npz or JSON with 'keypoints' (or 'keypoints_2d'): (T, J, 2) or "
        "(J, 2) pixels, optional 'image_size' [w, h]",
    )
    parser.add_argument(
        "--layout",
        choices=("auto", "h36m", "coco17"),
        default="auto",
        help="joint order of the input; auto: 16 joints = Human3.6M-16, 17 joints = --assume17",
    )
    parser.add_argument(
        "--assume17",
        choices=("h36m", "coco17"),
        default="h36m",
        help="how --layout auto reads 17-joint input",
    )
    parser.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        metavar=("W", "H"),
        default=None,
        help="image size in pixels (default: the file's image_size)",
    )
    parser.add_argument(
        "--frames",
        type=int,
        nargs="*",
        default=[0],
        help="frame indices to render as PNG (none: no pictures)",
    )
    parser.add_argument(
        "--flip-test",
        default=None,
        action=argparse.BooleanOptionalAction,
        help="test-time flip averaging (default: as in training)",
    )
    parser.add_argument("--out", default="outputs/infer", metavar="DIR", help="output folder")


def read_keypoints(path: str | Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Keypoints ``(T, J, 2)`` in pixels and the image size stored with them (if any)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"input file not found: {path}")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:  # never unpickle user files
            store: dict[str, Any] = {k: data[k] for k in data.files}
    elif path.suffix == ".json":
        store = json.loads(path.read_text())
    else:
        raise ValueError(f"input must be .npz or .json, got {path.name!r}")
    key = next((k for k in ("keypoints", "keypoints_2d") if k in store), None)
    if key is None:
        raise ValueError(
            f"{path} has no 'keypoints' or 'keypoints_2d' entry; found {sorted(store)}"
        )
    kp = np.asarray(store[key], dtype=np.float32)
    if kp.ndim == 2:
        kp = kp[None]
    if kp.ndim != 3 or kp.shape[-1] != 2:
        raise ValueError(f"keypoints must have shape (T, J, 2) or (J, 2), got {kp.shape}")
    size = store.get("image_size")
    return kp, (None if size is None else (int(np.ravel(size)[0]), int(np.ravel(size)[1])))


def to_model_layout(
    kp: np.ndarray, layout: str, num_joints: int, assume17: str = "h36m"
) -> np.ndarray:
    """Convert ``(T, J_in, 2)`` keypoints to the model's Human3.6M layout."""
    from examples.pose3d.skeleton import reduce_to

    j = kp.shape[1]
    if layout == "auto":
        layout = {16: "h36m", 17: assume17}.get(j, "")
        if not layout:
            raise ValueError(
                f"cannot guess the layout of {j}-joint keypoints: expected 16 "
                f"(Human3.6M-16) or 17 (Human3.6M-17 or COCO-17)"
            )
    if layout == "coco17":
        kp = coco17_to_h36m17(kp)
        j = 17
    if j == num_joints:
        return kp
    if j == 17 and num_joints == 16:
        return np.asarray(reduce_to(kp, 16))
    raise ValueError(f"the model expects {num_joints} joints, the input has {j} (layout {layout})")


def main(args: argparse.Namespace) -> int:
    import time

    from examples.pose3d import plots
    from examples.pose3d.camera import normalize_screen_coordinates
    from examples.pose3d.skeleton import get_skeleton
    from examples.pose3d.trainer import load_trained_model, predict

    model, config, _ = load_trained_model(args.checkpoint)
    kp_px, size = read_keypoints(args.input)
    if args.image_size is not None:
        size = tuple(args.image_size)
    if size is None:
        raise ValueError(
            "the image size is unknown: pass --image-size W H or store "
            "'image_size' in the input file"
        )
    kp_px = to_model_layout(kp_px, args.layout, config.num_joints, args.assume17)
    kp = np.asarray(normalize_screen_coordinates(kp_px, w=size[0], h=size[1]), dtype=np.float32)
    skeleton = get_skeleton(config.num_joints)
    flip = config.flip_test if args.flip_test is None else args.flip_test
    t0 = time.perf_counter()
    poses = predict(model, kp, skeleton, flip)
    elapsed = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(
        out / "poses_3d.npz",
        poses_3d=poses,
        keypoints_2d=kp_px,
        joint_names=np.array(skeleton.names),
        image_size=np.array(size),
    )
    (out / "poses_3d.json").write_text(
        json.dumps(
            {
                "unit": "mm, root-relative, camera coordinates",
                "joint_names": list(skeleton.names),
                "poses_3d": np.round(poses, 2).tolist(),
            }
        )
    )
    for f in args.frames:
        if not -len(poses) <= f < len(poses):
            raise ValueError(f"frame {f} out of range: the input has {len(poses)} frames")
        path = plots.pose_figure(
            kp_px[f],
            poses[f],
            skeleton,
            out / f"frame-{f % len(poses):05d}.png",
            title=f"frame {f}",
        )
        print(f"wrote {path}")
    print(
        f"lifted {len(poses)} frames in {elapsed:.3f}s ({len(poses) / max(elapsed, 1e-9):.0f} "
        f"frames/s); wrote {out / 'poses_3d.npz'} and {out / 'poses_3d.json'}"
    )
    return 0

"""``infer``: lift 2D keypoints in pixels (COCO-17 or Human3.6M order) to 3D poses."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

HELP = "Lift 2D keypoints (npz/JSON, pixels, COCO-17 or Human3.6M order) to 3D (npz/JSON/PNG)."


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
        help="npz or JSON with 'keypoints_2d' (or 'keypoints'): (T, J, 2) or (J, 2) pixels, "
        "optional 'image_size' [w, h] and 'joint_order' ('h36m' or 'coco'); files of the "
        "custom format (docs/pose3d_data.md) qualify",
    )
    parser.add_argument(
        "--layout",
        choices=("auto", "h36m", "coco17"),
        default="auto",
        help="joint order of the input; auto: the file's joint_order, else 16 joints = "
        "Human3.6M-16 and 17 joints = --assume17",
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


def read_keypoints(path: str | Path) -> tuple[np.ndarray, tuple[int, int] | None, str | None]:
    """Keypoints ``(T, J, 2)`` in pixels, and the image size and joint order stored with them."""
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
    key = next((k for k in ("keypoints_2d", "keypoints") if k in store), None)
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
    if size is not None:
        size = np.ravel(np.asarray(size))
        if size.shape != (2,) or (size <= 0).any():
            raise ValueError(f"image_size must be (w, h) > 0, got {store['image_size']}")
        size = (int(size[0]), int(size[1]))
    order = store.get("joint_order")
    order = None if order is None else {"coco": "coco17"}.get(str(order), str(order))
    return kp, size, order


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
        from examples.pose3d.datasets.coco import coco_to_h36m

        if j != 17:
            raise ValueError(f"COCO-17 input needs 17 joints, got {j}")
        return coco_to_h36m(kp, num_joints).astype(np.float32)
    if layout != "h36m":
        raise ValueError(f"layout must be 'h36m' or 'coco17', got {layout!r}")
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
    kp_px, size, order = read_keypoints(args.input)
    if args.image_size is not None:
        size = tuple(args.image_size)
    if size is None:
        raise ValueError(
            "the image size is unknown: pass --image-size W H or store "
            "'image_size' in the input file"
        )
    layout = order if args.layout == "auto" and order else args.layout
    kp_px = to_model_layout(kp_px, layout, config.num_joints, args.assume17)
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

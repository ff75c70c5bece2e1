"""Human3.6M from the field's preprocessed files, read without unpickling anything unsafe.

Files (brought by the user, put in ``root``, default ``data/h36m``):

* ``data_3d_h36m.npz``: ``positions_3d`` = {subject: {take: (T, 32, 3) world metres}}
  (a 17-joint version is accepted too).
* ``data_2d_h36m_gt.npz`` (``dataset="h36m"``) or ``data_2d_h36m_cpn_ft_h36m_dbb.npz``
  (``dataset="h36m-cpn"``): ``positions_2d`` = {subject: {take: [4 x (T, J, 2) pixels]}}
  and ``metadata`` (``num_joints``, ``keypoints_symmetry``), J = 17 or 16.

Protocol: train S1 S5 S6 S7 S8, test S9 S11, all four cameras, all frames (50 Hz); the
3D target is root-relative in camera coordinates (mm). The validation split is held
out of the training subjects (the last ``val_fraction`` of every take by default, or
whole subjects with ``val_subjects``), so checkpoints are never chosen on S9/S11.

Cameras: the world->camera rotation of each (subject, camera) comes from a camera file
the user supplies (``camera_file=path.json``), or else is *estimated* from the files
themselves: the 2D file's keypoints are projections of the 3D file's joints, so a
direct linear transform over all of a subject's frames recovers each camera's
projection matrix (intrinsics, rotation, translation). See ``docs/pose3d_data.md``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from examples.pose3d.camera import normalize_screen_coordinates, project_to_2d, qinverse
from examples.pose3d.datasets.safe_npz import load_npz
from examples.pose3d.errors import InputError
from examples.pose3d.fileio import read_json
from examples.pose3d.skeleton import get_skeleton, reduce_to

__all__ = [
    "TRAIN_SUBJECTS",
    "TEST_SUBJECTS",
    "ACTIONS",
    "H36M_32_TO_17",
    "RESOLUTIONS",
    "action_of",
    "estimate_camera",
    "load_h36m_gt",
    "load_h36m_cpn",
]

TRAIN_SUBJECTS = ("S1", "S5", "S6", "S7", "S8")
TEST_SUBJECTS = ("S9", "S11")
ACTIONS = (
    "Directions", "Discussion", "Eating", "Greeting", "Phoning", "Photo", "Posing",
    "Purchases", "Sitting", "SittingDown", "Smoking", "Waiting", "WalkDog", "Walking",
    "WalkTogether",
)  # fmt: skip
_ACTION_ALIASES = {"TakingPhoto": "Photo", "WalkingDog": "WalkDog"}
#: Joints of the 32-joint mocap skeleton kept by the 17-joint layout.
H36M_32_TO_17 = [0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27]
#: Image size (w, h) of the four cameras, in the files' camera order.
RESOLUTIONS = ((1000, 1002), (1000, 1000), (1000, 1000), (1000, 1002))
#: Takes the field leaves out (damaged recording).
CORRUPTED = {("S11", "Directions")}
FILE_3D = "data_3d_h36m.npz"
FILE_2D = {"gt": "data_2d_h36m_gt.npz", "cpn": "data_2d_h36m_cpn_ft_h36m_dbb.npz"}
DEFAULT_ROOT = "data/h36m"

_HOW_TO_GET = (
    "Human3.6M is not redistributable: register at http://vision.imar.ro/human3.6m and "
    "download the poses, then build data_3d_h36m.npz and data_2d_h36m_gt.npz with "
    "VideoPose3D's data/prepare_data_h36m.py; the CPN detections "
    "data_2d_h36m_cpn_ft_h36m_dbb.npz are linked from VideoPose3D's DATASETS.md. Put the "
    "files in {root} (or pass root= / --data-root). See docs/pose3d_data.md."
)


def action_of(take: str) -> str:
    """Action label of a take name: up to the first space, with the usual renames."""
    name = take.split(" ")[0]
    return _ACTION_ALIASES.get(name, name)


def _file(root: Path, name: str) -> Path:
    path = root / name
    if not path.is_file():
        how = _HOW_TO_GET.format(root=root)
        raise FileNotFoundError(f"Human3.6M file {path} not found. {how}")
    return path


def _rq(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition ``m = K @ R`` with K upper triangular (positive diagonal), R orthogonal."""
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ m).T)
    k = flip @ r.T @ flip
    rot = flip @ q.T
    signs = np.diag(np.sign(np.diag(k)))
    return k @ signs, signs @ rot


def estimate_camera(
    points_3d: np.ndarray, points_2d: np.ndarray, refine: bool = True, distortion: bool = True
) -> dict[str, np.ndarray]:
    """Fit a camera to 3D-2D correspondences.

    A normalised direct linear transform gives the projection matrix, split into
    intrinsics and pose by an RQ decomposition; then (``distortion=True``, needs scipy)
    a robust least-squares fit refines pose, intrinsics and the radial/tangential
    distortion of :func:`~examples.pose3d.camera.project_to_2d`, the model of the
    Human3.6M calibration that produced the field's 2D files.

    Args:
        points_3d: ``(N, 3)`` world points (any unit).
        points_2d: ``(N, 2)`` their pixel positions, ``N >= 6``.
        refine: Refit the linear solution once without points whose error exceeds 3x
            the median.
        distortion: Refine with lens distortion (non-linear; scipy).

    Returns:
        ``{"R": (3, 3) world->camera rotation, "t": (3,) translation (unit of points_3d),
        "intrinsics": (4,) fx, fy, cx, cy, "distortion": (5,) k1 k2 k3 p1 p2,
        "rms_px": () reprojection error}``.
    """
    x3 = np.asarray(points_3d, dtype=np.float64)
    x2 = np.asarray(points_2d, dtype=np.float64)
    if x3.shape[0] < 6 or x3.shape[0] != x2.shape[0]:
        raise InputError(f"need >= 6 matching points; got {x3.shape} and {x2.shape}")
    # Hartley normalisation keeps the linear system well conditioned.
    m3, m2 = x3.mean(0), x2.mean(0)
    s3 = np.sqrt(3) / np.linalg.norm(x3 - m3, axis=1).mean()
    s2 = np.sqrt(2) / np.linalg.norm(x2 - m2, axis=1).mean()
    t3 = np.diag([s3, s3, s3, 1.0])
    t3[:3, 3] = -s3 * m3
    t2 = np.diag([s2, s2, 1.0])
    t2[:2, 2] = -s2 * m2
    h3 = np.c_[(x3 - m3) * s3, np.ones(len(x3))]
    u, v = ((x2 - m2) * s2).T
    zeros = np.zeros_like(h3)
    a = np.concatenate(
        [np.c_[h3, zeros, -u[:, None] * h3], np.c_[zeros, h3, -v[:, None] * h3]], axis=0
    )
    p = np.linalg.svd(a, full_matrices=False)[2][-1].reshape(3, 4)
    if refine:
        # One robust pass: refit without the worst points (detector outliers).
        q = np.c_[(x3 - m3) * s3, np.ones(len(x3))] @ p.T
        err = np.linalg.norm(q[:, :2] / q[:, 2:] - (x2 - m2) * s2, axis=1)
        keep = err <= 3.0 * np.median(err) + 1e-12
        if 6 <= keep.sum() < len(keep):
            p = np.linalg.svd(a[np.r_[keep, keep]], full_matrices=False)[2][-1].reshape(3, 4)
    p = np.linalg.inv(t2) @ p @ t3
    if np.linalg.det(p[:, :3]) < 0:  # the null vector's sign is arbitrary
        p = -p
    k, rot = _rq(p[:, :3])
    t = np.linalg.solve(k, p[:, 3])
    k = k / k[2, 2]
    if np.median((x3 @ rot.T + t)[:, 2]) < 0:
        raise InputError("camera fit put the subject behind the camera: 2D and 3D do not match")
    intr = np.r_[k[0, 0], k[1, 1], k[0, 2], k[1, 2], np.zeros(5)]
    if distortion:
        rot, t, intr = _refine(x3, x2, rot, t, intr)
    proj = project_to_2d(x3 @ rot.T + t, intr)
    rms = np.sqrt(((proj - x2) ** 2).sum(-1).mean())
    return {"R": rot, "t": t, "intrinsics": intr[:4], "distortion": intr[4:],
            "rms_px": np.array(rms)}  # fmt: skip


def _refine(
    x3: np.ndarray, x2: np.ndarray, rot: np.ndarray, t: np.ndarray, intr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares refinement of pose, intrinsics and lens distortion.

    Meant for exact projections: on detections (noise, outliers) the distortion terms
    overfit, so :func:`_load` fits cameras on the ground-truth 2D file.
    """
    try:
        from scipy.optimize import least_squares
        from scipy.spatial.transform import Rotation
    except ImportError:  # scipy is optional: keep the linear, distortion-free fit
        warnings.warn("scipy not installed: camera fit ignores lens distortion", stacklevel=3)
        return rot, t, intr
    scale = np.r_[np.ones(3), np.full(3, 1000.0), np.full(4, 1000.0), np.full(5, 0.1)]

    def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = z * scale
        return Rotation.from_rotvec(z[:3]).as_matrix(), z[3:6], z[6:]

    def residual(z: np.ndarray) -> np.ndarray:
        r, tt, kk = unpack(z)
        return (project_to_2d(x3 @ r.T + tt, kk) - x2).ravel()

    z0 = np.r_[Rotation.from_matrix(rot).as_rotvec(), t, intr] / scale
    # Levenberg-Marquardt: exact projections (ground-truth 2D) converge in a few steps.
    fit = least_squares(residual, z0, method="lm")
    return unpack(fit.x)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _read_camera_file(path: Path) -> dict[str, list[dict[str, object]]]:
    """JSON ``{subject: [4 x {"orientation": [w,x,y,z], "translation": [x,y,z] mm, ...}]}``."""
    if not path.is_file():
        raise FileNotFoundError(f"camera file {path} not found")
    data = read_json(path, "camera file")
    if not isinstance(data, dict):
        raise InputError(f"camera file {path} must hold a mapping, got {type(data).__name__}")
    cams: dict[str, list[dict[str, object]]] = {}
    for subject, entries in data.items():
        if not isinstance(entries, list) or len(entries) != 4:
            raise InputError(f"{path}: {subject} must list 4 cameras; got {entries!r:.80}")
        cams[subject] = []
        for i, entry in enumerate(entries):
            if "orientation" not in entry or "translation" not in entry:
                raise InputError(f"{path}: {subject} camera {i} needs orientation and translation")
            orient = np.asarray(entry["orientation"], dtype=np.float64)
            centre = np.asarray(entry["translation"], dtype=np.float64)
            rot = _quat_to_matrix(qinverse(orient))  # world -> camera
            cam: dict[str, object] = {"R": rot, "t": -rot @ centre}
            if "focal_length" in entry and "center" in entry:
                cam["intrinsics"] = np.r_[entry["focal_length"], entry["center"]].astype(float)
            if "res_w" in entry and "res_h" in entry:
                cam["image_size"] = (int(entry["res_w"]), int(entry["res_h"]))
            cams[subject].append(cam)
    return cams


def _check_layout(positions_2d: object, metadata: object, path: Path) -> int:
    if not isinstance(positions_2d, dict) or not positions_2d:
        raise InputError(f"{path}: positions_2d must be a non-empty dict of subjects")
    first = next(iter(next(iter(positions_2d.values())).values()))
    if not isinstance(first, (list, tuple)) or len(first) != 4:
        raise InputError(f"{path}: each take must hold 4 camera arrays (T, J, 2)")
    num = int(first[0].shape[1])
    if num not in (16, 17):
        raise InputError(f"{path}: expected 16 or 17 joints in the 2D keypoints; got {num}")
    if isinstance(metadata, dict):
        meta_num = int(metadata.get("num_joints", num))
        if meta_num != num:
            raise InputError(f"{path}: metadata says {meta_num} joints, arrays have {num}")
        sym = metadata.get("keypoints_symmetry")
        skel = get_skeleton(num)
        if sym is not None and [list(map(int, s)) for s in sym] != [
            skel.joints_left,
            skel.joints_right,
        ]:
            raise InputError(
                f"{path}: keypoints_symmetry {sym} is not the Human3.6M {num}-joint layout "
                f"(left {skel.joints_left}, right {skel.joints_right})"
            )
    return num


def _poses_17_mm(array: object, where: str) -> np.ndarray:
    arr = np.asarray(array, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[1] not in (32, 17):
        raise InputError(f"{where}: expected 3D poses (T, 32 or 17, 3); got {arr.shape}")
    if arr.shape[1] == 32:
        arr = arr[:, H36M_32_TO_17]
    return arr * 1000.0  # metres -> millimetres


def _select(names: list[str] | tuple[str, ...] | None, valid: tuple[str, ...], what: str) -> tuple:
    if names is None:
        return valid
    names = (names,) if isinstance(names, str) else tuple(names)
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise InputError(f"unknown {what} {unknown}; expected some of {list(valid)}")
    return names


def _load(
    kind: str,
    split: str,
    num_joints: int = 16,
    root: str | None = None,
    subjects: list[str] | None = None,
    actions: list[str] | None = None,
    camera_file: str | None = None,
    cameras: list[int] | tuple[int, ...] | None = None,
    val_fraction: float = 0.1,
    val_subjects: list[str] | None = None,
    keep_corrupted: bool = False,
) -> list:
    from examples.pose3d.datasets import Sequence, _check_finite

    root_dir = Path(root or os.environ.get("POSE3D_H36M_ROOT", DEFAULT_ROOT))
    path_3d, path_2d = _file(root_dir, FILE_3D), _file(root_dir, FILE_2D[kind])
    if not 0.0 <= val_fraction < 1.0:
        raise InputError(f"val_fraction must be in [0, 1); got {val_fraction}")
    held = _select(val_subjects, TRAIN_SUBJECTS, "validation subject") if val_subjects else ()
    if split == "test":
        pool = TEST_SUBJECTS
    elif split == "val" and held:
        pool = held
    else:
        pool = tuple(s for s in TRAIN_SUBJECTS if s not in held)
    wanted = _select(subjects, TRAIN_SUBJECTS + TEST_SUBJECTS, "subject")
    chosen = [s for s in pool if s in wanted]
    wanted_actions = _select(actions, ACTIONS, "action")

    positions_3d = load_npz(path_3d, ["positions_3d"])["positions_3d"]
    if not isinstance(positions_3d, dict):
        raise InputError(f"{path_3d}: positions_3d must be a dict {{subject: {{take: array}}}}")
    data_2d = load_npz(path_2d, ["positions_2d", "metadata"])
    positions_2d, metadata = data_2d["positions_2d"], data_2d["metadata"]
    file_joints = _check_layout(positions_2d, metadata, path_2d)
    if num_joints == 17 and file_joints == 16:
        raise InputError(
            f"{path_2d} has 16 joints (the variant without Neck/Nose); use num_joints=16"
        )
    camera_table = _read_camera_file(Path(camera_file)) if camera_file else None
    cam_ids = [0, 1, 2, 3] if cameras is None else [int(c) for c in cameras]
    if any(not 0 <= c < 4 for c in cam_ids):
        raise InputError(f"Human3.6M camera indices must be in 0..3; got {list(cameras)}")
    # Cameras are fitted on exact projections: the ground-truth 2D file when it is there
    # (also for CPN inputs), else the detections themselves without lens distortion.
    fit_path = root_dir / FILE_2D["gt"]
    fit_views: dict | None = None
    if camera_table is None and kind == "cpn":
        if fit_path.is_file():
            fit_views = load_npz(fit_path, ["positions_2d"])["positions_2d"]
            fit_joints = _check_layout(fit_views, None, fit_path)
        else:
            warnings.warn(
                f"{fit_path.name} not found: fitting cameras on CPN detections without lens "
                "distortion (targets less exact); pass camera_file= for exact ones",
                stacklevel=3,
            )
            fit_path = path_2d

    sequences = []
    for subject in chosen:
        if subject not in positions_3d and subjects is None:
            # A partial file (some subjects only) still loads; asked-for subjects must exist.
            warnings.warn(f"{path_3d.name} has no {subject}; skipped", stacklevel=3)
            continue
        if subject not in positions_3d or subject not in positions_2d:
            raise InputError(
                f"subject {subject} missing from {path_3d.name} or {path_2d.name}; "
                f"they hold {sorted(positions_3d)} and {sorted(positions_2d)}"
            )
        takes = sorted(
            t
            for t in positions_3d[subject]
            if action_of(t) in wanted_actions and (keep_corrupted or (subject, t) not in CORRUPTED)
        )
        unknown = sorted({action_of(t) for t in positions_3d[subject]} - set(ACTIONS))
        if unknown:
            raise InputError(f"{path_3d}: {subject} has unknown actions {unknown}")
        world: dict[str, np.ndarray] = {}
        views: dict[str, list[np.ndarray]] = {}
        for take in takes:
            world[take] = _poses_17_mm(positions_3d[subject][take], f"{subject}/{take}")
            _check_finite(world[take], f"{subject}/{take}", "3D poses")
            if take not in positions_2d[subject]:
                raise InputError(f"{path_2d.name} lacks {subject}/{take}")
            views[take] = []
            for c, kp in enumerate(positions_2d[subject][take]):
                kp = np.asarray(kp, dtype=np.float64)
                if kp.shape[0] < world[take].shape[0]:
                    raise InputError(
                        f"{subject}/{take}/cam{c}: 2D has {kp.shape[0]} frames, 3D has "
                        f"{world[take].shape[0]}; the files do not match"
                    )
                # Detections can outlast the mocap: trim to it, as the field does.
                kp = kp[: world[take].shape[0]]
                _check_finite(kp, f"{subject}/{take}/cam{c}", "keypoints_2d")
                views[take].append(kp if file_joints == num_joints else reduce_to(kp, num_joints))
        fit_source = views
        if fit_views is not None:
            missing = [t for t in takes if t not in fit_views.get(subject, {})]
            if missing:
                raise InputError(f"{fit_path.name} lacks {subject} takes {missing}")
            fit_source = {
                t: [_fit_view(v, world[t], fit_joints, num_joints) for v in fit_views[subject][t]]
                for t in takes
            }
        for c in cam_ids:
            if camera_table is not None:
                cam = _table_camera(camera_table, subject, c)
            else:
                key = (str(fit_path), fit_path.stat().st_mtime_ns, subject, c, num_joints,
                       tuple(takes))  # fmt: skip
                if key not in _CAMERA_CACHE:
                    exact = fit_path.name == FILE_2D["gt"]
                    _CAMERA_CACHE[key] = _fit_camera(
                        subject, c, world, fit_source, num_joints, distortion=exact
                    )
                cam = _CAMERA_CACHE[key]
            w, h = cam.get("image_size", RESOLUTIONS[c])
            for take in takes:
                xyz = world[take] @ cam["R"].T + cam["t"]
                rel = reduce_to(xyz - xyz[:, :1], num_joints)
                kp = normalize_screen_coordinates(views[take][c], w, h)
                start, stop = 0, len(rel)
                cut = int(round(len(rel) * (1.0 - val_fraction))) if not held else len(rel)
                suffix = ""
                if split == "train":
                    stop = cut
                elif split == "val" and not held:
                    start, suffix = cut, "[val]"
                if stop - start <= 0:
                    continue
                sequences.append(
                    Sequence(
                        name=f"{subject}/{take}/cam{c}{suffix}",
                        subject=subject,
                        action=action_of(take),
                        camera=c,
                        keypoints_2d=kp[start:stop].astype(np.float32),
                        poses_3d=rel[start:stop].astype(np.float32),
                        image_size=(int(w), int(h)),
                        fps=50.0,
                        intrinsics=np.asarray(cam["intrinsics"], dtype=np.float32),
                    )
                )
    if not sequences:
        raise InputError(f"no Human3.6M sequences for split {split!r} with these filters")
    return sequences


def _fit_view(kp: object, world: np.ndarray, file_joints: int, num_joints: int) -> np.ndarray:
    kp = np.asarray(kp, dtype=np.float64)[: world.shape[0]]
    return kp if file_joints == num_joints else reduce_to(kp, num_joints)


def _table_camera(table: dict, subject: str, c: int) -> dict[str, object]:
    if subject not in table:
        raise InputError(f"camera file has no entry for {subject}; it has {sorted(table)}")
    cam = dict(table[subject][c])
    cam.setdefault("intrinsics", np.full(4, np.nan))
    return cam


#: Fitted cameras, keyed by fitting file (path, mtime), subject, camera, joints, takes:
#: loading train, val and test in one process fits each camera once.
_CAMERA_CACHE: dict[tuple, dict[str, np.ndarray]] = {}


def _fit_camera(
    subject: str,
    c: int,
    world: dict[str, np.ndarray],
    views: dict[str, list[np.ndarray]],
    num_joints: int,
    distortion: bool,
) -> dict[str, np.ndarray]:
    # Fit on every take of the subject; ~200 evenly spaced frames (3,400 points) pin the
    # 15 camera parameters down, and keep the fit well under a second.
    x3 = np.concatenate([reduce_to(world[t], num_joints) for t in world])
    x2 = np.concatenate([views[t][c] for t in world])
    if x3.shape[0] == 0:
        raise InputError(f"{subject}: no frames to estimate camera {c} from")
    idx = np.linspace(0, x3.shape[0] - 1, min(200, x3.shape[0])).round().astype(int)
    return estimate_camera(x3[idx].reshape(-1, 3), x2[idx].reshape(-1, 2), distortion=distortion)


def load_h36m_gt(split: str, num_joints: int = 16, root: str | None = None, **options) -> list:
    """Human3.6M with ground-truth 2D (``data_2d_h36m_gt.npz``).

    Args:
        split: ``"train"`` (S1 S5 S6 S7 S8 less validation), ``"val"``, ``"test"`` (S9 S11).
        num_joints: 16 or 17 (17 needs the 17-joint 2D file).
        root: Directory of the files (default ``$POSE3D_H36M_ROOT`` or ``data/h36m``).
        **options: ``subjects``, ``actions``, ``cameras`` (camera indices; filters),
            ``camera_file`` (camera JSON; default: estimated from the files),
            ``val_fraction`` (tail of each training take held out for validation, default
            0.1), ``val_subjects`` (hold out whole training subjects instead),
            ``keep_corrupted`` (keep S11 Directions).

    Returns:
        One sequence per (subject, take, camera).
    """
    return _load("gt", split, num_joints, root, **options)


def load_h36m_cpn(split: str, num_joints: int = 16, root: str | None = None, **options) -> list:
    """Human3.6M with CPN-detected 2D (``data_2d_h36m_cpn_ft_h36m_dbb.npz``); see
    :func:`load_h36m_gt` for the options."""
    return _load("cpn", split, num_joints, root, **options)

"""Human3.6M loading from small files built in exactly the field's layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from examples.pose3d.camera import look_at_quaternion, project_to_2d, world_to_camera
from examples.pose3d.datasets import load_sequences
from examples.pose3d.datasets.embedded import load_clips
from examples.pose3d.datasets.h36m import H36M_32_TO_17, action_of, estimate_camera

SYMMETRY = {17: [[4, 5, 6, 11, 12, 13], [1, 2, 3, 14, 15, 16]],
            16: [[4, 5, 6, 10, 11, 12], [1, 2, 3, 13, 14, 15]]}  # fmt: skip
TAKES = {
    "S1": ["Walking 1", "Directions", "TakingPhoto"],
    "S5": ["Walking"],
    "S6": ["Eating 2"],
    "S7": ["Phoning"],
    "S8": ["Sitting 1"],
    "S9": ["Walking 1", "WalkingDog"],
    "S11": ["Directions", "Walking"],
}
RES = [(1000, 1002), (1000, 1000), (1000, 1000), (1000, 1002)]
INTR = [[1145.0, 1144.0, 512.0, 515.0], [1149.0, 1147.0, 508.0, 508.0],
        [1149.0, 1148.0, 519.0, 501.0], [1145.0, 1144.0, 515.0, 502.0]]  # fmt: skip


def _cameras(subject: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Four cameras (orientation quaternion, centre in mm), differing per subject."""
    shift = 10.0 * int(subject[1:])
    out = []
    for c in range(4):
        az = np.deg2rad(45 + 90 * c + shift)
        eye = np.array([4500 * np.cos(az), 4500 * np.sin(az), 1500.0 + 50 * c])
        out.append((look_at_quaternion(eye, [0, 0, 900.0], [0, 0, 1.0]), eye))
    return out


def _world_32(clip: np.ndarray) -> np.ndarray:
    """(T, 17, 3) mm -> (T, 32, 3) metres with the unused joints filled in."""
    out = np.repeat(clip[:, :1], 32, axis=1)
    out[:, H36M_32_TO_17] = clip
    out = out - np.r_[clip[:, 0, :2].mean(0), 0.0]  # centre the take in the room
    return (out / 1000.0).astype(np.float32)


def build_files(root: Path, num_joints: int = 17, cpn_extra: int = 0) -> dict:
    """Write data_3d_h36m.npz, data_2d_h36m_gt.npz and the CPN file under ``root``."""
    clips = load_clips()
    pool = [c["poses"][:40] for c in clips.values() if c["source"] == "deepmimic"]
    positions_3d, positions_2d, cpn, truth = {}, {}, {}, {}
    i = 0
    for subject, takes in TAKES.items():
        positions_3d[subject], positions_2d[subject], cpn[subject] = {}, {}, {}
        for take in takes:
            world = _world_32(pool[i % len(pool)])
            i += 1
            positions_3d[subject][take] = world
            views, long_views = [], []
            for c, (quat, eye) in enumerate(_cameras(subject)):
                xyz = world_to_camera(world[:, H36M_32_TO_17].astype(np.float64) * 1000, quat, eye)
                truth[(subject, take, c)] = xyz - xyz[:, :1]
                px = project_to_2d(xyz, INTR[c]).astype(np.float32)
                if num_joints == 16:
                    px = px[:, [j for j in range(17) if j != 9]]
                views.append(px)
                long_views.append(np.concatenate([px, px[:cpn_extra]]))
            positions_2d[subject][take] = views
            cpn[subject][take] = long_views
    meta = {"layout_name": "h36m", "num_joints": num_joints,
            "keypoints_symmetry": SYMMETRY[num_joints]}  # fmt: skip
    root.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(root / "data_3d_h36m.npz", positions_3d=positions_3d)
    np.savez_compressed(root / "data_2d_h36m_gt.npz", positions_2d=positions_2d, metadata=meta)
    np.savez_compressed(root / "data_2d_h36m_cpn_ft_h36m_dbb.npz", positions_2d=cpn, metadata=meta)
    return truth


@pytest.fixture(scope="module")
def h36m17(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("h36m17")
    return root, build_files(root, 17, cpn_extra=5)


def test_protocol_subjects_actions_and_cameras(h36m17: tuple[Path, dict]) -> None:
    root, _ = h36m17
    test = load_sequences("h36m", "test", num_joints=17, root=str(root))
    assert {s.subject for s in test} == {"S9", "S11"}
    # S11 Directions is dropped as in the field; four cameras per take.
    assert sorted({s.name.rsplit("/", 1)[0] for s in test}) == [
        "S11/Walking", "S9/Walking 1", "S9/WalkingDog"
    ]  # fmt: skip
    assert sorted(s.camera for s in test if s.name.startswith("S9/Walking 1")) == [0, 1, 2, 3]
    assert {s.action for s in test} == {"Walking", "WalkDog"}
    train = load_sequences("h36m", "train", num_joints=17, root=str(root))
    assert {s.subject for s in train} == {"S1", "S5", "S6", "S7", "S8"}
    assert "Photo" in {s.action for s in train}
    assert {s.image_size for s in train} == {(1000, 1000), (1000, 1002)}
    assert all(s.image_size == RES[s.camera] for s in train)


def test_3d_is_root_relative_camera_mm_with_estimated_cameras(h36m17: tuple[Path, dict]) -> None:
    root, truth = h36m17
    for seq in load_sequences("h36m", "test", num_joints=17, root=str(root)):
        subject, take, cam = seq.name.split("/")
        expected = truth[(subject, take, int(cam[3:]))]
        np.testing.assert_allclose(seq.poses_3d, expected, atol=0.5)  # mm
        np.testing.assert_allclose(seq.intrinsics, INTR[seq.camera], rtol=1e-3)
        assert np.abs(seq.keypoints_2d).max() < 1.5  # screen-normalised, not pixels


def test_camera_file_gives_the_same_targets(h36m17: tuple[Path, dict], tmp_path: Path) -> None:
    root, truth = h36m17
    table = {
        s: [{"orientation": q.tolist(), "translation": t.tolist(), "res_w": 1000, "res_h": 1000}
            for q, t in _cameras(s)]
        for s in TAKES
    }  # fmt: skip
    path = tmp_path / "cams.json"
    path.write_text(json.dumps(table))
    seqs = load_sequences("h36m", "test", num_joints=17, root=str(root), camera_file=str(path))
    for seq in seqs:
        subject, take, cam = seq.name.split("/")
        np.testing.assert_allclose(seq.poses_3d, truth[(subject, take, int(cam[3:]))], atol=1e-2)
        assert seq.image_size == (1000, 1000)


def test_validation_is_held_out_of_training_subjects(h36m17: tuple[Path, dict]) -> None:
    root, _ = h36m17
    kw = {"num_joints": 17, "root": str(root)}
    train = {s.name: s for s in load_sequences("h36m", "train", **kw)}
    val = load_sequences("h36m", "val", **kw)
    assert {s.subject for s in val} == {"S1", "S5", "S6", "S7", "S8"}
    for v in val:
        t = train[v.name.removesuffix("[val]")]
        assert t.num_frames + v.num_frames == 40 and v.num_frames == 4
        assert not np.isin(v.poses_3d[:, 1:], t.poses_3d).all()
    by_subject = load_sequences("h36m", "val", val_subjects=["S5"], **kw)
    assert {s.subject for s in by_subject} == {"S5"}
    rest = load_sequences("h36m", "train", val_subjects=["S5"], **kw)
    assert {s.subject for s in rest} == {"S1", "S6", "S7", "S8"}


def test_16_joint_variant_and_reduction(h36m17: tuple[Path, dict], tmp_path: Path) -> None:
    root17, truth = h36m17
    seqs = load_sequences("h36m", "test", num_joints=16, root=str(root17))
    assert seqs[0].keypoints_2d.shape[1:] == (16, 2) and seqs[0].poses_3d.shape[1:] == (16, 3)
    root16 = tmp_path / "h36m16"
    build_files(root16, 16)
    seqs16 = load_sequences("h36m", "test", num_joints=16, root=str(root16))
    np.testing.assert_allclose(seqs16[0].poses_3d, seqs[0].poses_3d, atol=0.5)
    with pytest.raises(ValueError, match="16 joints"):
        load_sequences("h36m", "test", num_joints=17, root=str(root16))


def test_cpn_detections_longer_than_mocap_are_trimmed(h36m17: tuple[Path, dict]) -> None:
    root, _ = h36m17
    seqs = load_sequences("h36m-cpn", "test", num_joints=17, root=str(root))
    assert all(s.num_frames == 40 for s in seqs)


def test_action_names() -> None:
    assert action_of("Directions 1") == "Directions"
    assert action_of("TakingPhoto 1") == "Photo" and action_of("WalkingDog") == "WalkDog"


def test_unknown_subject_and_action(h36m17: tuple[Path, dict]) -> None:
    root = str(h36m17[0])
    with pytest.raises(ValueError, match="unknown subject"):
        load_sequences("h36m", "test", root=root, subjects=["S10"])
    with pytest.raises(ValueError, match="unknown action"):
        load_sequences("h36m", "test", root=root, actions=["Dancing"])
    with pytest.raises(ValueError, match="unknown validation subject"):
        load_sequences("h36m", "val", root=root, val_subjects=["S9"])
    only = load_sequences("h36m", "test", num_joints=17, root=root, actions=["Walking"])
    assert {s.action for s in only} == {"Walking"}
    two = load_sequences("h36m", "test", num_joints=17, root=root, cameras=[1, 3])
    assert {s.camera for s in two} == {1, 3}
    with pytest.raises(ValueError, match="camera indices"):
        load_sequences("h36m", "test", root=root, cameras=[4])


def test_missing_files_say_how_to_get_them(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="prepare_data_h36m"):
        load_sequences("h36m", "train", root=str(tmp_path))


def test_wrong_layout_and_non_finite_keypoints(tmp_path: Path) -> None:
    root = tmp_path / "bad"
    build_files(root, 17)
    with np.load(root / "data_2d_h36m_gt.npz", allow_pickle=True) as f:  # our own test file
        p2d, meta = f["positions_2d"].item(), f["metadata"].item()
    meta_bad = dict(meta, keypoints_symmetry=[[1, 2, 3], [4, 5, 6]])
    np.savez(root / "data_2d_h36m_gt.npz", positions_2d=p2d, metadata=meta_bad)
    with pytest.raises(ValueError, match="keypoints_symmetry"):
        load_sequences("h36m", "test", num_joints=17, root=str(root))
    p2d["S9"]["Walking 1"][2][7, 3] = np.nan
    np.savez(root / "data_2d_h36m_gt.npz", positions_2d=p2d, metadata=meta)
    with pytest.raises(ValueError, match=r"S9/Walking 1/cam2: non-finite keypoints_2d at frame 7"):
        load_sequences("h36m", "test", num_joints=17, root=str(root), cameras=[2],
                       subjects=["S9"], actions=["Walking"])  # fmt: skip


def test_estimate_camera_recovers_a_known_camera() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3)) * 400 + [0, 0, 900]
    eye = np.array([3000.0, -3500.0, 1600.0])
    quat = look_at_quaternion(eye, [0, 0, 900.0], [0, 0, 1.0])
    px = project_to_2d(world_to_camera(pts, quat, eye), INTR[0])
    cam = estimate_camera(pts, px)
    np.testing.assert_allclose(
        pts @ cam["R"].T + cam["t"], world_to_camera(pts, quat, eye), atol=1e-3
    )
    np.testing.assert_allclose(cam["intrinsics"], INTR[0], rtol=1e-6)
    assert float(cam["rms_px"]) < 1e-6


def test_estimate_camera_with_lens_distortion() -> None:
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(3000, 3)) * [500, 500, 400] + [0, 0, 900]
    eye = np.array([-3200.0, 3400.0, 1700.0])
    quat = look_at_quaternion(eye, [0, 0, 900.0], [0, 0, 1.0])
    # Distortion of the order of Human3.6M's calibration.
    intr = np.array(INTR[1] + [-0.2, 0.24, -0.003, -0.0009, -0.0018])
    cam_true = world_to_camera(pts, quat, eye)
    px = project_to_2d(cam_true, intr)
    linear = estimate_camera(pts, px, distortion=False)
    full = estimate_camera(pts, px)
    err_linear = np.abs(pts @ linear["R"].T + linear["t"] - cam_true).max()
    err_full = np.abs(pts @ full["R"].T + full["t"] - cam_true).max()
    assert err_full < 0.5 < err_linear  # mm: the distortion fit recovers the camera
    np.testing.assert_allclose(full["distortion"][:2], intr[4:6], atol=0.01)
    assert float(full["rms_px"]) < 0.01


def test_cpn_without_gt_file_fits_cameras_on_detections(
    h36m17: tuple[Path, dict], tmp_path: Path
) -> None:
    root, truth = h36m17
    for name in ("data_3d_h36m.npz", "data_2d_h36m_cpn_ft_h36m_dbb.npz"):
        (tmp_path / name).write_bytes((root / name).read_bytes())
    with pytest.warns(UserWarning, match="without lens distortion"):
        seqs = load_sequences("h36m-cpn", "test", num_joints=17, root=str(tmp_path))
    seq = seqs[0]
    subject, take, cam = seq.name.split("/")
    np.testing.assert_allclose(seq.poses_3d, truth[(subject, take, int(cam[3:]))], atol=0.5)


def test_wrong_joint_counts_are_refused(tmp_path: Path) -> None:
    root = tmp_path / "counts"
    build_files(root, 17)
    with np.load(root / "data_2d_h36m_gt.npz", allow_pickle=True) as f:  # our own test file
        p2d, meta = f["positions_2d"].item(), f["metadata"].item()
    with np.load(root / "data_3d_h36m.npz", allow_pickle=True) as f:
        p3d = f["positions_3d"].item()
    bad2d = {s: {t: [v[:, :15] for v in views] for t, views in takes.items()}
             for s, takes in p2d.items()}  # fmt: skip
    np.savez(root / "data_2d_h36m_gt.npz", positions_2d=bad2d, metadata=meta)
    with pytest.raises(ValueError, match="expected 16 or 17 joints.*got 15"):
        load_sequences("h36m", "test", num_joints=16, root=str(root))
    np.savez(root / "data_2d_h36m_gt.npz", positions_2d=p2d, metadata=meta)
    p3d["S9"]["Walking 1"] = p3d["S9"]["Walking 1"][:, :20]
    np.savez(root / "data_3d_h36m.npz", positions_3d=p3d)
    with pytest.raises(ValueError, match=r"S9/Walking 1: expected 3D poses \(T, 32 or 17, 3\)"):
        load_sequences("h36m", "test", num_joints=16, root=str(root))

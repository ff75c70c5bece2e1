"""The custom npz format, the COCO-17 mapping and the MPI-INF-3DHP test file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from examples.pose3d.camera import image_coordinates
from examples.pose3d.datasets import load_sequences
from examples.pose3d.datasets.coco import COCO_TO_H36M_DIRECT, coco_to_h36m
from examples.pose3d.datasets.custom import write_custom_file
from examples.pose3d.skeleton import H36M_17

RNG = np.random.default_rng(0)


def test_custom_h36m_file_round_trip(tmp_path: Path) -> None:
    kp = RNG.uniform(100, 900, size=(5, 17, 2))
    p3 = RNG.normal(size=(5, 17, 3)) * 300 + [0, 0, 4000]
    write_custom_file(tmp_path / "clipA.npz", kp, (1280, 720), poses_3d=p3, action="wave")
    (seq,) = load_sequences("custom", "test", num_joints=17, root=str(tmp_path / "clipA.npz"))
    assert seq.name == "custom/clipA" and seq.action == "wave" and seq.image_size == (1280, 720)
    np.testing.assert_allclose(image_coordinates(seq.keypoints_2d, 1280, 720), kp, rtol=1e-5)
    np.testing.assert_allclose(seq.poses_3d, p3 - p3[:, :1], atol=1e-2)
    (seq16,) = load_sequences("custom", "test", num_joints=16, root=str(tmp_path))
    assert seq16.keypoints_2d.shape == (5, 16, 2)


def test_custom_without_3d_and_a_directory(tmp_path: Path) -> None:
    for name in ("b", "a"):
        write_custom_file(tmp_path / f"{name}.npz", RNG.uniform(0, 99, (3, 16, 2)), (100, 100))
    seqs = load_sequences("custom", "test", root=str(tmp_path))
    assert [s.name for s in seqs] == ["custom/a", "custom/b"]
    assert all(s.poses_3d is None for s in seqs)


def test_coco_mapping_builds_the_missing_joints() -> None:
    coco = RNG.normal(size=(4, 17, 2)) * 100
    h = coco_to_h36m(coco)
    for hj, cj in COCO_TO_H36M_DIRECT.items():
        np.testing.assert_allclose(h[:, hj], coco[:, cj])
    np.testing.assert_allclose(h[:, 0], (coco[:, 11] + coco[:, 12]) / 2)
    np.testing.assert_allclose(h[:, 8], (coco[:, 5] + coco[:, 6]) / 2)
    np.testing.assert_allclose(h[:, 7], (h[:, 0] + h[:, 8]) / 2)
    # Every Human3.6M left joint comes from a COCO left joint (odd COCO index >= 5).
    for j in H36M_17.joints_left:
        assert COCO_TO_H36M_DIRECT[j] % 2 == 1
    assert coco_to_h36m(coco, 16).shape == (4, 16, 2)
    with pytest.raises(ValueError, match="17, C"):
        coco_to_h36m(coco[:, :16])


def test_custom_coco_file(tmp_path: Path) -> None:
    # An upright COCO person: head on top, so the derived crown is above the nose.
    coco = np.array([[50, 20], [48, 18], [52, 18], [45, 20], [55, 20], [40, 35], [60, 35],
                     [38, 50], [62, 50], [37, 62], [63, 62], [44, 65], [56, 65], [44, 80],
                     [56, 80], [44, 95], [56, 95]], dtype=float)[None]  # fmt: skip
    write_custom_file(tmp_path / "det.npz", coco, (100, 100), joint_order="coco")
    (seq,) = load_sequences("custom", "test", num_joints=17, root=str(tmp_path))
    px = image_coordinates(seq.keypoints_2d[0], 100, 100)
    assert px[10, 1] < px[9, 1] < px[8, 1] < px[0, 1]  # head, nose, thorax, hip (y down)
    assert px[1, 0] > px[4, 0]  # right hip is COCO's right (x 56 > 44)


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"image_size": np.array([10, 10])}, "missing required key 'keypoints_2d'"),
        ({"keypoints_2d": np.zeros((2, 15, 2)), "image_size": np.array([10, 10])}, "got 15"),
        ({"keypoints_2d": np.zeros((2, 17, 3)), "image_size": np.array([10, 10])}, r"\(T, J, 2\)"),
        ({"keypoints_2d": np.zeros((2, 17, 2)), "image_size": np.array([0, 10])}, "image_size"),
        ({"keypoints_2d": np.zeros((2, 17, 2)), "image_size": np.array([9, 9]),
          "joint_order": np.array("openpose")}, "joint_order"),
        ({"keypoints_2d": np.zeros((2, 17, 2)), "image_size": np.array([9, 9]),
          "poses_3d": np.zeros((3, 17, 3))}, "poses_3d must be"),
        ({"keypoints_2d": np.zeros((2, 17, 2)), "image_size": np.array([9, 9]),
          "extra": np.zeros(1)}, "unknown keys"),
        ({"keypoints_2d": np.array([{"a": 1}], dtype=object), "image_size": np.array([9, 9])},
         "pickled"),
    ],
)  # fmt: skip
def test_custom_bad_files(tmp_path: Path, arrays: dict, match: str) -> None:
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=match):
        load_sequences("custom", "test", num_joints=17, root=str(tmp_path / "bad.npz"))


def test_custom_non_finite_names_sequence_and_frame(tmp_path: Path) -> None:
    kp = RNG.uniform(0, 99, (6, 17, 2))
    kp[4, 2, 0] = np.inf
    write_custom_file(tmp_path / "shaky.npz", kp, (100, 100))
    with pytest.raises(ValueError, match=r"custom/shaky: non-finite keypoints_2d at frame 4"):
        load_sequences("custom", "test", root=str(tmp_path))


def test_custom_split_and_missing_root(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="only the 'test' split"):
        load_sequences("custom", "train", root=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="no .npz"):
        load_sequences("custom", "test", root=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="root="):
        load_sequences("custom", "test")


def _write_3dhp(path: Path, n: int = 12, **extra: np.ndarray) -> np.ndarray:
    pose3d = RNG.normal(size=(n, 16, 3)) * 200
    pose3d[:, 1] = pose3d[:, 2] - [0, 400, 0]  # plausible thigh length in mm
    np.savez(path, pose3d=pose3d.astype(np.float32),
             pose2d=RNG.uniform(-1, 1, (n, 16, 2)).astype(np.float32), **extra)  # fmt: skip
    return pose3d


def test_3dhp_file(tmp_path: Path) -> None:
    pose3d = _write_3dhp(tmp_path / "test_3dhp.npz")
    (seq,) = load_sequences("3dhp", "test", root=str(tmp_path))
    assert seq.keypoints_2d.shape == (12, 16, 2)
    np.testing.assert_allclose(seq.poses_3d, pose3d - pose3d[:, :1], atol=1e-3)
    labels = np.array(["TS1"] * 5 + ["TS5"] * 7)
    _write_3dhp(tmp_path / "test_3dhp.npz", seq=labels)
    seqs = load_sequences("3dhp", "test", root=str(tmp_path / "test_3dhp.npz"))
    assert [(s.name, s.num_frames) for s in seqs] == [("3dhp/TS1", 5), ("3dhp/TS5", 7)]


def test_3dhp_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="PoseAug"):
        load_sequences("3dhp", "test", root=str(tmp_path))
    _write_3dhp(tmp_path / "test_3dhp.npz")
    with pytest.raises(ValueError, match="16 joints"):
        load_sequences("3dhp", "test", num_joints=17, root=str(tmp_path))
    with pytest.raises(ValueError, match="only the 'test' split"):
        load_sequences("3dhp", "train", root=str(tmp_path))
    np.savez(tmp_path / "test_3dhp.npz", pose3d=np.zeros((3, 17, 3)), pose2d=np.zeros((3, 17, 2)))
    with pytest.raises(ValueError, match=r"\(N, 16, 3\)"):
        load_sequences("3dhp", "test", root=str(tmp_path))
    np.savez(tmp_path / "test_3dhp.npz", pose3d=RNG.normal(size=(3, 16, 3)) * 300,
             pose2d=RNG.uniform(0, 2048, (3, 16, 2)))  # fmt: skip
    with pytest.raises(ValueError, match="looks like pixels"):
        load_sequences("3dhp", "test", root=str(tmp_path))
    (seq,) = load_sequences("3dhp", "test", root=str(tmp_path), image_size=(2048, 2048))
    assert np.abs(seq.keypoints_2d).max() <= 1.0

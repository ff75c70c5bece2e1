"""The embedded real-mocap dataset: split, cameras, units, noise."""

from __future__ import annotations

import numpy as np
import pytest

from examples.pose3d.camera import image_coordinates
from examples.pose3d.datasets import load_sequences
from examples.pose3d.datasets.embedded import CAMERAS, SPLIT, load_clips
from examples.pose3d.skeleton import H36M_16


@pytest.fixture(scope="module")
def splits() -> dict[str, list]:
    return {s: load_sequences("embedded", s, num_joints=16) for s in ("train", "val", "test")}


def test_shipped_file_holds_plain_arrays_of_17_joints_in_mm() -> None:
    clips = load_clips()
    assert len(clips) == 18
    for name, clip in clips.items():
        poses = clip["poses"]
        assert poses.dtype == np.float32 and poses.shape[1:] == (17, 3), name
        assert np.isfinite(poses).all()
        # Ankle-knee-hip-pelvis-spine-thorax-nose-head chain: an adult body in millimetres.
        chain = [3, 2, 1, 0, 7, 8, 9, 10]
        length = np.linalg.norm(np.diff(poses[:, chain], axis=1), axis=-1).sum(-1).mean()
        assert 1350 < length < 1900, (name, length)


def test_splits_are_disjoint_by_take(splits: dict[str, list]) -> None:
    takes = {s: {q.name.split("/")[0] for q in seqs} for s, seqs in splits.items()}
    assert takes["train"].isdisjoint(takes["test"])
    assert takes["train"].isdisjoint(takes["val"])
    assert takes["val"].isdisjoint(takes["test"])
    assert set().union(*takes.values()) == set(load_clips())
    assert takes == {s: set(v) for s, v in SPLIT.items()}


def test_sequences_are_root_relative_camera_mm(splits: dict[str, list]) -> None:
    for seq in splits["test"][:8]:
        assert seq.keypoints_2d.shape == (seq.num_frames, 16, 2)
        assert seq.poses_3d.dtype == np.float32 and seq.keypoints_2d.dtype == np.float32
        np.testing.assert_array_equal(seq.poses_3d[:, 0], 0.0)
        thigh = np.linalg.norm(seq.poses_3d[:, 2] - seq.poses_3d[:, 1], axis=-1)
        assert 300 < thigh.mean() < 500  # mm
        assert seq.image_size in ((1000, 1000), (1000, 1002))
        # The head is above the feet in most frames (camera y points down).
        head_up = seq.poses_3d[:, 9, 1] < seq.poses_3d[:, [3, 6], 1].min(-1)
        if seq.action in ("walk", "kick", "playground"):
            assert head_up.mean() > 0.95


def test_four_cameras_and_each_view_differs(splits: dict[str, list]) -> None:
    views = [s for s in splits["val"] if s.name.startswith("deepmimic_jump/")]
    assert sorted(s.camera for s in views) == list(range(len(CAMERAS)))
    a, b = views[0].keypoints_2d, views[1].keypoints_2d
    assert np.abs(a - b).mean() > 0.05
    # Same body, different rotation: bone lengths agree across views.
    bones = [H36M_16.bone_lengths(v.poses_3d.astype(np.float64)) for v in views]
    np.testing.assert_allclose(bones[0], bones[1], atol=0.05)


def test_keypoints_are_mostly_in_the_image(splits: dict[str, list]) -> None:
    for seq in splits["train"]:
        px = image_coordinates(seq.keypoints_2d, *seq.image_size)
        inside = (
            (px >= 0).all(-1)
            & (px[..., 0] <= seq.image_size[0])
            & (px[..., 1] <= seq.image_size[1])
        )
        assert inside.mean() > 0.97, seq.name


def test_detector_noise_is_seeded_and_of_the_documented_size() -> None:
    clean = load_sequences("embedded", "val", cameras=[0])
    a = load_sequences("embedded", "val", cameras=[0], noise="detector", noise_seed=3)
    b = load_sequences("embedded", "val", cameras=[0], noise="detector", noise_seed=3)
    c = load_sequences("embedded", "val", cameras=[0], noise="detector", noise_seed=4)
    np.testing.assert_array_equal(a[0].keypoints_2d, b[0].keypoints_2d)
    assert not np.array_equal(a[0].keypoints_2d, c[0].keypoints_2d)
    np.testing.assert_array_equal(a[0].poses_3d, clean[0].poses_3d)
    err = image_coordinates(a[0].keypoints_2d, 1000, 1002) - image_coordinates(
        clean[0].keypoints_2d, 1000, 1002
    )
    rms = float(np.sqrt((err**2).mean()))
    assert 2.0 < rms < 10.0


def test_bad_options_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown split"):
        load_sequences("embedded", "training")
    with pytest.raises(ValueError, match="unknown dataset"):
        load_sequences("h37m", "train")
    with pytest.raises(ValueError, match="camera index"):
        load_sequences("embedded", "val", cameras=[7])
    with pytest.raises(ValueError, match="noise"):
        load_sequences("embedded", "val", noise="gaussian")
    with pytest.raises(FileNotFoundError, match="convert_mocap"):
        load_sequences("embedded", "val", root="/nonexistent/dir")

"""Metrics: MPJPE, PA-MPJPE (similarity Procrustes with the reflection fix), PCK, AUC."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from examples.pose3d.metrics import (
    AUC_THRESHOLDS_MM,
    auc,
    evaluate_poses,
    group_means,
    mpjpe_per_frame,
    pa_mpjpe_per_frame,
    pck,
    procrustes_align,
)


def _poses(n: int, j: int = 16, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 300.0, (n, j, 3))


def test_mpjpe_known_value():
    gt = np.zeros((2, 4, 3))
    pred = gt.copy()
    pred[0, :, 0] = 3.0
    pred[0, :, 1] = 4.0  # every joint off by 5 mm in frame 0
    np.testing.assert_allclose(mpjpe_per_frame(pred, gt), [5.0, 0.0])


def test_pa_mpjpe_removes_a_similarity_transform():
    gt = _poses(20)
    rot = Rotation.random(20, random_state=1).as_matrix()
    scale = np.random.default_rng(2).uniform(0.5, 2.0, 20)
    shift = np.random.default_rng(3).normal(0, 500, (20, 1, 3))
    pred = scale[:, None, None] * np.einsum("nik,njk->nji", rot, gt) + shift
    assert mpjpe_per_frame(pred, gt).min() > 10.0
    np.testing.assert_allclose(pa_mpjpe_per_frame(pred, gt), 0.0, atol=1e-8)


def test_pa_mpjpe_matches_an_independent_reference():
    gt = _poses(30, seed=4)
    pred = gt + np.random.default_rng(5).normal(0, 40, gt.shape)
    pred[::3, :, 0] *= -1.0  # mirrored frames: the best proper rotation cannot undo them
    ours = pa_mpjpe_per_frame(pred, gt)
    ref = []
    for p, g in zip(pred, gt, strict=True):
        p0, g0 = p - p.mean(0), g - g.mean(0)
        rot, _ = Rotation.align_vectors(g0, p0)  # proper rotation, g0 ~ R p0
        rp = rot.apply(p0)
        c = (rp * g0).sum() / (p0**2).sum()
        ref.append(np.linalg.norm(c * rp + g.mean(0) - g, axis=-1).mean())
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)


def test_procrustes_uses_a_proper_rotation_and_is_optimal():
    gt = _poses(10, seed=6)
    pred = gt.copy()
    pred[..., 0] *= -1.0  # a pure reflection
    aligned = procrustes_align(pred, gt)
    base = mpjpe_per_frame(aligned, gt)
    assert (base > 1.0).all()  # a reflection is not allowed to be undone
    # Perturbing the aligned pose by small rotations/scales never lowers the error much.
    rng = np.random.default_rng(7)
    for _ in range(20):
        r = Rotation.from_rotvec(rng.normal(0, 0.02, (10, 3))).as_matrix()
        c = aligned.mean(1, keepdims=True)
        moved = 1.01 * np.einsum("nik,njk->nji", r, aligned - c) + c
        sq_base = (np.linalg.norm(aligned - gt, axis=-1) ** 2).sum(-1)
        sq_moved = (np.linalg.norm(moved - gt, axis=-1) ** 2).sum(-1)
        assert (sq_moved >= sq_base - 1e-6).all()


def test_actions_are_frame_weighted_then_averaged():
    gt = np.zeros((4, 2, 3))
    pred = gt.copy()
    pred[:3, :, 0] = 10.0  # action a: 3 frames at 10 mm
    pred[3, :, 0] = 40.0  # action b: 1 frame at 40 mm
    res = evaluate_poses(pred, gt, ["a", "a", "a", "b"], clips=["c1", "c1", "c2", "c3"])
    assert res["per_action"]["a"]["mpjpe"] == pytest.approx(10.0)
    assert res["per_action"]["a"]["frames"] == 3
    assert res["mpjpe"] == pytest.approx(25.0)  # mean over actions, not 17.5 over frames
    assert res["mpjpe_frames"] == pytest.approx(17.5)
    assert res["per_clip"]["c3"]["mpjpe"] == pytest.approx(40.0)
    assert list(res["per_clip"]) == ["c1", "c2", "c3"]


def test_group_means_keeps_first_seen_order():
    means = group_means(np.array([1.0, 2.0, 3.0, 5.0]), ["z", "a", "z", "a"])
    assert list(means) == ["z", "a"]
    assert means == {"z": 2.0, "a": 3.5}


def test_pck_and_auc_known_values():
    gt = np.zeros((5, 4, 3))
    pred = gt.copy()
    pred[..., 2] = 100.0  # every joint 100 mm off
    assert pck(pred, gt) == pytest.approx(100.0)
    assert AUC_THRESHOLDS_MM.size == 31
    # PCK is 100 % at the 10 thresholds above 100 mm (105..150) and 0 % otherwise.
    assert auc(pred, gt) == pytest.approx(100.0 * 10 / 31)
    pred[:, :2, 2] = 200.0  # half the joints now beyond 150 mm
    assert pck(pred, gt) == pytest.approx(50.0)


def test_auc_matches_the_loop_definition():
    gt = _poses(50, seed=8)
    pred = gt + np.random.default_rng(9).normal(0, 60, gt.shape)
    err = np.linalg.norm(pred - gt, axis=-1)
    loop = np.mean([(err < t).mean() * 100 for t in AUC_THRESHOLDS_MM])
    assert auc(pred, gt) == pytest.approx(loop)


def test_vectorised_on_100k_frames():
    gt = _poses(100_000, seed=10).astype(np.float32)
    pred = gt + 20.0
    res = evaluate_poses(pred, gt, np.repeat(np.arange(10).astype(str), 10_000))
    assert res["num_frames"] == 100_000
    assert res["mpjpe"] == pytest.approx(20.0 * np.sqrt(3), rel=1e-4)
    assert res["pa_mpjpe"] == pytest.approx(0.0, abs=1e-2)


def test_bad_shapes_are_clear_errors():
    with pytest.raises(ValueError, match=r"\(N, J, 3\)"):
        mpjpe_per_frame(np.zeros((2, 16, 3)), np.zeros((2, 17, 3)))
    with pytest.raises(ValueError, match="groups"):
        group_means(np.zeros(3), ["a"])

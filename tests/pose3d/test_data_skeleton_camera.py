"""Skeletons (16/17 joints) and camera geometry of the pose3d example."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from examples.pose3d import camera
from examples.pose3d.skeleton import H36M_16, H36M_17, Skeleton, get_skeleton, reduce_to


def test_h36m_layouts_match_the_brief() -> None:
    assert H36M_17.num_joints == 17 and H36M_16.num_joints == 16
    assert H36M_17.parents == [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15]
    assert H36M_16.parents == [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 8, 10, 11, 8, 13, 14]
    assert H36M_16.joints_left == [4, 5, 6, 10, 11, 12]
    assert H36M_16.joints_right == [1, 2, 3, 13, 14, 15]
    assert "Neck/Nose" not in H36M_16.names and H36M_17.names[9] == "Neck/Nose"
    # The 16-joint parents are the 17-joint ones with joint 9 removed.
    for j16, name in enumerate(H36M_16.names):
        p16 = H36M_16.parents[j16]
        j17 = H36M_17.names.index(name)
        p17 = H36M_17.parents[j17]
        if name == "Head":
            assert H36M_16.names[p16] == "Thorax"
        elif p16 >= 0:
            assert H36M_16.names[p16] == H36M_17.names[p17]


@pytest.mark.parametrize("skel", [H36M_16, H36M_17])
def test_edge_index_is_undirected_tree(skel: Skeleton) -> None:
    ei = skel.edge_index()
    assert ei.dtype == torch.long and ei.shape == (2, 2 * (skel.num_joints - 1))
    pairs = {tuple(e) for e in ei.t().tolist()}
    assert all((b, a) in pairs for a, b in pairs)
    assert len(pairs) == 2 * (skel.num_joints - 1)


@pytest.mark.parametrize("skel", [H36M_16, H36M_17])
def test_flip_permutation_swaps_sides_and_is_an_involution(skel: Skeleton) -> None:
    perm = skel.flip_permutation()
    assert sorted(perm) == list(range(skel.num_joints))
    assert [perm[p] for p in perm] == list(range(skel.num_joints))
    for left, right in zip(skel.joints_left, skel.joints_right, strict=True):
        assert perm[left] == right and "L" in skel.names[left] and "R" in skel.names[right]


def test_get_skeleton_and_reduce() -> None:
    assert get_skeleton(16) is H36M_16 and get_skeleton(17) is H36M_17
    with pytest.raises(ValueError, match="16 or 17"):
        get_skeleton(15)
    x = np.arange(17 * 3, dtype=np.float32).reshape(17, 3)
    assert reduce_to(x, 16).shape == (16, 3)
    assert 9 * 3 not in reduce_to(x, 16)[:, 0]  # Neck/Nose dropped
    with pytest.raises(ValueError, match="17 joints"):
        reduce_to(x[:16], 16)


def test_bad_skeleton_is_refused() -> None:
    with pytest.raises(ValueError, match="root"):
        Skeleton(names=["a", "b"], parents=[0, -1])
    with pytest.raises(ValueError, match="one name per joint"):
        Skeleton(names=["a"], parents=[-1, 0])


def test_screen_normalisation_round_trip_and_range() -> None:
    px = np.array([[0.0, 0.0], [1000.0, 1002.0], [500.0, 501.0]])
    n = camera.normalize_screen_coordinates(px, 1000, 1002)
    np.testing.assert_allclose(n[:, 0], [-1, 1, 0])
    np.testing.assert_allclose(n[2, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(camera.image_coordinates(n, 1000, 1002), px)
    t = camera.normalize_screen_coordinates(torch.tensor(px), 1000, 1002)
    np.testing.assert_allclose(t.numpy(), n)
    with pytest.raises(ValueError, match="last dimension 2"):
        camera.normalize_screen_coordinates(np.zeros((3, 3)), 10, 10)


def test_world_camera_round_trip_numpy_and_torch() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    t = rng.normal(size=3) * 1000
    x = rng.normal(size=(5, 17, 3)) * 500
    xc = camera.world_to_camera(x, q, t)
    np.testing.assert_allclose(camera.camera_to_world(xc, q, t), x, atol=1e-8)
    # Rotations keep distances.
    np.testing.assert_allclose(np.linalg.norm(xc - xc[:, :1], axis=-1),
                               np.linalg.norm(x - x[:, :1], axis=-1), atol=1e-8)  # fmt: skip
    xt = camera.world_to_camera(torch.tensor(x), torch.tensor(q), torch.tensor(t))
    np.testing.assert_allclose(xt.numpy(), xc, atol=1e-8)


def test_look_at_points_the_optical_axis_at_the_target() -> None:
    eye, target = np.array([3000.0, 4000.0, 1600.0]), np.array([0.0, 0.0, 900.0])
    q = camera.look_at_quaternion(eye, target, np.array([0.0, 0.0, 1.0]))
    xc = camera.world_to_camera(target[None], q, eye)[0]
    np.testing.assert_allclose(xc[:2], 0.0, atol=1e-9)
    assert xc[2] > 0
    above = camera.world_to_camera((target + [0, 0, 100])[None], q, eye)[0]
    assert above[1] < 0  # image y points down


def test_project_to_2d_pinhole_and_distortion() -> None:
    x = np.array([[100.0, -50.0, 1000.0]])
    k = [1000.0, 1100.0, 500.0, 400.0]
    np.testing.assert_allclose(camera.project_to_2d(x, k), [[600.0, 345.0]])
    k9 = k + [0.0] * 5
    np.testing.assert_allclose(camera.project_to_2d(x, k9), [[600.0, 345.0]])
    k9[4] = 0.1  # k1 pushes points outwards
    assert camera.project_to_2d(x, k9)[0, 0] > 600.0
    tp = camera.project_to_2d(torch.tensor(x), torch.tensor(k9))
    np.testing.assert_allclose(tp.numpy(), camera.project_to_2d(x, k9))
    with pytest.raises(ValueError, match="4 or 9"):
        camera.project_to_2d(x, [1.0, 2.0])

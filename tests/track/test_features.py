"""Pose features: fast effector skinning vs full LBS, frames, placement, mirroring."""

import math

import pytest
import torch

from torchtrack.body import Actor, skeleton as sk
from torchtrack.sensor.camera import camera_preset, look_at
from torchtrack.track import features as ft
from torchtrack.track.database import mirror_poses, sample_poses

pytestmark = pytest.mark.usefixtures("one_thread")


def _rotz(p, a):
    c, s = math.cos(a), math.sin(a)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=p.dtype)
    return p @ R.T


def test_effector_points_equal_full_skinning(body_model, m1, gen):
    poses = sample_poses(16, gen)
    poses[:, :3] = torch.randn(16, 3, generator=gen) * 0.3
    ids = ft.feature_vertex_ids(body_model)
    fast, joints = ft.posed_effectors(body_model, m1.rest_vertices[None], poses, ids)
    full = body_model.pose_rest(m1.rest_vertices[None], poses, normals=False)
    torch.testing.assert_close(fast, full.vertices[:, ids], atol=2e-5, rtol=0)
    torch.testing.assert_close(joints, full.joints, atol=2e-5, rtol=0)


def test_feature_vertices_sit_at_the_tips(body_model):
    ids = ft.feature_vertex_ids(body_model)
    V, J = body_model.template, body_model.joint_template
    n = sk.JOINT_NAMES.index
    assert V[ids[0], 2] > J[n("head"), 2] + 0.12                      # top of the skull
    for k, s in ((1, "l"), (2, "r")):
        assert 0.03 < float((V[ids[k]] - J[n(f"middle_01_{s}")]).norm()) < 0.08   # on the fingers
        assert float((V[ids[k]] - J[n(f"hand_{s}")]).norm()) > 0.08
    for k, s in ((3, "l"), (4, "r")):
        assert float((V[ids[k]] - J[n(f"ball_{s}")]).norm()) < 0.12
        assert V[ids[k], 1] < J[n(f"ball_{s}")][1]                    # in front of the toe joint
    assert V[ids[1], 0] > 0 > V[ids[2], 0]                           # +X is the body's left


def test_features_invariant_to_horizontal_motion_and_frame_heading(gen):
    pts = torch.randn(4, 5, 3, generator=gen, dtype=torch.float64)
    f0 = ft.features_from_points(pts, 0.0).features
    shift = torch.tensor([0.7, -1.2, 0.0], dtype=torch.float64)
    a = 0.8
    moved = _rotz(pts, a) + shift
    f1 = ft.features_from_points(moved, a)
    torch.testing.assert_close(f1.features, f0)
    torch.testing.assert_close(f1.origin[:, :2], moved.mean(1)[:, :2])
    up = pts + torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)   # height is kept
    assert torch.allclose(ft.features_from_points(up, 0.0).features.reshape(4, 5, 3)[..., 2],
                          f0.reshape(4, 5, 3)[..., 2] + 0.3)


def test_camera_yaw_is_the_heading_a_facing_body_has():
    front = camera_preset("kinect_v1", look_at((0.0, -2.6, 1.0), (0.0, 0.0, 1.0)))
    assert ft.camera_yaw(front) == pytest.approx(0.0, abs=1e-12)
    side = camera_preset("kinect_v1", look_at((2.6, 0.0, 1.2), (0.0, 0.0, 1.0)))
    yaw = ft.camera_yaw(side)
    # A body at this yaw faces the camera: its forward (-Y rotated by yaw) points to +X.
    forward = _rotz(torch.tensor([[0.0, -1.0, 0.0]], dtype=torch.float64), yaw)[0]
    torch.testing.assert_close(forward, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))


def test_place_poses_moves_the_body_rigidly(body_model, m1, gen):
    poses = sample_poses(6, gen)
    poses[:, :3] = torch.randn(6, 3, generator=gen) * 0.2
    rest_root = body_model.rest_joints(m1.rest_vertices[None])[0, 0]
    src_o, dst_o = torch.randn(6, 3, generator=gen), torch.randn(6, 3, generator=gen)
    src_o[:, 2] = dst_o[:, 2] = 0.0
    src_y, dst_y = torch.rand(6, generator=gen) * 6, torch.rand(6, generator=gen) * 6
    placed = ft.place_poses(poses, rest_root, src_o, src_y, dst_o, dst_y)
    j0 = body_model.pose_rest(m1.rest_vertices[None], poses, normals=False).joints
    j1 = body_model.pose_rest(m1.rest_vertices[None], placed, normals=False).joints
    expect = torch.stack([_rotz(j0[i] - src_o[i], float(dst_y[i] - src_y[i])) + dst_o[i] for i in range(6)])
    torch.testing.assert_close(j1, expect, atol=1e-4, rtol=0)


def test_mirror_poses_mirror_the_skeleton(body_model, gen):
    mean = Actor.mean(body_model)
    poses = sample_poses(12, gen)
    poses[:, 0] = 0.1
    j = body_model.pose_rest(mean.rest_vertices[None], poses, normals=False).joints
    jm = body_model.pose_rest(mean.rest_vertices[None], mirror_poses(poses), normals=False).joints
    names = sk.JOINT_NAMES
    swap = [names.index(n[:-2] + {"_l": "_r", "_r": "_l"}[n[-2:]]) if n[-2:] in ("_l", "_r") else i
            for i, n in enumerate(names)]
    mirrored = j[:, swap] * torch.tensor([-1.0, 1.0, 1.0])
    err = (jm - mirrored).norm(dim=-1)
    assert float(err.max()) < 0.01   # the mean skeleton is symmetric to a few millimetres
    torch.testing.assert_close(mirror_poses(mirror_poses(poses)), poses)


def test_side_swaps_are_permutations():
    p = ft.side_swap_permutations()
    assert p.shape == (4, 5)
    assert all(sorted(r.tolist()) == list(range(5)) for r in p)
    assert (p[:, 0] == 0).all()

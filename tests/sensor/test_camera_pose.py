"""Camera pose from depth: rendered scenes with a known pose are the reference."""

import math

import numpy as np
import pytest
import torch

from torchtrack.sensor.camera import camera_preset, look_at
from torchtrack.sensor.camera_pose import (CameraPose, camera_from_angles, camera_pose_of, estimate_camera_pose,
                                           floor_transform, pitch_roll, up_in_camera)
from torchtrack.sensor.mannequin import mannequin_mesh
from torchtrack.sensor.noise import KinectV1Noise
from torchtrack.sensor.scene import Plane, floor_plane, render_planes, render_scene, wall_plane

# The range: pitch -35..+15 deg, roll +-10 deg, height 0.3-2.5 m.
POSES = [(1.0, 0.0, 0.0), (1.8, -30.0, 5.0), (0.6, -15.0, -10.0), (2.5, -35.0, 10.0), (1.5, -20.0, -10.0),
         (0.3, 0.0, 10.0), (1.2, 15.0, 0.0), (2.0, -10.0, 3.0)]


def _person_scene(camera, with_floor=True, seed=0):
    """Noisy Kinect depth of the mannequin 2.2-2.8 m in front of the camera, with a floor and
    a wall (or the wall alone), and the floor's share of the pixels."""
    V, F = mannequin_mesh()
    C = camera.position
    fwd = camera.T_cam_from_world[2, :3].clone()
    fwd[2] = 0
    fwd = fwd / fwd.norm()
    place = C[:2] + 2.5 * fwd[:2]
    V = V.double() + torch.tensor([float(place[0]), float(place[1]), 0.0], dtype=torch.float64)
    wall_at = float(C[1] + 4.0 * fwd[1]) if abs(float(fwd[1])) > 0.5 else 1e6
    planes = [floor_plane(0.0)] if with_floor else []
    planes.append(Plane((0.0, -1.0, 0.0), -wall_at, "wall"))
    sc = render_scene(V.float(), F, camera, planes)
    depth = KinectV1Noise().apply(sc.depth, camera, seed=seed)
    floor_share = float((sc.labels == 2).float().mean()) if with_floor else 0.0
    return depth, floor_share


def test_angles_round_trip():
    for h, p, r in POSES:
        T = camera_from_angles(h, math.radians(p), math.radians(r), yaw=0.7, position_xy=(0.3, -1.0))
        pitch, roll = pitch_roll(up_in_camera(T))
        assert math.degrees(pitch) == pytest.approx(p, abs=1e-9)
        assert math.degrees(roll) == pytest.approx(r, abs=1e-9)
        R = T[:3, :3]
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
        centre = -R.T @ T[:3, 3]
        assert float(centre[2]) == pytest.approx(h, abs=1e-12)
    # A level camera at 1 m equals look_at along +Y.
    assert torch.allclose(camera_from_angles(1.0), look_at((0, 0, 1.0), (0, 1, 1.0)), atol=1e-12)


def test_floor_transform_puts_the_floor_at_zero():
    cam = camera_preset("kinect_v1_320", camera_from_angles(1.3, math.radians(-25), math.radians(7)))
    fl = floor_plane(0.0).in_camera(cam)
    T = floor_transform(np.asarray(fl.normal), fl.offset)
    depth, labels = render_planes(cam, [floor_plane(0.0)], dtype=torch.float64)
    world = cam.with_extrinsics(T).backproject_world(depth)[labels == 2]
    assert world[:, 2].abs().max() < 1e-9
    assert float(cam.with_extrinsics(T).position[2]) == pytest.approx(1.3, abs=1e-9)


@pytest.mark.parametrize("height,pitch,roll", POSES)
def test_estimate_matches_rendered_pose(height, pitch, roll):
    cam = camera_preset("kinect_v1", camera_from_angles(height, math.radians(pitch), math.radians(roll),
                                                         yaw=0.4, position_xy=(0.2, -2.5)))
    depth, share = _person_scene(cam)
    est = estimate_camera_pose(depth, cam.with_extrinsics(np.eye(4)))
    if share < 0.02:  # looking up: no floor in view, so no floor may be reported
        assert est.source == "level-fallback"
        return
    if share < 0.10:
        pytest.skip(f"floor covers only {100 * share:.0f} % of this view (the accuracy claim needs 10 %)")
    assert est.source == "floor" and est.floor_known
    assert est.height == pytest.approx(height, abs=0.02)
    assert math.degrees(est.pitch) == pytest.approx(pitch, abs=1.0)
    assert math.degrees(est.roll) == pytest.approx(roll, abs=1.0)
    # The estimated world has the true floor at z = 0 (heading and origin are free).
    est_cam = est.apply(cam)
    fl = floor_plane(0.0).in_camera(cam)
    pts = cam.backproject(depth)[depth > 0].double()
    on_floor = (pts @ torch.tensor(fl.normal, dtype=torch.float64) - fl.offset).abs() < 0.005
    world = est_cam.camera_to_world(pts[on_floor])
    assert world[:, 2].abs().median() < 0.02


def test_several_frames_are_combined():
    cam = camera_preset("kinect_v1", camera_from_angles(1.1, math.radians(-12), math.radians(4)))
    frames = torch.stack([_person_scene(cam, seed=s)[0] for s in range(3)])
    est = estimate_camera_pose(frames, cam.with_extrinsics(np.eye(4)))
    assert est.frames == 3 and est.height == pytest.approx(1.1, abs=0.02)
    assert math.degrees(est.pitch) == pytest.approx(-12, abs=1.0)


def test_no_floor_gives_a_level_fallback_anchored_under_the_person():
    cam = camera_preset("kinect_v1", camera_from_angles(1.0))
    depth, _ = _person_scene(cam, with_floor=False)
    est = estimate_camera_pose(depth, cam.with_extrinsics(np.eye(4)))
    assert est.source == "level-fallback" and not est.floor_known and est.confidence == 0.0
    assert est.pitch == 0.0 and est.roll == 0.0
    # The mannequin stands on z = 0 of the true world, fully in view: its feet are the anchor.
    assert est.height == pytest.approx(1.0, abs=0.05)
    world = est.apply(cam).backproject_world(depth)[(depth > 0) & (depth < 3.2)]  # the person, not the wall
    assert abs(float(world[:, 0].mean())) < 0.15 and abs(float(world[:, 1].mean())) < 0.15


def test_fallback_with_a_body_cut_by_the_image_uses_the_stature():
    V, F = mannequin_mesh()
    cam = camera_preset("kinect_v1", look_at((0.0, -1.2, 1.3), (0.0, 0.0, 1.3)))  # waist up, no floor
    depth = render_scene(V, F, cam, []).depth
    stature = float(V[:, 2].max() - V[:, 2].min())
    est = estimate_camera_pose(depth, cam.with_extrinsics(np.eye(4)), stature=stature)
    assert est.source == "level-fallback"
    assert est.height == pytest.approx(1.3, abs=0.05)
    no_stature = estimate_camera_pose(depth, cam.with_extrinsics(np.eye(4)))
    assert no_stature.height < 0.9  # the lowest visible point is far above the feet


def test_floor_only_frame_and_empty_frame():
    cam = camera_preset("kinect_v1_320", camera_from_angles(1.4, math.radians(-30)))
    depth, _ = render_planes(cam, [floor_plane(0.0)])
    est = estimate_camera_pose(depth, cam.with_extrinsics(np.eye(4)))
    assert est.source == "floor" and est.height == pytest.approx(1.4, abs=0.01)
    empty = estimate_camera_pose(torch.zeros(240, 320), cam)
    assert empty.source == "level-fallback" and "nobody in view" in empty.note


def test_a_table_top_is_not_the_floor():
    cam = camera_preset("kinect_v1", camera_from_angles(1.6, math.radians(-30)))
    # A large table 0.75 m high in front, the floor visible around and beyond it.
    V = torch.tensor([[-0.8, 0.3, 0.75], [0.8, 0.3, 0.75], [0.8, 1.6, 0.75], [-0.8, 1.6, 0.75]])
    F = torch.tensor([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]])
    depth = render_scene(V, F, cam, [floor_plane(0.0), wall_plane(4.0)]).depth
    est = estimate_camera_pose(depth, cam.with_extrinsics(np.eye(4)))
    assert est.source == "floor" and est.height == pytest.approx(1.6, abs=0.02)


def test_given_pose():
    T = camera_from_angles(0.9, math.radians(-5), math.radians(2))
    pose = camera_pose_of(camera_preset("kinect_v1", T))
    assert isinstance(pose, CameraPose) and pose.source == "given" and pose.floor_known
    assert pose.height == pytest.approx(0.9) and math.degrees(pose.pitch) == pytest.approx(-5)
    d = pose.to_dict()
    assert d["source"] == "given" and d["pitch_deg"] == pytest.approx(-5, abs=1e-3)


def test_refresh_keeps_an_agreeing_pose_and_takes_a_moved_floor():
    from torchtrack.sensor.camera_pose import refresh_camera_pose

    first = camera_preset("kinect_v1_320", camera_from_angles(1.2, math.radians(-20)))
    moved = camera_preset("kinect_v1_320", camera_from_angles(1.5, math.radians(-28)))
    intr = first.with_extrinsics(np.eye(4))
    d1 = render_planes(first, [floor_plane(0.0)])[0]
    d2 = render_planes(moved, [floor_plane(0.0)])[0]
    pose = refresh_camera_pose(None, d1, intr, 0)
    assert pose.source == "floor" and pose.height == pytest.approx(1.2, abs=0.01)
    assert refresh_camera_pose(pose, d1, intr, 30) is None          # same floor: no restart
    assert refresh_camera_pose(pose, d2, intr, 31) is None          # not a check frame
    new = refresh_camera_pose(pose, d2, intr, 60)
    assert new is not None and new.height == pytest.approx(1.5, abs=0.01)
    given = camera_pose_of(first)
    assert refresh_camera_pose(given, d2, intr, 60) is None         # a given pose is never replaced
    assert refresh_camera_pose(pose, d2, intr, 60, every=0) is None

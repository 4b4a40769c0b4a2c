"""The tracker without extrinsics: the camera pose comes from the depth (floor in view), and
the tracked joints in the camera frame match those of a tracker given the true extrinsics."""

import math

import numpy as np
import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.sensor.camera import camera_preset
from torchtrack.sensor.camera_pose import camera_from_angles
from torchtrack.sensor.scene import Plane, floor_plane
from torchtrack.track.tracker import Tracker

EV = list(sk.EVAL_JOINT_INDICES)


def _clip(model, actor, camera, seconds=1.0):
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed

    mo = generate_motion("D2", seconds, take_seed(0, 2, "D2"), model=model)
    with torch.no_grad():
        q = ground_poses(model, actor.rest_vertices, mo.poses, mo.lift)
        joints = model.pose_rest(actor.rest_vertices[None].expand(q.shape[0], -1, -1), q, normals=False).joints
    wall = Plane((0.0, -1.0, 0.0), -1.0, "wall")
    depth = render_clip(model, actor, q, camera, planes=(floor_plane(0.0), wall)).depth
    return depth, camera.world_to_camera(joints)


def _camera_errors_mm(tracker, depth, joints_cam):
    out = []
    for t in range(depth.shape[0]):
        r = tracker.step(depth[t])
        assert not r.lost
        out.append(float((r.joints_camera[EV] - joints_cam[t, EV]).norm(dim=-1).mean()) * 1000)
    return np.array(out), r


@pytest.mark.parametrize("height,pitch,roll", [(1.0, 0.0, 0.0), (1.8, -20.0, 5.0)])
def test_unknown_camera_tracks_like_the_known_one(body_model, m1, small_db, one_thread, height, pitch, roll):
    T = camera_from_angles(height, math.radians(pitch), math.radians(roll), position_xy=(0.0, -2.6))
    cam = camera_preset("kinect_v1_320", T)
    depth, joints_cam = _clip(body_model, m1, cam)
    known, rk = _camera_errors_mm(Tracker(body_model, m1, small_db, cam), depth, joints_cam)
    unknown, ru = _camera_errors_mm(Tracker(body_model, m1, small_db, cam.with_extrinsics(np.eye(4))), depth,
                                    joints_cam)
    assert rk.camera_source == "given" and ru.camera_source == "floor"
    est_height = float(-(ru.T_cam_from_world[:3, :3].T @ ru.T_cam_from_world[:3, 3])[2])
    assert est_height == pytest.approx(height, abs=0.03)
    assert unknown.mean() < 1.1 * known.mean() + 3.0, (known.mean(), unknown.mean())
    assert unknown.mean() < 40.0


def test_a_bumped_camera_is_noticed(body_model, m1, small_db, one_thread):
    first = camera_preset("kinect_v1_320", camera_from_angles(1.0, 0.0, 0.0, position_xy=(0.0, -2.6)))
    second = camera_preset("kinect_v1_320", camera_from_angles(1.4, math.radians(-15), 0.0, position_xy=(0.0, -2.6)))
    da, _ = _clip(body_model, m1, first, seconds=0.5)
    db, jb = _clip(body_model, m1, second, seconds=1.5)
    tracker = Tracker(body_model, m1, small_db, first.with_extrinsics(np.eye(4)))
    for t in range(da.shape[0]):
        tracker.step(da[t])
    errors = []
    for t in range(15, db.shape[0]):
        r = tracker.step(db[t])
        errors.append(float((r.joints_camera[EV] - jb[t, EV]).norm(dim=-1).mean()) * 1000)
    height = float(-(r.T_cam_from_world[:3, :3].T @ r.T_cam_from_world[:3, 3])[2])
    assert height == pytest.approx(1.4, abs=0.03)
    assert np.mean(errors[-10:]) < 40.0, errors


def test_calibrate_and_track_agree_on_the_camera_pose(body_model, m1, small_db, tmp_path, one_thread):
    """The calibration pair and the tracked clip of one recording (same camera, no extrinsics
    given) get the same floor; a single 16-bit PNG is a frame for calibrate."""
    from torchtrack.cli.calibrate import load_frame
    from torchtrack.io_utils import write_png
    from torchtrack.sensor.camera_pose import cameras_with_pose
    from torchtrack.synth.dataset import calibration_poses, render_clip

    T = camera_from_angles(1.3, math.radians(-12), math.radians(3), position_xy=(0.0, -2.6))
    cam = camera_preset("kinect_v1_320", T)
    intr = cam.with_extrinsics(np.eye(4))
    wall = Plane((0.0, -1.0, 0.0), -1.0, "wall")
    calib = calibration_poses(body_model, m1)
    frames = [render_clip(body_model, m1, calib[v], cam, planes=(floor_plane(0.0), wall)).depth[0]
              for v in ("front", "back")]
    png = tmp_path / "front.png"
    write_png(png, (frames[0].numpy() * 1000).round().astype(np.uint16))
    loaded, _ = load_frame(png, intr)
    assert torch.allclose(loaded, frames[0], atol=6e-4)  # millimetre quantisation
    cams, pose = cameras_with_pose([loaded, frames[1]], [intr, intr])
    assert pose.source == "floor" and cams[0].has_extrinsics
    depth, _ = _clip(body_model, m1, cam, seconds=0.2)
    tracker = Tracker(body_model, m1, small_db, intr)
    r = tracker.step(depth[0])
    track_height = float(-(r.T_cam_from_world[:3, :3].T @ r.T_cam_from_world[:3, 3])[2])
    assert abs(track_height - pose.height) < 0.01 and abs(pose.height - 1.3) < 0.02
    assert abs(tracker.camera_pose.pitch - pose.pitch) < math.radians(0.5)

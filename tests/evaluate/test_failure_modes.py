"""Failure-mode conditions on hand-made skeletons with known answers, and the breakdown's means."""

import math

import numpy as np
import pytest
import torch

from torchtrack.body import Actor, BodyModel
from torchtrack.body import poses as named_poses
from torchtrack.body import skeleton as sk
from torchtrack.evaluate.failure_modes import error_breakdown, facing_direction, frame_conditions
from torchtrack.sensor.camera import camera_preset, look_at

J = sk.JOINT_NAMES.index


@pytest.fixture(scope="module")
def rest_joints():
    model = BodyModel.load()
    actor = Actor.mean(model)
    q = named_poses.rest_pose(1, model.template.dtype)
    with torch.no_grad():
        return model.pose_rest(actor.rest_vertices[None], q, normals=False).joints[0].double()


@pytest.fixture(scope="module")
def camera():
    # 3 m in front of the body (which faces -y), 1 m up, looking at the pelvis height
    return camera_preset("kinect_v1", look_at([0.0, -3.0, 1.0], [0.0, 0.0, 0.9]))


def _yawed(joints: torch.Tensor, yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=joints.dtype)
    p = joints[J("pelvis")].clone()
    p[2] = 0.0
    return (joints - p) @ R.T + p


def test_rest_pose_faces_minus_y_and_no_condition_holds(rest_joints, camera):
    assert torch.allclose(facing_direction(rest_joints[None]), torch.tensor([[0.0, -1.0]], dtype=torch.float64),
                          atol=1e-3)
    conds = frame_conditions(rest_joints[None], camera, fps=30.0)
    assert not any(bool(v[0]) for v in conds.values()), {k: bool(v[0]) for k, v in conds.items()}


def test_side_on_within_30_degrees_of_perpendicular(rest_joints, camera):
    yaws = np.radians([0.0, 45.0, 65.0, 90.0, 115.0, 135.0, 180.0, -80.0])
    seq = torch.stack([_yawed(rest_joints, float(y)) for y in yaws])
    side = frame_conditions(seq, camera, fps=1e-3)["side_on"]  # fps tiny: no spin from the sequence
    assert side.tolist() == [False, False, True, True, True, False, False, True]


def test_fast_spin_by_turn_rate(rest_joints, camera):
    fps = 30.0
    for rate_deg, expected in ((60.0, False), (100.0, False), (150.0, True), (-300.0, True)):
        seq = torch.stack([_yawed(rest_joints, math.radians(rate_deg) * t / fps) for t in range(12)])
        spin = frame_conditions(seq, camera, fps)["fast_spin"]
        assert bool(spin.all()) is expected and bool(spin.any()) is expected, (rate_deg, spin)


def test_crouch_from_pelvis_height_over_leg_length(rest_joints, camera):
    leg = float((rest_joints[J("thigh_l")] - rest_joints[J("calf_l")]).norm()
                + (rest_joints[J("calf_l")] - rest_joints[J("foot_l")]).norm())
    above = float(rest_joints[J("pelvis"), 2] - rest_joints[[J("foot_l"), J("foot_r")], 2].min())
    frames = []
    for target in (0.9 * leg, 0.7 * leg, 0.4 * leg):
        j = rest_joints.clone()
        j[J("pelvis"), 2] -= above - target
        frames.append(j)
    crouch = frame_conditions(torch.stack(frames), camera, fps=30.0)["crouch"]
    assert crouch.tolist() == [above < 0.75 * leg, True, True]
    assert above > 0.75 * leg  # standing is not a crouch


def test_arms_at_torso_and_out_of_frame(rest_joints, camera):
    touching = rest_joints.clone()
    touching[J("hand_r")] = rest_joints[J("spine_01")] + torch.tensor([0.10, -0.05, 0.0], dtype=torch.float64)
    away = rest_joints + torch.tensor([6.0, 0.0, 0.0], dtype=torch.float64)
    conds = frame_conditions(torch.stack([touching, away]), camera, fps=1e-3)
    assert conds["arms_at_torso"].tolist() == [True, False]
    assert conds["out_of_frame"].tolist() == [False, True]


def test_error_breakdown_means():
    err = {"a": torch.tensor([0.01, 0.02, 0.03, 0.04]), "b": torch.tensor([0.1, 0.1, 0.2, 0.2])}
    rows = error_breakdown(err, {"x": torch.tensor([True, True, False, False])})
    assert rows[0] == {"condition": "all", "frames": 4, "share": 1.0, "a_mm": 25.0, "a_other_mm": rows[0]["a_other_mm"],
                       "b_mm": 150.0, "b_other_mm": rows[0]["b_other_mm"]}
    assert math.isnan(rows[0]["a_other_mm"])
    x = rows[1]
    assert (x["frames"], x["share"], x["a_mm"], x["a_other_mm"], x["b_mm"], x["b_other_mm"]) == (2, 0.5, 15.0, 35.0,
                                                                                                  100.0, 200.0)

"""The depth-reflected twin of a pose: same silhouette, depth mirrored about the pelvis."""

import math

import torch

from torchtrack.body import skeleton as sk
from torchtrack.track import continuity as ct

# Each joint's left/right partner (an independent reference built from the names).
_NAMES = sk.JOINT_NAMES
_PARTNER = [_NAMES.index(n[:-2] + ("_r" if n.endswith("_l") else "_l")) if n[-2:] in ("_l", "_r") else i
            for i, n in enumerate(_NAMES)]


def _reflect_points(p: torch.Tensor, pelvis: torch.Tensor, heading: float) -> torch.Tensor:
    """Points (..., 3) reflected across the vertical plane through pelvis (3,) whose normal is the
    horizontal line of sight of heading ``heading`` (direction (-sin c, cos c, 0))."""
    d = torch.tensor([-math.sin(heading), math.cos(heading), 0.0], dtype=p.dtype)
    return p - 2 * ((p - pelvis) @ d)[..., None] * d


def test_wrap_angle_through_pi():
    a = torch.tensor([math.pi + 0.1, -math.pi - 0.1, 3 * math.pi, 0.5, -0.5], dtype=torch.float64)
    w = ct.wrap_angle(a)
    ref = torch.tensor([-math.pi + 0.1, math.pi - 0.1, -math.pi, 0.5, -0.5], dtype=torch.float64)
    assert torch.allclose(w, ref, atol=1e-12)


def test_view_heading_matches_camera_yaw_convention():
    cam = torch.tensor([0.0, -3.0, 1.0])
    pelvis = torch.tensor([[0.0, 0.0, 1.0], [-3.0, -3.0, 0.9]])  # straight ahead (+Y); towards -X
    assert torch.allclose(ct.view_heading(cam, pelvis), torch.tensor([0.0, math.pi / 2]), atol=1e-6)


def test_yaw_closed_form_and_facing():
    q = torch.zeros(3, 31, dtype=torch.float64)
    q[:, 3] = torch.tensor([0.0, 0.3, math.pi / 2], dtype=torch.float64)
    out = ct.depth_reflect(q, 0.0)
    # facing the camera -> facing away (yaw pi); 0.3 -> pi - 0.3; side-on stays side-on
    want = torch.tensor([math.pi, math.pi - 0.3, math.pi / 2], dtype=torch.float64)
    assert torch.allclose(ct.wrap_angle(out[:, 3] - want), torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert (out[:, 3] - q[:, 3]).abs().max() <= math.pi + 1e-12  # within pi of the original yaw
    assert ct.facing_differs(out[:, 3], q[:, 3]).tolist() == [True, True, False]
    # twice reflected is the pose itself (up to 2 pi in yaw)
    back = ct.depth_reflect(out, 0.0)
    assert torch.allclose(ct.wrap_angle(back[:, 3] - q[:, 3]), torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(back[:, 4:], q[:, 4:])


def test_twin_joints_are_the_reflected_joints(body_model, m1):
    g = torch.Generator().manual_seed(3)
    lo = torch.tensor([d.lower for d in sk.DOFS], dtype=torch.float32).clamp(-1.0, 1.0)
    hi = torch.tensor([d.upper for d in sk.DOFS], dtype=torch.float32).clamp(-1.0, 1.0)
    q = lo + (hi - lo) * torch.rand(4, 31, generator=g)
    q[:, :3] = torch.tensor([0.3, -0.2, 0.05])
    q[:, 3] = torch.tensor([0.0, 1.0, -2.5, 3.0])
    rest = body_model.rest_joints(m1.rest_vertices[None].to(body_model.template))
    mirrored = rest[:, _PARTNER] * torch.tensor([-1.0, 1.0, 1.0])
    rest = 0.5 * (rest + mirrored)  # an exactly symmetric skeleton (the actor's is so to about 4 mm)
    for heading in (0.0, 0.7, -2.0):
        twin = ct.depth_reflect(q, heading)
        j = body_model.pose_joints(rest.expand(4, -1, -1), q).positions
        jt = body_model.pose_joints(rest.expand(4, -1, -1), twin).positions
        for h in range(4):
            want = _reflect_points(j[h], j[h, 0], heading)[_PARTNER]
            err = (jt[h] - want).norm(dim=-1).max()
            assert err < 1e-3, (heading, h, float(err))  # 0.2 mm: hinge axes come from the rest mesh


def test_flip_penalty_only_for_flips_of_a_tracked_body():
    yaw = torch.tensor([0.1, 3.0, -1.4, 2.0, 0.0], dtype=torch.float64)
    ref = torch.tensor([0.0, -3.0, 0.0, float("nan"), 3.2], dtype=torch.float64)
    # 0.1 vs 0: same facing; 3.0 vs -3.0: 0.28 rad apart through pi; -1.4 vs 0: 1.4 < pi / 2;
    # NaN: no track; 0.0 vs 3.2: a flip
    pen = ct.flip_penalty(yaw, ref, 0.004)
    assert torch.allclose(pen, torch.tensor([0.0, 0.0, 0.0, 0.0, 0.004], dtype=torch.float64))


def test_best_of_the_other_facing():
    from torchtrack.track.fusion import best_of_stream

    scores = torch.tensor([0.010, 0.012, 0.011, 0.020, 0.009], dtype=torch.float64)
    stream = torch.tensor([0, 0, 0, 0, 1])
    yaw = torch.tensor([0.0, 3.1, 0.2, -3.0, 0.0], dtype=torch.float64)
    away = ct.facing_differs(yaw, yaw[0])
    assert away.tolist() == [False, True, False, True, False]
    assert best_of_stream(scores, stream, 0, 1, away) == [1]  # rows 1 and 3 face away; row 1 scores better
    assert best_of_stream(scores, stream, 0, 4, away) == [1, 3]
    assert best_of_stream(scores, stream, 1, 1, ct.facing_differs(yaw, yaw[4]) & (stream == 1)) == []


def test_reflected_twins_drop_side_on_poses():
    q = torch.zeros(3, 31, dtype=torch.float64)
    q[:, 3] = torch.tensor([0.2, math.pi / 2, math.pi - 0.1], dtype=torch.float64)  # frontal, side-on, back
    tw = ct.reflected_twins(q, 0.0, math.pi / 2)
    assert tw.shape == (2, 31)  # the side-on twin faces the same way: dropped
    assert torch.allclose(ct.wrap_angle(tw[:, 3]), torch.tensor([math.pi - 0.2, 0.1], dtype=torch.float64))
    assert ct.reflected_twins(q, 0.0, 0.0).shape == (3, 31)

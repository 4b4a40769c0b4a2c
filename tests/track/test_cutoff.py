"""Bodies cut by the frame: the tracker's local optimisation keeps a body whose feet are out of the
image, or beyond the sensor's far range limit, where the rendered ground truth puts it (image
borders and range limits are unobserved, not empty)."""

import dataclasses
import math

import pytest
import torch

from torchtrack.body import Actor
from torchtrack.body import poses as named_poses
from torchtrack.body import skeleton as sk
from torchtrack.fit.correspondences import DepthRange
from torchtrack.sensor.camera import camera_preset, look_at
from torchtrack.sensor.render import render_depth
from torchtrack.track import fusion as fu
from torchtrack.track import local_opt as lo

pytestmark = pytest.mark.usefixtures("one_thread")

EYE = (0.0, -2.6, 1.0)


@pytest.fixture(scope="module")
def tall(body_model):
    """The tallest benchmark actor (1.91 m), its tracking template and a grounded calibration pose."""
    actor = Actor.benchmark(body_model, "M2")
    tpl = lo.body_template(body_model, actor.rest_vertices, lo.tracking_vertex_ids(body_model, 600))
    q = named_poses.calibration_pose()
    q[0, sk.dof_index("shoulder_l_flex")] = 0.5
    q[0, sk.dof_index("knee_r_flex")] = 0.3
    v = body_model.pose_rest(actor.rest_vertices[None], q).vertices[0]
    q[0, 2] -= float(v[:, 2].min())  # soles on z = 0
    return actor, tpl, q, float(v[:, 2].max() - v[:, 2].min())


def _bottom_cut_camera(height: float, fraction: float):
    """320x240 camera at EYE pitched up until the bottom image border passes through
    z = fraction * height at y = 0 (ray elevation = pitch - atan((v - cy) / fy))."""
    cam = camera_preset("kinect_v1_320")
    pitch = math.atan2(fraction * height - EYE[2], -EYE[1]) + math.atan((cam.height - 0.5 - cam.cy) / cam.fy)
    return camera_preset("kinect_v1_320", look_at(EYE, (0.0, 0.0, EYE[2] - EYE[1] * math.tan(pitch))))


def _observation(model, actor, pose, camera, depth_range: DepthRange):
    """Exact depth of the body, gated to ``depth_range`` as the segmentation would."""
    out = model.pose_rest(actor.rest_vertices[None], pose)
    depth = render_depth(out.vertices, model.faces, camera).depth[0]
    depth = torch.where((depth >= depth_range.near) & (depth <= depth_range.far), depth, torch.zeros_like(depth))
    obs, _ = fu.build_observation(depth, camera, (depth > 0).numpy(), lo.SpaceMap.identity(),
                                  torch.Generator().manual_seed(0), 2500)
    return dataclasses.replace(obs, depth_range=depth_range)


def _drift(model, actor, tpl, q_true, obs, view=None, iterations: int = 10) -> tuple[torch.Tensor, float]:
    """Local optimisation started at the true pose: (root translation change (3,), mean error of
    the evaluation joints in ``view``'s observed volume (default ``obs``'s), metres; the
    unobserved ones only follow the weak prior)."""
    res = lo.gauss_newton(model, tpl, q_true.clone(), [obs], lo.LocalOptConfig(), iterations=iterations)
    ev = list(sk.EVAL_JOINT_INDICES)
    truth = model.pose_rest(actor.rest_vertices[None], q_true).joints[0, ev]
    found = lo.pose_body(model, tpl, res.poses).joints[0, ev]
    seen = lo.in_view_mask(truth, obs if view is None else view)
    return res.poses[0, :3] - q_true[0, :3], float((found - truth).norm(dim=-1)[seen].mean())


def test_make_pairs_mask_only_mesh_to_cloud(body_model, tall):
    actor, tpl, q, height = tall
    cam = _bottom_cut_camera(height, 0.3)
    obs = _observation(body_model, actor, q, cam, DepthRange(0.4, 4.5))
    cfg = lo.LocalOptConfig(num_mesh=600, num_cloud=300)
    posed = lo.pose_body(body_model, tpl, q)
    pairs = lo.make_pairs(posed, [obs], cfg)
    v = posed.vertices[0]
    mesh = pairs.weight[0, :cfg.num_mesh] > 0
    used = pairs.vertex[0, :cfg.num_mesh][mesh]
    interior = lo.in_view_mask(v, obs, cfg.border_margin_px, cfg.range_margin)
    visible = lo.visible_mask(v, posed.normals[0], obs, cfg.occlusion_tol)
    assert bool(interior[used].all())
    assert int(mesh.sum()) == int((visible & interior).sum())
    assert int((visible & ~interior).sum()) > 0  # the legs at the border: visible, but unpaired
    assert int((pairs.weight[0, cfg.num_mesh:] > 0).sum()) == cfg.num_cloud  # every sampled cloud point


def test_feet_out_of_frame_are_not_pulled_in(body_model, tall):
    """The bottom border through the knees (30 % of the height): the body stays where the rendered
    ground truth is, as closely as with the whole body in view."""
    actor, tpl, q, height = tall
    full = camera_preset("kinect_v1_320", look_at(EYE, (0.0, 0.0, EYE[2])))
    cut = _bottom_cut_camera(height, 0.3)
    rng = DepthRange(0.4, 4.5)
    d_full, e_full = _drift(body_model, actor, tpl, q, _observation(body_model, actor, q, full, rng))
    d_cut, e_cut = _drift(body_model, actor, tpl, q, _observation(body_model, actor, q, cut, rng))
    assert float(d_cut.norm()) < 0.008 and abs(float(d_cut[2])) < 0.005  # not pulled up into the frame
    assert e_cut < e_full + 0.003 and e_cut < 0.012


def test_feet_beyond_the_far_range_limit_are_not_pulled_in(body_model, tall):
    """A high camera looking down sees the feet farthest; with the far limit below the knees, the
    unobserved lower legs stay put. The reference without range masking (an unbounded range)
    drags the legs towards the data and the body up by about 1.4 cm."""
    actor, tpl, q, _ = tall
    cam = camera_preset("kinect_v1_320", look_at((0.0, -2.2, 2.2), (0.0, 0.0, 0.9)))
    out = body_model.pose_rest(actor.rest_vertices[None], q)
    z = cam.world_to_camera(out.vertices[0])[:, 2]
    rng = DepthRange(0.4, 2.65)
    assert float(z.max()) > rng.far + 0.3  # the lower legs and feet are beyond the limit
    obs = _observation(body_model, actor, q, cam, rng)
    d, e = _drift(body_model, actor, tpl, q, obs)
    unbounded = dataclasses.replace(obs, depth_range=DepthRange(0.0, math.inf))
    d_ref, e_ref = _drift(body_model, actor, tpl, q, unbounded, view=obs)
    assert float(d.norm()) < 0.008 and abs(float(d[2])) < 0.005 and e < 0.008
    assert float(d_ref[2]) > 0.01 and e_ref > e + 0.005

"""Tracker building blocks against independent references: the body model's own kinematics,
skinning and Jacobians (slow twins), autograd in float64, closed forms."""

import copy
import math

import pytest
import torch

from torchtrack.body import Actor
from torchtrack.body import poses as named_poses
from torchtrack.body import skeleton as sk
from torchtrack.fit.correspondences import CloudIndex
from torchtrack.track import fusion as fu
from torchtrack.track import local_opt as lo
from torchtrack.track.smoothing import (
    OneEuroConfig,
    OneEuroFilter,
    constant_velocity,
    unwrap_yaw,
)


def _random_pose(gen, batch=1, scale=0.4):
    q = named_poses.calibration_pose().expand(batch, -1).clone()
    q[:, 3:] += scale * torch.randn(batch, 28, generator=gen)
    q[:, :3] += 0.1 * torch.randn(batch, 3, generator=gen)
    lo_, hi = sk.dof_limits()
    return torch.maximum(torch.minimum(q, hi), lo_)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def template(body_model):
    actor = Actor.benchmark(body_model, "F1")
    ids = lo.tracking_vertex_ids(body_model, 600)
    return actor, ids, lo.body_template(body_model, actor.rest_vertices, ids)


def test_tracking_vertices_are_spread(body_model):
    ids = lo.tracking_vertex_ids(body_model, 400)
    assert ids.unique().numel() == 400
    v = body_model.template[ids]
    d = torch.cdist(v, v) + torch.eye(400) * 10
    # farthest-point sampling: no two chosen vertices closer than a third of the typical spacing
    assert float(d.min()) > float(d.min(1).values.median()) / 3


def test_nearest_rows_equals_brute_force(gen):
    x, y = torch.randn(3, 50, 3, generator=gen), torch.randn(3, 80, 3, generator=gen)
    allowed = torch.rand(3, 80, generator=gen) > 0.4
    d = torch.cdist(x, y) + (~allowed[:, None, :]) * 1e3
    assert torch.equal(lo.nearest_rows(x, y, allowed), d.argmin(-1))
    assert torch.equal(lo.nearest_rows(x, y), torch.cdist(x, y).argmin(-1))


def test_pose_body_matches_pose_rest_and_jacobian(model_on, template, gen, device, dtype):
    """The local optimiser's posing of its vertex subset, on each device and dtype, against the body
    model's full forward pass and Jacobian (float64 to rounding, float32 to 1e-5)."""
    m = model_on
    actor, ids, _ = template
    rest = actor.rest_vertices.to(device, dtype)
    tpl = lo.body_template(m, rest, ids.to(device))
    q = _random_pose(gen, 3).to(device, dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    posed = lo.pose_body(m, tpl, q, jacobian=True)
    assert posed.vertices.dtype == dtype and posed.vertices.device.type == device.type
    ref = m.pose_rest(rest[None].expand(3, -1, -1), q)
    idx = ids.to(device)
    assert torch.allclose(posed.vertices, ref.vertices[:, idx], atol=tol)
    assert torch.allclose(posed.joints, ref.joints, atol=tol)
    # LBS-rotated rest normals vs the re-triangulated normals: close, not equal
    cos = (posed.normals * ref.normals[:, idx]).sum(-1)
    assert float(cos.median()) > 0.995
    jac = m.pose_jacobian_rest(rest[None].expand(3, -1, -1), q, idx).vertices_pose
    assert torch.allclose(posed.jacobian, jac, atol=tol)
    full = m.skin(rest[None].expand(3, -1, -1), posed.transforms)
    assert torch.allclose(full, ref.vertices, atol=tol)


def _observation(body_model, actor, pose, camera, gen):
    """An exact observation: the visible surface of the body rendered by the camera."""
    from torchtrack.sensor.render import render_depth

    out = body_model.pose_rest(actor.rest_vertices[None], pose)
    depth = render_depth(out.vertices, body_model.faces, camera).depth[0]
    mask = (depth > 0).numpy()
    obs, _ = fu.build_observation(depth, camera, mask, lo.SpaceMap.identity(), gen, 2500)
    return obs


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch's vectorised forward-mode uses torch.jit
def test_normal_equations_match_autograd(body_model, template, camera, gen):
    actor, ids, _ = template
    m64 = copy.deepcopy(body_model).double()
    tpl = lo.body_template(m64, actor.rest_vertices.double(), ids)
    q_true = named_poses.calibration_pose(dtype=torch.float64)
    obs = _observation(body_model, actor, q_true.float(), camera, gen)
    obs = lo.Observation(obs.points.double(), CloudIndex(obs.points.double()), obs.centroid.double(), obs.depth,
                         obs.camera, lo.SpaceMap.identity(torch.float64), obs.camera_position.double(), gen,
                         obs.spacing)
    q0 = (q_true + 0.05 * torch.randn(1, 31, generator=gen, dtype=torch.float64)).requires_grad_(False)
    cfg = lo.LocalOptConfig(delta=1.0, num_mesh=80, num_cloud=80)  # quadratic regime: IRLS weights 1
    posed = lo.pose_body(m64, tpl, q0, jacobian=True)
    pairs = lo.make_pairs(posed, [obs], cfg)
    H, g, energy = lo.normal_equations_batched(posed, pairs, cfg)
    assert bool(pairs.point.any()) and bool((~pairs.point).any())  # both d_tau modes are exercised
    nrm = posed.normals.detach()

    def residuals(q):
        p = lo.pose_body(m64, tpl, q)
        diff = p.vertices[0, pairs.vertex[0]] - pairs.target[0]
        n = nrm[0, pairs.vertex[0]]
        plane = (diff * n).sum(-1)
        point = pairs.point[0]
        return torch.cat([diff[point].reshape(-1) * pairs.weight[0][point].repeat_interleave(3).sqrt(),
                          plane[~point] * pairs.weight[0][~point].sqrt()])

    r = residuals(q0)
    Jr = torch.autograd.functional.jacobian(residuals, q0, vectorize=True, strategy="forward-mode")[:, 0]
    assert torch.allclose(g[0], Jr.T @ r, rtol=1e-6, atol=1e-10)
    assert torch.allclose(H[0], Jr.T @ Jr, rtol=1e-6, atol=1e-10)
    assert torch.allclose(energy[0], 0.5 * (r * r).sum(), rtol=1e-6)


def test_gauss_newton_reduces_energy_and_joint_error(body_model, template, camera, gen):
    actor, _, tpl = template
    q_true = named_poses.calibration_pose()
    q_true[0, sk.dof_index("shoulder_l_flex")] = 0.8
    q_true[0, sk.dof_index("knee_r_flex")] = 0.6
    obs = _observation(body_model, actor, q_true, camera, gen)
    q0 = q_true.clone()
    q0[0, :3] += torch.tensor([0.04, -0.03, 0.02])
    q0[0, 3:] += 0.12 * torch.randn(28, generator=gen)
    cfg = lo.LocalOptConfig()
    st0 = lo.gn_start(body_model, tpl, q0, cfg)
    e0 = lo.normal_equations_batched(st0.posed, lo.make_pairs(st0.posed, [obs], cfg), cfg)[2]
    res = lo.gauss_newton(body_model, tpl, q0, [obs], cfg, iterations=8)
    st1 = lo.gn_start(body_model, tpl, res.poses, cfg)
    e1 = lo.normal_equations_batched(st1.posed, lo.make_pairs(st1.posed, [obs], cfg), cfg)[2]
    ev = list(sk.EVAL_JOINT_INDICES)
    j_true = body_model.pose_rest(actor.rest_vertices[None], q_true).joints[0, ev]
    err0 = float((st0.posed.joints[0, ev] - j_true).norm(dim=-1).mean())
    err1 = float((st1.posed.joints[0, ev] - j_true).norm(dim=-1).mean())
    assert float(e1) < 0.3 * float(e0)
    assert err1 < 0.4 * err0 and err1 < 0.02


def test_batched_gauss_newton_equals_single(body_model, template, camera, gen):
    actor, _, tpl = template
    q_true = named_poses.calibration_pose()
    obs_a = _observation(body_model, actor, q_true, camera, torch.Generator().manual_seed(3))
    obs_b = _observation(body_model, actor, q_true, camera, torch.Generator().manual_seed(3))
    obs_c = _observation(body_model, actor, q_true, camera, torch.Generator().manual_seed(3))
    q0 = torch.cat([q_true + 0.05, q_true - 0.05])
    both = lo.gauss_newton(body_model, [tpl, tpl], q0, [obs_a, obs_b], iterations=3)
    one = lo.gauss_newton(body_model, tpl, q0[1:], [obs_c], iterations=3)
    assert torch.allclose(both.poses[1], one.poses[0], atol=1e-5)


def test_score_prefers_the_true_pose(body_model, template, camera, gen):
    actor, ids, tpl = template
    q_true = named_poses.calibration_pose()
    obs = _observation(body_model, actor, q_true, camera, gen)
    arm = q_true.clone()
    arm[0, sk.dof_index("shoulder_r_flex")] += 0.8
    moved = q_true.clone()
    moved[0, 0] += 0.1
    posed = lo.pose_body(body_model, tpl, torch.cat([q_true, arm, moved]))
    spacing = lo.point_spacing(body_model.template[ids[:400]])
    sc = fu.score_hypotheses(posed, torch.zeros(3, dtype=torch.long), [obs], vertex_spacing=spacing).score
    assert float(sc[0]) < 0.012  # a perfect fit scores a few millimetres
    assert float(sc[1]) > float(sc[0]) + 0.005 and float(sc[2]) > float(sc[0]) + 0.02
    conf = fu.confidence_from_score(sc)
    assert float(conf[0]) == 1.0 and float(conf[2]) < 0.5


def test_replace_at_cloud_recovers_a_translation(body_model, template, camera, gen):
    actor, _, tpl = template
    q_true = named_poses.calibration_pose()
    obs = _observation(body_model, actor, q_true, camera, gen)
    q = q_true.clone()
    q[0, :3] += torch.tensor([0.3, -0.2, 0.1])
    posed = lo.pose_body(body_model, tpl, q, vertex_slice=400)
    placed, _ = fu.replace_at_cloud(q, posed, torch.zeros(1, dtype=torch.long), [obs], 400)
    assert float((placed[0, :3] - q_true[0, :3]).norm()) < 0.03
    assert torch.allclose(placed[0, 3:], q[0, 3:])


def test_one_euro_filter_closed_forms():
    f = OneEuroFilter(OneEuroConfig(enabled=True, min_cutoff=1.0, beta=0.0))
    x = torch.ones(2, 31)
    assert torch.equal(f(x, 1 / 30), x)
    assert torch.allclose(f(x, 1 / 30), x)  # a constant passes unchanged
    step = f(x + 1.0, 1 / 30)
    tau = 1 / (2 * math.pi * 1.0)
    alpha = 1 / (1 + tau * 30)
    assert torch.allclose(step, x + alpha, atol=1e-6)  # first-order low-pass, cut-off 1 Hz
    f.reset(torch.tensor([True, False]))
    out = f(x + 5.0, 1 / 30)
    assert torch.allclose(out[0], x[0] + 5.0)  # a reset stream takes the new value at once
    assert float(out[1, 0]) < 6.0
    off = OneEuroFilter(OneEuroConfig(enabled=False))
    assert torch.equal(off(x * 3, 0.1), x * 3)


def test_constant_velocity_and_unwrap():
    a, b = torch.zeros(1, 31), torch.ones(1, 31)
    assert torch.allclose(constant_velocity(b, a, 0.5), torch.full((1, 31), 1.5))
    assert torch.equal(constant_velocity(b, None), b)
    q = torch.zeros(1, 31)
    q[0, 3] = 3.0 + 2 * math.pi
    assert abs(float(unwrap_yaw(q, torch.zeros(1, 31))[0, 3]) - 3.0) < 1e-5


def test_arm_priors_match_autograd(gen):
    """The priors' gradient and Hessian diagonal against autograd of their energy (float64); the
    neutral arm pose is the documented one."""
    cfg = lo.LocalOptConfig(prior=3e-5, neutral_prior=1e-4)
    q, ref = _random_pose(gen, 3).double(), _random_pose(gen, 3).double()
    h, g = lo._prior_terms(q, ref, cfg)
    x = q.clone().requires_grad_(True)
    lo._prior_energy(x, ref, cfg).sum().backward()
    assert torch.allclose(g, x.grad, rtol=1e-12, atol=1e-15)
    hess = torch.autograd.functional.hessian(lambda y: lo._prior_energy(y[None], ref[:1], cfg).sum(), q[0])
    assert torch.allclose(hess, torch.diag(h), atol=1e-15)
    assert lo.ARM_DOFS == slice(11, 21)  # the skeleton's table: shoulders, elbows, wrists
    assert float(h[11:21].min()) == pytest.approx(1e-4 + 3e-5) and float(h[21:].max()) == pytest.approx(3e-5)
    neutral = lo.neutral_arms(torch.float64)
    for side in ("l", "r"):
        for name, deg in lo.NEUTRAL_ARM_DEGREES.items():
            joint, dof = name.split("_")
            assert float(neutral[sk.dof_index(f"{joint}_{side}_{dof}")]) == pytest.approx(math.radians(deg))
    assert float(neutral[:11].abs().sum() + neutral[21:].abs().sum()) == 0.0
    off = lo.LocalOptConfig(neutral_prior=0.0)
    assert torch.equal(lo._prior_energy(q, ref, off), 0.5 * off.prior * ((q - ref)[:, 4:] ** 2).sum(1))


def test_a_hidden_arm_goes_to_the_neutral_pose_and_a_seen_one_stays(body_model, template, camera):
    """Rendered ground truth. Side-on (yaw 90 deg) the left arm is behind the body: started folded
    back, it stays there without the neutral prior (no data moves it) and comes down towards the
    neutral pose with it, the seen arm held by the data either way. Facing the camera with raised
    arms, started at the truth: the default prior moves the hands by at most about a centimetre."""
    actor, _, tpl = template
    hand_l, hand_r = sk.JOINT_NAMES.index("hand_l"), sk.JOINT_NAMES.index("hand_r")
    on, off = lo.LocalOptConfig(), lo.LocalOptConfig(neutral_prior=0.0)
    assert on.neutral_prior > 0

    def run(cfg, start, observation):
        res = lo.gauss_newton(body_model, tpl, start, [observation], cfg, iterations=10)
        return res.poses[0], lo.pose_body(body_model, tpl, res.poses).joints[0]

    q = named_poses.calibration_pose()
    q[0, 3] = math.pi / 2
    obs = _observation(body_model, actor, q, camera, torch.Generator().manual_seed(0))
    posed = lo.pose_body(body_model, tpl, q)
    seen = lo.visible_mask(posed.vertices[0], posed.normals[0], obs, on.occlusion_tol)
    arm_l = body_model.dense_weights[tpl.ids][:, [sk.JOINT_NAMES.index(n) for n in ("upperarm_l", "lowerarm_l",
                                                                                      "hand_l")]].sum(1) > 0.5
    assert float(seen[arm_l].float().mean()) < 0.25  # the premise: the left arm is hidden
    q0 = q.clone()
    q0[0, sk.dof_index("elbow_l_flex")], q0[0, sk.dof_index("shoulder_l_flex")] = math.radians(120), math.radians(-40)
    truth = body_model.pose_rest(actor.rest_vertices[None], q).joints[0]
    neutral = lo.neutral_arms()[11:16]
    start_gap = float((q0[0, 11:16] - neutral).norm())
    off_q, off_j = run(off, q0, obs)
    on_q, on_j = run(on, q0, obs)
    assert float((off_q[11:16] - neutral).norm()) > 0.9 * start_gap  # no data: the arm stays put
    assert float((on_q[11:16] - neutral).norm()) < 0.75 * start_gap
    assert float((on_j[hand_l] - truth[hand_l]).norm()) < 0.5 * float((off_j[hand_l] - truth[hand_l]).norm())
    assert float((on_j[hand_r] - truth[hand_r]).norm()) < 0.015

    q = named_poses.calibration_pose()
    q[0, sk.dof_index("shoulder_l_flex")] = math.radians(70)
    q[0, sk.dof_index("shoulder_r_abduct")], q[0, sk.dof_index("elbow_r_flex")] = math.radians(80), math.radians(60)
    obs = _observation(body_model, actor, q, camera, torch.Generator().manual_seed(0))
    truth = body_model.pose_rest(actor.rest_vertices[None], q).joints[0]
    _, off_j = run(off, q.clone(), obs)
    _, on_j = run(on, q.clone(), obs)
    for j in (hand_l, hand_r):
        assert float((on_j[j] - truth[j]).norm()) < float((off_j[j] - truth[j]).norm()) + 0.012

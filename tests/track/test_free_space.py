"""The local optimisation's free-space term against closed forms and autograd."""

import copy
import math

import pytest
import torch

from torchtrack.body import Actor
from torchtrack.body import poses as named_poses
from torchtrack.track import fusion as fu
from torchtrack.track import free_space as fs
from torchtrack.track import local_opt as lo

pytestmark = pytest.mark.usefixtures("one_thread")


def _observation(model, actor, pose, camera, gen, raw=None):
    from torchtrack.sensor.render import render_depth

    out = model.pose_rest(actor.rest_vertices[None], pose)
    depth = render_depth(out.vertices, model.faces, camera).depth[0]
    obs, _ = fu.build_observation(depth, camera, (depth > 0).numpy(), lo.SpaceMap.identity(), gen, 2500)
    if raw is not None:
        obs.raw_depth = raw
    return obs


def test_toward_silhouette_points_at_a_disc():
    H, W, cy, cx, R = 60, 80, 30.0, 40.0, 8.0
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    mask = (yy - cy) ** 2 + (xx - cx) ** 2 <= R * R
    dist = fs.silhouette_distance(mask)
    rows, cols = torch.tensor([5, 30, 55, 10]), torch.tensor([40, 75, 70, 5])
    d = fs.toward_silhouette(dist, rows, cols)
    want = torch.stack((cx - cols.double(), cy - rows.double()), -1)
    want = want / want.norm(dim=-1, keepdim=True)
    assert float((d * want).sum(-1).min()) > math.cos(math.radians(8))
    # the map is the distance to the disc: r - R within a pixel
    r = ((rows.double() - cy) ** 2 + (cols.double() - cx) ** 2).sqrt()
    assert torch.allclose(dist[rows, cols].double(), r - R, atol=1.0)


@pytest.fixture(scope="module")
def setup(body_model):
    actor = Actor.benchmark(body_model, "F1")
    ids = lo.tracking_vertex_ids(body_model, 600)
    return actor, ids


def test_pairs_only_over_free_background(body_model, setup, camera, gen):
    actor, ids = setup
    tpl = lo.body_template(body_model, actor.rest_vertices, ids)
    q_true = named_poses.calibration_pose()
    obs = _observation(body_model, actor, q_true, camera, gen)
    q = q_true.clone()
    q[0, 0] += 0.15  # 15 cm sideways: one flank sticks out of the silhouette
    posed = lo.pose_body(body_model, tpl, q)
    cfg = fs.FreeSpaceConfig(weight=1.0)
    pairs = fs.free_space_pairs(posed.vertices, [obs], cfg)
    active = pairs.weight[0] > 0
    assert 20 < int(active.sum()) < 400
    # every paired vertex projects onto background, farther than the margin from the person
    proj = camera.project(posed.vertices[0][active][None])
    u, v = proj.pixels[0, :, 0].round().long(), proj.pixels[0, :, 1].round().long()
    assert bool((obs.depth[v, u] == 0).all())
    # the residual is the image-plane distance to the silhouette in metres (dist * z / f)
    r = fs._residuals(posed.vertices, pairs)[0][active].norm(dim=-1)
    want = fs.silhouette_distance(obs.depth > 0)[v, u] * proj.depth[0] / camera.fx
    assert torch.allclose(r, want.to(r), rtol=0.05, atol=0.004)
    # with the true pose nothing (beyond ragged edges) sticks out
    posed0 = lo.pose_body(body_model, tpl, q_true)
    assert int((fs.free_space_pairs(posed0.vertices, [obs], cfg).weight[0] > 0).sum()) <= 3
    # a removed surface 3 cm behind every vertex (contact: the nearest vertex of each pixel, + 3 cm) or an
    # occluder in front of them all: no evidence
    proj_all = camera.project(posed.vertices)
    H, W = obs.depth.shape
    pix = (proj_all.pixels[0, :, 1].round().long().clamp(0, H - 1) * W
           + proj_all.pixels[0, :, 0].round().long().clamp(0, W - 1))
    contact = torch.full((H * W,), float("inf")).scatter_reduce(0, pix, proj_all.depth[0] + 0.03, "amin")
    contact = torch.where(torch.isinf(contact), torch.zeros_like(contact), contact).reshape(H, W)
    for raw in (contact, torch.full_like(obs.depth, 0.5)):
        obs_raw = _observation(body_model, actor, q_true, camera, gen, raw=raw)
        assert int((fs.free_space_pairs(posed.vertices, [obs_raw], cfg).weight[0] > 0).sum()) == 0
    # a far wall (3 m behind) is no excuse: the pairs stay
    obs_far = _observation(body_model, actor, q_true, camera, gen, raw=torch.where(contact > 0, contact + 3.0, contact))
    assert torch.equal(fs.free_space_pairs(posed.vertices, [obs_far], cfg).weight > 0, pairs.weight > 0)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_system_is_the_gradient_of_the_energy(body_model, setup, camera, gen):
    actor, ids = setup
    m64 = copy.deepcopy(body_model).double()
    tpl = lo.body_template(m64, actor.rest_vertices.double(), ids)
    q_true = named_poses.calibration_pose()
    obs = _observation(body_model, actor, q_true, camera, gen)
    q0 = q_true.double().clone()
    q0[0, 0] += 0.12
    q0[0, 5:] += 0.3 * torch.randn(26, generator=gen, dtype=torch.float64)
    posed = lo.pose_body(m64, tpl, q0, jacobian=True)
    cfg = fs.FreeSpaceConfig(weight=1.0, delta=0.02)  # some residuals beyond delta: the Huber branch too
    pairs = fs.free_space_pairs(posed.vertices, [obs], cfg)
    d = fs._residuals(posed.vertices, pairs).norm(dim=-1)[pairs.weight > 0]
    assert bool((d > cfg.delta).any()) and bool((d < cfg.delta).any())
    H, g, e = fs.free_space_system(posed.vertices, posed.jacobian, pairs, cfg)
    q = q0.clone().requires_grad_(True)
    energy = fs.free_space_energy(lo.pose_body(m64, tpl, q).vertices, pairs, cfg)
    (grad,) = torch.autograd.grad(energy.sum(), q)
    assert torch.allclose(e, energy.detach())
    assert torch.allclose(g, grad, rtol=1e-6, atol=1e-10 * float(grad.abs().max()))
    # H is J^T W P J: symmetric positive semi-definite, and blind along the optical axis
    assert torch.allclose(H, H.transpose(1, 2))
    assert float(torch.linalg.eigvalsh(H[0]).min()) > -1e-10 * float(H.abs().max())


def test_a_step_reduces_free_space(body_model, setup, camera, gen):
    """A damped Gauss-Newton step on the term alone pulls the body back into its silhouette."""
    actor, ids = setup
    tpl = lo.body_template(body_model, actor.rest_vertices, ids)
    q_true = named_poses.calibration_pose()
    obs = _observation(body_model, actor, q_true, camera, gen)
    q = q_true.clone()
    q[0, 0] += 0.10
    cfg = fs.FreeSpaceConfig(weight=1.0)
    posed = lo.pose_body(body_model, tpl, q, jacobian=True)
    pairs = fs.free_space_pairs(posed.vertices, [obs], cfg)
    H, g, e0 = fs.free_space_system(posed.vertices, posed.jacobian, pairs, cfg)
    H = H + 1e-3 * torch.eye(31) * H.diagonal(dim1=1, dim2=2).amax()
    step = -torch.linalg.solve(H, g[..., None])[..., 0]
    q1 = q + step
    e1 = fs.free_space_energy(lo.pose_body(body_model, tpl, q1).vertices, pairs, cfg)
    assert float(e1) < 0.5 * float(e0)
    assert float(q1[0, 0]) < float(q[0, 0]) - 0.03  # moved back towards the true position

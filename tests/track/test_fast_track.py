"""The tracker's hot path (issue #19: fewer torch ops per frame) against its previous code, kept in
``reference_track.py``: the same masks, pairs (random draws included) and scores, bit for bit."""

import dataclasses
import math
from types import SimpleNamespace

import pytest
import reference_track as ref
import torch

from torchtrack.body import Actor
from torchtrack.body import poses as named_poses
from torchtrack.fit.correspondences import CloudIndex, DepthRange, in_view
from torchtrack.sensor.camera import Projection
from torchtrack.track import fusion as fu
from torchtrack.track import local_opt as lo
from torchtrack.track import observation as ob

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene(body_model, camera):
    """Two observations of actor F1 (one with a floor in its raw depth), the tracking template and
    hypotheses (H, 31) around the true pose: small and large changes, one moved far out of the
    image and one beyond the far range limit."""
    from torchtrack.sensor.render import render_depth

    actor = Actor.benchmark(body_model, "F1")
    ids = lo.tracking_vertex_ids(body_model, 600)
    tpl = lo.body_template(body_model, actor.rest_vertices, ids)
    q = named_poses.calibration_pose()
    out = body_model.pose_rest(actor.rest_vertices[None], q)
    depth = render_depth(out.vertices, body_model.faces, camera).depth[0]
    obs_a, _ = fu.build_observation(depth, camera, (depth > 0).numpy(), lo.SpaceMap.identity(),
                                    torch.Generator().manual_seed(1), 2500)
    raw = torch.where(depth > 0, depth, torch.full_like(depth, 3.2))
    raw[:, :40] = 0.0  # no return there
    obs_b, _ = fu.build_observation(depth, camera, (depth > 0).numpy(), lo.SpaceMap.identity(),
                                    torch.Generator().manual_seed(2), 1200)
    obs_b.raw_depth = raw
    gen = torch.Generator().manual_seed(0)
    hyp = q.expand(7, -1).clone()
    hyp[1:, 3:] += 0.05 * torch.randn(6, 28, generator=gen)
    hyp[3, 11:16] += 0.8
    hyp[4, :3] += torch.tensor([0.1, -0.05, 0.0])
    hyp[5, 0] += 1.5  # mostly out of the image
    hyp[6, 1] += 3.0  # beyond the far limit
    return SimpleNamespace(model=body_model, tpl=tpl, obs=(obs_a, obs_b), hyp=hyp, ids=ids)


def _states(observations):
    return [o.generator.get_state() for o in observations]


def _restore(observations, states):
    for o, s in zip(observations, states):
        o.generator.set_state(s)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("near,far", [(0.4, 4.5), (0.0, 4.5), (-1.0, 2.0)])
@pytest.mark.parametrize("border,margin", [(0.0, 0.0), (2.0, 0.05), (3.5, 0.3)])
def test_in_view_fast_equals_in_view(camera, dtype, near, far, border, margin):
    """Random projections and every bound with its neighbouring values, NaN and infinities."""
    gen = torch.Generator().manual_seed(0)
    obs = SimpleNamespace(camera=camera, depth_range=DepthRange(near, far))
    b = border - 0.5
    inf = torch.tensor(math.inf, dtype=dtype)

    def around(x):
        t = torch.tensor(x, dtype=dtype)
        return [torch.nextafter(t, -inf), t, torch.nextafter(t, inf)]

    us = torch.stack([*around(b), *around(camera.width - 1 - b), torch.tensor(160.0, dtype=dtype)])
    vs = torch.stack([*around(b), *around(camera.height - 1 - b), torch.tensor(120.0, dtype=dtype)])
    zs = torch.cat([torch.stack([*around(near + margin), *around(far - margin), *around(0.0)]),
                    torch.tensor([2.0, math.nan, math.inf, -math.inf], dtype=dtype)])
    grid = torch.cartesian_prod(us, vs, zs)
    rand = torch.rand(4000, 3, generator=gen, dtype=torch.float64).to(dtype) * torch.tensor(
        [camera.width + 20.0, camera.height + 20.0, far + 1.0], dtype=dtype) - torch.tensor([10.0, 10.0, 0.5],
                                                                                            dtype=dtype)
    pts = torch.cat([grid, rand])
    proj = Projection(pts[:, :2], pts[:, 2])
    want = in_view(proj, camera, border_px=border, depth_range=obs.depth_range, range_margin=margin)
    assert torch.equal(ob.in_view_fast(proj, obs, border, margin), want)
    batched = Projection(rand[:, :2].reshape(40, 100, 2), rand[:, 2].reshape(40, 100))  # (..., M) shapes
    assert torch.equal(ob.in_view_fast(batched, obs, border, margin), want[-4000:].view(40, 100))


def test_pixel_index_and_masks_equal_reference(scene):
    posed = lo.pose_body(scene.model, scene.tpl, scene.hyp)
    v, n = posed.vertices, posed.normals
    for obs in scene.obs:
        proj = obs.project(v)
        H, W = obs.depth.shape
        uv = proj.pixels.round().long()
        want = obs.depth[uv[..., 1].clamp(0, H - 1), uv[..., 0].clamp(0, W - 1)]
        assert torch.equal(obs.depth.take(ob.pixel_index(proj, obs)), want)
        assert torch.equal(ob.hidden_mask(proj, obs, 0.06), ref.hidden_mask(proj, obs, 0.06))
        for occlusion in (True, False):
            got = ob.visible_mask(v, n, obs, 0.06, occlusion=occlusion)
            assert torch.equal(got, ref.visible_mask(v, n, obs, 0.06, occlusion=occlusion))
        assert 0 < int(ob.visible_mask(v, n, obs, 0.06).sum()) < v.shape[0] * v.shape[1]


def test_gather_rows_equals_reference(scene):
    posed = lo.pose_body(scene.model, scene.tpl, scene.hyp, jacobian=True)
    gen = torch.Generator().manual_seed(0)
    for B in (1, 3):
        idx = torch.randint(0, posed.vertices.shape[1], (B, 250), generator=gen)
        for x in (posed.vertices[:B], posed.jacobian[:B]):
            assert torch.equal(lo.gather_rows(x, idx), ref.gather_rows(x, idx))


@pytest.mark.parametrize("cloud_to_hidden", [False, True])
def test_make_pairs_equals_reference(scene, cloud_to_hidden):
    """Three streams, two of them sharing one observation (and so one random generator)."""
    a, b = scene.obs
    observations = [a, b, a]
    cfg = lo.LocalOptConfig(cloud_to_hidden=cloud_to_hidden)
    posed = lo.pose_body(scene.model, scene.tpl, scene.hyp[[1, 3, 5]])
    start = _states(scene.obs)
    got = lo.make_pairs(posed, observations, cfg)
    after = _states(scene.obs)
    _restore(scene.obs, start)
    want = ref.make_pairs(posed, observations, cfg)
    for x, y in zip(got, want):
        assert x.dtype == y.dtype and torch.equal(x, y)
    assert all(torch.equal(s, t) for s, t in zip(after, _states(scene.obs)))  # the same draws
    used = (got.weight[:, :cfg.num_mesh] > 0).sum(1)
    assert int(used[2]) < int(used[0]) and int(used[0]) > 100  # the body moved out of view has fewer pairs


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_score_hypotheses_equals_reference(scene, weight):
    a, b = scene.obs
    cfg = fu.FusionConfig(free_space_weight=weight)
    posed = lo.pose_body(scene.model, scene.tpl, scene.hyp, vertex_slice=cfg.num_vertices)
    spacing = lo.point_spacing(scene.model.template[scene.ids[:cfg.num_vertices]])
    H = scene.hyp.shape[0]
    empty = dataclasses.replace(a, points=a.points[:0], index=CloudIndex(a.points[:0]))
    cases = [
        (torch.zeros(H, dtype=torch.long), [a]),  # one stream: every row in one group
        (torch.tensor([0, 1, 0, 0, 1, 1, 0]), [a, b]),  # two streams, interleaved
        (torch.arange(H), [a, b, a, a, b, a, b]),  # the refinement's call: one observation per row
        (torch.tensor([0, 1, 1, 0, 2, 2, 0]), [b, empty, a]),  # a stream with no points
        (torch.tensor([0, 0, 0, 0, 0, 0, 0]), [b, None]),  # an inactive stream
    ]
    a.cached("test-key", lambda: 1)  # a cache made before the copy is not the copy's
    assert "test-key" in a._cache and "test-key" not in dataclasses.replace(a)._cache
    for stream, observations in cases:
        got = fu.score_hypotheses(posed, stream, observations, cfg, spacing)
        want = ref.score_hypotheses(posed, stream, [o if o is not None else a for o in observations], cfg, spacing)
        for x, y in zip(got, want):
            assert x.dtype == y.dtype and torch.equal(x, y)
    none = fu.score_hypotheses(posed.rows(torch.zeros(0, dtype=torch.long)), torch.zeros(0, dtype=torch.long), [a],
                               cfg, spacing)
    assert none.score.shape == (0,) and none.visible.shape == (0,)

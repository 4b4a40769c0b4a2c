"""The free-space term of the hypothesis score: a slow per-point twin, and what it measures
on a rendered frame (the true pose occupies no empty space, a wrong arm does)."""

import math

import numpy as np
import torch

from torchtrack.track import fusion as fu
from torchtrack.track import local_opt as lo


def _frame(body_model, m1, camera, pose, floor=False):
    from torchtrack.sensor.scene import floor_plane, render_scene

    with torch.no_grad():
        v = body_model.pose_rest(m1.rest_vertices[None], pose[None], normals=False).vertices
    sc = render_scene(v, body_model.faces, camera, [floor_plane(0.0)] if floor else [])
    depth, mask = sc.depth[0], sc.body_mask[0].numpy()
    obs, _ = fu.build_observation(depth, camera, mask, lo.SpaceMap.identity(), torch.Generator().manual_seed(0))
    return obs


def _slow_violation(points, obs, cfg):
    """Per point: project, nearest foreground pixel by brute force, the rule of the docstring."""
    fg = np.argwhere(obs.depth.numpy() > 0)  # (K, 2) rows, cols
    H, W = obs.depth.shape
    out = []
    for p in points:
        pc = obs.camera.world_to_camera(p.double())
        z = float(pc[2])
        u = round(obs.camera.fx * float(pc[0]) / z + obs.camera.cx)
        v = round(obs.camera.fy * float(pc[1]) / z + obs.camera.cy)
        near, far = obs.depth_range.near, obs.depth_range.far
        if not (0 <= u < W and 0 <= v < H) or not near <= z <= far:
            out.append(0.0)
            continue
        seen = float(obs.depth[v, u])
        if seen > 0:
            out.append(min(max(seen - z - cfg.occlusion_tol, 0.0), cfg.cap))
        elif obs.raw_depth is not None and float(obs.raw_depth[v, u]) > 0 and \
                z >= float(obs.raw_depth[v, u]) - cfg.occlusion_tol:
            out.append(0.0)
        else:
            d = float(np.sqrt(((fg - [v, u]) ** 2).sum(1)).min())
            out.append(min(max(d - cfg.free_space_margin_px, 0.0) * z / obs.camera.fx, cfg.cap))
    return torch.tensor(out)


def test_free_space_matches_a_slow_twin(body_model, m1, camera):
    from torchtrack.body import poses as named_poses

    pose = named_poses.calibration_pose()[0]
    obs = _frame(body_model, m1, camera, pose, floor=True)  # floor pixels: raw depth behind the points
    g = torch.Generator().manual_seed(3)
    centre = obs.centroid
    pts = centre + torch.randn(300, 3, generator=g) * torch.tensor([0.5, 0.6, 0.6])  # around and in front
    cfg = fu.FusionConfig()
    fast = fu.free_space_violation(pts, obs, fu.background_distance(obs.depth > 0), cfg)
    slow = _slow_violation(pts, obs, cfg)
    assert torch.allclose(fast, slow.to(fast), atol=1e-5)
    assert (fast > 0).sum() > 30 and (fast == 0).sum() > 30  # both cases are exercised


def test_free_space_penalises_an_arm_where_the_depth_is_empty(body_model, m1, camera):
    from torchtrack.body import poses as named_poses
    from torchtrack.body import skeleton as sk

    true = named_poses.calibration_pose()[0]
    obs = _frame(body_model, m1, camera, true)
    wrong = true.clone()
    wrong[sk.DOF_NAMES.index("shoulder_l_abduct")] += math.radians(60)
    ids = lo.tracking_vertex_ids(body_model, 600)
    tpl = lo.body_template(body_model, m1.rest_vertices.to(body_model.template), ids)
    posed = lo.pose_body(body_model, lo.stack_templates([tpl], [0, 0]), torch.stack([true, wrong]))
    sc = fu.score_hypotheses(posed, torch.tensor([0, 0]), [obs], fu.FusionConfig(free_space_weight=1.0))
    assert float(sc.free_space[0]) < 0.002  # the true pose stands in its own silhouette
    assert float(sc.free_space[1]) > 3 * float(sc.free_space[0]) + 0.002
    off = fu.score_hypotheses(posed, torch.tensor([0, 0]), [obs], fu.FusionConfig(free_space_weight=0.0))
    assert torch.allclose(sc.score - off.score, sc.free_space)
    assert float(sc.score[1] - sc.score[0]) > float(off.score[1] - off.score[0])  # it separates them more


def test_limb_composites_swap_exactly_one_limb():
    g = torch.Generator().manual_seed(0)
    base, donors = torch.randn(31, generator=g), torch.randn(3, 31, generator=g)
    out = fu.limb_composites(base, donors)
    assert out.shape == (4 * 3, 31)
    for k, dofs in enumerate(fu.LIMB_DOFS.values()):
        for d in range(3):
            q = out[k * 3 + d]
            cols = torch.tensor(dofs)
            assert torch.equal(q[cols], donors[d, cols])
            rest = torch.ones(31, dtype=torch.bool)
            rest[cols] = False
            assert torch.equal(q[rest], base[rest])
    assert sorted(i for d in fu.LIMB_DOFS.values() for i in d) == list(range(11, 31))


def test_tracker_with_limb_hypotheses_tracks(body_model, m1, small_db, camera, one_thread):
    from dataclasses import replace

    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed
    from torchtrack.track.tracker import Tracker, TrackerConfig
    from torchtrack.sensor.scene import default_room

    mo = generate_motion("D2", 0.7, take_seed(0, 2, "D2"), model=body_model)
    q = ground_poses(body_model, m1.rest_vertices, mo.poses, mo.lift)
    joints = body_model.pose_rest(m1.rest_vertices[None].expand(q.shape[0], -1, -1), q, normals=False).joints
    depth = render_clip(body_model, m1, q, camera, planes=default_room()).depth
    cfg = TrackerConfig()
    cfg = replace(cfg, lookup_every=1, fusion=replace(cfg.fusion, limb_candidates=3, free_space_weight=1.0))
    tracker = Tracker(body_model, m1, small_db, camera, cfg)
    err = [float((tracker.step(depth[t]).joints - joints[t]).norm(dim=-1).mean()) for t in range(depth.shape[0])]
    assert np.mean(err) < 0.04, err


def test_limb_hypotheses_take_the_best_scored_donors_of_each_stream():
    g = torch.Generator().manual_seed(1)
    q_db = torch.randn(6, 31, generator=g)
    st_db = torch.tensor([0, 0, 0, 1, 1, 1])
    sc_db = torch.tensor([0.3, 0.1, 0.2, 0.05, 0.5, 0.04])
    local = torch.randn(2, 31, generator=g)
    poses, owner = fu.limb_hypotheses(q_db, sc_db, st_db, [0, 1], local, 2)
    assert poses.shape == (16, 31) and owner.tolist() == [0] * 8 + [1] * 8
    assert torch.equal(poses[:8], fu.limb_composites(local[0], q_db[[1, 2]]))
    assert torch.equal(poses[8:], fu.limb_composites(local[1], q_db[[5, 3]]))
    none, who = fu.limb_hypotheses(q_db, sc_db, st_db, [0, 1], local, 0)
    assert none.shape == (0, 31) and who.numel() == 0

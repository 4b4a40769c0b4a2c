"""The tracker's hot-path code as it was before the op-count work of issue #19 (commit e6c6dd7),
kept as the slow twins of ``tests/track/test_fast_track.py``: pair construction
(:func:`make_pairs`), the fusion score (:func:`score_hypotheses`) and the visibility masks,
written with one torch op per step and advanced indexing. Not used by the package."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from scipy.spatial import cKDTree

from torchtrack.fit.correspondences import in_view
from torchtrack.sensor.camera import Projection
from torchtrack.track.fusion import FusionConfig, Scores, free_space_violation
from torchtrack.track.local_opt import LocalOptConfig, PairBatch, Posed
from torchtrack.track.observation import Observation


def hidden_mask(proj: Projection, obs: Observation, tol: float) -> torch.Tensor:
    H, W = obs.depth.shape
    uv = proj.pixels.round().long()
    seen = obs.depth.to(proj.depth)[uv[..., 1].clamp(0, H - 1), uv[..., 0].clamp(0, W - 1)]
    return (seen > 0) & (seen < proj.depth - tol)


def visible_mask(vertices, normals, obs: Observation, tol: float, occlusion: bool = True, proj=None):
    facing = ((vertices - obs.camera_position.to(vertices)) * normals).sum(-1) < 0
    proj = obs.project(vertices) if proj is None else proj
    inside = in_view(proj, obs.camera, depth_range=obs.depth_range)
    if not occlusion:
        return facing & inside
    return facing & inside & ~hidden_mask(proj, obs, tol)


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    B, M = x.shape[:2]
    if B == 1:
        return x[0].index_select(0, index[0])[None]
    flat = (index + M * torch.arange(B, device=index.device)[:, None]).reshape(-1)
    return x.reshape(B * M, *x.shape[2:]).index_select(0, flat).reshape(*index.shape, *x.shape[2:])


def nearest_rows(x: torch.Tensor, y: torch.Tensor, allowed: torch.Tensor | None = None) -> torch.Tensor:
    out = torch.zeros(x.shape[:2], dtype=torch.long)
    xs, ys = x.detach().cpu().double().numpy(), y.detach().cpu().double().numpy()
    for b in range(x.shape[0]):
        ids = torch.arange(y.shape[1]) if allowed is None else allowed[b].nonzero().squeeze(1).cpu()
        if ids.numel() == 0:
            continue
        _, j = cKDTree(ys[b, ids.numpy()], balanced_tree=False, compact_nodes=False).query(xs[b])
        out[b] = ids[torch.as_tensor(j, dtype=torch.long)]
    return out.to(x.device)


def _sample(count: int, n: int, gen: torch.Generator) -> torch.Tensor:
    if count <= n:
        return torch.arange(count)
    return torch.randperm(count, generator=gen)[:n]


def _mesh_to_cloud(v, vis, obs: Observation, cfg: LocalOptConfig):
    n_m = cfg.num_mesh
    vertex = torch.zeros(n_m, dtype=torch.long)
    target = torch.zeros(n_m, 3, dtype=v.dtype)
    dist = torch.full((n_m,), float("inf"), dtype=v.dtype)
    vis_ids = vis.nonzero().squeeze(1).cpu()
    if vis_ids.numel() and len(obs.index):
        vm = vis_ids[_sample(vis_ids.numel(), n_m, obs.generator)]
        d_m, i_m = obs.index.nearest(v[vm].cpu())
        m = vm.numel()
        vertex[:m], target[:m], dist[:m] = vm, obs.points[i_m].cpu().to(v.dtype), d_m.to(v.dtype)
    return vertex, target, dist


def _stream_masks(v, normals, obs: Observation, cfg: LocalOptConfig):
    proj = obs.project(v)
    seen = visible_mask(v, normals, obs, cfg.occlusion_tol, occlusion=False, proj=proj)
    vis = seen & ~hidden_mask(proj, obs, cfg.occlusion_tol)
    observed = in_view(proj, obs.camera, border_px=cfg.border_margin_px, depth_range=obs.depth_range,
                       range_margin=cfg.range_margin)
    return vis, observed, seen if cfg.cloud_to_hidden else vis


def make_pairs(posed: Posed, observations: Sequence[Observation], cfg: LocalOptConfig) -> PairBatch:
    v = posed.vertices.detach()
    dev, dt = v.device, v.dtype
    B, n_c = v.shape[0], cfg.num_cloud
    vis, observed, cand = zip(*(_stream_masks(v[b], posed.normals[b], o, cfg) for b, o in enumerate(observations)))
    vis, cand = torch.stack(vis), torch.stack(cand)
    mesh = [_mesh_to_cloud(v[b], vis[b] & observed[b], o, cfg) for b, o in enumerate(observations)]
    vm, tm, dm = (torch.stack(t).to(dev) for t in zip(*mesh))
    pts = torch.zeros(B, n_c, 3, dtype=dt, device=dev)
    have = torch.zeros(B, n_c, dtype=torch.bool, device=dev)
    for b, o in enumerate(observations):
        ci = _sample(len(o.index), n_c, o.generator)
        pts[b, :ci.numel()] = o.points[ci].to(pts)
        have[b, :ci.numel()] = True
    vc = nearest_rows(pts, v, cand)
    dc = torch.linalg.vector_norm(pts - gather_rows(v, vc), dim=-1)
    dc = torch.where(have & cand.any(1, keepdim=True), dc, torch.full_like(dc, float("inf")))
    ok_m, ok_c = dm <= cfg.max_distance, dc <= cfg.max_distance
    w_m = ok_m.to(dt) * cfg.mesh_weight / ok_m.sum(1, keepdim=True).clamp_min(1)
    w_c = ok_c.to(dt) * cfg.cloud_weight / ok_c.sum(1, keepdim=True).clamp_min(1)
    dist = torch.cat([dm, dc], 1)
    return PairBatch(torch.cat([vm, vc], 1), torch.cat([tm, pts], 1), dist > cfg.tau, torch.cat([w_m, w_c], 1))


def _cloud_samples(observations: Sequence[Observation], n: int, dtype, device):
    out = torch.zeros(len(observations), n, 3, dtype=dtype, device=device)
    valid = torch.zeros(len(observations), n, dtype=torch.bool, device=device)
    for b, obs in enumerate(observations):
        N = obs.points.shape[0]
        if N == 0:
            continue
        idx = torch.linspace(0, N - 1, min(n, N)).round().long()
        out[b, :idx.numel()] = obs.points[idx].to(out)
        valid[b, :idx.numel()] = True
    return out, valid


def _pair_distance(x, y, normal, radius: float):
    diff = x - y
    return torch.maximum((diff * normal).sum(-1).abs(), torch.linalg.vector_norm(diff, dim=-1) - radius)


def score_hypotheses(posed: Posed, stream: torch.Tensor, observations: Sequence[Observation],
                     cfg: FusionConfig = FusionConfig(), vertex_spacing: float = 0.0) -> Scores:
    v = posed.vertices[:, :cfg.num_vertices]
    nrm = posed.normals[:, :cfg.num_vertices]
    samples, valid = _cloud_samples(observations, cfg.num_cloud, v.dtype, v.device)
    s = samples[stream]
    ok = valid[stream]
    j = nearest_rows(s, v)
    d_c = _pair_distance(s, gather_rows(v, j), gather_rows(nrm, j), 0.5 * vertex_spacing).clamp(max=cfg.cap)
    c2m = (d_c * ok).sum(1) / ok.sum(1).clamp_min(1)
    m2c = torch.full_like(c2m, cfg.cap)
    free = torch.zeros_like(c2m)
    count = torch.zeros(v.shape[0], dtype=torch.long, device=v.device)
    for b, obs in enumerate(observations):
        hs = (stream == b).nonzero().squeeze(1)
        if hs.numel() == 0 or len(obs.index) == 0:
            continue
        vh, nh = v[hs], nrm[hs]
        proj = obs.project(vh)
        if cfg.free_space_weight > 0:
            facing = ((vh - obs.camera_position.to(v)) * nh).sum(-1) < 0
            fs = free_space_violation(vh, obs, cfg, proj)
            free[hs] = (fs * facing).sum(1) / facing.sum(1).clamp_min(1)
        vis = visible_mask(vh, nh, obs, cfg.occlusion_tol, proj=proj)
        pv, pn = vh[vis], nh[vis]
        _, i = obs.index.nearest(pv)
        d = _pair_distance(pv, obs.points[i].to(pv), pn, 0.5 * obs.spacing).clamp(max=cfg.cap)
        per = torch.zeros(hs.numel(), dtype=v.dtype, device=v.device)
        per.index_add_(0, vis.nonzero()[:, 0], d)
        n = vis.sum(1)
        m2c[hs] = torch.where(n > 0, per / n.clamp_min(1), torch.full_like(per, cfg.cap))
        count[hs] = n
    return Scores(c2m + m2c + cfg.free_space_weight * free, c2m, m2c, count, free)

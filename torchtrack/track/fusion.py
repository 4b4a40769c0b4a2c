"""Per-frame observation and late fusion (Baak et al. 2011).

Observation: segmentation (:func:`segment_frame`: the full
:func:`~torchtrack.sensor.segment.segment_foreground` without a track, a fast
:class:`SceneGate` around the last position while tracking), the cloud in the model
space with its k-d tree (:func:`build_observation`), and the labelled geodesic
extrema for the database query (:func:`extrema_points`).

Late fusion: score pose hypotheses against the point cloud, keep the best.

Every hypothesis (database poses and the local optimisation's result) is posed on
the first ``num_vertices`` tracking vertices (an evenly spread prefix of the
farthest-point order, see :mod:`.local_opt`) and compared with the frame's cloud by
a cheap symmetric distance in the spirit of Baak's sparse Hausdorff distance:

    score = mean_{c in C_s} min(d(c, V_h), cap) + mean_{v in V_h visible} min(d(v, C), cap)

with C_s a fixed spread sample of ``num_cloud`` cloud points, V_h the hypothesis'
posed vertices (all of them for the cloud -> model term, so a cloud point on a thin
limb finds the limb) and C the frame's cloud (k-d tree) for the model -> cloud term,
over the vertices that are visible by the projective test of
:func:`.local_opt.visible_mask` (occluded vertices are not penalised). Both sides are
sparse samples of surfaces, so a nearest-point distance has a floor of about a
third of the sample spacing even for a perfect fit; the distance of a pair
(x, nearest y, normal n of the model vertex) is therefore taken as

    d = max(|n . (x - y)|, |x - y| - r)

with r half the sample spacing of the side searched (vertices: measured on the
template; cloud: measured per frame): the point-to-plane distance near the surface,
the point distance (less the sampling radius) far from it. Distances are metres, so
the score is a mean distance in metres (a few millimetres for a perfect fit).

Database poses are first re-placed at the cloud: a translation moves the
projection-weighted centroid of their camera-facing vertices onto the cloud centroid
(the weight -n.view mimics the pixel density of a depth image, so the two centroids
estimate the same surface mean).

Glossary: H hypotheses (all streams together), Ns sampled cloud points, M vertices.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from ..errors import TorchtrackError
from ..fit.correspondences import CloudIndex, DepthRange, in_view
from ..sensor.camera import PinholeCamera, Projection
from ..sensor.segment import SegmentConfig, segment_foreground
from .geodesic import geodesic_extrema, label_extrema
from .local_opt import Posed, gather_rows, host_float64, nearest_rows_host
from .observation import (
    Observation,
    SpaceMap,
    facing_mask,
    in_view_fast,
    pixel_index,
    point_spacing,
    visible_mask,
)

log = logging.getLogger(__name__)

__all__ = [
    "FusionConfig",
    "GateConfig",
    "SceneGate",
    "Scores",
    "best_distinct",
    "build_observation",
    "confidence_from_score",
    "decimate",
    "extrema_points",
    "mask_bbox",
    "replace_at_cloud",
    "score_hypotheses",
    "limb_composites",
    "limb_hypotheses",
    "LIMB_DOFS",
    "free_space_violation",
    "segment_frame",
    "select_best",
]


@dataclass(frozen=True)
class FusionConfig:
    """Settings of the late fusion (metres)."""

    #: hypotheses are posed on the first ``num_vertices`` tracking vertices
    num_vertices: int = 400
    #: the cloud -> model term uses a fixed spread sample of ``num_cloud`` cloud points
    num_cloud: int = 200
    #: every pair distance is capped at ``cap`` (metres), so outliers cost a bounded amount
    cap: float = 0.2
    #: a vertex hidden behind the observed surface by more than this (metres) is not penalised
    occlusion_tol: float = 0.06
    #: a database pose must beat the local result by this much (metres) to replace it
    switch_margin: float = 0.002
    #: also refine the best whole-body database pose (and the best per-limb hypothesis) when the
    #: local result wins (the refined scores decide; 3 challengers instead of 1 were worse on the
    #: validation clips: 43.1 vs 39.6 mm)
    refine_challenger: bool = True
    #: and the other way round: when a database pose wins the unrefined scoring, the local result
    #: is refined too and competes in the final choice (an unrefined score says little about
    #: where a pose ends up after its refinement)
    keep_local: bool = True
    #: confidence is 1 at or below ``score_good`` and 0 at or above ``score_bad`` (metres)
    score_good: float = 0.012
    score_bad: float = 0.05
    #: weight of the free-space term: visible model points where the depth says "nothing here"
    #: (over background pixels: their distance to the silhouette; in front of the observed
    #: surface: by how much), metres, mean over the visible points (Ganapathi et al. 2012's
    #: free-space constraint, Wei et al. 2012's silhouette term); 0 turns it off
    free_space_weight: float = 1.0
    #: silhouette distances below this many pixels are free (segmentation edges are ragged)
    free_space_margin_px: float = 1.5
    #: per-limb hypotheses: the local result with one limb (an arm or a leg) taken from each of
    #: the ``limb_candidates`` best-scored database poses (0: whole-body hypotheses only). The
    #: best of them is refined beside the whole-body challenger (see ``refine_challenger``); 1 and 2
    #: were neutral on the validation clips (39.2 / 39.7 against 39.6 mm over three seeds), 1 mixed
    #: on the test clips (better with the camera known, worse unknown; README, session 8)
    limb_candidates: int = 0


class Scores(NamedTuple):
    """score (H,) symmetric distance plus the weighted free-space term (metres); cloud_to_model
    (H,), model_to_cloud (H,), free_space (H,) the terms; visible (H,) long count of visible
    vertices used."""

    score: torch.Tensor
    cloud_to_model: torch.Tensor
    model_to_cloud: torch.Tensor
    visible: torch.Tensor
    free_space: torch.Tensor | None = None


def free_space_violation(vertices: torch.Tensor, obs: Observation, cfg: FusionConfig,
                         proj: Projection | None = None) -> torch.Tensor:
    """Metres (..., M) by which model points vertices (..., M, 3) (model space) occupy space the
    depth shows empty: over a background pixel, the distance to the silhouette (pixels beyond
    ``free_space_margin_px``, times depth / f) unless the frame's raw depth there (a floor or a
    wall the segmentation removed) lies within ``occlusion_tol`` behind the point (a foot on the
    floor); over the person, how far they stand in front of the observed surface (beyond
    ``occlusion_tol``). Points outside the image or the depth range
    give 0 (unobserved).
    The silhouette distance is :meth:`Observation.background_distance`; ``proj``:
    ``obs.project(vertices)`` when the caller has it."""
    proj = obs.project(vertices) if proj is None else proj
    uv = proj.pixels.round().long()
    H, W = obs.depth.shape
    u, v = uv[..., 0], uv[..., 1]
    inside = in_view(proj, obs.camera, depth_range=obs.depth_range)
    uc, vc = u.clamp(0, W - 1), v.clamp(0, H - 1)
    seen = obs.depth.to(vertices)[vc, uc]
    off = ((obs.background_distance(vc, uc).to(vertices) - cfg.free_space_margin_px).clamp_min(0)
           * proj.depth / obs.camera.fx)
    if obs.raw_depth is not None:  # over a removed surface (floor, wall) the point may touch it: no evidence
        raw = obs.raw_depth.to(vertices)[vc, uc]
        off = torch.where((raw > 0) & (proj.depth >= raw - cfg.occlusion_tol), torch.zeros_like(off), off)
    front = (seen - proj.depth - cfg.occlusion_tol).clamp_min(0)
    return torch.where(inside, torch.where(seen > 0, front, off), torch.zeros_like(off)).clamp(max=cfg.cap)


def _cloud_sample(obs: Observation, n: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """One stream's spread sample (n, 3) of its cloud (zero rows past its size), its validity (n,)
    and the sample as a float64 host array (n, 3); made once per observation."""
    def make():
        out = torch.zeros(n, 3, dtype=dtype, device=device)
        valid = torch.zeros(n, dtype=torch.bool, device=device)
        N = obs.points.shape[0]
        if N:
            idx = torch.linspace(0, N - 1, min(n, N)).round().long()  # cloud points are in pixel order
            out[:idx.numel()] = obs.points[idx].to(out)
            valid[:idx.numel()] = True
        return out, valid, host_float64(out)

    return obs.cached(("cloud_sample", n, dtype, device), make)


def _pair_distance(x: torch.Tensor, y: torch.Tensor, normal: torch.Tensor, radius: float) -> torch.Tensor:
    """max(|n . (x - y)|, |x - y| - radius) (...) for points x, y, normals n (..., 3)."""
    diff = x - y
    return torch.maximum((diff * normal).sum(-1).abs(), torch.linalg.vector_norm(diff, dim=-1) - radius)


def _groups(stream: torch.Tensor, observations: Sequence[Observation]) -> list[tuple[Observation, list[int]]]:
    """The hypotheses (rows) of each distinct observation (by identity; several streams or
    candidates may share one), in order of first appearance."""
    groups: dict[int, tuple[Observation, list[int]]] = {}
    for h, b in enumerate(stream.tolist()):
        obs = observations[b]
        groups.setdefault(id(obs), (obs, []))[1].append(h)
    return list(groups.values())


def score_hypotheses(posed: Posed, stream: torch.Tensor, observations: Sequence[Observation],
                     cfg: FusionConfig = FusionConfig(), vertex_spacing: float = 0.0) -> Scores:
    """Scores (H,) of hypotheses posed on tracking vertices (H, M', 3) (the first cfg.num_vertices
    used), hypothesis h belonging to stream ``stream[h]`` (H,) long of ``observations``;
    ``vertex_spacing`` metres is the typical distance between those vertices (see the module
    docstring; 0 gives plain nearest-point distances).

    Hypotheses that share an observation are scored together (one projection, one k-d query);
    each per-hypothesis sum runs over its own points in the same order as alone."""
    v = posed.vertices[:, :cfg.num_vertices]
    nrm = posed.normals[:, :cfg.num_vertices]
    H = v.shape[0]
    groups = _groups(stream, observations)
    rows = [None] * H
    for obs, hs in groups:
        for h in hs:
            rows[h] = _cloud_sample(obs, cfg.num_cloud, v.dtype, v.device)
    v_host = host_float64(v)
    if H:
        s, ok = torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows])  # (H, Ns, 3), (H, Ns)
        j = nearest_rows_host(np.stack([r[2] for r in rows]), v_host, None).to(v.device)  # (H, Ns) nearest vertex
    else:
        s, ok = v.new_zeros(0, cfg.num_cloud, 3), torch.zeros(0, cfg.num_cloud, dtype=torch.bool, device=v.device)
        j = torch.zeros(0, cfg.num_cloud, dtype=torch.long, device=v.device)
    d_c = _pair_distance(s, gather_rows(v, j), gather_rows(nrm, j), 0.5 * vertex_spacing).clamp(max=cfg.cap)
    c2m = (d_c * ok).sum(1) / ok.sum(1).clamp_min(1)
    m2c = torch.full_like(c2m, cfg.cap)
    free = torch.zeros_like(c2m)
    count = torch.zeros(H, dtype=torch.long, device=v.device)
    for obs, hs in groups:
        if len(obs.index) == 0:
            continue
        every = len(hs) == H  # all rows, in order (the hypotheses are listed by stream)
        at = None if every else torch.tensor(hs, device=v.device)
        m, f, n = _model_to_cloud(v if every else v[at], nrm if every else nrm[at],
                                  v_host if every else v_host[hs], obs, cfg)
        if every:
            m2c, count = m, n
            free = free if f is None else f
        else:
            m2c[at], count[at] = m, n
            if f is not None:
                free[at] = f
    return Scores(c2m + m2c + cfg.free_space_weight * free, c2m, m2c, count, free)


def _model_to_cloud(vh: torch.Tensor, nh: torch.Tensor, host: np.ndarray, obs: Observation, cfg: FusionConfig):
    """The model -> cloud term (G,), the free-space term (G,) (None when off) and the visible
    counts (G,) long of G hypotheses vh, nh (G, M, 3) (host: vh as float64) of one observation."""
    proj = obs.project(vh)
    pix = pixel_index(proj, obs)
    inside = in_view_fast(proj, obs)
    facing = facing_mask(vh, nh, obs)
    seen = obs.depth.to(vh).take(pix)
    observed = seen > 0
    free = None
    if cfg.free_space_weight > 0:
        fs = _free_space(proj, pix, inside, seen, observed, obs, cfg)
        free = (fs * facing).sum(1) / facing.sum(1).clamp_min(1)
    vis = facing & inside & ~(observed & (seen < proj.depth - cfg.occlusion_tol))  # visible_mask
    pv, pn = vh[vis], nh[vis]
    vis_host = vis.cpu().numpy()
    _, i = obs.index.tree.query(host[vis_host])
    target = obs.points.index_select(0, torch.from_numpy(i).to(obs.points.device)).to(pv)
    d = _pair_distance(pv, target, pn, 0.5 * obs.spacing).clamp(max=cfg.cap)
    per = torch.zeros(vh.shape[0], dtype=vh.dtype, device=vh.device)
    per.index_add_(0, torch.from_numpy(np.nonzero(vis_host)[0]).to(vh.device), d)
    n = vis.sum(1)
    return torch.where(n > 0, per / n.clamp_min(1), torch.full_like(per, cfg.cap)), free, n


def _free_space(proj: Projection, pix: torch.Tensor, inside: torch.Tensor, seen: torch.Tensor, observed: torch.Tensor,
                obs: Observation, cfg: FusionConfig) -> torch.Tensor:
    """:func:`free_space_violation` from the projection's pixel index, in-view mask and segmented
    depth there (what :func:`_model_to_cloud` has anyway)."""
    z = proj.depth
    off = (obs.background_map().to(z).take(pix) - cfg.free_space_margin_px).clamp_min(0) * z / obs.camera.fx
    if obs.raw_depth is not None:  # over a removed surface (floor, wall) the point may touch it: no evidence
        raw = obs.raw_depth.to(z).take(pix)
        off = off.masked_fill((raw > 0) & (z >= raw - cfg.occlusion_tol), 0.0)
    front = (seen - z - cfg.occlusion_tol).clamp_min(0)
    return torch.where(observed, front, off).masked_fill(~inside, 0.0).clamp(max=cfg.cap)


def replace_at_cloud(poses: torch.Tensor, posed: Posed, stream: torch.Tensor, observations: Sequence[Observation],
                     num_vertices: int = 400, rounds: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Translate hypotheses so their facing surface centroid meets the cloud centroid.

    Only the part of the body inside the image counts (a body cut by the frame, say an upper
    body at 1 m, must not be pulled up by its unseen legs): after a first placement, ``rounds``
    more use only the vertices that then project into the image. poses (H, 31), posed
    tracking vertices (H, M, 3) of those poses. Returns (new poses (H, 31), shifts (H, 3));
    ``posed`` vertices move by the shift (the caller adds it)."""
    v = posed.vertices[:, :num_vertices]
    n = posed.normals[:, :num_vertices]
    # streams without a person (None) have no hypotheses: index only the present observations
    present = [b for b, o in enumerate(observations) if o is not None]
    row = torch.full((len(observations),), -1, dtype=torch.long)
    row[present] = torch.arange(len(present))
    cam = torch.stack([observations[b].camera_position.to(v) for b in present])[row[stream]]  # (H, 3)
    cen = torch.stack([observations[b].centroid.to(v) for b in present])[row[stream]]
    ray = v - cam[:, None]
    ray = ray / ray.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    w = (-(ray * n).sum(-1)).clamp_min(0)  # projected area per vertex area
    shift = torch.zeros_like(cen)
    for r in range(rounds + 1):
        wr = w if r == 0 else w * _in_image(v + shift[:, None], n, stream, observations)
        if r and bool((wr.sum(1) <= 0).any()):
            wr = torch.where(wr.sum(1, keepdim=True) > 0, wr, w)
        mean = (wr[..., None] * v).sum(1) / wr.sum(1, keepdim=True).clamp_min(1e-9)
        shift = cen - mean
    out = poses.clone()
    out[:, :3] = out[:, :3] + shift
    return out, shift


def _in_image(v: torch.Tensor, n: torch.Tensor, stream: torch.Tensor,
              observations: Sequence[Observation]) -> torch.Tensor:
    """(H, M) float: 1 where the vertex (model space) projects into its stream's image."""
    out = torch.zeros(v.shape[:2], dtype=v.dtype, device=v.device)
    for b, obs in enumerate(observations):
        hs = (stream == b).nonzero().squeeze(1)
        if hs.numel() and obs is not None:
            out[hs] = visible_mask(v[hs], n[hs], obs, 0.0, occlusion=False).to(v.dtype)
    return out


#: DoF indices (columns of a pose (31,)) of each limb: shoulder 3 + elbow + wrist, hip 3 + knee + ankle.
LIMB_DOFS = {"arm_l": tuple(range(11, 16)), "arm_r": tuple(range(16, 21)),
             "leg_l": tuple(range(21, 26)), "leg_r": tuple(range(26, 31))}


def limb_composites(base: torch.Tensor, donors: torch.Tensor) -> torch.Tensor:
    """Poses (4 D, 31): ``base`` (31,) with one limb's DoFs (:data:`LIMB_DOFS`) replaced by those of
    each donor (D, 31); limb-major order (all donors' left arms first)."""
    out = []
    for dofs in LIMB_DOFS.values():
        q = base.expand(donors.shape[0], -1).clone()
        idx = torch.tensor(dofs)
        q[:, idx] = donors[:, idx]
        out.append(q)
    return torch.cat(out)


def limb_hypotheses(q_db: torch.Tensor, sc_db: torch.Tensor, st_db: torch.Tensor, tracked: Sequence[int],
                    local_poses: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-limb hypotheses of the tracked streams ``tracked`` (L,) with local results
    local_poses (L, 31): each with one limb from each of its ``n`` best-scored database poses
    q_db (D, 31), scores sc_db (D,), streams st_db (D,) (:func:`limb_composites`); returns
    (poses (C, 31), streams (C,))."""
    out, owner = [], []
    for row, b in enumerate(tracked):
        mine = (st_db == b).nonzero().squeeze(1)
        if n <= 0 or mine.numel() == 0:
            continue
        c = limb_composites(local_poses[row], q_db[mine[torch.argsort(sc_db[mine])[:n]]])
        out.append(c)
        owner += [b] * c.shape[0]
    if not out:
        return torch.zeros(0, q_db.shape[-1], dtype=q_db.dtype), torch.zeros(0, dtype=torch.long)
    return torch.cat(out), torch.tensor(owner, dtype=torch.long)


def confidence_from_score(score: torch.Tensor, cfg: FusionConfig = FusionConfig()) -> torch.Tensor:
    """Confidence in [0, 1] (...) from fused scores (...) metres: 1 at ``score_good``, 0 at ``score_bad``, linear."""
    return ((cfg.score_bad - score) / (cfg.score_bad - cfg.score_good)).clamp(0.0, 1.0)


def select_best(scores: torch.Tensor, stream: torch.Tensor, is_local: torch.Tensor, num_streams: int,
                margin: float = 0.0, allowed: torch.Tensor | None = None) -> torch.Tensor:
    """Index (B,) into the hypotheses (H,) of the best one per stream (-1 when a stream has none).

    A local-optimisation hypothesis (``is_local`` (H,) bool) gets a bonus of ``margin``
    metres, so a database pose must beat it clearly to take over (no flicker);
    ``allowed`` (H,) bool restricts the choice."""
    eff = scores - margin * is_local.to(scores.dtype)
    if allowed is not None:
        eff = torch.where(allowed, eff, torch.full_like(eff, float("inf")))
    best = torch.full((num_streams,), -1, dtype=torch.long)
    for b in range(num_streams):
        hs = (stream == b).nonzero().squeeze(1)
        if hs.numel() and bool(torch.isfinite(eff[hs]).any()):
            best[b] = hs[torch.argmin(eff[hs])]
    return best


def best_of_stream(scores: torch.Tensor, stream: torch.Tensor, b: int, n: int,
                   allowed: torch.Tensor | None = None) -> list[int]:
    """Indices of the (at most) ``n`` best-scored hypotheses of stream ``b``, best first: scores
    (H,), stream (H,) long; ``allowed`` (H,) bool restricts the choice."""
    ok = stream == b
    if allowed is not None:
        ok = ok & allowed
    hs = ok.nonzero().squeeze(1)
    return hs[torch.argsort(scores[hs], stable=True)[:n]].tolist()


# ------------------------------------------------------------------ observation
def decimate(depth: torch.Tensor, camera: PinholeCamera, width: int | None):
    """Depth (H, W) and camera at a processing width (integer stride, nearest pixel)."""
    if width is None or camera.width <= width:
        return depth, camera
    s = math.ceil(camera.width / width)
    d = depth[::s, ::s]
    return d, camera.resized(d.shape[1], d.shape[0])


@dataclass(frozen=True)
class GateConfig:
    """The fast segmentation of :func:`segment_frame` while a stream has a track (pixels, metres)."""

    #: fewest foreground pixels for somebody to be in view (the full segmentation's min_points too)
    min_points: int = 150
    #: horizontal radius (metres) around the last pelvis position that the person stays within
    radius: float = 1.2
    #: the last mask's bounding box, grown by this fraction of its size (+ 4 px), is searched
    roi_margin: float = 0.25
    #: connected specks under this many pixels are dropped
    min_component: int = 20


class SceneGate:
    """Per-pixel constants for the fast tracking segmentation of one camera and its scene planes.

    For the pixel ray r (camera frame, z = 1) a point at depth z is X = z r, so its signed
    distance to a camera-frame plane n . X = d is z (n . r) - d, and its world position is
    z (R^T r) - R^T t: both are affine in z with per-pixel constants, precomputed here.
    Planes come from :func:`torchtrack.sensor.segment.segment_foreground` (camera frame,
    normals towards the camera); points on or behind a plane (within
    ``max(plane_tol, plane_tol_rel z^2)``) are background, as there.
    """

    def __init__(self, camera: PinholeCamera, planes: tuple):
        rays = camera.pixel_rays().numpy()  # (H, W, 3)
        self.planes = planes
        self.plane_a = [rays @ np.asarray(p.normal, dtype=np.float32) for p in planes]
        self.plane_d = [np.float32(p.offset) for p in planes]
        R = camera.T_cam_from_world[:3, :3].numpy().astype(np.float32)
        t = camera.T_cam_from_world[:3, 3].numpy().astype(np.float32)
        q = rays @ R  # (R^T r) per pixel
        self.qx, self.qy = q[..., 0].copy(), q[..., 1].copy()
        self.c = -(R.T @ t)
        self.key = (camera.intrinsics_tuple(), tuple(camera.T_cam_from_world.flatten().tolist()), planes)

    def mask(self, z: np.ndarray, centre: np.ndarray, radius: float, roi: tuple[int, int, int, int],
             segment: SegmentConfig) -> np.ndarray:
        """Foreground (H, W) bool inside roi (r0, r1, c0, c1): in the range of ``segment``, in front
        of every plane (by its plane tolerances), within ``radius`` (horizontal) of the world point
        centre (3,)."""
        r0, r1, c0, c1 = roi
        win = np.s_[r0:r1, c0:c1]
        zs = z[win]
        with np.errstate(invalid="ignore"):
            keep = (zs >= segment.min_depth) & (zs <= segment.max_depth)
        tol = np.maximum(np.float32(segment.plane_tol), np.float32(segment.plane_tol_rel) * zs * zs)
        for a, d in zip(self.plane_a, self.plane_d):
            keep &= zs * a[win] - d >= tol
        wx = zs * self.qx[win] + (self.c[0] - centre[0])
        wy = zs * self.qy[win] + (self.c[1] - centre[1])
        keep &= wx * wx + wy * wy <= radius * radius
        out = np.zeros(z.shape, dtype=bool)
        out[win] = keep
        return out


def _roi(bbox: tuple[int, int, int, int] | None, shape: tuple[int, int], margin: float) -> tuple[int, int, int, int]:
    """The previous mask's bounding box (r0, r1, c0, c1) grown by ``margin`` of its size (+ 4 px)."""
    H, W = shape
    if bbox is None:
        return 0, H, 0, W
    r0, r1, c0, c1 = bbox
    m = int(margin * max(r1 - r0, c1 - c0)) + 4
    return max(0, r0 - m), min(H, r1 + m), max(0, c0 - m), min(W, c1 + m)


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def segment_frame(depth: torch.Tensor, camera: PinholeCamera, gate: SceneGate | None, centre: torch.Tensor | None,
                  bbox, config: GateConfig = GateConfig(), segment: SegmentConfig = SegmentConfig()
                  ) -> tuple[np.ndarray | None, tuple, str]:
    """Foreground mask (H, W) bool of depth (H, W) metres, or None; the scene planes; a reason.

    Without a ``gate`` or a ``centre`` (no track): full :func:`segment_foreground` with
    ``segment`` (and the gate's min_points), which also finds the planes. Else the fast
    :class:`SceneGate` around the world point ``centre`` (3,), searched inside the previous
    mask's ``bbox`` (r0, r1, c0, c1) grown by ``config.roi_margin``, then connected specks
    removed (``segment``'s range and plane tolerances are honoured by the gate).
    """
    if gate is None or centre is None:
        seg = segment_foreground(depth, camera, segment, min_points=config.min_points)
        planes = tuple(seg.planes)
        if not seg.person_found:
            return None, planes, seg.reason
        return seg.mask.cpu().numpy(), planes, ""
    z = depth.detach().cpu().float().numpy()
    roi = _roi(bbox, z.shape, config.roi_margin)
    mask = gate.mask(z, centre.detach().cpu().numpy(), config.radius, roi, segment)
    win = np.s_[roi[0]:roi[1], roi[2]:roi[3]]  # the gate keeps nothing outside it: specks lie within
    mask[win] = _drop_specks(mask[win], config.min_component)
    if int(mask.sum()) < config.min_points:
        return None, gate.planes, f"no person: {int(mask.sum())} foreground pixels near the last position"
    return mask, gate.planes, ""


_RAYS: dict = {}


def _rays(camera: PinholeCamera) -> np.ndarray:
    key = camera.intrinsics_tuple()
    if key not in _RAYS:
        if len(_RAYS) > 8:
            _RAYS.clear()
        _RAYS[key] = camera.pixel_rays().numpy().reshape(-1, 3)
    return _RAYS[key]


def _drop_specks(mask: np.ndarray, min_size: int) -> np.ndarray:
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    small = stats[:, cv2.CC_STAT_AREA] < min_size
    small[0] = False
    return mask & ~small[labels]


def build_observation(depth: torch.Tensor, camera: PinholeCamera, mask: np.ndarray, space: SpaceMap,
                      generator: torch.Generator, max_points: int = 2500,
                      segment: SegmentConfig = SegmentConfig()) -> tuple[Observation, torch.Tensor]:
    """Observation (model space) of depth (H, W) segmented by mask (H, W), with at most
    ``max_points`` cloud points (an even spread in pixel order) in its k-d tree; and all
    foreground points (N, 3) in model space, in the mask's row-major pixel order. The depth range
    the segmentation kept (``segment``'s min/max_depth) marks what the camera observes."""
    z = depth.detach().cpu().float()
    flat = torch.from_numpy(np.flatnonzero(mask))
    rays = torch.from_numpy(_rays(camera))
    pc = z.reshape(-1)[flat, None] * rays[flat]
    pts = space.to_model(camera.camera_to_world(pc))
    n = pts.shape[0]
    sub = pts if n <= max_points else pts[torch.linspace(0, n - 1, max_points).long()]
    seg_depth = torch.where(torch.from_numpy(mask), z, torch.zeros_like(z))
    index = CloudIndex(sub)
    obs = Observation(sub, index, pts.mean(0), seg_depth, camera, space, space.to_model(camera.position.float()),
                      generator, point_spacing(sub, index), DepthRange(segment.min_depth, segment.max_depth), z)
    return obs, pts


def extrema_points(mask: np.ndarray, pts_model: torch.Tensor, yaw: float, max_pixels: int = 1200,
                   max_edge: float = 0.06) -> tuple[torch.Tensor, bool] | None:
    """Five geodesic extrema of the foreground, labelled (head, hands, feet; see :mod:`.geodesic`):
    (points (5, 3) model space, ambiguous_sides), or None when none are found.

    mask (H, W) bool; pts_model (N, 3) the foreground points in mask pixel order; yaw the
    camera heading; the mask is sampled on a grid so that at most about ``max_pixels`` nodes
    remain, and the edge cut ``max_edge`` grows with the grid step."""
    count = int(mask.sum())
    s = max(1, math.ceil(math.sqrt(count / max(max_pixels, 1))))
    grid = np.full(mask.shape, -1, dtype=np.int64)
    grid.reshape(-1)[np.flatnonzero(mask)] = np.arange(count)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    sel = grid[rows[0]:rows[-1] + 1:s, cols[0]:cols[-1] + 1:s]
    m = sel >= 0
    p = torch.zeros(*sel.shape, 3, dtype=pts_model.dtype)
    p[torch.from_numpy(m)] = pts_model[torch.from_numpy(sel[m])]
    try:
        ext = geodesic_extrema(torch.from_numpy(m), p, 5, max_edge=max_edge * s, stride=1)
    except TorchtrackError:
        return None
    lab = label_extrema(ext, yaw=yaw)
    return lab.points, lab.ambiguous_sides


def best_distinct(indices: torch.Tensor, distances: torch.Tensor, poses: torch.Tensor, k: int) -> torch.Tensor:
    """Poses (k', 31) of the k best distinct database rows among several query rows:
    indices, distances (R, k0), poses (R, k0, 31)."""
    idx, dist, q = indices.reshape(-1), distances.reshape(-1), poses.reshape(-1, poses.shape[-1])
    order = torch.argsort(dist, stable=True)
    seen, keep = set(), []
    for i in order.tolist():
        j = int(idx[i])
        if j >= 0 and j not in seen:
            seen.add(j)
            keep.append(i)
        if len(keep) == k:
            break
    return q[keep]

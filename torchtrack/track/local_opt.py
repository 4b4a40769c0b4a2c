"""Local pose optimisation for tracking: batched damped Gauss-Newton on the d_tau energy, shape fixed.

The energy is the shape-fitting energy of :mod:`torchtrack.fit.energy` (paper Eqs. 2-5)
with the actor's rest mesh held fixed and only the 31 pose DoF free, evaluated on a
fixed, evenly spread subset of M mesh vertices (the *tracking vertices*, chosen once
per body model by farthest-point sampling on the template, so every actor and every
stream of a batch shares them and the pose Jacobian is one batched call):

* mesh -> cloud pairs: ``num_mesh`` visible tracking vertices, each with its nearest
  cloud point (a :class:`~torchtrack.fit.correspondences.CloudIndex` k-d tree);
* cloud -> mesh pairs: ``num_cloud`` random cloud points, each with its nearest visible
  tracking vertex (as in the paper; ``cloud_to_hidden`` also admits vertices hidden
  behind the observed surface, so that a limb that slipped behind the torso can be
  pulled back out; measured neutral on the synthetic clips, so off by default).

A pair is point-to-point when it is farther apart than tau = 15 mm, else
point-to-plane along the vertex normal (Eq. 4). Every pair contributes three rows,
``r = A (v - t)`` with ``A = I`` (point) or ``A = n n^T`` (plane), so a batch of
streams with equal pair counts is one ``bmm`` (padding pairs carry weight 0). Each
direction's weights sum to 1 (a mean squared distance per direction, as in
:func:`torchtrack.fit.correspondences.find_pairs`), times Huber IRLS weights
(:func:`torchtrack.fit.energy.robust_weights`); pairs farther than ``max_distance``
are dropped.

Visibility of a tracking vertex and the observed volume (image borders and range limits are
unobserved, not empty) are :mod:`.observation`'s: a vertex outside the observed volume by
``border_margin_px`` / ``range_margin`` has no data by construction, so it gets no mesh ->
cloud pair, which would pull the body into the frame; it still serves as a cloud -> mesh
candidate when visible.

Step control (per stream, no host sync): Levenberg-Marquardt damping ``mu``; the
pairs are rebuilt at every iteration; a step is kept when the energy of the
*previous* pairs at the new pose is lower than at the old pose, else it is undone
and the damping grows. Joint limits by projection (:func:`skeleton.dof_limits`).
A weak prior ``0.5 * prior * |q_rot - q_ref_rot|^2`` keeps unobserved DoF still, and
``0.5 * neutral_prior * |q_arm - q_neutral|^2`` pulls the arms towards hanging at the sides
(:func:`neutral_arms`): an arm hidden behind the body, or a forearm the depth cannot tell folded on
the chest from hanging beside the hip, goes to the likeliest pose instead of staying wherever a
database pose put it.

Free space (``LocalOptConfig.free_space``, :mod:`.free_space`): tracking vertices over
pixels where the depth shows nothing are pulled towards the silhouette in the image
plane; its pairs, like the data pairs, are rebuilt per iteration and held for the
acceptance test.

Glossary: B streams, M tracking vertices, n pairs per stream, N cloud points, J joints.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..body import kinematics as kin
from ..body import skeleton as sk
from ..fit.energy import TAU, robust_cost, robust_weights
from .free_space import FreeSpaceConfig, free_space_energy, free_space_pairs, free_space_system
from .observation import (Observation, SpaceMap, facing_mask, hidden_mask, in_view_fast, in_view_mask, point_spacing,
                          visible_mask)

__all__ = [
    "BodyTemplate",
    "GNResult",
    "GNState",
    "LocalOptConfig",
    "Observation",
    "PairBatch",
    "Posed",
    "SpaceMap",
    "body_template",
    "cat_states",
    "farthest_point_order",
    "gather_rows",
    "gauss_newton",
    "gn_iterate",
    "gn_start",
    "host_float64",
    "in_view_mask",
    "make_pairs",
    "merge_states",
    "nearest_rows",
    "nearest_rows_host",
    "normal_equations_batched",
    "pair_energy",
    "point_spacing",
    "pose_body",
    "stack_templates",
    "tracking_vertex_ids",
    "visible_mask",
]


@dataclass(frozen=True)
class LocalOptConfig:
    """Settings of the local optimisation (metres, radians; energies are mean squared distances)."""

    #: pairs per stream and iteration: visible tracking vertices (mesh -> cloud) and random
    #: cloud points (cloud -> mesh)
    num_mesh: int = 300
    num_cloud: int = 300
    #: pairs farther apart than tau (metres) are point-to-point, nearer ones point-to-plane (Eq. 4)
    tau: float = TAU
    #: IRLS weights of the pair distances: "huber" with threshold ``delta`` (metres). Kinect v1
    #: depth at 2.6 m comes in steps of about 2 cm (z^2 / (f b) / 8 with f = 580 px, b = 7.5 cm),
    #: so a 3 cm threshold down-weighted inlier pairs; 5 cm was better on the validation clips
    robust: str = "huber"
    delta: float = 0.05
    #: pairs farther apart than this (metres) are dropped
    max_distance: float = 0.25
    #: weights of the two directions (each direction's pair weights sum to its weight)
    mesh_weight: float = 1.0
    cloud_weight: float = 1.0
    #: weight of the prior 0.5 * prior * |q_rot - q_ref_rot|^2 that keeps unobserved DoF still
    prior: float = 2e-5
    #: weight of a prior 0.5 * neutral_prior * |q_arm - q_neutral|^2 on the arm DoF towards arms
    #: hanging at the sides (:func:`neutral_arms`). Depth at 320x240 hardly tells a forearm folded
    #: on the chest from one hanging beside the hip, and an arm hidden behind the body has no data
    #: at all; without it such an arm stays wherever a database pose or the last frame put it. It
    #: biases an observed raised arm by about a centimetre (tests/track/test_tracker_local.py);
    #: 1e-5 / 3e-5 / 1e-4 / 3e-4 on the validation clips: README, session 9 (0: off)
    neutral_prior: float = 3e-5
    #: Levenberg-Marquardt damping: initial value, factor after a rejected and after an accepted step
    damping: float = 1e-2
    damping_up: float = 4.0
    damping_down: float = 0.4
    #: a vertex behind the observed surface by more than this (metres) is hidden
    occlusion_tol: float = 0.06
    #: mesh -> cloud pairs only from vertices at least this many pixels (of the observation's
    #: camera) inside the image border and this far (metres) inside the depth range
    border_margin_px: float = 2.0
    range_margin: float = 0.05
    #: cloud -> mesh pairs may also pick vertices hidden behind the observed surface
    cloud_to_hidden: bool = False
    #: steps are projected onto the joint limits (:func:`skeleton.dof_limits`)
    limits: bool = True
    #: the free-space term (:mod:`.free_space`): model points over pixels the depth shows empty
    free_space: FreeSpaceConfig = field(default_factory=FreeSpaceConfig)


class BodyTemplate(NamedTuple):
    """Per-actor data for fast posing of the tracking vertices: rest_points (B|1, M, 3) the rest
    mesh at the tracking vertices, rest_joints (B|1, J, 3), ids (M,) tracking vertex ids,
    rest_normals (B|1, M, 3) unit normals of the rest mesh there."""

    rest_points: torch.Tensor
    rest_joints: torch.Tensor
    ids: torch.Tensor
    rest_normals: torch.Tensor


class Posed(NamedTuple):
    """Tracking vertices of B bodies: vertices (B, M, 3), unit normals (B, M, 3), joints
    (B, J, 3), skinning transforms (B, R, 3, 4) of the rotating joints (``BodyModel.skin``
    skins the full mesh with them without another kinematics pass), vertex pose Jacobian
    (B, M, 3, 31) or None."""

    vertices: torch.Tensor
    normals: torch.Tensor
    joints: torch.Tensor
    transforms: torch.Tensor
    jacobian: torch.Tensor | None

    def rows(self, index) -> Posed:
        """The bodies ``index`` (B',) of this batch."""
        return Posed(*(None if x is None else x[index] for x in self))

    def shifted(self, shift: torch.Tensor) -> Posed:
        """All points moved by shift (B, 3) (a pure translation of the bodies)."""
        T = self.transforms.clone()
        T[..., 3] = T[..., 3] + shift[:, None]
        return Posed(self.vertices + shift[:, None], self.normals, self.joints + shift[:, None], T, self.jacobian)


def farthest_point_order(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices (count,) of points (N, 3) in greedy farthest-point order from ``start``:
    every prefix is an evenly spread subset."""
    d = np.full(points.shape[0], np.inf)
    out = np.empty(count, dtype=np.int64)
    cur = start
    for i in range(count):
        out[i] = cur
        d = np.minimum(d, ((points - points[cur]) ** 2).sum(1))
        cur = int(np.argmax(d))
    return out


@functools.lru_cache(maxsize=4)
def _cached_ids(checksum: str, template_bytes: bytes, count: int) -> np.ndarray:
    pts = np.frombuffer(template_bytes, dtype=np.float32).reshape(-1, 3).astype(np.float64)
    return farthest_point_order(pts, count, start=int(np.argmax(pts[:, 2])))


def tracking_vertex_ids(model, count: int = 600) -> torch.Tensor:
    """The model's M = ``count`` tracking vertices (M,) long, farthest-point order on the template."""
    t = model.template.detach().cpu().float().numpy()
    return torch.from_numpy(_cached_ids(model.model_checksum, t.tobytes(), int(count)).copy())


def body_template(model, rest_vertices: torch.Tensor, ids: torch.Tensor) -> BodyTemplate:
    """:class:`BodyTemplate` of an actor's rest mesh (P, 3) for tracking vertices ids (M,)."""
    rest = rest_vertices.to(model.template)[None]
    ids = ids.to(rest.device)
    normals = kin.vertex_normals(rest, model.faces)[:, ids]
    return BodyTemplate(rest[:, ids], model.rest_joints(rest), ids, normals)


def stack_templates(templates: Sequence[BodyTemplate], index: Sequence[int] | torch.Tensor | None = None
                    ) -> BodyTemplate:
    """One BodyTemplate of B bodies from per-stream templates (picked by ``index`` (B,) if given)."""
    templates = list(templates)
    if index is not None:
        templates = [templates[int(i)] for i in index]
    cat = lambda f: torch.cat([getattr(t, f) for t in templates])
    return BodyTemplate(cat("rest_points"), cat("rest_joints"), templates[0].ids, cat("rest_normals"))


def pose_body(model, template: BodyTemplate, pose: torch.Tensor, jacobian: bool = False,
              vertex_slice: int | None = None) -> Posed:
    """Pose the tracking vertices (optionally only the first ``vertex_slice``) for poses (B, 31).

    ``template`` holds one body (broadcast to B) or B bodies. One forward kinematics pass serves
    the skinning and, with ``jacobian``, the analytic vertex Jacobian
    (:meth:`BodyModel.pose_vertices`). Normals are the rest normals turned by the blended
    skinning rotation (standard LBS normals), renormalised.
    """
    ids = template.ids if vertex_slice is None else template.ids[:vertex_slice]
    M = ids.shape[0]
    out = model.pose_vertices(template.rest_points[:, :M], pose, ids, jacobian=jacobian,
                              rest_joints=template.rest_joints, rest_normals=template.rest_normals[:, :M])
    return Posed(out.vertices, out.normals, out.kinematics.positions, out.transforms, out.jacobian)


class PairBatch(NamedTuple):
    """Pairs of B streams, n per stream (padded): vertex (B, n) long index into the tracking
    vertices; target (B, n, 3); point (B, n) bool point-to-point mode; weight (B, n) the
    direction weights (0 for padding and dropped pairs; IRLS weights are applied later)."""

    vertex: torch.Tensor
    target: torch.Tensor
    point: torch.Tensor
    weight: torch.Tensor


def _sample(count: int, n: int, gen: torch.Generator) -> np.ndarray:
    """``n`` distinct indices below ``count`` drawn from ``gen`` (all of them, in order, if
    ``count <= n``; then no random number is drawn)."""
    if count <= n:
        return np.arange(count)
    return torch.randperm(count, generator=gen)[:n].numpy()


def _mesh_to_cloud(v: np.ndarray, vis: np.ndarray, obs: Observation, cfg: LocalOptConfig, vertex, target, dist):
    """num_mesh visible vertices of one stream with their nearest cloud points, written into its
    rows vertex (n_m,) long, target (n_m, 3), distance (n_m,) (host arrays, padded by the caller):
    v (M, 3) float64 and vis (M,) bool host arrays."""
    vis_ids = np.flatnonzero(vis)
    if vis_ids.size and len(obs.index):
        vm = vis_ids[_sample(vis_ids.size, cfg.num_mesh, obs.generator)]
        d_m, i_m = obs.index.tree.query(v[vm])
        m = vm.size
        vertex[:m], target[:m], dist[:m] = vm, obs.host_points()[i_m], d_m


def nearest_rows(x: torch.Tensor, y: torch.Tensor, allowed: torch.Tensor | None = None) -> torch.Tensor:
    """Index (B, N) of the nearest of points y (B, M, 3) to each of x (B, N, 3), among ``allowed``
    (B, M) bool (rows without any allowed point get index 0). One small host k-d tree per batch
    row (faster than a dense distance matrix at these sizes, about 2.5x on this CPU); the
    bookkeeping is numpy (no torch op per row)."""
    mask = None if allowed is None else allowed.detach().cpu().numpy()
    return nearest_rows_host(host_float64(x), host_float64(y), mask).to(x.device)


def nearest_rows_host(xs: np.ndarray, ys: np.ndarray, allowed: np.ndarray | None) -> torch.Tensor:
    """:func:`nearest_rows` of host arrays xs (B, N, 3), ys (B, M, 3) float64, allowed (B, M) bool or
    None; a host tensor (B, N) long."""
    out = np.zeros(xs.shape[:2], dtype=np.int64)
    for b in range(xs.shape[0]):
        ids = None if allowed is None else np.flatnonzero(allowed[b])
        if ids is not None and ids.size == 0:
            continue
        _, j = cKDTree(ys[b] if ids is None else ys[b, ids], balanced_tree=False, compact_nodes=False).query(xs[b])
        out[b] = j if ids is None else ids[j]
    return torch.from_numpy(out)


def host_float64(x: torch.Tensor) -> np.ndarray:
    """x as a float64 host array (what the k-d trees take; float32 -> float64 is exact)."""
    x = x.detach() if x.requires_grad else x
    return (x if x.device.type == "cpu" else x.cpu()).numpy().astype(np.float64)


def make_pairs(posed: Posed, observations: Sequence[Observation], cfg: LocalOptConfig) -> PairBatch:
    """Both-way pairs of B streams at posed tracking vertices (B, M, 3).

    mesh -> cloud by the stream's k-d tree, from the visible tracking vertices inside the
    observed volume by the configured margins; cloud -> mesh by a small k-d tree over the
    visible tracking vertices (host)."""
    v = posed.vertices.detach()
    dev, dt = v.device, v.dtype
    B, n_c = v.shape[0], cfg.num_cloud
    vis, observed, cand = zip(*(_stream_masks(v[b], posed.normals[b], o, cfg) for b, o in enumerate(observations)))
    vis, cand = torch.stack(vis), torch.stack(cand)
    v_host, use = host_float64(v), (vis & torch.stack(observed)).cpu().numpy()
    npdt = torch.empty((), dtype=dt).numpy().dtype
    vm = np.zeros((B, cfg.num_mesh), dtype=np.int64)
    tm = np.zeros((B, cfg.num_mesh, 3), dtype=npdt)
    dm = np.full((B, cfg.num_mesh), np.inf, dtype=npdt)  # the k-d distances rounded to dt
    for b, o in enumerate(observations):
        _mesh_to_cloud(v_host[b], use[b], o, cfg, vm[b], tm[b], dm[b])
    pts = np.zeros((B, n_c, 3), dtype=npdt)
    have = np.zeros((B, n_c), dtype=bool)
    for b, o in enumerate(observations):  # after every stream's mesh sample (streams may share a generator)
        ci = _sample(len(o.index), n_c, o.generator)
        pts[b, :ci.size] = o.host_points()[ci]
        have[b, :ci.size] = True
    vc = _from_host(nearest_rows_host(pts.astype(np.float64), v_host, cand.cpu().numpy()), dev)  # (B, n_c)
    vm, tm, dm, pts, have = (_from_host(x, dev) for x in (vm, tm, dm, pts, have))
    dc = torch.linalg.vector_norm(pts - gather_rows(v, vc), dim=-1)
    dc = torch.where(have & cand.any(1, keepdim=True), dc, torch.full_like(dc, float("inf")))
    ok_m, ok_c = dm <= cfg.max_distance, dc <= cfg.max_distance
    w_m = ok_m.to(dt) * cfg.mesh_weight / ok_m.sum(1, keepdim=True).clamp_min(1)
    w_c = ok_c.to(dt) * cfg.cloud_weight / ok_c.sum(1, keepdim=True).clamp_min(1)
    dist = torch.cat([dm, dc], 1)
    return PairBatch(torch.cat([vm, vc], 1), torch.cat([tm, pts], 1), dist > cfg.tau, torch.cat([w_m, w_c], 1))


def _from_host(x, device: torch.device) -> torch.Tensor:
    """A host array or tensor on ``device`` (no op when that is the host)."""
    x = torch.from_numpy(x) if isinstance(x, np.ndarray) else x
    return x if device.type == "cpu" else x.to(device)


def _stream_masks(v: torch.Tensor, normals: torch.Tensor, obs: Observation, cfg: LocalOptConfig):
    """One stream's tracking vertices v (M, 3), normals (M, 3) from one projection: visible (M,)
    bool (:func:`visible_mask`), observed (M,) bool (inside the margins, :func:`in_view_mask`)
    and the cloud -> mesh candidates (M,) bool (the visible ones, or with ``cloud_to_hidden``
    those visible but for the occlusion test)."""
    proj = obs.project(v)
    seen = facing_mask(v, normals, obs) & in_view_fast(proj, obs)
    vis = seen & ~hidden_mask(proj, obs, cfg.occlusion_tol)
    observed = in_view_fast(proj, obs, cfg.border_margin_px, cfg.range_margin)
    return vis, observed, seen if cfg.cloud_to_hidden else vis


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, M, ...) gathered at index (B, n) -> (B, n, ...) (one ``index_select`` on the flattened
    batch: cheaper than advanced indexing)."""
    B, M = x.shape[:2]
    if B == 1:  # one op on dim 1 (cheaper than select, index_select on dim 0, unsqueeze)
        return x.index_select(1, index.view(-1))
    flat = (index + M * torch.arange(B, device=index.device)[:, None]).reshape(-1)
    return x.reshape(B * M, *x.shape[2:]).index_select(0, flat).reshape(*index.shape, *x.shape[2:])


def _rows(posed: Posed, pairs: PairBatch):
    """Residual rows: r (B, n, 3), and the pair distance |d_tau| (B, n) in its mode."""
    diff = gather_rows(posed.vertices, pairs.vertex) - pairs.target.to(posed.vertices)
    nrm = gather_rows(posed.normals, pairs.vertex)
    plane = (diff * nrm).sum(-1)
    zero = torch.zeros_like(plane)
    r = torch.where(pairs.point[..., None], diff, torch.stack([plane, zero, zero], -1))
    dist = torch.where(pairs.point, torch.linalg.vector_norm(diff, dim=-1), plane.abs())
    return r, dist, nrm


def pair_energy(posed: Posed, pairs: PairBatch, cfg: LocalOptConfig) -> torch.Tensor:
    """Robust data energy (B,) of the pairs at a pose: sum_i w_i rho(|d_tau,i|) (Huber)."""
    _, dist, _ = _rows(posed, pairs)
    return (pairs.weight * robust_cost(dist, cfg.robust, cfg.delta)).sum(1)


def normal_equations_batched(posed: Posed, pairs: PairBatch, cfg: LocalOptConfig):
    """Gauss-Newton system per stream: H (B, 31, 31) = R^T W R, g (B, 31) = R^T W r, and the robust
    energy (B,) (as :func:`pair_energy`), for the rows r = A (v - t) of every pair (A = I for
    point pairs: three rows J; A = n n^T for plane pairs: the single row n^T J) with weights
    w_pair * IRLS(|d_tau|). Normals and weights are held fixed."""
    diff = gather_rows(posed.vertices, pairs.vertex) - pairs.target.to(posed.vertices)
    nrm = gather_rows(posed.normals, pairs.vertex)
    plane = (diff * nrm).sum(-1)
    dist = torch.where(pairs.point, torch.linalg.vector_norm(diff, dim=-1), plane.abs())
    J = gather_rows(posed.jacobian, pairs.vertex)  # (B, n, 3, 31)
    nJ = (nrm.unsqueeze(-1) * J).sum(2)  # plane rows (B, n, 31); the 3-term sum in order, as a product would
    w = pairs.weight * robust_weights(dist, cfg.robust, cfg.delta)
    w_pl = w * ~pairs.point
    B, n = w.shape
    Jf = J.view(B, n * 3, -1)
    Jw = (J * (w * pairs.point).view(B, n, 1, 1)).view(B, n * 3, -1)  # point rows, each weighted 3 times
    nJw = nJ * w_pl.unsqueeze(-1)
    JwT, nJwT = Jw.transpose(1, 2), nJw.transpose(1, 2)
    H = torch.bmm(JwT, Jf) + torch.bmm(nJwT, nJ)
    g = torch.bmm(JwT, diff.view(B, n * 3, 1)).view(B, -1) + torch.bmm(nJwT, plane.unsqueeze(-1)).view(B, -1)
    energy = (pairs.weight * robust_cost(dist, cfg.robust, cfg.delta)).sum(1)
    return H, g, energy


@functools.lru_cache(maxsize=8)
def _dof_limits(dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`skeleton.dof_limits`, made once per dtype and device (outside inference mode, so
    that any caller may use them); read only."""
    with torch.inference_mode(False):
        return sk.dof_limits(dtype, device)


@functools.lru_cache(maxsize=8)
def _rotation_mask(dtype, device) -> torch.Tensor:
    """(31,) 1 on the rotational DoF but the yaw, 0 on the translations and the yaw; read only."""
    with torch.inference_mode(False):
        mask = torch.zeros(sk.NUM_DOF, dtype=dtype, device=device)
        mask[4:] = 1.0
        return mask


def _prior_terms(pose: torch.Tensor, ref: torch.Tensor, cfg: LocalOptConfig):
    """Prior Hessian diagonal (31,) and gradient (B, 31): ``cfg.prior`` towards ``ref`` on the
    rotational DoF (not the yaw), plus ``cfg.neutral_prior`` towards :func:`neutral_arms` on the arm
    DoF."""
    mask = cfg.prior * _rotation_mask(pose.dtype, pose.device)
    grad = mask * (pose - ref)
    if cfg.neutral_prior > 0:
        arms = cfg.neutral_prior * _arm_mask(pose.dtype, pose.device)
        mask = mask + arms
        grad = grad + arms * (pose - neutral_arms(pose.dtype, pose.device))
    return mask, grad


#: the arm DoF (both shoulders, elbows and wrists), the columns the neutral prior acts on
ARM_DOFS = slice(sk.dof_index("shoulder_l_flex"), sk.dof_index("wrist_r_flex") + 1)


@functools.lru_cache(maxsize=8)
def _arm_mask(dtype, device) -> torch.Tensor:
    """(31,) 1 on :data:`ARM_DOFS`, 0 elsewhere; read only."""
    with torch.inference_mode(False):
        mask = torch.zeros(sk.NUM_DOF, dtype=dtype, device=device)
        mask[ARM_DOFS] = 1.0
        return mask


#: the arm pose the neutral prior pulls to, degrees per arm DoF: about the mean of the shipped mocap
#: pose set (arms hanging at the sides, elbows slightly bent; see ``torchtrack/assets``)
NEUTRAL_ARM_DEGREES = {"shoulder_flex": 10.0, "shoulder_abduct": -30.0, "shoulder_twist": 0.0, "elbow_flex": 15.0,
                       "wrist_flex": 0.0}


@functools.lru_cache(maxsize=8)
def neutral_arms(dtype=torch.float32, device=None) -> torch.Tensor:
    """(31,) zeros but the arm DoF, which hold :data:`NEUTRAL_ARM_DEGREES` (radians); read only."""
    with torch.inference_mode(False):
        q = torch.zeros(sk.NUM_DOF, dtype=dtype, device=device)
        for side in ("l", "r"):
            for name, deg in NEUTRAL_ARM_DEGREES.items():
                joint, dof = name.split("_")
                q[sk.dof_index(f"{joint}_{side}_{dof}")] = math.radians(deg)
        return q


def _damped_solve(H: torch.Tensor, g: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    """Steps (B, 31) solving (H + mu (diag H + eps)) d = -g by batched Cholesky; failures give 0."""
    d = H.diagonal(dim1=1, dim2=2).clamp_min(0)
    d = d + 1e-9 + 1e-6 * d.amax(1, keepdim=True)
    A = H + torch.diag_embed(mu[:, None] * d)
    L, info = torch.linalg.cholesky_ex(A)
    step = -torch.cholesky_solve(g[..., None], L)[..., 0]
    ok = (info == 0)[:, None] & torch.isfinite(step).all(1, keepdim=True)
    return torch.where(ok, step, torch.zeros_like(step))


def _clamp(pose: torch.Tensor, limits) -> torch.Tensor:
    return pose if limits is None else torch.maximum(torch.minimum(pose, limits[1]), limits[0])


class GNState(NamedTuple):
    """Resumable Gauss-Newton state of B bodies: poses (B, 31); posed at those poses (with the
    Jacobian when another iteration may follow); mu (B,) damping; ref (B, 31) prior reference;
    energy (B,) the data energy of the last pairs at ``poses``."""

    poses: torch.Tensor
    posed: Posed
    mu: torch.Tensor
    ref: torch.Tensor
    energy: torch.Tensor

    def rows(self, index) -> GNState:
        return GNState(self.poses[index], self.posed.rows(index), self.mu[index], self.ref[index], self.energy[index])


def cat_states(states: Sequence[GNState]) -> GNState:
    """Concatenate GN states (all with Jacobians or all without)."""
    posed = Posed(*(None if xs[0] is None else torch.cat(xs) for xs in zip(*(s.posed for s in states))))
    return GNState(torch.cat([s.poses for s in states]), posed, torch.cat([s.mu for s in states]),
                   torch.cat([s.ref for s in states]), torch.cat([s.energy for s in states]))


def merge_states(state: GNState, extra: GNState, rows: torch.Tensor, keep_jacobian: bool = False) -> GNState:
    """``state`` with rows ``rows`` replaced by ``extra``. Rows that are not replaced keep their
    Jacobians only with ``keep_jacobian`` (then ``extra`` must carry them too)."""
    def put(a, b):
        out = a.clone()
        out[rows] = b
        return out

    posed = Posed(*(None if a is None or b is None else put(a, b) for a, b in zip(state.posed, extra.posed)))
    if not keep_jacobian:
        posed = posed._replace(jacobian=None)
    return GNState(put(state.poses, extra.poses), posed, put(state.mu, extra.mu),
                   put(state.ref, extra.ref), put(state.energy, extra.energy))


def gn_start(model, template: BodyTemplate, poses: torch.Tensor, cfg: LocalOptConfig = LocalOptConfig(),
             ref_poses: torch.Tensor | None = None) -> GNState:
    """GN state at poses (B, 31) (clamped into the joint limits); ref_poses default: the poses."""
    limits = _dof_limits(poses.dtype, poses.device) if cfg.limits else None
    q = _clamp(poses.detach().clone(), limits)
    ref = q.clone() if ref_poses is None else ref_poses.to(q)
    mu = torch.full((q.shape[0],), cfg.damping, dtype=q.dtype, device=q.device)
    return GNState(q, pose_body(model, template, q, jacobian=True), mu, ref,
                   torch.full_like(mu, float("inf")))


def _prior_energy(q: torch.Tensor, ref: torch.Tensor, cfg: LocalOptConfig) -> torch.Tensor:
    """The priors' energy (B,) (see :func:`_prior_terms`)."""
    e = 0.5 * cfg.prior * ((q - ref)[:, 4:] ** 2).sum(1)
    if cfg.neutral_prior > 0:
        e = e + 0.5 * cfg.neutral_prior * ((q - neutral_arms(q.dtype, q.device))[:, ARM_DOFS] ** 2).sum(1)
    return e


def gn_iterate(model, template: BodyTemplate, state: GNState, observations: Sequence[Observation],
               cfg: LocalOptConfig = LocalOptConfig(), iterations: int = 2, keep_jacobian: bool = False) -> GNState:
    """``iterations`` damped Gauss-Newton iterations from ``state`` (which must carry Jacobians).

    Per iteration: pairs at the current pose, the damped step, the candidate posed (one
    kinematics pass, with the Jacobian unless it is the last iteration and not
    ``keep_jacobian``), and per-stream acceptance by the energy of those pairs.
    """
    limits = _dof_limits(state.poses.dtype, state.poses.device) if cfg.limits else None
    q, posed, mu, ref, energy = state
    for it in range(iterations):
        pairs = make_pairs(posed, observations, cfg)
        H, g, e_data = normal_equations_batched(posed, pairs, cfg)
        free = None
        if cfg.free_space.weight > 0:  # model points over empty space (see .free_space)
            free = free_space_pairs(posed.vertices, observations, cfg.free_space)
            H_f, g_f, e_f = free_space_system(posed.vertices, posed.jacobian, free, cfg.free_space)
            H, g, e_data = H + H_f, g + g_f, e_data + e_f
        ph, pg = _prior_terms(q, ref, cfg)
        e_old = e_data + _prior_energy(q, ref, cfg)
        cand = _clamp(q + _damped_solve(H + torch.diag_embed(ph.expand_as(q)), g + pg, mu), limits)
        jac = keep_jacobian or it < iterations - 1
        posed_c = pose_body(model, template, cand, jacobian=jac)
        e_new = pair_energy(posed_c, pairs, cfg) + _prior_energy(cand, ref, cfg)
        if free is not None:
            e_new = e_new + free_space_energy(posed_c.vertices, free, cfg.free_space)
        acc = e_new < e_old
        q = torch.where(acc[:, None], cand, q)
        mu = torch.where(acc, mu * cfg.damping_down, mu * cfg.damping_up).clamp(1e-6, 1e4)
        energy = torch.where(acc, e_new, e_old)
        posed = _select_posed(acc, posed_c, posed, keep_jacobian=jac)
    return GNState(q, posed, mu, ref, energy)


class GNResult(NamedTuple):
    """poses (B, 31); energy (B,) final data energy of the last pairs; posed: the tracking
    vertices at the final poses (no Jacobian); iterations run."""

    poses: torch.Tensor
    energy: torch.Tensor
    posed: Posed
    iterations: int


def gauss_newton(model, templates: BodyTemplate | Sequence[BodyTemplate], poses: torch.Tensor,
                 observations: Sequence[Observation], cfg: LocalOptConfig = LocalOptConfig(),
                 iterations: int = 3, ref_poses: torch.Tensor | None = None) -> GNResult:
    """Run ``iterations`` damped Gauss-Newton iterations for B streams at once.

    templates: one BodyTemplate per stream (or one for all); poses (B, 31) initial poses;
    observations: B :class:`Observation`; ref_poses (B, 31) the prior's reference
    (default: the initial poses). Pairs are rebuilt at every iteration.
    """
    tpl = templates if isinstance(templates, BodyTemplate) else stack_templates(templates)
    st = gn_iterate(model, tpl, gn_start(model, tpl, poses, cfg, ref_poses), observations, cfg, iterations)
    posed = st.posed._replace(jacobian=None)
    return GNResult(st.poses, st.energy, posed, iterations)


def _select_posed(acc: torch.Tensor, a: Posed, b: Posed, keep_jacobian: bool) -> Posed:
    flags = {}  # acc (B,) shaped (B, 1, ...) once per rank

    def pick(x, y):
        if x.ndim not in flags:
            flags[x.ndim] = acc.view(-1, *([1] * (x.ndim - 1)))
        return torch.where(flags[x.ndim], x, y)

    jac = pick(a.jacobian, b.jacobian) if keep_jacobian and a.jacobian is not None else None
    return Posed(pick(a.vertices, b.vertices), pick(a.normals, b.normals), pick(a.joints, b.joints),
                 pick(a.transforms, b.transforms), jac)

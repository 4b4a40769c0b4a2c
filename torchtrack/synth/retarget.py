"""Retarget BVH motion capture onto the 31-DoF body.

Steps (:func:`import_bvh`):

1. Forward kinematics of the file (:func:`bvh.forward_kinematics`) gives global
   joint positions and rotations in the file's frame.
2. Frame: a Y-up file (CMU, most BVH, our writer) maps to our frame by
   ``(X, Y, Z) -> (X, -Z, Y)`` (+Y up becomes +Z, a +Z-facing body faces -Y);
   ``up="z"`` takes the file's axes as ours. Rotations become ``A R A^T``.
3. Scale: source positions are multiplied by ``s = sum(our bone lengths) /
   sum(source bone lengths)`` over the mapped bones, which scales the source
   skeleton (and its root translation) to the actor; file units cancel.
4. Resample to ``fps`` (positions linearly, the head rotation by slerp).
5. Optionally turn the motion about +Z so that the first frame faces -Y and
   move it so that the first frame's hips are above the origin.
6. Solve for the 31 DoF of every frame at once (batched Levenberg-Marquardt on
   the analytic pose Jacobian, ``BodyModel.pose_jacobian_rest``, projected onto
   the joint limits) minimising, with weights from the :class:`SkeletonMap`:
   joint positions minus scaled source joints, bone directions minus source bone
   directions (scaled by our bone length, so proportions may differ), and the
   head orientation (two head-surface markers follow the source head's rotation).
   Frames that converged worse than a neighbour are re-solved warm-started from
   that neighbour's solution.
7. Ground the result: ``ground="frames"`` (default) sets every frame's pelvis
   height so that our lowest foot joint stands at its rest height plus the
   source's lift (the height of the source's lowest foot joint above its usual
   level: jumps stay jumps, and different leg proportions cannot push the feet
   through the floor); ``"global"`` shifts the whole motion so that the feet's
   usual height becomes the floor; ``"none"`` keeps the source's heights.

Shapes: T frames, M mapped joints, B bones.
"""

from __future__ import annotations

import copy
import logging
import math
import os
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from ..body import skeleton as sk
from ..errors import TorchtrackError
from .bvh import OURS_TO_YUP, BvhData, forward_kinematics, read_bvh, rest_positions
from .motions import Motion, ground_poses, lift_of, posed_joints

log = logging.getLogger(__name__)

#: CMU units to metres (the CMU database's documented scale).
CMU_METRES_PER_UNIT = 0.056444


@dataclass(frozen=True)
class SkeletonMap:
    """How a source skeleton corresponds to ours.

    joints: our joint -> candidate source names (the first present is used; names
    match case-insensitively, after dropping a ``namespace:`` prefix);
    position_weights: our joint -> weight of its position residual (absent = 0);
    bones: (our joint, our joint, weight) whose direction is matched to the source's;
    head: candidate source joints whose rotation drives our head orientation;
    prior_weights: DoF name -> weight of a pull towards 0 (metres per radian), which
    settles redundancies such as pelvis pitch against spine flexion;
    relative_bones: bones whose direction is transferred *relative to the rest poses*
    (our rest direction turned by the rotation that takes the source's rest direction to
    its current one), for bones whose rest directions differ by skeleton design (the
    spine's curve, the feet) while both rest poses mean the same posture; the other
    bones copy the source's absolute direction (limbs, whose rest poses differ: A-pose
    against arms down or T-pose).
    """

    name: str
    joints: dict[str, tuple[str, ...]]
    position_weights: dict[str, float] = field(default_factory=dict)
    bones: tuple[tuple[str, str, float], ...] = ()
    head: tuple[str, ...] = ()
    head_weight: float = 1.0
    prior_weights: dict[str, float] = field(default_factory=dict)
    relative_bones: tuple[tuple[str, str], ...] = ()


def _torchtrack_map() -> SkeletonMap:
    names = sk.JOINT_NAMES
    bones = tuple((names[p], names[j], 1.0) for j, p in enumerate(sk.JOINT_PARENTS) if p >= 0)
    return SkeletonMap("torchtrack", {n: (n,) for n in names}, {n: 1.0 for n in names}, bones, ("head",))


def _cmu_map() -> SkeletonMap:
    """CMU as converted to BVH (classic ``LeftUpLeg`` names and the ``LeftHip``/``LeftElbow`` variant),
    also Mixamo-style names."""
    j: dict[str, tuple[str, ...]] = {"pelvis": ("Hips", "Hip", "pelvis"),
                                     "spine_03": ("Spine2", "Spine1", "Chest2", "Chest"), "head": ("Head",)}
    for s, side in (("l", "Left"), ("r", "Right")):
        c = side[0]
        j |= {f"thigh_{s}": (f"{side}UpLeg", f"{side}Hip"), f"calf_{s}": (f"{side}Leg", f"{side}Knee"),
              f"foot_{s}": (f"{side}Foot", f"{side}Ankle"), f"ball_{s}": (f"{side}ToeBase", f"{side}Toe"),
              f"upperarm_{s}": (f"{side}Arm", f"{side}Shoulder"), f"lowerarm_{s}": (f"{side}ForeArm", f"{side}Elbow"),
              f"hand_{s}": (f"{side}Hand", f"{side}Wrist"),
              f"middle_01_{s}": (f"{side}HandMiddle1", f"{side}FingerBase", f"{c}Fingers", f"{side}HandIndex1")}
    # The source's hip joints place the pelvis; everything else follows bone directions only,
    # as the proportions differ (CMU's trunk is short, its hip joints sit low).
    w = {"thigh_l": 1.0, "thigh_r": 1.0}
    bones = [("thigh_l", "thigh_r", 1.0), ("upperarm_r", "upperarm_l", 1.0), ("pelvis", "spine_03", 1.0),
             ("spine_03", "head", 1.0)]
    for s in "lr":
        bones += [(f"thigh_{s}", f"calf_{s}", 1.0), (f"calf_{s}", f"foot_{s}", 1.0), (f"foot_{s}", f"ball_{s}", 0.5),
                  (f"upperarm_{s}", f"lowerarm_{s}", 1.0), (f"lowerarm_{s}", f"hand_{s}", 1.0),
                  (f"hand_{s}", f"middle_01_{s}", 0.3)]  # our wrist is a hinge: the hand only roughly follows
    prior = {n: 0.05 for n in ("root_pitch", "root_roll", "spine_flex", "spine_lateral", "spine_twist")}
    relative = (("pelvis", "spine_03"), ("spine_03", "head"), ("foot_l", "ball_l"), ("foot_r", "ball_r"))
    return SkeletonMap("cmu", j, w, tuple(bones), ("Head",), prior_weights=prior, relative_bones=relative)


SKELETON_MAPS: dict[str, SkeletonMap] = {"torchtrack": _torchtrack_map(), "cmu": _cmu_map()}


class ResolvedMap(NamedTuple):
    """A map applied to one file: our (M,) and source (M,) joint indices, position weights (M,),
    bones (B, 2) into the M mapped joints, their weights (B,) and relative flags (B,) bool,
    source head joint (-1 = none), prior weights (31,)."""

    name: str
    ours: torch.Tensor
    source: torch.Tensor
    weights: torch.Tensor
    bones: torch.Tensor
    bone_weights: torch.Tensor
    relative: torch.Tensor
    head: int
    prior: torch.Tensor


def _key(name: str) -> str:
    return name.rsplit(":", 1)[-1].lower()


def resolve_map(smap: SkeletonMap, bvh: BvhData) -> ResolvedMap:
    """Look the map's source names up in ``bvh`` (raises when fewer than 8 joints match)."""
    lookup = {_key(n): i for i, n in enumerate(bvh.names) if not bvh.joints[i].is_end}
    ours, src = [], []
    for our_name, candidates in smap.joints.items():
        hit = next((lookup[_key(c)] for c in candidates if _key(c) in lookup), None)
        if hit is not None:
            ours.append(sk.JOINT_NAMES.index(our_name))
            src.append(hit)
    if len(ours) < 8:
        raise TorchtrackError(f"{bvh.path or 'BVH'}: only {len(ours)} joints match the {smap.name!r} skeleton map")
    pos = {o: k for k, o in enumerate(ours)}
    bones = [(pos[a], pos[b], w) for a, b, w in ((sk.JOINT_NAMES.index(x), sk.JOINT_NAMES.index(y), w)
                                                 for x, y, w in smap.bones) if a in pos and b in pos]
    head = next((lookup[_key(c)] for c in smap.head if _key(c) in lookup), -1)
    weights = [smap.position_weights.get(sk.JOINT_NAMES[o], 0.0) for o in ours]
    prior = torch.tensor([smap.prior_weights.get(n, 0.0) for n in sk.DOF_NAMES], dtype=torch.float64)
    f64 = lambda a: torch.tensor(a, dtype=torch.float64)
    relative = {(sk.JOINT_NAMES.index(x), sk.JOINT_NAMES.index(y)) for x, y in smap.relative_bones}
    rel = lambda ab: (ours[ab[0]], ours[ab[1]]) in relative
    return ResolvedMap(smap.name, torch.tensor(ours), torch.tensor(src), f64(weights),
                       torch.tensor([b[:2] for b in bones], dtype=torch.long).reshape(-1, 2),
                       f64([b[2] for b in bones]), torch.tensor([rel(b[:2]) for b in bones], dtype=torch.bool),
                       head, prior)


def detect_map(bvh: BvhData) -> SkeletonMap:
    """The skeleton map matching most of the file's joint names."""
    best, score = None, -1
    for smap in SKELETON_MAPS.values():
        try:
            n = len(resolve_map(smap, bvh).ours) / len(smap.joints)
        except TorchtrackError:
            continue
        if n > score:
            best, score = smap, n
    if best is None:
        raise TorchtrackError(f"{bvh.path or 'BVH'}: joint names match no known skeleton "
                              f"({', '.join(SKELETON_MAPS)}); pass a SkeletonMap")
    return best


# ------------------------------------------------------------------------------ targets
class Targets(NamedTuple):
    """Per output frame: joint positions (T, M, 3) metres (our frame), bone directions (T, B, 3),
    head rotation (T, 3, 3) or None, the source's lift (T,) metres (0 without mapped feet)."""

    positions: torch.Tensor
    directions: torch.Tensor
    head: torch.Tensor | None
    lift: torch.Tensor


def _frame_matrix(up: str, bvh: BvhData, rmap: ResolvedMap) -> np.ndarray:
    if up == "auto":
        rest = rest_positions(bvh)
        legs = [s for o, s in zip(rmap.ours.tolist(), rmap.source.tolist()) if sk.JOINT_NAMES[o].startswith("foot")]
        top = [s for o, s in zip(rmap.ours.tolist(), rmap.source.tolist()) if sk.JOINT_NAMES[o] in ("head", "spine_03")]
        axis = np.abs(rest[top].mean(0) - rest[legs].mean(0)) if legs and top else np.array([0.0, 1.0, 0.0])
        up = "xyz"[int(np.argmax(axis))]
    if up == "y":
        return OURS_TO_YUP.T
    if up == "z":
        return np.eye(3)
    raise TorchtrackError(f"up axis must be 'y', 'z' or 'auto', got {up!r}")


def _resample(times_src: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of values (T_src, ...) at times (T,)."""
    i = np.clip(np.searchsorted(times_src, times, side="right") - 1, 0, len(times_src) - 2)
    w = ((times - times_src[i]) / (times_src[i + 1] - times_src[i])).reshape(-1, *([1] * (values.ndim - 1)))
    return values[i] * (1 - w) + values[i + 1] * w


def _heading(positions: np.ndarray, rmap: ResolvedMap) -> float:
    """Yaw (radians) of the left-minus-right hip (or shoulder) vector at frame 0; 0 faces -Y."""
    ours = rmap.ours.tolist()
    for left, right in (("thigh_l", "thigh_r"), ("upperarm_l", "upperarm_r")):
        a, b = sk.JOINT_NAMES.index(left), sk.JOINT_NAMES.index(right)
        if a in ours and b in ours:
            v = positions[0, ours.index(a)] - positions[0, ours.index(b)]
            return math.atan2(v[1], v[0])
    return 0.0


def build_targets(bvh: BvhData, rmap: ResolvedMap, rest_joints: torch.Tensor, fps: float, up: str = "auto",
                  align_heading: bool = True, recenter: bool = True) -> tuple[Targets, float]:
    """Targets for our body with rest joints (51, 3); also returns the scale s (metres per file unit)."""
    A = _frame_matrix(up, bvh, rmap)
    pos, rot = forward_kinematics(bvh)
    src = rmap.source.numpy()
    pos = pos[:, src] @ A.T
    rest_src = rest_positions(bvh)[src] @ A.T
    ours = rest_joints.double().cpu().numpy()[rmap.ours.numpy()]
    b = rmap.bones.numpy()
    len_ours = np.linalg.norm(ours[b[:, 1]] - ours[b[:, 0]], axis=-1)
    len_src = np.linalg.norm(rest_src[b[:, 1]] - rest_src[b[:, 0]], axis=-1)
    keep = len_src > 1e-9 * max(1.0, len_src.max())
    scale = float(len_ours[keep].sum() / len_src[keep].sum())
    pos = pos * scale
    t_src = np.arange(bvh.num_frames) * bvh.frame_time
    n_out = math.floor(t_src[-1] * fps + 1e-3) + 1 if bvh.num_frames > 1 else 1
    t = np.minimum(np.arange(n_out) / fps, t_src[-1])
    pos = _resample(t_src, t, pos) if bvh.num_frames > 1 else pos
    head = None
    if rmap.head >= 0:
        Rh = A @ rot[:, rmap.head] @ A.T
        head = Slerp(t_src, Rotation.from_matrix(Rh))(t).as_matrix() if bvh.num_frames > 1 else Rh
    if align_heading:
        yaw = _heading(pos, rmap)
        c, s = math.cos(-yaw), math.sin(-yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pos = pos @ Rz.T
        head = None if head is None else Rz @ head
    if recenter:
        pos[..., :2] -= pos[0].mean(0)[:2] - ours.mean(0)[:2]
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True).clip(1e-12)
    dirs = unit(pos[:, b[:, 1]] - pos[:, b[:, 0]])
    rel = rmap.relative.numpy()
    if rel.any():
        src_rest = unit(rest_src[b[rel, 1]] - rest_src[b[rel, 0]])
        our_rest = unit(ours[b[rel, 1]] - ours[b[rel, 0]])
        dirs[:, rel] = _rotate_like(src_rest, dirs[:, rel], our_rest)
    dirs[:, ~keep] = 0.0
    f64 = lambda a: None if a is None else torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)
    return Targets(f64(pos), f64(dirs), f64(head), f64(_source_lift(pos, rest_src * scale, rmap))), scale


def _source_lift(pos: np.ndarray, rest: np.ndarray, rmap: ResolvedMap) -> np.ndarray:
    """Height (T,) of the source's lowest foot joint (relative to its rest height) above its 5 % level."""
    feet = [k for k, o in enumerate(rmap.ours.tolist()) if sk.JOINT_NAMES[o].startswith(("foot_", "ball_"))]
    if not feet:
        return np.zeros(pos.shape[0])
    clearance = (pos[:, feet, 2] - (rest[feet, 2] - rest[feet, 2].min())).min(1)
    return np.clip(clearance - np.percentile(clearance, 5), 0.0, None)


def _rotate_like(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Turn unit vectors c (B, 3) by the smallest rotations taking unit a (B, 3) to unit b (T, B, 3)."""
    a = np.broadcast_to(a, b.shape)
    c = np.broadcast_to(c, b.shape)
    v = np.cross(a, b)
    cos = (a * b).sum(-1, keepdims=True)
    # Rodrigues with axis v / |v| and angle atan2(|v|, cos): R c = c cos + (v x c) + v (v . c) / (1 + cos)
    return c * cos + np.cross(v, c) + v * (v * c).sum(-1, keepdims=True) / np.clip(1.0 + cos, 1e-9, None)


# ------------------------------------------------------------------------------ solver
def head_markers(model) -> torch.Tensor:
    """Two vertices (2,) fully skinned to the head: the top of the skull and the nose tip."""
    h = sk.JOINT_NAMES.index("head")
    full = (((model.skin_joints == h) * model.skin_weights).sum(1) > 0.999).nonzero().squeeze(1)
    V = model.template[full]
    return torch.stack([full[V[:, 2].argmax()], full[V[:, 1].argmin()]])


def _marker_positions(model, rest_v, joints, rots, idx, o):
    """Linear blend skinning of vertices idx (V,): (T, V, 3) from joints (T, 51, 3), rotations (T, 51, 3, 3)
    and rest joints o (51, 3)."""
    jk, wk = model.skin_joints[idx], model.skin_weights[idx]              # (V, K)
    local = rest_v[idx][:, None] - o[jk]                                  # (V, K, 3)
    moved = torch.einsum("tvkij,vkj->tvki", rots[:, jk], local) + joints[:, jk]
    return (wk[None, ..., None] * moved).sum(2)


class _Problem(NamedTuple):
    model: object
    rest_v: torch.Tensor
    rmap: ResolvedMap
    targets: Targets
    markers: torch.Tensor
    marker_dirs: torch.Tensor    # (2, 3) rest directions head -> marker (unit)
    marker_len: torch.Tensor     # (2,)
    bone_len: torch.Tensor       # (B,) our bone lengths times the bone weights (0: no direction known)
    head_weight: float
    rest_joints: torch.Tensor    # (1, 51, 3)


def _direction_rows(p0, p1, J0, J1, target, length, weight):
    """Residuals (T, B, 3) weight*length*(unit(p1 - p0) - target) and their Jacobians (T, B, 3, 31)."""
    v = p1 - p0
    n = v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    u = v / n
    scale = (weight * length)[None, :, None]
    r = scale * (u - target)
    if J0 is None:
        return r, None
    P = (torch.eye(3, dtype=v.dtype) - u[..., :, None] * u[..., None, :]) / n[..., None]
    return r, scale[..., None] * (P @ (J1 - J0))


def _residuals(prob: _Problem, q: torch.Tensor, sel: torch.Tensor, jacobian: bool):
    """Stacked residuals (T', N) (and Jacobians (T', N, 31)) of frames ``sel`` at poses q (T', 31)."""
    model, dt = prob.model, torch.float64
    joints, rots = posed_joints(model, prob.rest_v, q.float(), rest_joints=prob.rest_joints)
    joints, rots = joints.double(), rots.double()
    tg_pos, tg_dir = prob.targets.positions[sel], prob.targets.directions[sel]
    ours, bones = prob.rmap.ours, prob.rmap.bones
    w = prob.rmap.weights.sqrt()[None, :, None]
    rows = [(w * (joints[:, ours] - tg_pos)).reshape(len(q), -1)]
    Jj = Jv = None
    if jacobian:
        jac = model.pose_jacobian_rest(prob.rest_v[None], q.float(), vertex_indices=prob.markers)
        Jj, Jv = jac.joints_pose.to(dt), jac.vertices_pose.to(dt)
    jac_rows = [] if not jacobian else [(w[..., None] * Jj[:, ours]).reshape(len(q), -1, sk.NUM_DOF)]
    if len(bones):
        a, b = ours[bones[:, 0]], ours[bones[:, 1]]
        r, J = _direction_rows(joints[:, a], joints[:, b], Jj[:, a] if jacobian else None, Jj[:, b] if jacobian else None,
                               tg_dir, prob.bone_len, 1.0)
        rows.append(r.reshape(len(q), -1))
        if jacobian:
            jac_rows.append(J.reshape(len(q), -1, sk.NUM_DOF))
    if prob.targets.head is not None:
        h = sk.JOINT_NAMES.index("head")
        m = _marker_positions(model, prob.rest_v, joints.float(), rots.float(), prob.markers, prob.rest_joints[0]).double()
        target = torch.einsum("tij,kj->tki", prob.targets.head[sel], prob.marker_dirs)
        Jh = Jj[:, h:h + 1].expand(-1, 2, -1, -1) if jacobian else None
        r, J = _direction_rows(joints[:, h:h + 1].expand(-1, 2, -1), m, Jh, Jv if jacobian else None,
                               target, prob.marker_len, prob.head_weight)
        rows.append(r.reshape(len(q), -1))
        if jacobian:
            jac_rows.append(J.reshape(len(q), -1, sk.NUM_DOF))
    if bool((prob.rmap.prior > 0).any()):
        rows.append(prob.rmap.prior[None] * q)
        if jacobian:
            jac_rows.append(torch.diag(prob.rmap.prior).expand(len(q), -1, -1))
    r = torch.cat(rows, 1)
    return (r, torch.cat(jac_rows, 1)) if jacobian else (r, None)


def _lm(prob: _Problem, q: torch.Tensor, sel: torch.Tensor, iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Projected Levenberg-Marquardt on frames sel; returns poses (T', 31) and costs (T',).

    Every 5 iterations, frames whose cost fell by less than 0.01 % (+ 1e-12 m^2) since the
    last check are frozen, so the batch shrinks as frames converge.
    """
    lo, hi = (t.double() for t in sk.dof_limits())
    q = torch.maximum(torch.minimum(q.double(), hi), lo)
    mu = torch.full((len(q), 1, 1), 1e-3, dtype=torch.float64)
    eye = torch.eye(sk.NUM_DOF, dtype=torch.float64)
    active = torch.arange(len(q))
    checkpoint = None
    for it in range(iterations):
        qa = q[active]
        r, J = _residuals(prob, qa, sel[active], True)
        cost = (r * r).sum(1)
        if it % 5 == 0:
            if checkpoint is not None:
                keep = checkpoint[active] - cost > 1e-4 * checkpoint[active] + 1e-12
                if not bool(keep.any()):
                    break
                active, qa, r, J, cost = active[keep], qa[keep], r[keep], J[keep], cost[keep]
            checkpoint = torch.full((len(q),), math.inf, dtype=torch.float64).index_copy(0, active, cost)
        JtJ = J.transpose(1, 2) @ J
        g = J.transpose(1, 2) @ r[..., None]
        m = mu[active]
        A = JtJ + m * (torch.diagonal(JtJ, dim1=1, dim2=2)[:, None, :] * eye) + 1e-9 * eye
        q_new = torch.maximum(torch.minimum(qa - torch.linalg.solve(A, g)[..., 0], hi), lo)
        r_new, _ = _residuals(prob, q_new, sel[active], False)
        better = (r_new * r_new).sum(1) < cost
        q = q.index_copy(0, active, torch.where(better[:, None], q_new, qa))
        mu = mu.index_copy(0, active, torch.where(better[:, None, None], m / 3, m * 5).clamp(1e-7, 1e4))
    r, _ = _residuals(prob, q, sel, False)
    return q, (r * r).sum(1)


def _initial_poses(targets: Targets, rmap: ResolvedMap, rest_joints: torch.Tensor) -> torch.Tensor:
    """Root translation from the hips (or pelvis) and yaw from the hip line; everything else rest."""
    T = targets.positions.shape[0]
    q = torch.zeros(T, sk.NUM_DOF, dtype=torch.float64)
    ours = rmap.ours.tolist()
    rest = rest_joints.double()
    pairs = [(sk.JOINT_NAMES.index("thigh_l"), sk.JOINT_NAMES.index("thigh_r")),
             (sk.JOINT_NAMES.index("upperarm_l"), sk.JOINT_NAMES.index("upperarm_r"))]
    for a, b in pairs:
        if a in ours and b in ours:
            pa, pb = targets.positions[:, ours.index(a)], targets.positions[:, ours.index(b)]
            v = pa - pb
            q[:, 3] = torch.atan2(v[:, 1], v[:, 0])
            q[:, :3] = 0.5 * (pa + pb) - 0.5 * (rest[a] + rest[b])
            return q
    p = sk.JOINT_NAMES.index("pelvis")
    if p in ours:
        q[:, :3] = targets.positions[:, ours.index(p)] - rest[p]
    return q


def solve_poses(model, rest_vertices: torch.Tensor, rmap: ResolvedMap, targets: Targets,
                smap: SkeletonMap, iterations: int = 25, repair_passes: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses (T, 31) float64 fitted to ``targets`` and the per-frame cost (T,) (squared metres)."""
    rest_v = rest_vertices.to(model.template)
    rest_joints = model.rest_joints(rest_v[None])[0].double()
    markers = head_markers(model)
    h = rest_joints[sk.JOINT_NAMES.index("head")]
    mv = rest_v[markers].double() - h
    ours = rmap.ours
    bone_len = (rest_joints[ours[rmap.bones[:, 1]]] - rest_joints[ours[rmap.bones[:, 0]]]).norm(dim=-1)
    bone_len = bone_len * rmap.bone_weights * (targets.directions.abs().sum((0, 2)) > 0)
    prob = _Problem(model, rest_v, rmap, targets, markers, mv / mv.norm(dim=-1, keepdim=True), mv.norm(dim=-1),
                    bone_len, smap.head_weight, rest_joints[None].to(model.template))
    T = targets.positions.shape[0]
    all_frames = torch.arange(T)
    with torch.no_grad():
        q, cost = _lm(prob, _initial_poses(targets, rmap, rest_joints), all_frames, iterations)
        for _ in range(repair_passes if T > 1 else 0):
            q, cost = _repair(prob, q, cost, iterations)
    return q, cost


def _repair(prob: _Problem, q: torch.Tensor, cost: torch.Tensor, iterations: int):
    """Re-solve frames whose cost exceeds a neighbour's, warm-started from that neighbour."""
    for shift in (1, -1):
        nb = torch.roll(torch.arange(len(q)), shift)
        bad = (cost > 2.0 * cost[nb] + 1e-6)
        bad[0 if shift == 1 else -1] = False
        sel = bad.nonzero().squeeze(1)
        if len(sel) == 0:
            continue
        q_try, c_try = _lm(prob, q[nb[sel]], sel, iterations)
        win = c_try < cost[sel]
        q[sel[win]], cost[sel[win]] = q_try[win], c_try[win]
        log.debug("retarget repair (shift %d): %d frames re-solved, %d improved", shift, len(sel), int(win.sum()))
    return q, cost


# ------------------------------------------------------------------------------ import
class ImportResult(NamedTuple):
    """motion (Motion, T frames at fps); joint_error_m (T,) mean distance of position-mapped joints to
    the scaled source joints; direction_error_deg (T,) mean angle between matched bones;
    scale (metres of actor per file unit); map_name; source_fps."""

    motion: Motion
    joint_error_m: torch.Tensor
    direction_error_deg: torch.Tensor
    scale: float
    map_name: str
    source_fps: float


def import_bvh(source: str | os.PathLike | BvhData, model, rest_vertices: torch.Tensor | None = None, *,
               fps: float = 30.0, skeleton_map: SkeletonMap | str | None = None, up: str = "auto",
               align_heading: bool = True, recenter: bool = True, ground: str = "frames",
               iterations: int = 25, name: str = "") -> ImportResult:
    """Retarget a BVH file (or parsed :class:`BvhData`) onto our body ``rest_vertices`` (P, 3)
    (default: the mean body) at ``fps``. Returns :class:`ImportResult`; poses within joint limits.

    ``skeleton_map``: a :class:`SkeletonMap`, a name in :data:`SKELETON_MAPS` or None (detect);
    ``up``: the file's up axis ("y", "z" or "auto"); ``ground``: see the module docstring.
    The joint error is measured after grounding, against source joints moved with the pelvis.
    The solve runs on the CPU (a CPU copy of a GPU model); the motion comes back on the CPU.
    """
    bvh = source if isinstance(source, BvhData) else read_bvh(source)
    if model.template.device.type != "cpu":  # the solver's small tensors live on the CPU
        model = copy.deepcopy(model).to("cpu")
        rest_vertices = None if rest_vertices is None else rest_vertices.cpu()
    smap = detect_map(bvh) if skeleton_map is None else (
        SKELETON_MAPS[skeleton_map] if isinstance(skeleton_map, str) else skeleton_map)
    rmap = resolve_map(smap, bvh)
    rest_v = (model.template if rest_vertices is None else rest_vertices).to(model.template)
    rest_joints = model.rest_joints(rest_v[None])[0]
    targets, scale = build_targets(bvh, rmap, rest_joints, fps, up, align_heading, recenter)
    q, _ = solve_poses(model, rest_v, rmap, targets, smap, iterations)
    q[:, 3] = torch.from_numpy(np.unwrap(q[:, 3].numpy()))
    poses = q.float()
    before = poses[:, 2].clone()
    with torch.no_grad():
        if ground == "frames":
            poses = ground_poses(model, rest_v, poses, targets.lift.float())
        elif ground == "global":
            poses[:, 2] -= float(torch.quantile(lift_of(model, rest_v, poses), 0.05))
        elif ground != "none":
            raise TorchtrackError(f"ground must be 'frames', 'global' or 'none', got {ground!r}")
        lift = lift_of(model, rest_v, poses)
        joints, _ = posed_joints(model, rest_v, poses)
    tgt = targets.positions.float().clone()
    tgt[..., 2] += (poses[:, 2] - before)[:, None]
    err = _joint_error(joints, tgt, rmap)
    ang = _direction_error(joints, targets.directions.float(), rmap)
    labels = (name or os.path.basename(getattr(bvh, "path", "") or "bvh"),) * len(poses)
    motion = Motion(poses.contiguous(), float(fps), labels, lift.float().contiguous(), "bvh", None,
                    name or os.path.splitext(os.path.basename(bvh.path or "bvh"))[0])
    log.info("imported %s: %d frames, map %s, scale %.4f, joint error %.1f mm, direction error %.1f deg",
             bvh.path, len(poses), smap.name, scale, 1000 * float(err.mean()), float(ang.mean()))
    return ImportResult(motion, err, ang, scale, smap.name, bvh.fps)


def _joint_error(joints, targets, rmap) -> torch.Tensor:
    use = rmap.weights > 0
    d = (joints[:, rmap.ours[use]] - targets[:, use]).norm(dim=-1)
    return d.mean(1)


def _direction_error(joints, directions, rmap) -> torch.Tensor:
    if len(rmap.bones) == 0:
        return torch.zeros(joints.shape[0])
    a, b = rmap.ours[rmap.bones[:, 0]], rmap.ours[rmap.bones[:, 1]]
    v = joints[:, b] - joints[:, a]
    u = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    valid = directions.abs().sum(-1) > 0
    cos = (u * directions).sum(-1).clamp(-1, 1)
    ang = torch.rad2deg(torch.acos(cos))
    return (ang * valid).sum(1) / valid.sum(1).clamp_min(1)

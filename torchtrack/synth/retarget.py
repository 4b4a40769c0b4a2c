"""Retarget BVH motion capture onto the 31-DoF body.

Steps (:func:`import_bvh`):

0. Skeleton map (:mod:`torchtrack.synth.skeleton_maps`): detected from the joint names
   (CMU, CC_Base, Mixamo, ours) or given (a map, a built-in name, a JSON file). Leading
   T-pose frames (arms straight along the shoulder line, which converters prepend) are
   dropped when the map says its files carry them (``cc_base``) or ``drop_tpose=True``.
1. Forward kinematics of the file (:func:`bvh.forward_kinematics`) gives global
   joint positions and rotations in the file's frame.
2. Frame: a Y-up file (CMU, most BVH, our writer) maps to our frame by
   ``(X, Y, Z) -> (X, -Z, Y)`` (+Y up becomes +Z, a +Z-facing body faces -Y);
   ``up="z"`` takes the file's axes as ours; ``"auto"`` picks the axis along which the
   head is farthest from the feet over the motion. Rotations become ``A R A^T``.
3. Rest geometry and scale: the source's rest posture is its zero pose, or for rigs
   whose zero pose is no posture (CC_Base: every bone along its parent's +Y) the
   motion's median bone lengths and the map's rest directions. Units are detected
   from the head joint's height above the feet (:func:`detect_units`: m, cm, mm,
   inches, CMU units) unless the map states them. Source positions are multiplied by
   ``s = sum(our bone lengths) / sum(source bone lengths)`` over the mapped bones,
   which scales the source skeleton (and its root translation) to the actor
   (``size="actor"``, default; file units cancel), or by the file's metres per unit
   (``size="source"``).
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
from typing import NamedTuple

import numpy as np
import torch

from ..body import skeleton as sk
from ..errors import TorchtrackError
from .bvh import BvhData, forward_kinematics, read_bvh
from .motions import Motion, default_model, ground_poses, lift_of, posed_joints
from .retarget_targets import Targets, build_targets, detect_units, unit_vectors
from .skeleton_maps import (CMU_METRES_PER_UNIT, SKELETON_MAPS, ResolvedMap, SkeletonMap, as_skeleton_map,
                            describe_unmapped, detect_map, resolve_map)

log = logging.getLogger(__name__)

__all__ = ["CMU_METRES_PER_UNIT", "SKELETON_MAPS", "ImportResult", "ResolvedMap", "SkeletonMap", "Targets",
           "build_targets", "detect_map", "detect_units", "import_bvh", "leading_tpose_frames", "load_bvh",
           "resolve_map", "solve_poses"]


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
    scale (metres of actor per file unit); map_name; source_fps; dropped_frames (leading T-pose frames
    removed); metres_per_unit and units of the file (detected or from the map; nan / "" unknown);
    source_height_m (the source's head joint above its feet, metres)."""

    motion: Motion
    joint_error_m: torch.Tensor
    direction_error_deg: torch.Tensor
    scale: float
    map_name: str
    source_fps: float
    dropped_frames: int = 0
    metres_per_unit: float = math.nan
    units: str = ""
    source_height_m: float = math.nan


def leading_tpose_frames(bvh: BvhData, rmap: ResolvedMap, tolerance_deg: float = 10.0) -> int:
    """How many frames at the start of ``bvh`` hold a T-pose: both arms straight and along the
    shoulder line (upper arm and forearm within ``tolerance_deg`` of it). 0 when the arms are unmapped.

    Converters put such a frame first (the IClone-CMU-Mocap ``CC_Base`` files); one file there
    (003_02) holds it for 25 frames while the legs already walk, so the count is not capped at 1.
    """
    names = [f"{p}_{s}" for s in "lr" for p in ("upperarm", "lowerarm", "hand")]
    ours = rmap.ours.tolist()
    if any(sk.JOINT_NAMES.index(n) not in ours for n in names):
        return 0
    idx = [int(rmap.source[ours.index(sk.JOINT_NAMES.index(n))]) for n in names]
    cos_tol, count, step = math.cos(math.radians(tolerance_deg)), 0, 120
    while count < bvh.num_frames:
        p = forward_kinematics(bvh, bvh.motion[count:count + step])[0][:, idx]   # (t, 6, 3)
        line = unit_vectors(p[:, 0] - p[:, 3])                                           # right -> left shoulder
        ok = np.ones(len(p), dtype=bool)
        for k, sign in ((0, 1.0), (3, -1.0)):
            for a in (k, k + 1):
                ok &= (unit_vectors(p[:, a + 1] - p[:, a]) * line).sum(-1) * sign > cos_tol
        n = int(np.argmin(ok)) if not ok.all() else len(ok)
        count += n
        if n < len(ok):
            break
    return count


def _drop_tpose(bvh: BvhData, rmap: ResolvedMap, drop: bool) -> tuple[BvhData, int]:
    n = leading_tpose_frames(bvh, rmap) if drop else 0
    if n >= bvh.num_frames:
        log.warning("%s: every frame holds a T-pose; keeping them", bvh.path)
        return bvh, 0
    if n:
        log.info("%s: dropped %d leading T-pose frame(s)", bvh.path, n)
    return (BvhData(bvh.joints, bvh.motion[n:], bvh.frame_time, bvh.path) if n else bvh), n


def _choose_map(bvh: BvhData, skeleton_map) -> tuple[SkeletonMap, ResolvedMap]:
    smap = detect_map(bvh) if skeleton_map is None else as_skeleton_map(skeleton_map)
    try:
        rmap = resolve_map(smap, bvh)
    except TorchtrackError:
        missing, unused = describe_unmapped(bvh, smap)
        raise TorchtrackError(f"{bvh.path or 'BVH'}: the skeleton map {smap.name!r} does not fit this rig: it "
                              f"finds no joint for {', '.join(missing)}; joint names it could not map: {unused}") from None
    missing, _ = describe_unmapped(bvh, smap)
    if missing:
        log.info("%s: map %s found no source joint for %s", bvh.path, smap.name, ", ".join(missing))
    return smap, rmap


def import_bvh(source: str | os.PathLike | BvhData, model, rest_vertices: torch.Tensor | None = None, *,
               fps: float = 30.0, skeleton_map: SkeletonMap | str | os.PathLike | None = None, up: str = "auto",
               align_heading: bool = True, recenter: bool = True, ground: str = "frames",
               iterations: int = 25, name: str = "", drop_tpose: bool | None = None,
               size: str = "actor") -> ImportResult:
    """Retarget a BVH file (or parsed :class:`BvhData`) onto our body ``rest_vertices`` (P, 3)
    (default: the mean body) at ``fps``. Returns :class:`ImportResult`; poses within joint limits.

    ``skeleton_map``: a :class:`SkeletonMap`, a name in :data:`SKELETON_MAPS`, the path of a JSON map
    (:func:`torchtrack.synth.skeleton_maps.load_skeleton_map`) or None (detect: :func:`detect_map`;
    an unknown rig raises an error listing the joint names it could not map);
    ``up``: the file's up axis ("y", "z" or "auto"); ``ground``: see the module docstring;
    ``drop_tpose``: drop the leading T-pose frames (:func:`leading_tpose_frames`); None = the map's
    ``leading_tpose`` (True for ``cc_base``); ``size``: "actor" scales the source to the body,
    "source" keeps its size in metres (file units detected, cm -> 0.01 m).
    The joint error is measured after grounding, against source joints moved with the pelvis.
    The solve runs on the CPU (a CPU copy of a GPU model); the motion comes back on the CPU.
    """
    bvh = source if isinstance(source, BvhData) else read_bvh(source)
    if model.template.device.type != "cpu":  # the solver's small tensors live on the CPU
        model = copy.deepcopy(model).to("cpu")
        rest_vertices = None if rest_vertices is None else rest_vertices.cpu()
    smap, rmap = _choose_map(bvh, skeleton_map)
    bvh, dropped = _drop_tpose(bvh, rmap, smap.leading_tpose if drop_tpose is None else drop_tpose)
    rest_v = (model.template if rest_vertices is None else rest_vertices).to(model.template)
    rest_joints = model.rest_joints(rest_v[None])[0]
    built = build_targets(bvh, rmap, rest_joints, fps, up, align_heading, recenter, smap.metres_per_unit, size)
    targets, scale = built.targets, built.scale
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
    log.info("imported %s: %d frames, map %s, units %s, scale %.4f, joint error %.1f mm, direction error %.1f deg",
             bvh.path, len(poses), smap.name, built.units or "?", scale, 1000 * float(err.mean()), float(ang.mean()))
    return ImportResult(motion, err, ang, scale, smap.name, bvh.fps, dropped, built.metres_per_unit, built.units,
                        built.source_height_m)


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


def load_bvh(path: str | os.PathLike, model=None, rest_vertices: torch.Tensor | None = None, **kwargs) -> Motion:
    """The retargeted :class:`~torchtrack.synth.motions.Motion` (T frames, 30 fps by default) of a BVH file.

    ``model`` defaults to the packaged body model; keywords go to :func:`import_bvh`.
    """
    return import_bvh(path, model if model is not None else default_model(), rest_vertices, **kwargs).motion

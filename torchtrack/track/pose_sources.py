"""Pose candidates for the pose database (build steps 1-3 of :mod:`.database`): motion
libraries, mocap and BVH poses, their mirror images, a sampler, the grounding and the
greedy thinning that make the actor-independent pose set.

Shapes: N poses.
"""

from __future__ import annotations

import logging
import math
import os
from typing import NamedTuple, Sequence

import torch
from tqdm.auto import tqdm

from ..body import skeleton as sk
from . import features as ft
from .index import FeatureIndex

log = logging.getLogger(__name__)

THIN_JOINTS = ("head", "lowerarm_l", "lowerarm_r", "middle_01_l", "middle_01_r", "calf_l", "calf_r",
               "ball_l", "ball_r")
FOOT_JOINTS = ("foot_l", "ball_l", "foot_r", "ball_r")


class PoseSet(NamedTuple):
    """Candidate poses (N, 31), jump lift (N,) metres, source tag (N,) int8 (see :data:`SOURCE_NAMES`:
    0 procedural motion, 1 its mirror image, 2 sampled, 3 real mocap, 4 its mirror image)."""

    poses: torch.Tensor
    lift: torch.Tensor
    source: torch.Tensor


_MIRROR_NEGATE = ("root_tx", "root_yaw", "root_roll", "spine_lateral", "spine_twist", "head_turn",
                  "shoulder_l_twist", "shoulder_r_twist")


def mirror_poses(poses: torch.Tensor) -> torch.Tensor:
    """Left/right mirror images (N, 31) of poses (N, 31) about the body's sagittal plane (x = 0).

    Left and right limb DoF swap; rotations about axes lying in the mirror plane flip
    sign (yaw, roll, lateral bend, twists, head turn) and so does the arm twist (about
    the bone, whose mirror image is the other bone reversed). Exact for a symmetric
    skeleton; the model's is symmetric to about a millimetre.
    """
    names = sk.DOF_NAMES
    perm = [names.index(n.replace("_l_", "_X_").replace("_r_", "_l_").replace("_X_", "_r_")) for n in names]
    out = poses[:, perm].clone()
    for n in _MIRROR_NEGATE:
        out[:, names.index(n)] = -out[:, names.index(n)]
    return out


def sample_poses(n: int, generator: torch.Generator, base: torch.Tensor | None = None,
                 perturb_fraction: float = 0.5, perturb_deg: float = 12.0) -> torch.Tensor:
    """Random poses (n, 31) inside the joint limits (translations 0, feet not yet grounded).

    A ``perturb_fraction`` of them perturbs random ``base`` poses (M, 31) by normal noise of
    ``perturb_deg`` degrees per DoF; the others draw every angle from a normal around zero (the
    A-pose) with a third of the DoF's range as spread, clipped into the limits, and
    a heading that faces the camera within about 35 degrees (70 %) or is uniform.
    """
    lo, hi = sk.dof_limits(dtype=torch.float64)
    lo, hi = lo.clone(), hi.clone()
    lo[:4], hi[:4] = 0.0, 0.0
    span = (hi - lo).clamp(max=math.pi)
    g = generator
    q = torch.randn(n, sk.NUM_DOF, generator=g, dtype=torch.float64) * span / 3
    q[:, 4:6] *= 0.35  # pelvis pitch and roll: people rarely lean far
    yaw = torch.randn(n, generator=g, dtype=torch.float64) * math.radians(35)
    uniform = torch.rand(n, generator=g, dtype=torch.float64) < 0.3
    q[:, 3] = torch.where(uniform, (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi, yaw)
    if base is not None and base.shape[0] > 0 and perturb_fraction > 0:
        m = int(round(n * perturb_fraction))
        pick = torch.randint(0, base.shape[0], (m,), generator=g)
        noise = torch.randn(m, sk.NUM_DOF, generator=g, dtype=torch.float64) * math.radians(perturb_deg)
        noise[:, :3] = 0.0
        q[:m] = base[pick].double() + noise
    lo[3], hi[3] = -math.inf, math.inf
    out = torch.maximum(torch.minimum(q, hi), lo)
    out[:, :3] = 0.0
    return out.float()


def library_poses(take: int = 1, seconds_per_class: float = 180.0, seed: int = 0, model=None) -> PoseSet:
    """Poses of take ``take`` of the synthetic motion library, all difficulty classes."""
    from ..synth.motions import motion_library

    lib = motion_library(take, seconds_per_class=seconds_per_class, seed=seed, model=model)
    poses = torch.cat([m.poses for m in lib.values()])
    lift = torch.cat([m.lift for m in lib.values()])
    return PoseSet(poses.float(), lift.float(), torch.zeros(poses.shape[0], dtype=torch.int8))


#: Names of the PoseSet source tags.
SOURCE_NAMES = ("procedural", "procedural-mirrored", "sampled", "mocap", "mocap-mirrored")


def mocap_pose_set(exclude_subjects: Sequence[int] = (), path: str | os.PathLike | None = None) -> PoseSet:
    """The shipped real-motion pose set (:func:`torchtrack.synth.mocap_poses.load_mocap_poses`),
    without the poses of CMU subjects ``exclude_subjects`` (benchmarks keep test subjects out)."""
    from ..synth.mocap_poses import load_mocap_poses

    m = load_mocap_poses(path=path)
    keep = ~torch.isin(m.subject, torch.tensor(list(exclude_subjects), dtype=torch.int64))
    n = int(keep.sum())
    return PoseSet(m.poses[keep].float(), m.lift[keep].float(), torch.full((n,), 3, dtype=torch.int8))


def source_counts(source: torch.Tensor) -> dict[str, int]:
    """Poses per source name of source tags (N,)."""
    return {name: int((source == i).sum()) for i, name in enumerate(SOURCE_NAMES)}


def bvh_poses(paths: Sequence[str | os.PathLike], model) -> PoseSet:
    """Poses of BVH files, retargeted onto the mean body by the synth BVH importer (30 fps)."""
    from ..synth.retarget import load_bvh

    motions = [load_bvh(p, model=model) for p in paths]
    if not motions:
        return PoseSet(torch.zeros(0, sk.NUM_DOF), torch.zeros(0), torch.zeros(0, dtype=torch.int8))
    q = torch.cat([m.poses.float() for m in motions])
    lift = torch.cat([m.lift.float() for m in motions])
    return PoseSet(q, lift, torch.full((q.shape[0],), 3, dtype=torch.int8))


def _foot_clearance(model, joints0: torch.Tensor, floor: torch.Tensor, q: torch.Tensor):
    """Joint positions (n, J, 3) of poses q (n, 31) with root_tz = 0, and the height (n,)
    of the lowest foot joint above its rest height over the floor."""
    q = q.clone()
    q[:, 2] = 0.0
    p = ft.actor_kinematics(model, joints0, q).positions
    idx = [sk.JOINT_NAMES.index(n) for n in FOOT_JOINTS]
    return p, (p[:, idx, 2] - (joints0[0, idx, 2] - floor)).min(1).values


def ground_height(model, rest_vertices: torch.Tensor, poses: torch.Tensor, chunk: int = 16384) -> torch.Tensor:
    """root_tz (N,) putting the lowest foot joint of each pose (N, 31) at its rest height
    above z = 0 for the body ``rest_vertices`` (P, 3) (joints-only FK; the same rule as
    the synth motion library's grounding)."""
    rest = rest_vertices.to(model.template)[None]
    joints0 = model.rest_joints(rest)
    floor = rest[0, :, 2].min()
    out = [-_foot_clearance(model, joints0, floor, poses[i:i + chunk].to(model.template))[1]
           for i in range(0, poses.shape[0], chunk)]
    return torch.cat(out).to(poses) if out else poses.new_zeros(0)


def ground_and_describe(model, poses: torch.Tensor, lift: torch.Tensor, frame: str,
                        chunk: int = 16384) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean-body grounding and thinning descriptors of poses (N, 31) with jump lift (N,).

    Returns (root_tz (N,), descriptors (N, 27)): nine mean-body joints (:data:`THIN_JOINTS`)
    relative to the pelvis' horizontal position, in the feature frame, divided by 3 so
    that the Euclidean distance of two descriptors is their RMS joint distance.
    """
    joints0 = model.joint_template[None]
    floor = model.template[:, 2].min()
    idx = [sk.JOINT_NAMES.index(n) for n in THIN_JOINTS]
    tzs, descs = [], []
    for i in range(0, poses.shape[0], chunk):
        q = poses[i:i + chunk].to(model.template)
        p, clearance = _foot_clearance(model, joints0, floor, q)
        tz = lift[i:i + chunk].to(p) - clearance
        origin = torch.stack([p[:, 0, 0], p[:, 0, 1], -tz], 1)  # subtracting -tz adds the grounding
        yaw = q[:, 3] if frame == "root" else torch.zeros_like(q[:, 3])
        tzs.append(tz)
        descs.append(ft.to_frame(p[:, idx], origin, yaw).reshape(q.shape[0], -1) / 3.0)
    if not descs:
        return poses.new_zeros(0), poses.new_zeros(0, 3 * len(THIN_JOINTS))
    return torch.cat(tzs).cpu(), torch.cat(descs).cpu()


def thin_poses(descriptors: torch.Tensor, min_distance: float, kept: torch.Tensor | None = None,
               limit: int | None = None, chunk: int = 2048) -> torch.Tensor:
    """Greedy thinning in row order: indices (M,) of the rows of descriptors (N, d) kept.

    A row is kept when no kept descriptor (earlier rows, and ``kept`` (K, d) from
    earlier rounds) lies within ``min_distance``. Inside a chunk a row conflicting
    with any earlier row of the chunk is dropped (a slightly stricter rule that
    vectorises). Large sets search the kept rows with an inverted-file index (a few
    of its cells are probed), so a rare near neighbour can be missed. Stops after
    ``limit`` kept rows.
    """
    kept = descriptors.new_zeros(0, descriptors.shape[1]) if kept is None else kept
    index = FeatureIndex.empty_for(torch.cat([kept, descriptors]))
    if kept.shape[0]:
        index.add(kept)
    keep_rows: list[torch.Tensor] = []
    r2, total = min_distance ** 2, 0
    for i in range(0, descriptors.shape[0], chunk):
        x = descriptors[i:i + chunk].float()
        ok = torch.ones(x.shape[0], dtype=torch.bool)
        if index.size:
            ok &= index.search(x, 1).sq_distances[:, 0] >= r2
        close = (torch.cdist(x, x) < min_distance).tril_(-1) & ok[None, :]  # d < r, no squares needed
        ok &= ~close.any(1)
        rows = torch.nonzero(ok).squeeze(1)
        if limit is not None:
            rows = rows[:max(0, limit - total)]
        if rows.numel():
            keep_rows.append(rows + i)
            index.add(x[rows])
            total += rows.numel()
        if limit is not None and total >= limit:
            break
    return torch.cat(keep_rows) if keep_rows else torch.zeros(0, dtype=torch.long)


def candidate_poses(model, size: int, seed: int = 0, frame: str = "view", library: PoseSet | None = None,
                    extra: PoseSet | None = None, min_distance: float = 0.01, mirror: bool = True,
                    max_rounds: int = 12, perturb_fraction: float = 0.5, perturb_deg: float = 12.0,
                    progress: bool = True) -> PoseSet:
    """The thinned pose set of ``size`` poses (fewer, with a warning, if the sampler cannot
    fill it): library and ``extra`` poses in random order, then their mirror images,
    then sampler rounds. Poses are grounded on the mean body (root_tz)."""
    g = torch.Generator().manual_seed(int(seed))
    parts = [p for p in (library, extra) if p is not None and p.poses.shape[0]]
    if parts:
        pool = PoseSet(*(torch.cat(t) for t in zip(*parts)))
        pool = PoseSet(*(t[torch.randperm(pool.poses.shape[0], generator=g)] for t in pool))
        if mirror:
            mirrored = torch.where(pool.source == 3, 4, 1).to(torch.int8)
            pool = PoseSet(*(torch.cat(t) for t in zip(pool, PoseSet(mirror_poses(pool.poses), pool.lift, mirrored))))
    else:
        pool = PoseSet(torch.zeros(0, sk.NUM_DOF), torch.zeros(0), torch.zeros(0, dtype=torch.int8))
    base = pool.poses
    bar = tqdm(total=size, desc="pose set", disable=not progress, leave=False)
    chosen, kept_desc, rounds = [], torch.zeros(0, 3 * len(THIN_JOINTS)), 0
    while kept_desc.shape[0] < size and rounds <= max_rounds:
        if rounds > 0:  # sampler rounds fill what the motions leave
            need = size - kept_desc.shape[0]
            q = sample_poses(max(need + need // 4, 2048), g, base=base if base.shape[0] else None,
                             perturb_fraction=perturb_fraction, perturb_deg=perturb_deg)
            pool = PoseSet(q, torch.zeros(q.shape[0]), torch.full((q.shape[0],), 2, dtype=torch.int8))
        tz, desc = ground_and_describe(model, pool.poses, pool.lift, frame)
        keep = thin_poses(desc, min_distance, kept=kept_desc, limit=size - kept_desc.shape[0])
        sel = PoseSet(*(t[keep] for t in pool))
        sel.poses[:, 2] = tz[keep]
        chosen.append(sel)
        kept_desc = torch.cat([kept_desc, desc[keep]])
        bar.update(int(keep.numel()))
        rounds += 1
    bar.close()
    if kept_desc.shape[0] < size:
        log.warning("pose set: only %d of %d poses at min_distance %.3f m", kept_desc.shape[0], size, min_distance)
    return PoseSet(*(torch.cat(t) for t in zip(*chosen)))

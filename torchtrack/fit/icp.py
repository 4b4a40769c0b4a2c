"""The multiscale ICP loop of :func:`~.shape_fit.fit_shape` (step 3): per round visibility and
both-way closest-point pairs per frame (:func:`frame_pairs`), then Levenberg-Marquardt
iterations at fixed pairs (:func:`~.solver.lm_solve`) over the shape and all poses."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Sequence

import torch

from ..body import BodyModel, skeleton as sk
from ..errors import TorchtrackError
from .clouds import FrameCloud
from .config import FitConfig, Level
from .correspondences import CloudIndex, Pairs, concat_pairs, find_pairs, observed_vertices, plane_pairs, visible_surface
from .solver import BodyState, lm_solve, posed

__all__ = ["IcpProblem", "IcpRun", "run_icp", "frame_pairs", "foot_vertices", "Progress"]


class Progress:
    """A tqdm bar over the ICP rounds (or nothing)."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="fitting shape", unit="round", leave=False)

    def step(self, energy: float) -> None:
        if self.bar is not None:
            self.bar.set_postfix(energy=f"{energy:.3g}")
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def foot_vertices(model: BodyModel) -> list[torch.Tensor]:
    """Vertex ids of the left and right foot (dominant skinning joint foot_* or ball_*)."""
    dom = model.skin_joints.gather(1, model.skin_weights.argmax(1, keepdim=True))[:, 0]
    names = sk.JOINT_NAMES
    return [((dom == names.index(f"foot_{s}")) | (dom == names.index(f"ball_{s}"))).nonzero().squeeze(1)
            for s in ("l", "r")]


def frame_pairs(model, vertices, normals, cloud: FrameCloud, index: CloudIndex, level: Level,
                 config: FitConfig, table, gen, feet) -> Pairs:
    """Pairs of one frame for one ICP round: visibility, both-way closest points, floor contact.

    Vertices outside the observed volume (image border and depth range, with the
    configured margins) have no data by construction and are left out of the mesh -> cloud
    term; so, with a known floor, are vertices inside the band the segmentation removed with
    it, and instead the lowest
    ``floor_contact_vertices`` vertices of each foot are pulled onto the floor plane (the
    person stands on it during calibration).
    """
    surf = visible_surface(vertices, normals, model.faces, cloud.camera, facing=config.facing,
                           min_cos=config.min_facing_cos, tol=config.visibility_tol,
                           max_width=config.visibility_max_width)
    if cloud.floor_normal is not None:
        height = vertices @ cloud.floor_normal.to(vertices) - cloud.floor_offset
        surf = surf._replace(visible=surf.visible & (height > cloud.floor_band + config.floor_margin))
    if int(surf.visible.sum()) < 10:
        raise TorchtrackError("the body left the camera's view during fitting")
    observed = observed_vertices(vertices, cloud.camera, border_px=config.border_margin_px,
                                 depth_range=cloud.depth_range, range_margin=config.range_margin)
    pairs = find_pairs(vertices, surf, model.faces, table, index, num_mesh=level.num_mesh,
                       num_cloud=level.num_cloud, max_distance=level.max_distance,
                       tau=config.solver.tau if level.tau is None else level.tau,
                       mesh_weight=config.mesh_weight if level.mesh_weight is None else level.mesh_weight,
                       cloud_weight=config.cloud_weight, trim=level.trim, observed=observed,
                       generator=gen)
    if cloud.floor_normal is None or config.floor_weight <= 0 or feet is None:
        return pairs
    n = cloud.floor_normal.to(vertices)
    low = [ids[(vertices[ids] @ n).topk(min(config.floor_contact_vertices, ids.numel()), largest=False).indices]
           for ids in feet]
    contact = plane_pairs(vertices, torch.cat(low), n, cloud.floor_offset, config.floor_weight, config.solver.tau)
    return concat_pairs(pairs, contact)


def _pose_prior(config: FitConfig) -> tuple[float, ...] | float:
    """Per-DoF pose prior weights: ``config.pose_prior`` on ``config.pose_prior_dofs``."""
    if config.pose_prior <= 0 or not config.pose_prior_dofs:
        return config.solver.pose_prior
    w = [0.0] * sk.NUM_DOF
    for name in config.pose_prior_dofs:
        w[sk.dof_index(name)] = config.pose_prior
    return tuple(w)


@dataclass(frozen=True)
class IcpProblem:
    """What every ICP round of one fit reads: the target clouds (K,), the vertex -> face table of
    the mesh, the generator that draws the pairs (shared by all stages of a fit, so a fit is
    reproducible for a seed) and the foot vertex ids (left, right) of the floor-contact term,
    or None without it."""

    clouds: list[FrameCloud]
    table: torch.Tensor
    generator: torch.Generator
    feet: list[torch.Tensor] | None = None


@dataclass
class IcpRun:
    """Outcome of :func:`run_icp`: the final state; converged (a round of the last level settled);
    LM iterations and ICP rounds run; energy (iterations,) after each LM iteration and time_s
    (iterations,) seconds since ``t0`` at each (iterations of a round share its time linearly)."""

    state: BodyState
    converged: bool
    iterations: int
    rounds: int
    energy: list[float]
    time_s: list[float]


def run_icp(model, state: BodyState, problem: IcpProblem, levels: Sequence[Level], config: FitConfig,
         t0: float | None = None, progress: Progress | None = None) -> IcpRun:
    """The multiscale ICP loop over ``levels`` from ``state``; times relative to ``t0`` (default: now)."""
    t0 = time.perf_counter() if t0 is None else t0
    run = IcpRun(state, False, 0, 0, [], [])
    mu = None
    ref_poses = state.poses.clone()
    indexes = [CloudIndex(c.points) for c in problem.clouds]
    for li, level in enumerate(levels):
        settings = replace(config.solver, delta=config.solver.delta if level.delta is None else level.delta,
                           active_shape=level.components, pose_prior=_pose_prior(config))
        for _ in range(level.rounds):
            out = posed(model, run.state)
            pairs = [frame_pairs(model, out.vertices[k], out.normals[k], c, indexes[k], level, config,
                                  problem.table, problem.generator, problem.feet)
                     for k, c in enumerate(problem.clouds)]
            before = run.state
            run.state, trace, mu = lm_solve(model, run.state, pairs, settings, level.iterations, damping=mu,
                                            ref_poses=ref_poses, out=out)
            mu = mu.clamp_min(config.solver.damping)  # new pairs: do not trust a tiny damping blindly
            _log_round(run, trace.energy.tolist(), time.perf_counter() - t0)
            run.iterations += trace.iterations
            run.rounds += 1
            if progress is not None:
                progress.step(run.energy[-1])
            # a round that hardly moved the parameters ends the level (the last level: converged)
            if _settled(before, run.state, config):
                run.converged = li == len(levels) - 1
                break
    return run


def _log_round(run: IcpRun, energies: list[float], now: float) -> None:
    """Append one round's LM energies, spreading the round's wall time linearly over them."""
    start = run.time_s[-1] if run.time_s else 0.0
    run.energy.extend(energies)
    run.time_s.extend(start + (now - start) * (i + 1) / len(energies) for i in range(len(energies)))


def _settled(a: BodyState, b: BodyState, config: FitConfig) -> bool:
    d_shape = float((a.shape - b.shape).abs().max()) if a.shape is not None else 0.0
    d_pose = float((a.poses - b.poses).abs().max())
    return d_shape <= config.shape_tol and d_pose <= config.pose_tol

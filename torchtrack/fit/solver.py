"""Damped Gauss-Newton (Levenberg-Marquardt) over [shape, pose_1 .. pose_K] at fixed pairs.

Parameters: one shape vector phi (S,) shared by all K frames (optional: fixed, for
tracking) and one 31-DoF pose per frame. The Gauss-Newton matrix has the block-arrow
structure of a shared shape: per frame k the (S + 31)^2 block of [phi, chi_k] from
:func:`~.energy.normal_equations` is scattered into the (S + 31 K)^2 system, where the
phi-phi blocks add up. At K <= 8 frames the system is tiny (<= 261 unknowns) and solved
densely by Cholesky.

Priors and constraints:
* shape prior: 0.5 * shape_prior * ||phi||^2, phi in units of the PCA standard
  deviations (Tikhonov);
* pose prior (optional): 0.5 * sum_d pose_prior_d (chi_d - chi_ref_d)^2, a scalar weight
  for the rotational DoF except the root yaw or one weight per DoF (keeps DoF the data
  hardly see, such as ankles and wrists, near the reference pose);
* joint limits (skeleton.dof_limits) by projection: every step is clamped into the box.

Step control without host syncs: a candidate x + delta is evaluated (one forward pass,
which is reused as the next linearisation point when accepted) and accepted with
``torch.where`` when the robust energy decreases; the damping mu shrinks on
acceptance and grows on rejection. Convergence is checked every ``check_every``
iterations only (one host sync each).

Normals are held constant within an iteration (their derivative is neglected), as are
the IRLS weights; both are re-evaluated at every iteration. The point/plane mode of a
pair is decided when the pair is made and kept for the ICP round.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import torch

from ..body import skeleton as sk
from .correspondences import Pairs
from .energy import (TAU, Residuals, RowLayout, jacobian_rows, normal_equations, pair_normals, pair_points,
                     residuals, robust_cost, robust_weights, row_layout)

__all__ = ["SolverSettings", "BodyState", "LMTrace", "posed", "total_energy", "frame_residuals", "linearise",
           "lm_solve", "pose_gauss_newton"]


@dataclass(frozen=True)
class SolverSettings:
    """Energy and step-control settings (metres, radians; weights relative to a mean squared distance)."""

    tau: float = TAU  # used when pairs are made (find_pairs); the mode then stays with the pair
    robust: str = "huber"
    delta: float = 0.02
    shape_prior: float = 1e-6
    pose_prior: float | tuple[float, ...] = 0.0  # scalar, or one weight per DoF (31,)
    damping: float = 1e-3
    damping_up: float = 4.0
    damping_down: float = 0.3
    damping_min: float = 1e-7
    damping_max: float = 1e6
    check_every: int = 4
    rtol: float = 1e-4
    limits: bool = True
    active_shape: int | None = None  # optimise only the first n shape components (others frozen)


class BodyState(NamedTuple):
    """shape (1, S) or None when the rest mesh is fixed; poses (K, 31)."""

    shape: torch.Tensor | None
    poses: torch.Tensor


class LMTrace(NamedTuple):
    """Per-iteration robust energy (iterations,), damping (iterations,), accepted (iterations,) bool
    (tensors, synced only when read), and the iteration count actually run."""

    energy: torch.Tensor
    damping: torch.Tensor
    accepted: torch.Tensor
    iterations: int


def posed(model, state: BodyState, rest_vertices: torch.Tensor | None = None):
    """BodyOutput of all K frames: vertices (K, P, 3), normals (K, P, 3)."""
    K = state.poses.shape[0]
    if state.shape is None:
        return model.pose_rest(rest_vertices.expand(K, -1, -1), state.poses)
    return model(state.shape.expand(K, -1), state.poses)


def pose_prior_weights(s: SolverSettings, dtype=torch.float32, device=None) -> torch.Tensor | None:
    """Per-DoF pose prior weights (31,) or None when there is no pose prior."""
    if isinstance(s.pose_prior, (int, float)):
        if s.pose_prior <= 0:
            return None
        w = torch.zeros(sk.NUM_DOF, dtype=dtype, device=device)
        w[4:] = float(s.pose_prior)
        return w
    w = torch.as_tensor(s.pose_prior, dtype=dtype, device=device)
    if w.shape != (sk.NUM_DOF,):
        raise ValueError(f"pose_prior must be a scalar or {sk.NUM_DOF} weights, got shape {tuple(w.shape)}")
    return w if bool((w > 0).any()) else None


def _prior(state: BodyState, ref_poses: torch.Tensor | None, s: SolverSettings) -> torch.Tensor:
    e = state.poses.new_zeros(())
    if state.shape is not None and s.shape_prior > 0:
        e = e + 0.5 * s.shape_prior * (state.shape ** 2).sum()
    w = None if ref_poses is None else pose_prior_weights(s, state.poses.dtype, state.poses.device)
    if w is not None:
        e = e + 0.5 * (w * (state.poses - ref_poses) ** 2).sum()
    return e


def total_energy(model, state: BodyState, pairs: Sequence[Pairs], settings: SolverSettings,
                 rest_vertices: torch.Tensor | None = None, out=None, ref_poses: torch.Tensor | None = None,
                 layouts: Sequence[RowLayout] | None = None) -> torch.Tensor:
    """Robust energy () of all frames plus priors; ``out`` reuses a forward pass of ``state``."""
    out = posed(model, state, rest_vertices) if out is None else out
    layouts = [row_layout(p) for p in pairs] if layouts is None else layouts
    return _energy(state, pairs, frame_residuals(out, pairs, layouts), settings, ref_poses)


def frame_residuals(out, pairs: Sequence[Pairs], layouts: Sequence[RowLayout]) -> list[Residuals]:
    """Per frame the :class:`~.energy.Residuals` of its pairs at a forward pass ``out`` (vertices
    and normals (K, P, 3)): what both the energy and the linearisation read."""
    return [residuals(pair_points(out.vertices[k], p), pair_normals(out.normals[k], p), p, lay)
            for k, (p, lay) in enumerate(zip(pairs, layouts))]


def _energy(state: BodyState, pairs: Sequence[Pairs], res: Sequence[Residuals], settings: SolverSettings,
            ref_poses: torch.Tensor | None) -> torch.Tensor:
    """Robust energy () of the frames' residuals ``res`` plus the priors at ``state``
    (per frame :func:`~.energy.frame_energy`, from residuals already made)."""
    e = sum((p.weights * robust_cost(r.distance, settings.robust, settings.delta)).sum() for p, r in zip(pairs, res))
    return e + _prior(state, ref_poses, settings)


def _vertex_jacobian(model, state: BodyState, k: int, ids: torch.Tensor,
                     rest_vertices: torch.Tensor | None) -> torch.Tensor:
    """(V, 3, D) derivatives of frame k's vertices ``ids``: D = S + 31 (shape first) or 31."""
    pose = state.poses[k:k + 1]
    if state.shape is None:
        return model.pose_jacobian_rest(rest_vertices[:1], pose, ids).vertices_pose[0]
    jac = model.jacobian(state.shape, pose, ids)
    return torch.cat([jac.vertices_shape[0], jac.vertices_pose[0]], -1)


def linearise(model, state: BodyState, pairs: Sequence[Pairs], settings: SolverSettings, out,
              rest_vertices: torch.Tensor | None = None, ref_poses: torch.Tensor | None = None,
              layouts: Sequence[RowLayout] | None = None,
              res: Sequence[Residuals] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton system (H (N, N), g (N,)) of all frames at ``state`` (``out`` its forward pass;
    ``res``: its :func:`frame_residuals` when already made, then ``out`` is not read).

    Unknowns: [phi (S), chi_1 (31), ..., chi_K (31)], N = S + 31 K (S = 0 when the shape is fixed).
    """
    K = state.poses.shape[0]
    S = 0 if state.shape is None else state.shape.shape[-1]
    N = S + 31 * K
    dt = state.poses.dtype
    H = torch.zeros(N, N, dtype=dt, device=state.poses.device)
    g = torch.zeros(N, dtype=dt, device=state.poses.device)
    layouts = [row_layout(p) for p in pairs] if layouts is None else layouts
    res = frame_residuals(out, pairs, layouts) if res is None else res
    for k, (p, lay, r) in enumerate(zip(pairs, layouts, res)):
        w = (p.weights * robust_weights(r.distance, settings.robust, settings.delta))[lay.pair]
        rows = jacobian_rows(_vertex_jacobian(model, state, k, p.vertex_ids, rest_vertices), r, p, lay)
        ne = normal_equations(rows, r, w)
        idx = torch.cat([torch.arange(S), S + 31 * k + torch.arange(31)]).to(H.device)
        H.index_put_((idx[:, None], idx[None]), ne.H, accumulate=True)
        g.index_add_(0, idx, ne.g)
    if S and settings.shape_prior > 0:
        H[:S, :S] += settings.shape_prior * torch.eye(S, dtype=dt, device=H.device)
        g[:S] += settings.shape_prior * state.shape[0]
    w = None if ref_poses is None else pose_prior_weights(settings, dt, H.device)
    if w is not None:
        d = S + torch.arange(31 * K, device=H.device)
        H[d, d] += w.repeat(K)
        g[S:] += (w * (state.poses - ref_poses)).reshape(-1)
    if S and settings.active_shape is not None and settings.active_shape < S:
        # frozen components: decouple them and give them a zero step
        a = settings.active_shape
        H[a:S, :] = 0
        H[:, a:S] = 0
        H[a:S, a:S] = torch.eye(S - a, dtype=dt, device=H.device)
        g[a:S] = 0
    return H, g


def _damped_step(H: torch.Tensor, g: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    """Solve (H + mu (diag H + eps)) delta = -g by Cholesky (no host sync; a failed factorisation
    yields a zero step, which the energy test then rejects and the damping grows)."""
    d = H.diagonal().clamp_min(0) + 1e-12 * H.diagonal().abs().max().clamp_min(1e-30)
    A = H + torch.diag_embed(mu * d)
    L, info = torch.linalg.cholesky_ex(A)
    step = -torch.cholesky_solve(g[:, None], L)[:, 0]
    return torch.where((info == 0) & torch.isfinite(step).all(), step, torch.zeros_like(step))


def _apply_step(state: BodyState, step: torch.Tensor, limits) -> BodyState:
    S = 0 if state.shape is None else state.shape.shape[-1]
    shape = None if state.shape is None else state.shape + step[:S][None]
    poses = state.poses + step[S:].reshape(state.poses.shape)
    if limits is not None:
        poses = torch.maximum(torch.minimum(poses, limits[1]), limits[0])
    return BodyState(shape, poses)


def _select(accept: torch.Tensor, a, b):
    """Elementwise choice between two states / outputs (None passes through)."""
    if a is None:
        return None
    if isinstance(a, tuple):
        return type(a)(*(_select(accept, x, y) for x, y in zip(a, b)))
    return torch.where(accept, a, b)


def lm_solve(model, state: BodyState, pairs: Sequence[Pairs], settings: SolverSettings = SolverSettings(),
             iterations: int = 10, *, rest_vertices: torch.Tensor | None = None,
             ref_poses: torch.Tensor | None = None, damping: torch.Tensor | None = None, out=None
             ) -> tuple[BodyState, LMTrace, torch.Tensor]:
    """Run up to ``iterations`` LM iterations at fixed pairs (one per frame).

    state: BodyState (shape (1, S) or None with ``rest_vertices`` (1, P, 3)), poses (K, 31);
    ``out``: its forward pass (:func:`posed`) when the caller has it (used unless the joint
    limits move the state). Returns (new state, trace, damping () to carry into the next ICP round).

    The residuals of the state (and of every candidate) are made once and serve both its
    energy and, when accepted, its linearisation.
    """
    dt, dev = state.poses.dtype, state.poses.device
    limits = sk.dof_limits(dt, dev) if settings.limits else None
    if limits is not None:
        clamped = torch.maximum(torch.minimum(state.poses, limits[1]), limits[0])
        if out is not None and not torch.equal(clamped, state.poses):
            out = None
        state = BodyState(state.shape, clamped)
    mu = torch.as_tensor(settings.damping, dtype=dt, device=dev) if damping is None else damping
    layouts = [row_layout(p) for p in pairs]
    res = frame_residuals(posed(model, state, rest_vertices) if out is None else out, pairs, layouts)
    E = _energy(state, pairs, res, settings, ref_poses)
    energies, mus, accepted = [], [], []
    last_check = E
    it = 0
    for it in range(1, iterations + 1):
        H, g = linearise(model, state, pairs, settings, None, rest_vertices, ref_poses, layouts, res=res)
        cand = _apply_step(state, _damped_step(H, g, mu), limits)
        res_c = frame_residuals(posed(model, cand, rest_vertices), pairs, layouts)
        E_c = _energy(cand, pairs, res_c, settings, ref_poses)
        acc = E_c < E
        state = _select(acc, cand, state)
        res = [_select(acc, a, b) for a, b in zip(res_c, res)]
        E = torch.where(acc, E_c, E)
        mu = torch.where(acc, mu * settings.damping_down, mu * settings.damping_up).clamp(
            settings.damping_min, settings.damping_max)
        energies.append(E), mus.append(mu), accepted.append(acc)
        if it % settings.check_every == 0 and it < iterations:
            # one host sync per check: stop when the energy no longer decreases noticeably
            if float(last_check - E) <= settings.rtol * float(last_check):
                break
            last_check = E
    trace = LMTrace(torch.stack(energies) if energies else E[None], torch.stack(mus) if mus else mu[None],
                    torch.stack(accepted) if accepted else torch.zeros(1, dtype=torch.bool), it)
    return state, trace, mu


def pose_gauss_newton(model, rest_vertices: torch.Tensor, poses: torch.Tensor, pairs: Sequence[Pairs],
                      settings: SolverSettings = SolverSettings(), iterations: int = 3,
                      ref_poses: torch.Tensor | None = None) -> tuple[torch.Tensor, LMTrace]:
    """Pose-only LM (shape fixed): the tracker's local optimisation.

    rest_vertices (1, P, 3) the actor's rest mesh; poses (K, 31); pairs one per frame.
    Returns (poses (K, 31), trace).
    """
    state, trace, _ = lm_solve(model, BodyState(None, poses), pairs, settings, iterations,
                               rest_vertices=rest_vertices, ref_poses=ref_poses)
    return state.poses, trace


"""The d_tau fitting energy (paper Eqs. 2-5) with analytic Jacobians and normal equations.

For a pair with mesh point M (a vertex, or a point on a triangle with barycentrics b
on corners c_1..c_3), cloud point T and mesh normal N (the pair's barycentric blend
of vertex normals, re-normalised):

    d_point  = ||M - T||                      (Eq. 2)
    d_normal = <M - T, N>                     (Eq. 3)
    d_tau    = d_point if ||M - T|| > tau else d_normal      (Eq. 4), tau = 15 mm

The mode is decided when the pair is made (:attr:`Pairs.point`) and kept with it, so
within one ICP round the energy is a smooth least-squares problem.

Residual rows: a plane pair gives one row a . (M - T) with a = N; a point pair gives
three rows with a = e_x, e_y, e_z. Every row is linear in the three corner vertices,
row = sum_k b_k a . V_{c_k}, so the Jacobian of all rows w.r.t. the parameters is
S @ Jv, where Jv (3V, D) stacks the vertex Jacobians of the frame and S (R, 3V) is a
sparse matrix with 9 entries b_k a_c per row (column 3 c_k + c). S is built as CSR
(indices fixed per round, values recomputed per iteration); its product with Jv costs
9 R D multiply-adds, then H = Rows^T W Rows is one dense GEMM.

The energy sums a robust cost of d_tau over all pairs of all frames (Eq. 5, squared and
robustified: least squares needs squares, and Huber / truncation tames sensor outliers):

    E = sum_pairs  w_pair * rho(d_tau)  (+ priors, see :mod:`.solver`)

with per-pair weights from :class:`~.correspondences.Pairs` and rho Huber (0.5 d^2
below ``delta``); IRLS weights rho'(d)/d enter the normal equations.

Derivative conventions: the normals and the IRLS weights are held constant within one
solver iteration (their derivatives are neglected) and re-evaluated at the next one;
the mode is held for the ICP round. So Rows is exactly the derivative of the residuals
at frozen (normals, weights), and the tests check g = Rows^T W r against autograd of
0.5 * sum w r^2 in float64.

Glossary: n pairs, R residual rows, V vertices of a frame's pairs, D parameters.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch

from .correspondences import Pairs

__all__ = ["TAU", "RowLayout", "Residuals", "NormalEquations", "row_layout", "pair_points", "pair_normals",
           "residuals", "d_tau", "robust_weights", "robust_cost", "jacobian_rows", "normal_equations",
           "frame_energy"]

#: Paper's switch distance between point-to-plane and point-to-point (metres).
TAU = 0.015


class RowLayout(NamedTuple):
    """Residual rows of a frame's pairs (fixed per ICP round).

    pair (R,) long: the pair of each row; comp (R,) long: 0..2 for point rows (the
    coordinate), -1 for plane rows; cols (R * 9,) long: CSR column indices into the
    stacked vertex Jacobian (3V, D); crow (R + 1,) long: CSR row pointers.
    """

    pair: torch.Tensor
    comp: torch.Tensor
    cols: torch.Tensor
    crow: torch.Tensor

    @property
    def num_rows(self) -> int:
        return self.pair.shape[0]


class Residuals(NamedTuple):
    """values (R,) row residuals; coef (R, 3) the row directions a (unit normal or axis);
    distance (n,) |d_tau| per pair; diff (n, 3) M - T."""

    values: torch.Tensor
    coef: torch.Tensor
    distance: torch.Tensor
    diff: torch.Tensor


class NormalEquations(NamedTuple):
    """Gauss-Newton system of one frame: H (D, D) = Rows^T W Rows, g (D,) = Rows^T W r, and the
    IRLS-weighted quadratic energy () = 0.5 r^T W r."""

    H: torch.Tensor
    g: torch.Tensor
    energy: torch.Tensor


def row_layout(pairs: Pairs) -> RowLayout:
    """Row layout of ``pairs``: one row per plane pair, three per point pair."""
    dev = pairs.corners.device
    n = pairs.num_pairs
    reps = torch.where(pairs.point, 3, 1)
    pair = torch.repeat_interleave(torch.arange(n, device=dev), reps)
    start = torch.cumsum(reps, 0) - reps
    rank = torch.arange(pair.numel(), device=dev) - start[pair]
    comp = torch.where(pairs.point[pair], rank, -1)
    cols = (3 * pairs.corners[pair][:, :, None] + torch.arange(3, device=dev)).reshape(-1)
    crow = torch.arange(0, 9 * pair.numel() + 1, 9, device=dev)
    return RowLayout(pair, comp, cols, crow)


def pair_points(vertices: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """Mesh points (n, 3) of the pairs, from the frame's vertices (P, 3)."""
    v = vertices[pairs.vertex_ids]  # (V, 3)
    return torch.einsum("nk,nkc->nc", pairs.bary.to(v.dtype), v[pairs.corners])


def pair_normals(normals: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """Unit normals (n, 3) at the pairs' mesh points (blended vertex normals), detached."""
    n = normals.detach()[pairs.vertex_ids]
    b = torch.einsum("nk,nkc->nc", pairs.bary.to(n.dtype), n[pairs.corners])
    return b / b.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def residuals(points: torch.Tensor, normals: torch.Tensor, pairs: Pairs, layout: RowLayout) -> Residuals:
    """Row residuals of mesh points (n, 3) with unit normals (n, 3) (detached) against the targets."""
    diff = points - pairs.targets.to(points.dtype)
    normals = normals.detach().to(points.dtype)
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    plane = layout.comp < 0
    coef = torch.where(plane[:, None], normals[layout.pair], eye[layout.comp.clamp_min(0)])
    values = (coef * diff[layout.pair]).sum(-1)
    plane_d = (diff * normals).sum(-1).abs()
    distance = torch.where(pairs.point, diff.norm(dim=-1), plane_d)
    return Residuals(values, coef, distance, diff)


def d_tau(points: torch.Tensor, normals: torch.Tensor, targets: torch.Tensor, tau: float = TAU) -> torch.Tensor:
    """|d_tau| (n,) of Eq. 4 with the mode chosen by the current distance (for statistics)."""
    diff = points - targets
    dist = diff.norm(dim=-1)
    return torch.where(dist > tau, dist, (diff * normals).sum(-1).abs())


def robust_weights(distance: torch.Tensor, kind: str = "huber", delta: float = 0.02) -> torch.Tensor:
    """IRLS weights rho'(d)/d (n,) for distances (n,) >= 0: 1 below ``delta``; beyond it
    delta/d (Huber), 0 ("truncated"), or 1 ("none")."""
    d = distance.detach()
    if kind == "huber":
        return torch.where(d <= delta, torch.ones_like(d), delta / d.clamp_min(1e-12))
    if kind == "truncated":
        return (d <= delta).to(d.dtype)
    if kind == "none":
        return torch.ones_like(d)
    raise ValueError(f"robust kind must be 'huber', 'truncated' or 'none', got {kind!r}")


def robust_cost(distance: torch.Tensor, kind: str = "huber", delta: float = 0.02) -> torch.Tensor:
    """rho(d) (n,): 0.5 d^2 below ``delta``; delta (d - delta/2) (Huber), 0.5 delta^2
    (truncated) or 0.5 d^2 ("none") beyond it."""
    d = distance
    quad = 0.5 * d * d
    if kind == "huber":
        return torch.where(d <= delta, quad, delta * (d - 0.5 * delta))
    if kind == "truncated":
        return torch.where(d <= delta, quad, torch.full_like(d, 0.5 * delta * delta))
    if kind == "none":
        return quad
    raise ValueError(f"robust kind must be 'huber', 'truncated' or 'none', got {kind!r}")


def frame_energy(vertices: torch.Tensor, normals: torch.Tensor, pairs: Pairs, layout: RowLayout, *,
                 robust: str = "huber", delta: float = 0.02) -> torch.Tensor:
    """Robust energy () of one frame: sum w_pair rho(d_tau). vertices, normals (P, 3)."""
    res = residuals(pair_points(vertices, pairs), pair_normals(normals, pairs), pairs, layout)
    return (pairs.weights * robust_cost(res.distance, robust, delta)).sum()


def jacobian_rows(vertex_jacobian: torch.Tensor, res: Residuals, pairs: Pairs, layout: RowLayout) -> torch.Tensor:
    """d(row residuals)/dx (R, D) from vertex Jacobians (V, 3, D) of ``pairs.vertex_ids``."""
    V, _, D = vertex_jacobian.shape
    b = pairs.bary.to(vertex_jacobian.dtype)[layout.pair]  # (R, 3)
    vals = (b[:, :, None] * res.coef.to(b.dtype)[:, None, :]).reshape(-1)
    with warnings.catch_warnings():  # CSR support is labelled beta; the product used here is stable
        warnings.simplefilter("ignore", UserWarning)
        S = torch.sparse_csr_tensor(layout.crow, layout.cols, vals, (layout.num_rows, 3 * V),
                                    check_invariants=False)
        return S @ vertex_jacobian.reshape(3 * V, D)


def normal_equations(rows: torch.Tensor, res: Residuals, row_weights: torch.Tensor) -> NormalEquations:
    """H = Rows^T W Rows (D, D), g = Rows^T W r (D,) for Jacobian rows (R, D), residuals and
    row weights (R,) (pair weight x IRLS weight)."""
    wr = rows * row_weights[:, None]
    H = wr.T @ rows
    g = wr.T @ res.values
    return NormalEquations(H, g, 0.5 * (row_weights * res.values * res.values).sum())

"""Free-space term of the local optimisation: model points where the depth shows nothing.

The data terms of :mod:`.local_opt` pull the model onto the observed points but say
nothing about a limb that swings into empty space (over the background the mesh has no
data pair). This term does: a tracking vertex that projects onto a background pixel where
the depth shows free space (no return, or a surface the segmentation removed lying well
behind the vertex) is paired with its own position moved, at its own depth, by the
distance to the silhouette down the image's distance map (towards the nearest person pixel). Its residual is the offset in the image plane,
in metres:

    r_i = P (v_i - t_i),   P = I - a a^T,

``a`` the camera's optical axis in model space (so the term never pulls along the line of
sight, which it cannot observe). Vertices outside the image or the depth range, within
``margin_px`` of the silhouette (ragged segmentation edges) or behind an observed surface
give no pair (unobserved or occluded). Weights: ``weight / (in-view vertices)`` times
Huber IRLS weights, so the term is a mean over the vertices the camera could see, like the
data terms of :func:`.local_opt.make_pairs`. Ganapathi et al. 2012's free-space constraint
and Wei et al. 2012's silhouette term are the same idea.

The pairs are built once per Gauss-Newton iteration and held fixed for the step's
acceptance test, like the data pairs.

Shapes: B streams, M tracking vertices, K = M (pairs padded with weight 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..fit.correspondences import in_view
from ..fit.energy import robust_cost, robust_weights

__all__ = ["FreeSpaceConfig", "FreeSpacePairs", "silhouette_distance", "toward_silhouette", "free_space_pairs",
           "free_space_system", "free_space_energy"]


@dataclass(frozen=True)
class FreeSpaceConfig:
    """Settings of the free-space term (metres, pixels); ``weight`` 0 turns it off."""

    #: weight relative to the data terms (each of which sums to 1 over its pairs)
    weight: float = 0.0
    #: silhouette distances below this many pixels are free (segmentation edges are ragged)
    margin_px: float = 1.5
    #: a removed surface (floor, wall) within this distance behind the vertex is contact, not free space;
    #: an observed surface nearer than the vertex by more than this occludes it
    occlusion_tol: float = 0.06
    #: Huber threshold of the residual
    delta: float = 0.03


class FreeSpacePairs(NamedTuple):
    """vertex (B, M) long index into the tracking vertices; target (B, M, 3) model space;
    axis (B, 3) the optical axis in model space; weight (B, M) (0: no pair)."""

    vertex: torch.Tensor
    target: torch.Tensor
    axis: torch.Tensor
    weight: torch.Tensor


def silhouette_distance(mask: torch.Tensor) -> torch.Tensor:
    """Distance (H, W) float32 in pixels from every pixel to the nearest foreground pixel of
    mask (H, W) bool (0 on the foreground; a large value everywhere when it is empty); the tracker
    keeps it per observation as ``Observation.background_px``."""
    import cv2

    m = mask.detach().cpu().numpy()
    if not m.any():
        return torch.full(m.shape, float(max(m.shape)), dtype=torch.float32)
    return torch.from_numpy(cv2.distanceTransform((~m).astype("uint8"), cv2.DIST_L2, cv2.DIST_MASK_PRECISE))


def toward_silhouette(dist: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """Unit image directions (..., 2) (column, row) from pixels (rows, cols) (...) long down the
    distance map (H, W), i.e. towards the nearest foreground pixel (central differences,
    one-sided at the border; zero where the map is flat)."""
    H, W = dist.shape
    d = dist.to(torch.float64)
    gx = d[rows, (cols + 1).clamp(max=W - 1)] - d[rows, (cols - 1).clamp(min=0)]
    gy = d[(rows + 1).clamp(max=H - 1), cols] - d[(rows - 1).clamp(min=0), cols]
    g = -torch.stack((gx, gy), dim=-1)
    return g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _stream_pairs(v: torch.Tensor, obs, cfg: FreeSpaceConfig, dist: torch.Tensor):
    """One stream: (target (M, 3) model space, active (M,) bool, in-view count). The target is
    the vertex moved, at its own depth, by the silhouette distance down the distance map."""
    cam = obs.camera
    world = obs.space.to_world(v)
    proj = cam.project(world)
    inside = in_view(proj, cam, depth_range=obs.depth_range)
    H, W = obs.depth.shape
    u = proj.pixels[..., 0].round().long().clamp(0, W - 1)
    r = proj.pixels[..., 1].round().long().clamp(0, H - 1)
    z = proj.depth
    dpx = dist.to(v)[r, u]
    free = (obs.depth.to(v)[r, u] <= 0) & (dpx > cfg.margin_px)
    if obs.raw_depth is not None:  # a removed surface at or in front of the vertex: contact or occlusion
        raw = obs.raw_depth.to(v)[r, u]
        free = free & ~((raw > 0) & (z >= raw - cfg.occlusion_tol))
    active = inside & free
    step = toward_silhouette(dist, r, u).to(v) * dpx[..., None]
    pix = proj.pixels + step
    x = (pix[..., 0] - cam.cx) * z / cam.fx
    y = (pix[..., 1] - cam.cy) * z / cam.fy
    target_world = cam.camera_to_world(torch.stack((x, y, z), dim=-1).to(world))
    return obs.space.to_model(target_world).to(v), active, int(inside.sum())


def free_space_pairs(vertices: torch.Tensor, observations: Sequence, cfg: FreeSpaceConfig) -> FreeSpacePairs:
    """Pairs of B streams at tracking vertices (B, M, 3) model space (each observation's
    ``background_px`` distance map, computed on first use)."""
    v = vertices.detach()
    B, M, _ = v.shape
    target = torch.zeros_like(v)
    weight = torch.zeros(B, M, dtype=v.dtype, device=v.device)
    axis = torch.zeros(B, 3, dtype=v.dtype, device=v.device)
    for b, obs in enumerate(observations):
        dist = obs.background_map()
        t, active, n_in = _stream_pairs(v[b], obs, cfg, dist)
        target[b] = t
        weight[b] = active.to(v.dtype) * cfg.weight / max(n_in, 1)
        R_wc = obs.camera.T_world_from_cam[:3, :3].to(v)
        a_model = obs.space.to_model(obs.camera.position.to(v) + R_wc[:, 2]) - obs.space.to_model(
            obs.camera.position.to(v))
        axis[b] = a_model / a_model.norm().clamp_min(1e-12)
    return FreeSpacePairs(torch.arange(M, device=v.device).expand(B, M), target, axis, weight)


def _residuals(vertices: torch.Tensor, pairs: FreeSpacePairs) -> torch.Tensor:
    """r (B, M, 3) = P (v - t) with P projecting out the optical axis."""
    diff = vertices.gather(1, pairs.vertex[..., None].expand(-1, -1, 3)) - pairs.target.to(vertices)
    a = pairs.axis.to(vertices)[:, None, :]
    return diff - (diff * a).sum(-1, keepdim=True) * a


def free_space_energy(vertices: torch.Tensor, pairs: FreeSpacePairs, cfg: FreeSpaceConfig) -> torch.Tensor:
    """Robust energy (B,) sum_i w_i rho(|r_i|) at tracking vertices (B, M, 3)."""
    d = _residuals(vertices, pairs).norm(dim=-1)
    return (pairs.weight * robust_cost(d, "huber", cfg.delta)).sum(1)


def free_space_system(vertices: torch.Tensor, jacobian: torch.Tensor, pairs: FreeSpacePairs,
                      cfg: FreeSpaceConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton contribution: H (B, D, D) = sum_i w_i J_i^T P J_i, g (B, D) = sum_i w_i J_i^T r_i
    (w_i with the IRLS weight of |r_i|) and the energy (B,), for vertices (B, M, 3) with their
    pose Jacobian (B, M, 3, D)."""
    r = _residuals(vertices, pairs)
    d = r.norm(dim=-1)
    w = pairs.weight * robust_weights(d, "huber", cfg.delta)
    J = jacobian.gather(1, pairs.vertex[..., None, None].expand(-1, -1, *jacobian.shape[2:]))
    a = pairs.axis.to(J)
    PJ = J - a[:, None, :, None] * torch.einsum("bc,bmcd->bmd", a, J)[:, :, None, :]
    B, M = w.shape
    PJf = PJ.reshape(B, M * 3, -1)
    w3 = w.repeat_interleave(3, dim=1)[..., None]
    H = (PJf * w3).transpose(1, 2) @ PJf
    g = ((PJf * w3).transpose(1, 2) @ r.reshape(B, M * 3, 1))[..., 0]
    energy = (pairs.weight * robust_cost(d, "huber", cfg.delta)).sum(1)
    return H, g, energy

"""Foreground (person) segmentation of one depth frame.

Steps (camera frame throughout):

1. **Range gate**: keep depths in ``[min_depth, max_depth]``.
2. **Floor**: with ``floor="extrinsics"`` the world plane z = 0 is moved into
   the camera frame; with ``"ransac"`` a plane whose normal is within
   ``floor_max_tilt_deg`` of "up" (world +Z if the camera has extrinsics, else
   the camera's -y) is fitted by RANSAC and refined by least squares;
   ``"auto"`` uses the extrinsics when the camera has any. Points on the
   camera's far side of the plane or within ``max(plane_tol, plane_tol_rel z^2)``
   of it are removed (the tolerance grows like the Kinect's depth noise).
   RANSAC hypotheses are triplets of nearby pixels, scored on a subsample.
3. **Background planes** (walls): up to ``max_background_planes`` more RANSAC
   planes, each accepted only if its inliers span at least
   ``min_plane_extent`` metres in both in-plane directions (a torso does not).
4. **Components**: pixels whose depth jumps by more than
   ``max(depth_jump, depth_jump_rel * z^2)`` to a 4-neighbour are set aside,
   the rest is labelled with ``cv2.connectedComponents`` (4-connectivity), set-aside pixels rejoin the neighbouring component of
   closest depth, and the component with most pixels wins (it must cover
   ``min_area_m2``). Smaller components join it when they border it from the
   front along their shared outline (limbs held in front of the body, less than
   ``merge_max_jump`` nearer) or come within ``merge_radius`` of it in 3D without
   lying behind it (a hand whose forearm has no depth).

An empty or person-free frame gives ``person_found=False`` and a reason, not an
exception. Shapes: depth (H, W); points (N, 3) in the camera frame, row-major
pixel order of ``mask``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import torch

from ..errors import TorchtrackError
from .camera import PinholeCamera
from .scene import Plane, floor_plane

__all__ = ["SegmentConfig", "Segmentation", "segment_foreground", "fit_plane_ransac", "plane_extent"]


@dataclass(frozen=True)
class SegmentConfig:
    """Settings of :func:`segment_foreground` (metres, degrees, pixels); the steps they belong
    to are described in the module docstring."""

    #: range gate (step 1): camera-z depths outside [min_depth, max_depth] are dropped
    min_depth: float = 0.4
    max_depth: float = 4.5
    #: the floor (step 2): "auto" (the extrinsics when the camera has any, else RANSAC),
    #: "extrinsics" (the world plane z = 0), "ransac", None (keep it) or a :class:`Plane` in
    #: the camera frame
    floor: str | Plane | None = "auto"
    #: at most this many background planes (walls, step 3) are removed after the floor
    max_background_planes: int = 2
    #: plane inlier distance max(plane_tol, plane_tol_rel * z^2): it grows like Kinect noise
    plane_tol: float = 0.03
    plane_tol_rel: float = 0.006
    #: a RANSAC floor's normal lies within this angle of "up"
    floor_max_tilt_deg: float = 40.0
    #: a fitted plane is accepted only if its inliers span this much in both in-plane directions
    min_plane_extent: float = 1.0
    #: a 4-neighbour depth step above max(depth_jump, depth_jump_rel * z^2) separates components (step 4)
    depth_jump: float = 0.05
    depth_jump_rel: float = 0.03
    #: fewest pixels in range, and in the largest component, for a person
    min_points: int = 200
    #: the largest component must cover at least this area (square metres at its depth)
    min_area_m2: float = 0.02
    #: a smaller component bordering the person from the front, less than this nearer, joins it
    merge_max_jump: float = 0.8
    #: a smaller component within this 3D distance of the person, not behind it, joins it (0: off)
    merge_radius: float = 0.3
    #: planes are fitted on at most this many random pixels
    fit_points: int = 20000
    #: seed of the RANSAC sampling (the result is deterministic per frame and seed)
    seed: int = 0


class Segmentation(NamedTuple):
    """points (N, 3) camera frame; mask (H, W) bool; person_found; removed planes (camera
    frame); reason: why no person was found ('' when one was)."""

    points: torch.Tensor
    mask: torch.Tensor
    person_found: bool
    planes: tuple[Plane, ...]
    reason: str


def _dot3(points: np.ndarray, n: np.ndarray) -> np.ndarray:
    """points (..., 3) . n (3,) or (3, K) -> (...) or (..., K), by broadcasting: on small
    matrices a threaded BLAS call costs more than it saves on a busy 2-core machine."""
    p = points[..., None]
    return p[..., 0, :] * n[0] + p[..., 1, :] * n[1] + p[..., 2, :] * n[2] if n.ndim == 2 else \
        points[..., 0] * n[0] + points[..., 1] * n[1] + points[..., 2] * n[2]


def _orient_towards_camera(n: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    # Camera at the origin: its signed distance is -d; make it positive.
    return (-n, -d) if d > 0 else (n, d)


def fit_plane_ransac(points: np.ndarray, tol, rng: np.random.Generator, *, iters: int = 256,
                     sample: int = 1000, up: np.ndarray | None = None, max_tilt_deg: float = 90.0,
                     triplets: np.ndarray | None = None) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Best plane n . x = d through points (M, 3): returns (n (3,), d, inlier mask (M,)) or None.

    ``tol`` is a scalar or per-point (M,) inlier distance. ``up`` with ``max_tilt_deg``
    restricts the normal's direction. The normal points towards the camera (origin).
    Hypotheses come from ``triplets`` (K, 3, 3) if given, else from ``iters`` random
    point triplets; they are scored on a random subsample, the winner refined by least
    squares.
    """
    M = len(points)
    if M < 3:
        return None
    tol = np.broadcast_to(np.asarray(tol, dtype=points.dtype), (M,))
    pick = rng.integers(0, M, size=min(M, sample))
    sub, sub_tol = points[pick], tol[pick]
    tri = points[rng.integers(0, M, size=(iters, 3))] if triplets is None else triplets
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, tri = n[ok] / norm[ok, None], tri[ok]
    cos_max = math.cos(math.radians(max_tilt_deg))
    if up is not None:
        keep = np.abs(n @ up) >= cos_max
        n, tri = n[keep], tri[keep]
    if len(n) == 0:
        return None
    d = (n * tri[:, 0]).sum(1)
    scores = np.count_nonzero(np.abs(_dot3(sub, n.T) - d) < sub_tol[:, None], axis=0)
    best = int(np.argmax(scores))
    nb, db = n[best], float(d[best])
    for _ in range(2):                                 # least-squares refinement on the inliers
        inl = np.abs(_dot3(points, nb) - db) < tol
        if inl.sum() < 3:
            break
        c = points[inl].mean(0)
        x = points[inl] - c
        cand = np.linalg.eigh(x.T @ x)[1][:, 0]        # smallest-variance direction
        if up is not None and abs(cand @ up) < cos_max:
            break
        nb, db = cand, float(cand @ c)
    nb, db = _orient_towards_camera(nb, db)
    return nb, db, np.abs(_dot3(points, nb) - db) < tol


def plane_extent(points: np.ndarray, n: np.ndarray) -> tuple[float, float]:
    """(smaller, larger) 5th-95th percentile spans of points (M, 3) along the two in-plane
    principal axes."""
    if len(points) < 10:
        return 0.0, 0.0
    c = points - points.mean(0)
    c = c - np.outer(_dot3(c, n), n)
    axes = np.linalg.eigh(c.T @ c)[1][:, 1:]                      # the two in-plane directions
    lo, hi = np.percentile(_dot3(c, axes), [5, 95], axis=0)
    spans = hi - lo
    return float(spans.min()), float(spans.max())


def _jump_free_components(z: np.ndarray, mask: np.ndarray, thr: np.ndarray) -> np.ndarray:
    """Labels (H, W) int32 (0 = background) of 4-connected components of mask (H, W) that do
    not cross depth jumps larger than thr (H, W)."""
    import cv2

    H, W = z.shape
    zm = np.where(mask, z, np.float32(np.nan))
    with np.errstate(invalid="ignore"):
        jx = np.abs(zm[:, 1:] - zm[:, :-1]) > np.minimum(thr[:, 1:], thr[:, :-1])  # NaN: False
        jy = np.abs(zm[1:] - zm[:-1]) > np.minimum(thr[1:], thr[:-1])
    jumps = np.zeros_like(mask)
    jumps[:, 1:] |= jx
    jumps[:, :-1] |= jx
    jumps[1:] |= jy
    jumps[:-1] |= jy
    core = mask & ~jumps
    _, labels = cv2.connectedComponents(core.astype(np.uint8), connectivity=4)
    # Reattach the set-aside pixels, a few rounds, each to the 4-neighbour label of closest depth.
    pend = np.flatnonzero(mask & jumps)
    flat_lab, flat_z, flat_thr = labels.reshape(-1), z.reshape(-1), thr.reshape(-1)
    u, v = pend % W, pend // W
    nbs = np.stack([np.where(u + 1 < W, pend + 1, pend), np.where(u > 0, pend - 1, pend),
                    np.where(v + 1 < H, pend + W, pend), np.where(v > 0, pend - W, pend)], 1)
    for _ in range(3):
        if len(pend) == 0:
            break
        lab = flat_lab[nbs]                                          # (n, 4)
        dz = np.abs(flat_z[nbs] - flat_z[pend][:, None])
        dz[(lab == 0) | (dz > flat_thr[pend][:, None])] = np.inf
        k = dz.argmin(1)
        ok = np.isfinite(dz[np.arange(len(pend)), k])
        flat_lab[pend[ok]] = lab[np.arange(len(pend)), k][ok]
        pend, nbs = pend[~ok], nbs[~ok]
    return labels


def segment_foreground(depth: torch.Tensor, camera: PinholeCamera, config: SegmentConfig | None = None,
                       **overrides) -> Segmentation:
    """Isolate the person in depth (H, W) metres seen by ``camera``; see the module docstring.

    ``config`` (default :class:`SegmentConfig`) with ``overrides`` (its field names, e.g.
    ``floor=None``) replacing fields. Returns :class:`Segmentation`.
    """
    cfg = replace(config or _DEFAULT, **overrides) if overrides else (config or _DEFAULT)
    min_depth, max_depth, floor, min_points = cfg.min_depth, cfg.max_depth, cfg.floor, cfg.min_points
    plane_tol, plane_tol_rel, fit_points, seed = cfg.plane_tol, cfg.plane_tol_rel, cfg.fit_points, cfg.seed
    if depth.ndim != 2:
        raise TorchtrackError(f"segment_foreground takes one frame (H, W), got {tuple(depth.shape)}")
    camera.check_image(depth)
    z = depth.detach().cpu().float().numpy()
    H, W = z.shape
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z >= min_depth) & (z <= max_depth)
    z = np.where(valid, z, np.float32(0.0))
    pts = z[..., None] * camera.pixel_rays().numpy()                           # (H, W, 3) float32
    tol = np.maximum(plane_tol, plane_tol_rel * z * z).astype(np.float32)
    rng = np.random.default_rng(seed)
    planes: list[Plane] = []
    keep = valid.copy()

    def result(mask: np.ndarray, reason: str = "") -> Segmentation:
        m = torch.from_numpy(mask).to(depth.device)
        p = torch.from_numpy(pts[mask]).to(device=depth.device, dtype=depth.dtype)
        return Segmentation(p, m, not reason, tuple(planes), reason)

    def sample() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        idx = np.flatnonzero(keep)
        if len(idx) > fit_points:                      # with replacement: cheap, and enough
            idx = idx[rng.integers(0, len(idx), size=fit_points)]
        return pts.reshape(-1, 3)[idx], tol.reshape(-1)[idx], _local_triplets(idx, keep, pts, rng)

    def remove(plane: Plane) -> None:
        planes.append(plane)
        keep[...] &= ~(_dot3(pts, np.asarray(plane.normal, dtype=np.float32)) - plane.offset < tol)

    if valid.sum() < min_points:
        return result(np.zeros((H, W), bool), f"no person: only {int(valid.sum())} pixels in range "
                                              f"[{min_depth}, {max_depth}] m")
    fl = _floor_in_camera(floor, camera, *sample(), cfg.floor_max_tilt_deg, cfg.min_plane_extent, rng)
    if fl is not None:
        remove(fl)
    for _ in range(cfg.max_background_planes):
        if keep.sum() < min_points:
            break
        p, t, tri = sample()
        fit = fit_plane_ransac(p, t, rng, triplets=tri)
        if fit is None or plane_extent(p[fit[2]], fit[0])[0] < cfg.min_plane_extent:
            break
        remove(Plane(tuple(fit[0].tolist()), fit[1], "background"))
    thr = np.maximum(cfg.depth_jump, cfg.depth_jump_rel * z * z).astype(np.float32)
    labels = _jump_free_components(z, keep, thr)
    if labels.max() == 0:
        return result(np.zeros((H, W), bool), "no person: nothing left after removing the floor "
                                              "and background planes")
    count = np.bincount(labels.ravel())
    count[0] = 0
    best = int(np.argmax(count))
    if count[best] < min_points:
        return result(np.zeros((H, W), bool), f"no person: largest component has only "
                                              f"{int(count[best])} pixels")
    mask = _merge_occluders(labels, z, best, count, cfg.merge_max_jump)
    if cfg.merge_radius > 0:
        mask = _merge_nearby(labels, pts, mask, count, cfg.merge_radius)
    area = float((z[mask] ** 2).sum() / (camera.fx * camera.fy))
    if area < cfg.min_area_m2:
        return result(np.zeros((H, W), bool), f"no person: largest component covers {area:.3f} m^2")
    return result(mask)


_DEFAULT = SegmentConfig()


def _merge_occluders(labels: np.ndarray, z: np.ndarray, best: int, count: np.ndarray,
                     max_jump: float, rounds: int = 3) -> np.ndarray:
    """The winning component plus smaller components that border it from the front.

    A hand or forearm held in front of the body is cut off by the depth-jump rule; it
    touches the body in the image and lies nearer the camera along (nearly) all of
    the shared border, by less than ``max_jump``. Walls or people behind touch it from
    behind and stay out.
    """
    n = len(count)
    a_parts, b_parts, dz_parts = [], [], []
    for la, lb, za, zb in ((labels[:, :-1], labels[:, 1:], z[:, :-1], z[:, 1:]),
                           (labels[:-1], labels[1:], z[:-1], z[1:])):
        sel = (la != lb) & (la > 0) & (lb > 0)
        a, b, d = la[sel], lb[sel], za[sel] - zb[sel]
        a_parts += [a, b]
        b_parts += [b, a]
        dz_parts += [d, -d]                                  # dz > 0: b is in front of a
    a, b, dz = np.concatenate(a_parts), np.concatenate(b_parts), np.concatenate(dz_parts)
    inside = np.zeros(n, bool)
    inside[best] = True
    for _ in range(rounds):
        sel = inside[a] & ~inside[b]
        front = np.bincount(b[sel], weights=(dz[sel] > 0) & (dz[sel] < max_jump), minlength=n)
        total = np.bincount(b[sel], minlength=n)
        grow = (front >= 3) & (front >= 0.9 * total) & (count < count[best])
        if not grow.any():
            break
        inside |= grow
    inside[0] = False
    return inside[labels]


def _merge_nearby(labels: np.ndarray, pts: np.ndarray, mask: np.ndarray, count: np.ndarray,
                  radius: float, max_points: int = 20000) -> np.ndarray:
    """Add smaller components with a point within ``radius`` (3D) of the mask and not
    behind it (median depth at most ``radius`` farther): parts of the person cut off in
    the image, such as a hand whose forearm has no depth."""
    from scipy.spatial import cKDTree

    inside = pts[mask]
    if len(inside) > max_points:
        inside = inside[:: len(inside) // max_points + 1]
    others = (labels > 0) & ~mask
    if not others.any():
        return mask
    lab = labels[others]
    p = pts[others]
    dist, _ = cKDTree(inside).query(p, k=1, distance_upper_bound=radius)
    z_mask = float(np.median(pts[mask][:, 2]))
    n = len(count)
    close = np.bincount(lab, weights=np.isfinite(dist), minlength=n) > 0
    z_sum = np.bincount(lab, weights=p[:, 2], minlength=n)
    z_mean = z_sum / np.maximum(np.bincount(lab, minlength=n), 1)
    best_count = int(mask.sum())
    grow = close & (z_mean <= z_mask + radius) & (count < best_count)
    grow[0] = False
    return mask | grow[labels]


def _local_triplets(idx: np.ndarray, mask: np.ndarray, pts: np.ndarray, rng: np.random.Generator,
                    count: int = 256) -> np.ndarray:
    """Plane hypotheses (K, 3, 3): a random pixel of idx (flat indices into mask (H, W)) and
    two masked pixels within W/16 pixels of it, so that all three usually lie on one surface."""
    H, W = mask.shape
    if len(idx) == 0:
        return np.zeros((0, 3, 3), np.float32)
    seed = idx[rng.integers(0, len(idx), size=count)]
    r = max(2, W // 16)
    v0, u0 = np.divmod(seed, W)
    offs = rng.integers(-r, r + 1, size=(count, 2, 2))
    u = np.clip(u0[:, None] + offs[..., 0], 0, W - 1)
    v = np.clip(v0[:, None] + offs[..., 1], 0, H - 1)
    ok = mask[v, u].all(1)
    lin = np.concatenate([seed[:, None], v * W + u], 1)[ok]                 # (K', 3)
    return pts.reshape(-1, 3)[lin]


def _floor_in_camera(floor, camera, points, tol, triplets, max_tilt, min_extent,
                     rng) -> Plane | None:
    if floor is None:
        return None
    if isinstance(floor, Plane):
        return floor
    if floor not in ("auto", "extrinsics", "ransac"):
        raise TorchtrackError(f"floor must be 'auto', 'extrinsics', 'ransac', None or a Plane, got {floor!r}")
    if floor == "extrinsics" or (floor == "auto" and camera.has_extrinsics):
        p = floor_plane(0.0).in_camera(camera)
        n, d = _orient_towards_camera(np.asarray(p.normal), p.offset)
        return Plane(tuple(n.tolist()), d, "floor")
    up = (camera.T_cam_from_world[:3, 2].numpy() if camera.has_extrinsics
          else np.array([0.0, -1.0, 0.0]))
    fit = fit_plane_ransac(points, tol, rng, up=up, max_tilt_deg=max_tilt, triplets=triplets)
    if fit is None:
        return None
    n, d, inl = fit
    if plane_extent(points[inl], n)[0] < min_extent:
        return None
    return Plane(tuple(n.tolist()), d, "floor")

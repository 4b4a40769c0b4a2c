"""Slow, independent depth renderers: the test oracles for :mod:`.render`.

* :func:`render_depth_naive` - a per-triangle loop in float64 numpy that
  intersects every pixel-centre ray in the triangle's bounding box with the
  triangle (Moller-Trumbore), keeping the nearest hit. No screen-space
  interpolation, no binning, no scatter: a different algorithm from the fast one.
* :func:`raycast_depth` - trimesh ray casting (Embree through ``embreex`` when
  installed, trimesh's pure-numpy triangle intersector otherwise) through the
  pixel centres; ray distance is converted to camera z.

Both take one mesh: vertices (P, 3) world, faces (F, 3); they return depth
(H, W) float64 metres (0 = no hit) and face index (H, W) int64 (-1 = none).
"""

from __future__ import annotations

import numpy as np
import torch

from .camera import PinholeCamera

__all__ = ["render_depth_naive", "raycast_depth", "ray_backend"]


def _np(a) -> np.ndarray:
    return a.detach().cpu().double().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, float)


def _camera_arrays(camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    T = camera.T_cam_from_world.numpy()
    return T[:3, :3], T[:3, 3]


def render_depth_naive(vertices, faces, camera: PinholeCamera, near: float = 0.05,
                       cull_backfaces: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Reference z-buffer: vertices (P, 3) world, faces (F, 3) -> (depth (H, W), face (H, W))."""
    R, t = _camera_arrays(camera)
    V = _np(vertices) @ R.T + t
    Fa = np.asarray(faces.cpu() if isinstance(faces, torch.Tensor) else faces, dtype=np.int64)
    H, W = camera.shape
    depth = np.full((H, W), np.inf)
    face_index = np.full((H, W), -1, dtype=np.int64)
    for f, (i0, i1, i2) in enumerate(Fa):
        p0, p1, p2 = V[i0], V[i1], V[i2]
        if min(p0[2], p1[2], p2[2]) <= near:
            continue
        e1, e2 = p1 - p0, p2 - p0
        if cull_backfaces and np.dot(np.cross(e1, e2), p0) >= 0:
            continue
        P3 = np.stack([p0, p1, p2])
        us = camera.fx * P3[:, 0] / P3[:, 2] + camera.cx
        vs = camera.fy * P3[:, 1] / P3[:, 2] + camera.cy
        u0, u1 = max(int(np.floor(us.min())), 0), min(int(np.ceil(us.max())), W - 1)
        v0, v1 = max(int(np.floor(vs.min())), 0), min(int(np.ceil(vs.max())), H - 1)
        if u0 > u1 or v0 > v1:
            continue
        uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
        d = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy,
                      np.ones(uu.shape)], -1)                          # rays with z = 1
        h = np.cross(d, e2)
        a = h @ e1
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / a
            s = -p0
            b1 = inv * (h @ s)
            q = np.cross(s, e1)
            b2 = inv * (d @ q)
            tt = inv * (q @ e2)                                        # = camera z since d_z = 1
        hit = (np.abs(a) > 1e-15) & (b1 >= -1e-9) & (b2 >= -1e-9) & (b1 + b2 <= 1 + 1e-9) & (tt > near)
        win = hit & (tt < depth[v0:v1 + 1, u0:u1 + 1])
        depth[v0:v1 + 1, u0:u1 + 1][win] = tt[win]
        face_index[v0:v1 + 1, u0:u1 + 1][win] = f
    depth[~np.isfinite(depth)] = 0.0
    return depth, face_index


def ray_backend() -> str:
    """'embree' when embreex is importable, else 'triangle' (trimesh's numpy intersector)."""
    try:
        import embreex  # noqa: F401
        return "embree"
    except ImportError:
        return "triangle"


def raycast_depth(vertices, faces, camera: PinholeCamera,
                  backend: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast depth through pixel centres: vertices (P, 3) world -> (depth (H, W), face (H, W))."""
    import trimesh

    backend = backend or ray_backend()
    mesh = trimesh.Trimesh(_np(vertices), np.asarray(faces.cpu() if isinstance(faces, torch.Tensor)
                                                     else faces), process=False)
    if backend == "embree":
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    else:
        from trimesh.ray.ray_triangle import RayMeshIntersector
    caster = RayMeshIntersector(mesh)
    R, t = _camera_arrays(camera)
    H, W = camera.shape
    rays_cam = camera.pixel_rays(dtype=torch.float64).reshape(-1, 3).numpy()    # z = 1
    dirs = rays_cam @ R                                                          # R^T d, row-wise
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = -R.T @ t
    origins = np.broadcast_to(origin, dirs.shape).copy()
    loc, ray_idx, tri_idx = caster.intersects_location(origins, dirs, multiple_hits=False)
    depth = np.zeros(H * W)
    face_index = np.full(H * W, -1, dtype=np.int64)
    if len(ray_idx):
        z = (loc @ R.T + t)[:, 2]
        depth[ray_idx] = z
        face_index[ray_idx] = tri_idx
    return depth.reshape(H, W), face_index.reshape(H, W)

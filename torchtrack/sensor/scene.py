"""Scene extras for synthetic depth: analytic planes (floor, walls) composited with a body.

A :class:`Plane` is ``{X : normal . X = offset}`` in the world frame (metres).
Planes are rendered exactly per pixel: the centre ray ``X = C + t * d`` (camera
centre C, direction d with camera-frame z = 1, so t is the depth) meets the
plane at ``t = (offset - n . C) / (n . d)``; hits with ``t > near`` count.
Compositing keeps, per pixel, the nearest of the body and the planes.

Labels: 0 = no return, 1 = body, 2 + i = plane i.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import torch

from .camera import PinholeCamera
from .render import RenderResult, render_depth

__all__ = ["Plane", "floor_plane", "wall_plane", "default_room", "render_planes",
           "SceneRender", "render_scene", "LABEL_NONE", "LABEL_BODY"]

LABEL_NONE = 0
LABEL_BODY = 1


@dataclass(frozen=True)
class Plane:
    """normal . X = offset (world frame); normal is normalised on construction."""

    normal: tuple[float, float, float]
    offset: float
    name: str = "plane"

    def __post_init__(self) -> None:
        n = torch.tensor(self.normal, dtype=torch.float64)
        norm = float(n.norm())
        if norm == 0.0:
            raise ValueError("plane normal must be non-zero")
        object.__setattr__(self, "normal", tuple((n / norm).tolist()))
        object.__setattr__(self, "offset", float(self.offset) / norm)

    def in_camera(self, camera: PinholeCamera) -> "Plane":
        """The same plane expressed in the camera frame."""
        R = camera.T_cam_from_world[:3, :3]
        n_cam = R @ torch.tensor(self.normal, dtype=torch.float64)
        # X_world = R^T (X_cam - t)  =>  n . X_world = (R n) . X_cam - (R n) . t
        offset = self.offset + float(n_cam @ camera.T_cam_from_world[:3, 3])
        return Plane(tuple(n_cam.tolist()), offset, self.name)

    def signed_distance(self, points: torch.Tensor) -> torch.Tensor:
        """points (..., 3) -> (...) signed distance along the normal."""
        n = torch.tensor(self.normal, device=points.device, dtype=points.dtype)
        return points @ n - self.offset


def floor_plane(height: float = 0.0) -> Plane:
    """The floor z = height, normal +Z."""
    return Plane((0.0, 0.0, 1.0), height, "floor")


def wall_plane(y: float = 1.5) -> Plane:
    """A back wall y = const facing -Y (towards a camera standing at negative y)."""
    return Plane((0.0, -1.0, 0.0), -y, "wall")


def default_room(wall_y: float = 1.0) -> tuple[Plane, Plane]:
    """Floor z = 0 and a back wall ``wall_y`` metres behind the origin (3.6 m from the
    benchmark camera at y = -2.6 for the default)."""
    return floor_plane(0.0), wall_plane(wall_y)


def render_planes(camera: PinholeCamera, planes: Sequence[Plane], *, device=None,
                  dtype=torch.float32, near: float = 0.05) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact depth (H, W) of the nearest plane per pixel (0 = none) and labels (H, W) int64."""
    H, W = camera.shape
    depth = torch.zeros((H, W), device=device, dtype=dtype)
    labels = torch.zeros((H, W), device=device, dtype=torch.long)
    if not planes:
        return depth, labels
    rays = camera.pixel_rays(device=device, dtype=torch.float64)                 # (H, W, 3), z = 1
    best = torch.full((H, W), float("inf"), device=device, dtype=torch.float64)
    for i, plane in enumerate(planes):
        pc = plane.in_camera(camera)                                            # camera frame: C = 0
        n = torch.tensor(pc.normal, device=device, dtype=torch.float64)
        denom = rays @ n
        t = pc.offset / torch.where(denom.abs() > 1e-12, denom, torch.full_like(denom, 1e-12))
        hit = (t > near) & (t < best)
        best = torch.where(hit, t, best)
        labels = torch.where(hit, torch.full_like(labels, 2 + i), labels)
    depth = torch.where(torch.isfinite(best), best, torch.zeros_like(best)).to(dtype)
    return depth, labels


class SceneRender(NamedTuple):
    """depth (B, H, W) metres; labels (B, H, W) int64 (0 none, 1 body, 2+i plane i);
    body_mask (B, H, W) bool (body is the visible surface); body (RenderResult of the body alone)."""

    depth: torch.Tensor
    labels: torch.Tensor
    body_mask: torch.Tensor
    body: RenderResult


def render_scene(vertices: torch.Tensor, faces: torch.Tensor, camera: PinholeCamera,
                 planes: Sequence[Plane] = (), **render_kwargs) -> SceneRender:
    """Body vertices (B, P, 3) world + planes -> composited :class:`SceneRender` (batched)."""
    squeeze = vertices.ndim == 2
    if squeeze:
        vertices = vertices[None]
    body = render_depth(vertices, faces, camera, **render_kwargs)
    pd, pl = render_planes(camera, planes, device=vertices.device, dtype=vertices.dtype)
    body_wins = (body.depth > 0) & ((pd[None] <= 0) | (body.depth <= pd[None]))
    depth = torch.where(body_wins, body.depth, pd[None].expand_as(body.depth))
    labels = torch.where(body_wins, torch.full_like(pl[None], LABEL_BODY), pl[None]).expand_as(body.face_index)
    out = SceneRender(depth, labels.contiguous(), body_wins, body)
    if squeeze:
        out = SceneRender(depth[0], out.labels[0], body_wins[0], RenderResult(*(t[0] for t in body)))
    return out

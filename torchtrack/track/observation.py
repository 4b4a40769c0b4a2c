"""What the tracker sees of one stream in one frame, and where model points fall in it.

:class:`Observation` holds a stream's segmented frame in the tracker's model space
(:class:`SpaceMap`: the identity for the personalised tracker, an axis scaling for the
Baak-style baseline): the subsampled cloud and its k-d tree, the segmented and raw depth,
the camera, and caches (the folded model -> pixel projection, the silhouette distance map).

Visibility of a tracking vertex (:func:`visible_mask`): its normal faces the camera and,
projected into the segmented depth image, it falls inside the image and the segmentation's
depth range and is not hidden behind an observed surface by more than a tolerance
(:func:`hidden_mask`: a projective test against the observation, cheaper than a z-buffer and
right where the model's own occluders are wrong). :func:`in_view_mask` is the observed volume
with margins (image borders and range limits are unobserved, not empty).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from ..fit.correspondences import CloudIndex, DepthRange, in_view
from ..sensor.camera import PinholeCamera, Projection
from .free_space import silhouette_distance

__all__ = ["Observation", "SpaceMap", "facing_mask", "hidden_mask", "in_view_fast", "in_view_mask", "pixel_index",
           "point_spacing", "visible_mask"]


class SpaceMap(NamedTuple):
    """Axis-aligned scaling about an origin between the world and the *model space* the
    tracker works in: model = origin + scale * (world - origin). Identity for the
    personalised tracker; the Baak-style baseline scales the cloud to the mean body.
    origin (3,), scale (3,)."""

    origin: torch.Tensor
    scale: torch.Tensor

    @classmethod
    def identity(cls, dtype=torch.float32, device=None) -> SpaceMap:
        return cls(torch.zeros(3, dtype=dtype, device=device), torch.ones(3, dtype=dtype, device=device))

    def to_model(self, world: torch.Tensor) -> torch.Tensor:
        """World points (..., 3) -> model space."""
        o, s = self.origin.to(world), self.scale.to(world)
        return o + s * (world - o)

    def to_world(self, model: torch.Tensor) -> torch.Tensor:
        """Model-space points (..., 3) -> world."""
        o, s = self.origin.to(model), self.scale.to(model)
        return o + (model - o) / s


#: segment_foreground's default range gate, looked up once (an Observation is made per frame)
_SEGMENTATION_RANGE = functools.lru_cache(maxsize=1)(DepthRange.of_segmentation)


@dataclass
class Observation:
    """One stream's segmented frame, as the optimiser and the fusion see it.

    points (N, 3) model space (at most a few thousand, subsampled); index: their k-d tree;
    centroid (3,); depth (H, W) the segmented depth (0 outside the person) for the
    projective occlusion test; camera; space (the world <-> model map); camera_position
    (3,) in model space; generator: the stream's random source for pair sampling;
    spacing: typical distance between neighbouring points of ``points`` (metres);
    depth_range: the camera-z range the segmentation kept (default: segment_foreground's);
    raw_depth: the frame's depth (H, W) before segmentation (None: unknown), for the free-space test;
    background_px: distance (H, W) in pixels to the nearest person pixel (None: computed on use).
    """

    points: torch.Tensor
    index: CloudIndex
    centroid: torch.Tensor
    depth: torch.Tensor
    camera: PinholeCamera
    space: SpaceMap
    camera_position: torch.Tensor
    generator: torch.Generator
    spacing: float = 0.0
    depth_range: DepthRange = field(default_factory=_SEGMENTATION_RANGE)
    raw_depth: torch.Tensor | None = None
    background_px: torch.Tensor | None = None
    #: cached model -> camera affine maps {(dtype, device): (A (3, 3), b (3,), f (2,), c (2,))}
    _projector: dict = field(default_factory=dict, repr=False, compare=False)
    #: values derived from the points, made on first use (host copy, fusion cloud samples); not an
    #: init field, so ``dataclasses.replace`` starts a copy with an empty one
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def cached(self, key, make):
        """``make()``, made once per observation for ``key``."""
        out = self._cache.get(key)
        if out is None:
            out = self._cache[key] = make()
        return out

    def host_points(self) -> np.ndarray:
        """points (N, 3) as a host array in their dtype (a view, made once)."""
        return self.cached("host_points", lambda: self.points.detach().cpu().numpy())

    def background_distance(self, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        """Pixels (...) float32 from pixels (rows, cols) (...) long to the nearest person pixel
        (:meth:`background_map` there)."""
        return self.background_map().to(rows.device)[rows, cols]

    def background_map(self) -> torch.Tensor:
        """The distance map (H, W) (``background_px``, computed on first use)."""
        if self.background_px is None:
            self.background_px = silhouette_distance(self.depth > 0)
        return self.background_px

    def project(self, vertices: torch.Tensor) -> Projection:
        """Model-space points (..., 3) -> the camera's Projection (pixels (..., 2), depth (...)):
        ``space.to_world`` then ``camera.project`` folded into one affine map (cached per dtype
        and device), x_cam = A x_model + b, with A = R diag(1 / s) and b = R o (1 - 1 / s) + t."""
        key = (vertices.dtype, vertices.device)
        maps = self._projector.get(key)
        if maps is None:
            T = self.camera.T_cam_from_world.to(torch.float64)
            o, s = self.space.origin.detach().cpu().double(), self.space.scale.detach().cpu().double()
            R = T[:3, :3]
            A = R / s[None, :]
            b = R @ (o * (1 - 1 / s)) + T[:3, 3]
            f = torch.tensor([self.camera.fx, self.camera.fy], dtype=torch.float64)
            c = torch.tensor([self.camera.cx, self.camera.cy], dtype=torch.float64)
            maps = tuple(x.to(device=vertices.device, dtype=vertices.dtype) for x in (A.T.contiguous(), b, f, c))
            self._projector[key] = maps
        At, b, f, c = maps
        pc = torch.mm(vertices.reshape(-1, 3), At).view(*vertices.shape[:-1], 3) + b  # what ``@`` folds to
        z = pc[..., 2]
        return Projection(pc[..., :2] / z.unsqueeze(-1) * f + c, z)


def point_spacing(points: torch.Tensor, index: CloudIndex | None = None, sample: int = 64) -> float:
    """Median nearest-neighbour distance (metres) of points (N, 3), from a spread sample of them."""
    if points.shape[0] < 2:
        return 0.0
    idx = torch.linspace(0, points.shape[0] - 1, min(sample, points.shape[0])).round().long()
    tree = (index or CloudIndex(points)).tree
    d, _ = tree.query(points[idx].detach().cpu().double().numpy(), k=2)
    return float(np.median(d[:, 1]))


def in_view_mask(vertices: torch.Tensor, obs: Observation, margin_px: float = 0.0,
                 range_margin: float = 0.0) -> torch.Tensor:
    """Vertices (..., M) bool (model space (..., M, 3)) inside the volume the stream's camera
    observes: ``margin_px`` pixels inside the image, ``range_margin`` metres inside the
    depth range (see :func:`torchtrack.fit.correspondences.in_view`)."""
    return in_view(obs.project(vertices), obs.camera, border_px=margin_px, depth_range=obs.depth_range,
                   range_margin=range_margin)


def visible_mask(vertices: torch.Tensor, normals: torch.Tensor, obs: Observation, tol: float,
                 occlusion: bool = True, proj: Projection | None = None) -> torch.Tensor:
    """Visible tracking vertices (..., M) bool of one stream: facing the camera, inside the image
    and the depth range (a part beyond the image border or the range limits is not observed,
    so it must not be pulled into view) and not hidden behind the observed surface by more
    than ``tol`` (vertices, normals (..., M, 3) model space). ``occlusion=False`` skips the
    hidden test; ``proj``: ``obs.project(vertices)`` when the caller has it."""
    facing = facing_mask(vertices, normals, obs)
    proj = obs.project(vertices) if proj is None else proj
    inside = in_view_fast(proj, obs)
    if not occlusion:
        return facing & inside
    return facing & inside & ~hidden_mask(proj, obs, tol)


def hidden_mask(proj: Projection, obs: Observation, tol: float, pixels: torch.Tensor | None = None) -> torch.Tensor:
    """Projected points (...) bool behind the observed (segmented) surface by more than ``tol``;
    ``pixels``: ``pixel_index(proj, obs)`` when the caller has it."""
    seen = obs.depth.to(proj.depth).take(pixel_index(proj, obs) if pixels is None else pixels)
    return (seen > 0) & (seen < proj.depth - tol)


def facing_mask(vertices: torch.Tensor, normals: torch.Tensor, obs: Observation) -> torch.Tensor:
    """Vertices (..., M) bool whose normals (..., M, 3) face the stream's camera (model space)."""
    return ((vertices - obs.camera_position.to(vertices)) * normals).sum(-1) < 0


def pixel_index(proj: Projection, obs: Observation) -> torch.Tensor:
    """Row-major index (...) long into the stream's (H, W) images of the pixel nearest each
    projection (rounded, clamped into the image): ``image.take(index)`` is
    ``image[v.clamp(0, H - 1), u.clamp(0, W - 1)]``."""
    uv = proj.pixels.round().long()
    H, W = obs.depth.shape
    lo, hi, stride = _pixel_consts(H, W, uv.device)
    return (torch.clamp(uv, lo, hi) * stride).sum(-1)


@functools.lru_cache(maxsize=16)
def _pixel_consts(H: int, W: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clamp bounds and strides of :func:`pixel_index` (outside inference mode, so that any caller
    may use them; read only)."""
    with torch.inference_mode(False):
        return (torch.zeros(2, dtype=torch.long, device=device), torch.tensor([W - 1, H - 1], device=device),
                torch.tensor([1, W], device=device))


def in_view_fast(proj: Projection, obs: Observation, border_px: float = 0.0, range_margin: float = 0.0) -> torch.Tensor:
    """``in_view(proj, obs.camera, border_px=..., depth_range=obs.depth_range, range_margin=...)`` in
    a few ops: the pixel and depth tests as one comparison of (u, v, z) (..., 3) with bounds made
    once per camera. Each bound is the one :func:`in_view` compares with, in the projection's
    dtype (torch casts a Python scalar to it): ``z > 0 and z >= near`` is
    ``z >= max(near, the least positive value)`` and ``z <= far`` is ``z < nextafter(far, inf)``,
    exactly."""
    rng = obs.depth_range
    if rng is None or not (math.isfinite(rng.near) and math.isfinite(rng.far)):
        return in_view(proj, obs.camera, border_px=border_px, depth_range=rng, range_margin=range_margin)
    z = proj.depth
    cam = obs.camera
    lo, hi = _view_bounds(cam.width, cam.height, float(rng.near), float(rng.far), float(border_px),
                          float(range_margin), z.dtype, z.device)
    box = torch.cat([proj.pixels, z[..., None]], -1)
    return ((box >= lo) & (box < hi)).all(-1)


@functools.lru_cache(maxsize=64)
def _view_bounds(width: int, height: int, near: float, far: float, border_px: float, range_margin: float,
                 dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds (3,), (3,) of :func:`in_view_fast`: lo <= (u, v, z) < hi (read only)."""
    b = border_px - 0.5
    with torch.inference_mode(False):
        lo = torch.tensor([b, b, near + range_margin], dtype=dtype, device=device)
        hi = torch.tensor([width - 1 - b, height - 1 - b, far - range_margin], dtype=dtype, device=device)
        inf = torch.tensor(math.inf, dtype=dtype, device=device)
        lo[2] = torch.maximum(lo[2], torch.nextafter(torch.zeros_like(inf), inf))
        hi[2] = torch.nextafter(hi[2], inf)
    return lo, hi

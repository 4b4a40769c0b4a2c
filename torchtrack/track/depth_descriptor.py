"""Low-resolution normalised depth descriptor: what the camera sees of a body, on a coarse grid.

The end-effector features (:mod:`.features`) say where head, hands and toes are;
they do not say where the elbows, knees or the torso are, and the extrema of a
depth image are noisy. This descriptor adds the camera-facing surface as a small
depth image, computed the same way from a database pose and from an observed point
cloud, so that hypotheses found by the effector features can be re-ranked.

Frame. The feature frame of :mod:`.features`: origin (c_x, c_y, 0) (the horizontal
centroid of the effector points), rotated by ``-yaw`` about +Z, with ``yaw`` the
camera heading for "view" frames, so that the camera looks along the frame's +y.

Grid. An orthographic grid over frame x (columns, ``x_range``) and z (rows, height
above the floor, ``z_range``), ``cell`` metres square (default 0.1 m: 20 x 22 cells
over x in [-1, 1] m and z in [0, 2.2] m). Per cell: the nearest surface depth, the
minimum of frame-y over the points falling into it (so only the camera-facing
surface counts), then *normalised*: minus the median over the filled cells (which
removes the depth offset between the effector-centroid origin of the database and
that of noisy extrema), clipped to +-``clip``; empty cells hold ``empty``
(a far value, behind the body). Units: metres. Before splatting, frame x is taken
relative to the mean x of the points (all descriptor vertices on the database side,
all cloud points on the observed side): the extrema centroid of a depth frame is a
few cm off the true effector centroid, and a lateral shift of that size moved whole
columns of the grid (measured: brute-force descriptor lookups of rendered database
poses found the pose first in 38 % of frames with the extrema origin, 58 % with the
mean-x origin, 98 % with mean-x and the truncated distance below). z stays absolute
(height above the floor).

Distance (:func:`descriptor_distance`): the RMS over cells of the per-cell difference
truncated at ``tau`` (5 cm): a few silhouette cells that a sparse vertex set misses
(about 5 of 87 filled cells) would otherwise dominate the distance (each costs
``empty`` minus a depth).

Database side (:func:`pose_descriptors`): a fixed subset of mesh vertices
(:func:`descriptor_vertex_ids`, farthest-point sampled on the template, so that
they cover the surface evenly), posed by linear blend skinning of those vertices
only, splatted into the cells they fall in and, to fill the cells a sparse vertex
set misses at the silhouette, into a small footprint (``radius`` around each
vertex, a few points per vertex). Observed side (:func:`cloud_descriptor`): every
point of the segmented person (N, 3), world frame, splatted into its cell.

Shapes: B poses, V descriptor vertices, N cloud points, C = rows x cols cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import TorchtrackError
from . import features as ft

__all__ = ["DESCRIPTOR_VERSION", "DescriptorGrid", "DEFAULT_GRID", "descriptor_vertex_ids", "splat_min_depth",
           "normalise", "points_descriptor", "cloud_descriptor", "cloud_descriptors", "pose_descriptors",
           "descriptor_distance", "quantise", "dequantise", "QUANT_STEP", "TAU", "centre_x", "fit_projection"]

#: Bumped whenever descriptor values for the same pose change (grid, vertices, normalisation).
DESCRIPTOR_VERSION = 1
#: Database descriptors are stored as int8 in steps of QUANT_STEP metres (5 mm; 0.9 m span fits).
QUANT_STEP = 0.005
#: Truncation (m) of per-cell differences in :func:`descriptor_distance`.
TAU = 0.05


@dataclass(frozen=True)
class DescriptorGrid:
    """The orthographic grid: cell (m), x_range and z_range (m, in the feature frame),
    clip (m, of the normalised depth), empty (m, the value of empty cells)."""

    cell: float = 0.1
    x_range: tuple[float, float] = (-1.0, 1.0)
    z_range: tuple[float, float] = (0.0, 2.2)
    clip: float = 0.4
    empty: float = 0.5

    @property
    def cols(self) -> int:
        return int(round((self.x_range[1] - self.x_range[0]) / self.cell))

    @property
    def rows(self) -> int:
        return int(round((self.z_range[1] - self.z_range[0]) / self.cell))

    @property
    def size(self) -> int:
        """C, the descriptor length (rows x cols)."""
        return self.rows * self.cols

    def to_json(self) -> dict:
        return {"cell": self.cell, "x_range": list(self.x_range), "z_range": list(self.z_range),
                "clip": self.clip, "empty": self.empty}


DEFAULT_GRID = DescriptorGrid()


def descriptor_vertex_ids(model, count: int = 1500) -> torch.Tensor:
    """Vertex ids (V,) long: farthest-point sampling of ``count`` vertices on the template
    (deterministic, starting at the vertex nearest the template's centroid): even coverage
    of the surface, about 3.5 cm apart for 1500 vertices."""
    V = model.template.detach().double().cpu()
    if not 0 < count <= V.shape[0]:
        raise TorchtrackError(f"descriptor vertex count must be in 1..{V.shape[0]}, got {count}")
    first = int(torch.argmin((V - V.mean(0)).norm(dim=1)))
    ids = torch.empty(count, dtype=torch.long)
    d = torch.full((V.shape[0],), float("inf"), dtype=torch.float64)
    ids[0] = first
    for i in range(1, count):
        d = torch.minimum(d, (V - V[ids[i - 1]]).square().sum(1))
        ids[i] = torch.argmax(d)
    return ids


def _footprint(radius: float, dtype, device) -> torch.Tensor:
    """Offsets (S, 2) in the (x, z) plane: the centre and 8 points on a circle of ``radius``."""
    if radius <= 0:
        return torch.zeros(1, 2, dtype=dtype, device=device)
    a = torch.arange(8, dtype=dtype, device=device) * (torch.pi / 4)
    ring = torch.stack([torch.cos(a), torch.sin(a)], 1) * radius
    return torch.cat([torch.zeros(1, 2, dtype=dtype, device=device), ring])


def splat_min_depth(local: torch.Tensor, grid: DescriptorGrid = DEFAULT_GRID, valid: torch.Tensor | None = None,
                    radius: float = 0.0) -> torch.Tensor:
    """Raw min-depth grids (B, C) of points (B, N, 3) in the feature frame (metres): per cell
    the minimum frame-y of the points whose (x, z) (each offset by a footprint of ``radius``
    metres, see :func:`_footprint`) falls in it; +inf where none does. ``valid`` (B, N) bool
    masks points out (padding)."""
    return _splat(local[..., 0], local[..., 1], local[..., 2], grid, valid, radius)


def _splat(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, grid: DescriptorGrid, valid: torch.Tensor | None,
           radius: float) -> torch.Tensor:
    """:func:`splat_min_depth` of frame coordinates x, y, z (B, N) each.

    Cell indices are formed in floating point (small integers, exact) and converted to int64
    once: per point a handful of elementwise passes instead of a dozen int64 ones."""
    B = x.shape[0]
    if radius > 0:
        off = _footprint(radius, x.dtype, x.device)                          # (S, 2)
        x, z = x[..., None] + off[:, 0], z[..., None] + off[:, 1]            # (B, N, S)
        y = y[..., None].expand_as(x)
        if valid is not None:
            valid = valid[..., None].expand_as(x)
        x, y, z = x.reshape(B, -1), y.reshape(B, -1), z.reshape(B, -1)
        valid = None if valid is None else valid.reshape(B, -1)
    col = torch.floor((x - grid.x_range[0]) / grid.cell)
    row = torch.floor((z - grid.z_range[0]) / grid.cell)
    inside = (col >= 0) & (col < grid.cols) & (row >= 0) & (row < grid.rows)
    if valid is not None:
        inside &= valid
    C = grid.size
    # Points outside the grid go to a spare cell C of each row, dropped afterwards.
    base = (torch.arange(B, device=x.device, dtype=x.dtype) * (C + 1))[:, None]
    cell = torch.where(inside, row * grid.cols + col, C) + base
    out = torch.full((B * (C + 1),), float("inf"), dtype=y.dtype, device=y.device)
    out.scatter_reduce_(0, cell.reshape(-1).long(), y.reshape(-1), reduce="amin", include_self=True)
    return out.reshape(B, C + 1)[:, :C]


def normalise(raw: torch.Tensor, grid: DescriptorGrid = DEFAULT_GRID) -> torch.Tensor:
    """Descriptors (B, C) from raw min-depth grids (B, C) (+inf = empty): filled cells minus
    the median of the row's filled cells (the lower middle value for an even count), clipped to +-clip; empty cells = ``grid.empty``."""
    filled = torch.isfinite(raw)
    med = torch.nanmedian(torch.where(filled, raw, torch.full_like(raw, float("nan"))), dim=1).values
    med = torch.nan_to_num(med, nan=0.0)
    d = (raw - med[:, None]).clamp(-grid.clip, grid.clip)
    return torch.where(filled, d, torch.full_like(raw, grid.empty))


def centre_x(local: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Points (B, N, 3) with x minus the mean x of each row's (valid (B, N)) points."""
    if valid is None:
        mx = local[..., 0].mean(1, keepdim=True)
    else:
        w = valid.to(local.dtype)
        mx = (local[..., 0] * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp(min=1)
    x = local[..., 0] - mx
    return torch.stack([x, local[..., 1], local[..., 2]], -1)


def points_descriptor(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor,
                      grid: DescriptorGrid = DEFAULT_GRID, valid: torch.Tensor | None = None,
                      radius: float = 0.0) -> torch.Tensor:
    """Descriptors (B, C) of world points (B, N, 3) in the frame (origin (B, 3), yaw (B,)),
    x centred on the points' mean (see the module docstring)."""
    x, y, z = _frame_coords(points, origin, yaw, valid)
    return normalise(_splat(x, y, z, grid, valid, radius), grid)


def _frame_coords(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor,
                  valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Feature-frame coordinates x, y, z (B, N) each of world points (B, N, 3), x centred as
    :func:`centre_x`: the arithmetic of ``centre_x(features.to_frame(...))`` (Rz(-yaw) of
    p - origin), without its stacked (B, N, 3) intermediates."""
    c, s = torch.cos(-yaw)[:, None], torch.sin(-yaw)[:, None]
    dx = points[..., 0] - origin[:, None, 0]
    dy = points[..., 1] - origin[:, None, 1]
    x = c * dx - s * dy
    if valid is None:
        mx = x.mean(1, keepdim=True)
    else:
        w = valid.to(x.dtype)
        mx = (x * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp(min=1)
    return x - mx, s * dx + c * dy, points[..., 2] - origin[:, None, 2]


def cloud_descriptor(cloud: torch.Tensor, origin: torch.Tensor, yaw: float | torch.Tensor,
                     grid: DescriptorGrid = DEFAULT_GRID) -> torch.Tensor:
    """Descriptor (C,) of one observed cloud (N, 3) (world frame, the segmented person, metres)
    in the frame of origin (3,) and heading yaw (radians): every point splats into its cell."""
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise TorchtrackError(f"cloud must be (N, 3) world points, got {tuple(cloud.shape)}")
    c = cloud.to(torch.float32)
    yaw_t = torch.as_tensor(yaw, dtype=c.dtype, device=c.device).reshape(1)
    return points_descriptor(c[None], origin.to(c).reshape(1, 3), yaw_t, grid)[0]


def cloud_descriptors(clouds, origins: torch.Tensor, yaw: float | torch.Tensor,
                      grid: DescriptorGrid = DEFAULT_GRID) -> torch.Tensor:
    """Descriptors (Q, C) of Q clouds (a list of (N_i, 3)) with origins (Q, 3) and yaw (Q,) or a float.

    Rows that repeat the same cloud object with the same origin and yaw (e.g. one person queried
    with two labellings of the same extrema) share one computation."""
    yaw_t = torch.as_tensor(yaw, dtype=torch.float32).expand(len(clouds))
    if len(clouds) != origins.shape[0]:
        raise TorchtrackError(f"{len(clouds)} clouds but {origins.shape[0]} origins")
    done: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
    rows = []
    for i, c in enumerate(clouds):
        hit = done.get(id(c))
        if hit is None or not (torch.equal(hit[0], origins[i]) and torch.equal(hit[1], yaw_t[i])):
            hit = (origins[i], yaw_t[i], cloud_descriptor(c, origins[i], yaw_t[i], grid))
            done[id(c)] = hit
        rows.append(hit[2])
    return torch.stack(rows)


def pose_descriptors(model, rest_vertices: torch.Tensor, poses: torch.Tensor, origins: torch.Tensor,
                     yaw: torch.Tensor, vertex_ids: torch.Tensor, grid: DescriptorGrid = DEFAULT_GRID,
                     radius: float = 0.0, chunk: int = 256) -> torch.Tensor:
    """Descriptors (B, C) of a body (rest_vertices (1, P, 3)) under poses (B, 31) (already
    grounded), in the frames origins (B, 3), yaw (B,): the vertices ``vertex_ids`` (V,) posed
    by LBS and splatted (``radius`` > 0 adds a footprint per vertex; measured worse: it
    dilates the silhouette, 14 mismatched cells instead of 3 at 2 cm). Chunked by ``chunk`` poses."""
    rest = rest_vertices.to(poses)
    ids = vertex_ids.to(poses.device)
    out = []
    for i in range(0, poses.shape[0], chunk):
        v = ft.posed_effectors(model, rest, poses[i:i + chunk], ids)[0]
        out.append(points_descriptor(v, origins[i:i + chunk].to(v), yaw[i:i + chunk].to(v), grid, radius=radius))
    return torch.cat(out) if out else poses.new_zeros(0, grid.size)


def descriptor_distance(a: torch.Tensor, b: torch.Tensor, tau: float | None = TAU) -> torch.Tensor:
    """Truncated RMS difference (...,) metres of descriptors a (..., C) and b (..., C)
    (broadcasting): sqrt(mean(min(|a - b|, tau)^2)); ``tau=None``: plain RMS."""
    d = (a - b).abs()
    if tau is not None:
        d = d.clamp(max=tau)
    return d.square().mean(-1).sqrt()


def quantise(d: torch.Tensor) -> torch.Tensor:
    """int8 codes (..., C) of descriptors (..., C) in steps of :data:`QUANT_STEP` metres."""
    return torch.round(d / QUANT_STEP).clamp(-127, 127).to(torch.int8)


def dequantise(codes: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """Descriptors (..., C) metres of int8 codes (..., C)."""
    return codes.to(dtype) * QUANT_STEP


def fit_projection(descriptors: torch.Tensor, dims: int = 32, sample: int = 8192) -> tuple[torch.Tensor, torch.Tensor]:
    """PCA of descriptors (N, C): mean (C,) and basis (C, dims) (orthonormal columns), fitted
    on an evenly strided subset of at most ``sample`` rows (deterministic). Projections
    ``(d - mean) @ basis`` (N, dims) feed a faiss index that proposes candidates by shape."""
    x = descriptors.float()
    x = x[::max(1, x.shape[0] // sample)]
    mean = x.mean(0)
    _, _, vh = torch.linalg.svd(x - mean, full_matrices=False)
    basis = vh[:min(dims, vh.shape[0])].T.contiguous()
    # fix each component's sign (first large entry positive) so that builds are reproducible
    sign = torch.sign(basis.gather(0, basis.abs().argmax(0, keepdim=True)))
    return mean, (basis * sign).contiguous()

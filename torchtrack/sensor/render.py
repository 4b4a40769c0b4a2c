"""Batched triangle z-buffer depth rasteriser in pure torch (CPU and CUDA).

How it works (no Python loop over triangles or pixels):

1. Vertices go to the camera frame and are projected (OpenCV pinhole; pixel
   ``(u, v)``'s centre is at image coordinate ``(u, v)``, see :mod:`.camera`).
2. Triangles with a vertex closer than ``near`` (no clipping is done),
   degenerate ones, those whose bounding box holds no pixel centre of the
   image and, optionally, back faces are dropped (one vectorised pass).
3. Scanline expansion: each kept triangle becomes one entry per pixel row it
   spans and each row one entry per pixel centre it covers (two
   ``repeat_interleave`` steps), so only covered centres become candidates.
   Coverage is exact and half-open (``v_top <= y < v_bottom``,
   ``x_left <= x < x_right``); each edge is evaluated from its upper endpoint
   with the same float operations in both triangles that share it, so a centre
   on a shared edge belongs to exactly one of them (no cracks, no double hits).
   Inverse depth is affine in screen space, so ``1/z`` evaluated from the
   triangle's screen-space plane is perspective-correct.
4. The z-test is one ``scatter_reduce('amax')`` over int64 keys
   ``(float32 bits of 1/z) << 32 | face``: positive floats order like their bit
   patterns, so the largest key is the nearest surface and carries its face
   index (ties within float32 resolution go to the larger face index).
5. The output depth is recomputed for each covered pixel by intersecting its
   pixel-centre ray with the winning triangle's plane, in the input dtype; it is
   differentiable w.r.t. the vertices for the fixed face assignment (no
   silhouette gradients).

Batches are processed in chunks of ``chunk`` items (default: about a million
triangles per chunk) so that memory stays bounded.

Vertex visibility: a vertex is visible when it lies in front of the camera and
at least one of the (up to) four pixel centres around its projection has a
rendered depth ``d > 0`` with ``z_vertex <= d + visibility_tol`` (default 1 cm):
the vertex is not hidden behind another surface by more than the tolerance.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..errors import TorchtrackError
from .camera import PinholeCamera

__all__ = ["RenderResult", "render_depth", "vertex_visibility", "DEFAULT_TRIANGLES_PER_CHUNK"]

DEFAULT_TRIANGLES_PER_CHUNK = 1_000_000


class RenderResult(NamedTuple):
    """depth (B, H, W) metres, 0 = no return; face_index (B, H, W) int64, -1 = none;
    vertex_visible (B, P) bool (all False when not computed)."""

    depth: torch.Tensor
    face_index: torch.Tensor
    vertex_visible: torch.Tensor


def _check_inputs(vertices: torch.Tensor, faces: torch.Tensor) -> None:
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise TorchtrackError(f"vertices must be (B, P, 3), got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise TorchtrackError(f"faces must be (F, 3), got {tuple(faces.shape)}")
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[1]):
        raise TorchtrackError("faces index vertices out of range")


def render_depth(vertices: torch.Tensor, faces: torch.Tensor, camera: PinholeCamera, *,
                 chunk: int | None = None, cull_backfaces: bool = False, near: float = 0.05,
                 visibility: bool = True, visibility_tol: float = 0.01) -> RenderResult:
    """Render depth of meshes seen by ``camera``.

    vertices (B, P, 3) or (P, 3) in the world frame, faces (F, 3) int indices.
    Returns :class:`RenderResult` with depth (B, H, W) in metres (camera z),
    face_index (B, H, W) and vertex_visible (B, P); without a batch dim in the
    input, the outputs have none either. ``cull_backfaces`` skips triangles whose
    counter-clockwise (outward) normal faces away from the camera: it is exact for
    closed, consistently oriented meshes and about halves the work. Device and
    dtype follow ``vertices``.
    """
    squeeze = vertices.ndim == 2
    if squeeze:
        vertices = vertices[None]
    faces = faces.to(device=vertices.device, dtype=torch.long)
    _check_inputs(vertices, faces)
    B, F = vertices.shape[0], faces.shape[0]
    if chunk is None:
        chunk = max(1, DEFAULT_TRIANGLES_PER_CHUNK // max(F, 1))
    outs = [_render_chunk(vertices[i:i + chunk], faces, camera, cull_backfaces, near,
                          visibility, visibility_tol) for i in range(0, B, chunk)]
    if len(outs) == 1:
        result = RenderResult(*outs[0])
    else:
        result = RenderResult(*(torch.cat(parts) for parts in zip(*outs, strict=True)))
    if squeeze:
        result = RenderResult(*(t[0] for t in result))
    return result


def _render_chunk(vertices, faces, camera, cull, near, visibility, tol):
    b, P = vertices.shape[:2]
    H, W = camera.shape
    v_cam = camera.world_to_camera(vertices)                       # (b, P, 3)
    # Global vertex ids of each triangle corner, flattened over (b, F): three (b*F,) tensors.
    offset = (torch.arange(b, device=faces.device) * P)[:, None]
    corners = [(faces[:, k][None] + offset).reshape(-1) for k in range(3)]
    with torch.no_grad():
        key = _rasterise_keys(v_cam.detach().reshape(-1, 3), corners, faces.shape[0], b, camera,
                              cull, near)
    pix = (key >= 0).nonzero().squeeze(1)                          # covered pixels, flat over (b, H, W)
    face = key.index_select(0, pix) & 0xFFFFFFFF
    face_index = torch.full((b * H * W,), -1, dtype=torch.long, device=key.device)
    face_index = face_index.index_copy(0, pix, face).view(b, H, W)
    z = _depth_at_pixels(v_cam.reshape(-1, 3), corners, pix, face, faces.shape[0], camera)
    depth = torch.zeros(b * H * W, dtype=v_cam.dtype, device=v_cam.device).index_copy(0, pix, z)
    depth = depth.view(b, H, W)
    if visibility:
        vis = vertex_visibility(v_cam, depth, camera, tol=tol, near=near)
    else:
        vis = torch.zeros((b, P), dtype=torch.bool, device=v_cam.device)
    return depth, face_index, vis


# Performance notes (CPU): hot paths use contiguous 1-D tensors, index_select and
# arithmetic selects; torch.where, fancy indexing and strided columns cost several
# times more per element here.

def _select(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """where(mask, a, b) for finite floats, by arithmetic; exact (x * 1 = x, x * 0 + y = y)."""
    m = mask.to(a.dtype)
    return a * m + b * (1.0 - m)


def _sort3(u, v):
    """Sort three corners by v (a compare-swap network); u, v: lists of three (n,) tensors."""
    u, v = list(u), list(v)
    for i, j in ((0, 1), (1, 2), (0, 1)):
        swap = v[i] > v[j]
        u[i], u[j] = _select(swap, u[j], u[i]), _select(swap, u[i], u[j])
        v[i], v[j] = torch.minimum(v[i], v[j]), torch.maximum(v[i], v[j])
    return u, v


def _expand(counts: torch.Tensor):
    """For counts (n,): (owner (M,), rank within owner (M,)), M = counts.sum()."""
    owner = torch.repeat_interleave(counts)
    start = torch.cumsum(counts, 0) - counts
    return owner, torch.arange(owner.numel(), device=counts.device) - start.index_select(0, owner)


def _visible_triangles(flat_cam, corners, camera, cull, near):
    """Project corners; keep triangles that may cover a pixel centre.

    Returns (ids (n,) into the flattened (b*F) triangles, u [3 x (n,)], v [3 x (n,)],
    inverse depth [3 x (n,)], vmin (n,), vend (n,)): rows vmin <= y < vend may be covered.
    """
    H, W = camera.shape
    x, y, z = (flat_cam[:, i].contiguous() for i in range(3))
    # Vertices closer than `near` get NaN pixels: every comparison below is then False
    # and their triangles are dropped (no near-plane clipping).
    zs = torch.where(z > near, z, torch.full_like(z, float("nan")))
    per_vertex = (camera.fx * x / zs + camera.cx, camera.fy * y / zs + camera.cy, 1.0 / zs)
    u, v = ([a.index_select(0, c) for c in corners] for a in per_vertex[:2])
    # Half-open coverage: pixel centres c with min <= c < max (see _rasterise_keys).
    umin = torch.ceil(torch.minimum(torch.minimum(u[0], u[1]), u[2]))
    uend = torch.ceil(torch.maximum(torch.maximum(u[0], u[1]), u[2]))
    vmin = torch.ceil(torch.minimum(torch.minimum(v[0], v[1]), v[2])).clamp(min=0)
    vend = torch.ceil(torch.maximum(torch.maximum(v[0], v[1]), v[2])).clamp(max=H)
    area2 = (u[1] - u[0]) * (v[2] - v[0]) - (v[1] - v[0]) * (u[2] - u[0])
    # With x right, y down, z forward, a triangle whose counter-clockwise (outward)
    # normal faces the camera has a negative signed screen area.
    facing = (area2 < -1e-9) if cull else (area2.abs() > 1e-9)
    keep = (umin < uend) & (umin <= W - 1) & (uend >= 1) & (vmin < vend) & facing
    ids = keep.nonzero().squeeze(1)
    pick = lambda ts: [t.index_select(0, ids) for t in ts]  # noqa: E731
    iz = [per_vertex[2].index_select(0, c.index_select(0, ids)) for c in corners]
    return ids, pick(u), pick(v), iz, vmin.index_select(0, ids), vend.index_select(0, ids)


def _scanline_table(u, v, iz):
    """Per-triangle scanline data, each (n,): corners sorted by v (top t, mid m, bottom b),
    edge slopes du/dv, and the inverse-depth plane iz(x, y) = c + gx * x + gy * y."""
    q1u, q1v, q2u, q2v = u[1] - u[0], v[1] - v[0], u[2] - u[0], v[2] - v[0]
    area2 = q1u * q2v - q1v * q2u
    d1, d2 = iz[1] - iz[0], iz[2] - iz[0]
    gx = (q2v * d1 - q1v * d2) / area2
    gy = (q1u * d2 - q2u * d1) / area2
    c = iz[0] - gx * u[0] - gy * v[0]
    (ut, um, ub), (vt, vm, vb) = _sort3(u, v)
    # dv clamped: a horizontal edge is never used (no row lies in [v_a, v_a)), but its
    # slope must stay finite for the exact arithmetic select.
    slope = lambda du, dv: du / dv.clamp(min=1e-6)  # noqa: E731
    return dict(ut=ut, vt=vt, um=um, vm=vm, vb=vb, s_long=slope(ub - ut, vb - vt),
                s_tm=slope(um - ut, vm - vt), s_mb=slope(ub - um, vb - vm), c=c, gx=gx, gy=gy)


def _rasterise_keys(flat_cam, corners, F, b, camera, cull, near) -> torch.Tensor:
    """int64 z-buffer keys (b*H*W,), -1 where no triangle covers the pixel centre.

    Scanline expansion: triangle -> covered rows -> covered pixel spans, so only
    covered pixel centres become candidates. Coverage is half-open and exact: rows
    with v_top <= y < v_bottom, and in a row the centres with x_left <= x < x_right.
    Each edge is evaluated from its upper endpoint with the same float operations
    in every triangle that shares it, so a centre on a shared edge belongs to
    exactly one of the two triangles: no cracks, no double hits.
    """
    H, W = camera.shape
    zbuf = torch.full((b * H * W,), -1, dtype=torch.int64, device=flat_cam.device)
    ids, u, v, iz, vmin, vend = _visible_triangles(flat_cam, corners, camera, cull, near)
    if ids.numel() == 0:
        return zbuf
    table = _scanline_table(u, v, iz)
    table["base"] = torch.div(ids, F, rounding_mode="floor") * (H * W)
    table["face"] = ids - torch.div(ids, F, rounding_mode="floor") * F
    table["vmin"] = vmin
    tri, rank = _expand((vend - vmin).long())                      # one entry per covered row
    r = {k: t.index_select(0, tri) for k, t in table.items()}
    y = r["vmin"] + rank.to(vmin.dtype)
    x_long = r["ut"] + (y - r["vt"]) * r["s_long"]
    x_upper = r["ut"] + (y - r["vt"]) * r["s_tm"]
    x_lower = r["um"] + (y - r["vm"]) * r["s_mb"]
    x_short = _select(y < r["vm"], x_upper, x_lower)
    left = torch.ceil(torch.minimum(x_long, x_short)).clamp(min=0)
    end = torch.ceil(torch.maximum(x_long, x_short)).clamp(max=W)
    count = (end - left).clamp(min=0).long()
    row_iz = r["c"] + r["gx"] * left + r["gy"] * y
    row_lin = r["base"] + y.long() * W + left.long()
    row, k = _expand(count)                                        # one entry per covered pixel
    inv_z = row_iz.index_select(0, row) + r["gx"].index_select(0, row) * k.to(row_iz.dtype)
    key = (inv_z.float().view(torch.int32).long() << 32) | r["face"].index_select(0, row)
    zbuf.scatter_reduce_(0, row_lin.index_select(0, row) + k, key, reduce="amax", include_self=True)
    return zbuf


def _depth_at_pixels(flat_cam, corners, pix, face, F, camera) -> torch.Tensor:
    """Camera z (n,) where the centre rays of pixels pix (n,) (flat over (b, H, W)) meet the
    planes of their faces (n,); differentiable w.r.t. flat_cam (b*P, 3)."""
    H, W = camera.shape
    bi = torch.div(pix, H * W, rounding_mode="floor")
    rem = pix - bi * (H * W)
    vi = torch.div(rem, W, rounding_mode="floor")
    ui = rem - vi * W
    tri = bi * F + face
    cols = [flat_cam[:, i] for i in range(3)]                      # x, y, z of all vertices
    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = (
        [col.index_select(0, ids) for col in cols] for ids in (c.index_select(0, tri) for c in corners))
    ax, ay, az, bx, by, bz = x1 - x0, y1 - y0, z1 - z0, x2 - x0, y2 - y0, z2 - z0
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx   # face normal
    rx = (ui.to(flat_cam.dtype) - camera.cx) / camera.fx
    ry = (vi.to(flat_cam.dtype) - camera.cy) / camera.fy
    # Ray p = t * (rx, ry, 1): t is the camera-frame depth.
    return (nx * x0 + ny * y0 + nz * z0) / (nx * rx + ny * ry + nz)


def vertex_visibility(v_cam: torch.Tensor, depth: torch.Tensor, camera: PinholeCamera, *,
                      tol: float = 0.01, near: float = 0.05) -> torch.Tensor:
    """Visible vertices (B, P) bool from camera-frame vertices (B, P, 3) and rendered depth (B, H, W).

    Visible: z > near and some pixel centre of the 2 x 2 around its projection has
    depth d > 0 with z <= d + tol.
    """
    H, W = camera.shape
    z = v_cam[..., 2].detach()
    zs = torch.where(z > near, z, torch.ones_like(z))
    u = camera.fx * v_cam[..., 0].detach() / zs + camera.cx
    v = camera.fy * v_cam[..., 1].detach() / zs + camera.cy
    u0, v0 = torch.floor(u).long(), torch.floor(v).long()
    ok = (z > near) & (u0 >= -1) & (u0 <= W - 1) & (v0 >= -1) & (v0 <= H - 1)
    # A zero border makes off-image neighbours fail the d > 0 test.
    Wp = W + 2
    flat = torch.nn.functional.pad(depth.detach(), (1, 1, 1, 1)).reshape(depth.shape[0], -1)
    base = (v0.clamp(-1, H - 1) + 1) * Wp + (u0.clamp(-1, W - 1) + 1)
    visible = torch.zeros_like(ok)
    for off in (0, 1, Wp, Wp + 1):
        d = torch.gather(flat, 1, base + off)
        visible |= (d > 0) & (z <= d + tol)
    return visible & ok

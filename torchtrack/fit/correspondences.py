"""Closest-point correspondences between a posed body mesh and a target point cloud.

Paper Sect. III-B: the mesh point cloud is restricted to the vertices visible from
the depth camera; every (sampled) visible vertex is paired with its closest cloud
point (mesh -> cloud), and every (sampled) cloud point with its closest point on the
visible mesh surface (cloud -> mesh). The latter is a point *on a triangle*, given
by three corner vertices and barycentric weights, so that noise-free depth of the
true body has exactly zero residual (pairing with the closest vertex instead would
leave a bias of about curvature x spacing^2 / 2, i.e. ~1 mm on an arm).

Image borders and the sensor's depth range are *unobserved, not empty*: a visible model
point that projects outside the image (or within a few pixels of its border), or whose
depth lies beyond the range the data was gated to, has no data by construction, so it
gets no mesh -> cloud pair (:func:`observed_vertices`, the ``observed`` argument of
:func:`find_pairs`); pairing it with the nearest cloud point would pull the body into
the frame and shorten it (a 1.9 m body with the feet cut off was fitted 6 cm short).
Cloud -> mesh pairs are kept: every data point was observed.

All pairs of one frame live in one :class:`Pairs` record: a vertex pair is a
degenerate triangle (v, v, v) with weights (1, 0, 0).

Nearest neighbours use ``scipy.spatial.cKDTree`` on the host (the designs' measured
fastest option on CPU: ~4 ms for 3,000 x 1,500 points both ways); correspondences
are re-established once per ICP round, not per solver iteration.

Glossary: P vertices, F faces, N cloud points, n pairs, V vertices used by a frame.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from scipy.spatial import cKDTree

from ..body import kinematics as kin
from ..sensor.camera import PinholeCamera, Projection
from ..sensor.render import render_depth

__all__ = ["Pairs", "CloudIndex", "VisibleSurface", "DepthRange", "vertex_face_table", "visible_surface",
           "visible_vertices", "in_view", "observed_vertices",
           "closest_point_on_triangle", "mesh_to_cloud", "cloud_to_mesh", "pixel_faces", "find_pairs",
           "concat_pairs", "plane_pairs"]


class Pairs(NamedTuple):
    """Correspondences of one frame (n pairs).

    vertex_ids (V,) long: the mesh vertices the pairs touch (their Jacobians are needed);
    corners (n, 3) long: each pair's mesh point as three indices into ``vertex_ids``;
    bary (n, 3): barycentric weights of the mesh point on its corners (rows sum to 1);
    targets (n, 3): the paired cloud points, world frame;
    weights (n,): per-pair weight (each direction's weights sum to its direction weight);
    cloud_ids (n,) long: index of the cloud point for cloud -> mesh pairs, -1 for mesh -> cloud;
    point (n,) bool: point-to-point mode (the pair was farther apart than tau when it was
    made, paper Eq. 4), else point-to-plane. The mode is fixed with the pair.
    """

    vertex_ids: torch.Tensor
    corners: torch.Tensor
    bary: torch.Tensor
    targets: torch.Tensor
    weights: torch.Tensor
    cloud_ids: torch.Tensor
    point: torch.Tensor

    @property
    def num_pairs(self) -> int:
        return self.corners.shape[0]


class CloudIndex:
    """A target point cloud (N, 3) with a k-d tree, built once and queried every ICP round."""

    def __init__(self, points: torch.Tensor):
        if points.ndim != 2 or points.shape[-1] != 3:
            raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
        self.points = points
        self._host = points.detach().cpu().double().numpy()
        self.tree = cKDTree(self._host, balanced_tree=False, compact_nodes=False)  # same answers, half the build

    def __len__(self) -> int:
        return self.points.shape[0]

    def nearest(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Closest cloud point of each query (n, 3): (distance (n,), index (n,) long)."""
        d, i = self.tree.query(query.detach().cpu().double().numpy())
        return (torch.as_tensor(d, dtype=query.dtype, device=query.device),
                torch.as_tensor(i, dtype=torch.long, device=query.device))


def vertex_face_table(faces: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """Faces incident to each vertex, (P, D) long padded with -1 (D = the largest valence):
    :func:`torchtrack.body.kinematics.vertex_face_table` with that padding."""
    return kin.vertex_face_table(faces, num_vertices, pad=-1)


class VisibleSurface(NamedTuple):
    """What the camera sees of a posed mesh: visible (P,) bool vertices and the rendered
    face_index (H', W') long (-1 = background) at the resolution of ``camera``."""

    visible: torch.Tensor
    face_index: torch.Tensor
    camera: PinholeCamera


def visible_surface(vertices: torch.Tensor, normals: torch.Tensor, faces: torch.Tensor, camera: PinholeCamera,
                    *, facing: bool = True, min_cos: float = 0.0, tol: float = 0.01,
                    max_width: int | None = None) -> VisibleSurface:
    """Visible vertices of one posed mesh, vertices and normals (P, 3) world frame.

    A vertex is visible when it is in the image and not hidden behind another surface
    by more than ``tol`` (z-buffer of the posed mesh, see
    :func:`torchtrack.sensor.render.vertex_visibility`) and, with ``facing``, its normal
    is turned towards the camera by more than ``min_cos`` (cosine of the angle between
    the normal and the direction to the camera). Grazing vertices are worth dropping:
    depth sensors rarely return such surfaces, and where they do, the closest cloud
    point of a silhouette vertex lies a pixel inwards on a surface curving away, so a
    point-to-plane pair there is biased (~4 mm on an arm). ``max_width`` renders at a
    reduced resolution (same field of view).
    """
    cam = camera
    if max_width is not None and camera.width > max_width:
        cam = camera.resized(max_width, max(1, round(camera.height * max_width / camera.width)))
    with torch.no_grad():
        r = render_depth(vertices.detach()[None], faces, cam, visibility_tol=tol)
        vis = r.vertex_visible[0]
        if facing:
            to_cam = camera.position.to(vertices) - vertices.detach()
            cos = (to_cam * normals.detach()).sum(-1) / to_cam.norm(dim=-1).clamp_min(1e-9)
            vis = vis & (cos > min_cos)
    return VisibleSurface(vis, r.face_index[0], cam)


class DepthRange(NamedTuple):
    """The camera-z interval [near, far] (metres) in which the data can have points: the range
    gate of the segmentation (``segment_foreground``'s min_depth / max_depth)."""

    near: float
    far: float

    @classmethod
    def of_segmentation(cls, segment=None) -> DepthRange:
        """The range :func:`~torchtrack.sensor.segment.segment_foreground` keeps with ``segment``: a
        :class:`~torchtrack.sensor.segment.SegmentConfig`, or a dict of its fields (its defaults,
        0.4-4.5 m, for those not given)."""
        from ..sensor.segment import SegmentConfig

        cfg = segment if isinstance(segment, SegmentConfig) else SegmentConfig(**(segment or {}))
        return cls(float(cfg.min_depth), float(cfg.max_depth))


def in_view(proj: Projection, camera: PinholeCamera, *, border_px: float = 0.0,
            depth_range: DepthRange | None = None, range_margin: float = 0.0) -> torch.Tensor:
    """Points (...) bool of projections (pixels (..., 2), depth (...)) by ``camera`` that lie
    inside the volume it observes: at least ``border_px`` pixels inside the image (pixel
    centres at integers, the image spans [-0.5, W - 0.5)) and, with ``depth_range``, with a
    camera depth at least ``range_margin`` inside [near, far]. Occlusion is not tested here.

    The margins keep pairs away from where the data is truncated: a vertex just inside the
    border has its closest data point cut off on one side, and near the range limits the
    depth noise (~3 cm at 4.5 m on a Kinect v1) straddles the gate.
    """
    u, v, z = proj.pixels[..., 0], proj.pixels[..., 1], proj.depth
    b = border_px - 0.5
    ok = (z > 0) & (u >= b) & (u < camera.width - 1 - b) & (v >= b) & (v < camera.height - 1 - b)
    if depth_range is not None:
        ok = ok & (z >= depth_range.near + range_margin) & (z <= depth_range.far - range_margin)
    return ok


def observed_vertices(vertices: torch.Tensor, camera: PinholeCamera, *, border_px: float = 0.0,
                      depth_range: DepthRange | None = None, range_margin: float = 0.0) -> torch.Tensor:
    """Vertices (..., P) bool of world-frame vertices (..., P, 3) inside the observed volume of
    ``camera`` (see :func:`in_view`): where data could be, occlusion aside."""
    return in_view(camera.project(vertices.detach()), camera, border_px=border_px, depth_range=depth_range,
                   range_margin=range_margin)


def visible_vertices(vertices: torch.Tensor, normals: torch.Tensor, faces: torch.Tensor,
                     camera: PinholeCamera, *, facing: bool = True, min_cos: float = 0.0, tol: float = 0.01,
                     max_width: int | None = None) -> torch.Tensor:
    """Visible vertices (B, P) bool of posed meshes, vertices and normals (B, P, 3); see
    :func:`visible_surface`."""
    return torch.stack([visible_surface(v, n, faces, camera, facing=facing, min_cos=min_cos, tol=tol,
                                        max_width=max_width).visible for v, n in zip(vertices, normals)])


def closest_point_on_triangle(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                              c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Closest point on triangles abc, branch-free: (barycentrics (..., 3), squared distance (...)).

    points, a, b, c (..., 3), broadcastable. Candidates: the projection onto the plane
    (valid only inside the triangle) and the closest points on the three edges; the
    nearest wins. Everything follows from six dot products (f = p - a, e0 = b - a,
    e1 = c - a), so no candidate point is ever built. Degenerate triangles (segments,
    single points) fall back to the edges, whose parameter is clamped.
    """
    f, e0, e1 = points - a, b - a, c - a
    d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
    d20, d21, ff = (f * e0).sum(-1), (f * e1).sum(-1), (f * f).sum(-1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-12 * (d00 * d11).clamp_min(1e-30)
    den = torch.where(ok, den, torch.ones_like(den))
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    inside = ok & (v >= 0) & (w >= 0) & (v + w <= 1)
    dist_in = ff - 2 * (v * d20 + w * d21) + v * v * d00 + 2 * v * w * d01 + w * w * d11
    dist_in = torch.where(inside, dist_in, torch.full_like(dist_in, float("inf")))

    def edge(qe, ee, qq):  # segment start s, direction e: qe = (p-s).e, ee = e.e, qq = |p-s|^2
        t = (qe / ee.clamp_min(1e-30)).clamp(0, 1)
        return t, qq - 2 * t * qe + t * t * ee

    t_ab, dist_ab = edge(d20, d00, ff)
    t_ac, dist_ac = edge(d21, d11, ff)
    t_bc, dist_bc = edge(d21 - d20 - d01 + d00, d11 - 2 * d01 + d00, ff - 2 * d20 + d00)
    d2, k = torch.stack([dist_in, dist_ab, dist_ac, dist_bc], -1).min(-1)
    zero = torch.zeros_like(v)
    bary = torch.stack([torch.stack([1 - v - w, v, w], -1), torch.stack([1 - t_ab, t_ab, zero], -1),
                        torch.stack([1 - t_ac, zero, t_ac], -1), torch.stack([zero, 1 - t_bc, t_bc], -1)], -2)
    return bary.gather(-2, k[..., None, None].expand(*k.shape, 1, 3))[..., 0, :], d2.clamp_min(0)


def mesh_to_cloud(vertices: torch.Tensor, vertex_ids: torch.Tensor, cloud: CloudIndex
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Closest cloud point of each vertex ``vertex_ids`` (m,) of vertices (P, 3):
    (targets (m, 3), distances (m,))."""
    d, i = cloud.nearest(vertices[vertex_ids])
    return cloud.points[i].to(vertices), d


def cloud_to_mesh(points: torch.Tensor, vertices: torch.Tensor, visible: torch.Tensor,
                  faces: torch.Tensor, face_table: torch.Tensor, hint_faces: torch.Tensor | None = None,
                  k: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closest point on the visible surface for each of points (N, 3).

    Candidates per point: the faces incident to its ``k`` nearest visible vertices (k-d
    tree) whose three corners are all visible, the nearest vertex itself, and
    ``hint_faces`` (N,) long (-1 = none): for depth data, the face the camera ray of the
    point's pixel hits in a render of the posed mesh (:func:`pixel_faces`). The hint
    matters: on a mesh of uneven density the closest triangle often does not touch the
    closest vertex (k = 1 alone gets ~10% of the points of a body scan wrong, k = 8 still
    0.15%), while the rendered face is exact once the mesh is aligned with the data.
    vertices (P, 3), visible (P,) bool, faces (F, 3), face_table (P, D) from
    :func:`vertex_face_table`. Returns (corners (N, 3) global vertex ids, bary (N, 3),
    distances (N,)).
    """
    N, dev = points.shape[0], points.device
    vis_ids = visible.nonzero().squeeze(1)
    k = max(1, min(k, vis_ids.numel()))
    tree = cKDTree(vertices[vis_ids].detach().cpu().double().numpy(), balanced_tree=False, compact_nodes=False)
    _, j = tree.query(points.detach().cpu().double().numpy(), k=k)
    near = vis_ids[torch.as_tensor(j, dtype=torch.long, device=dev).reshape(N, k)]  # (N, k)
    cand = face_table[near].reshape(N, -1)  # (N, k D)
    good = (cand >= 0) & visible[faces[cand.clamp_min(0)]].all(-1)
    if hint_faces is not None:  # the rendered face is seen by construction, whatever its corners
        hint = hint_faces.to(dev)[:, None]
        cand, good = torch.cat([cand, hint], 1), torch.cat([good, hint >= 0], 1)
    pi, ci = good.nonzero(as_tuple=True)
    # The nearest vertex as a degenerate triangle guarantees every point one candidate.
    owner = torch.cat([torch.arange(N, device=dev), pi])
    tri_ids = torch.cat([near[:, :1].expand(-1, 3), faces[cand[pi, ci]]])  # (M, 3)
    tri = vertices[tri_ids]  # (M, 3, 3)
    bary, d2 = closest_point_on_triangle(points[owner], tri[:, 0], tri[:, 1], tri[:, 2])
    best = torch.full((N,), float("inf"), dtype=d2.dtype, device=dev).scatter_reduce(0, owner, d2, "amin")
    # the winning candidate of each point: the largest candidate index reaching the minimum
    hit = torch.where(d2 <= best[owner], torch.arange(owner.numel(), device=dev), -1)
    win = torch.full((N,), -1, dtype=torch.long, device=dev).scatter_reduce(0, owner, hit, "amax")
    corners, bary = tri_ids[win], bary[win]
    # the distance again from the closest point itself: the dot-product expansion used for
    # the selection loses ~0.05 mm to cancellation in float32
    closest = (bary[..., None] * vertices[corners]).sum(1)
    return corners, bary, (closest - points).norm(dim=-1)


def pixel_faces(points: torch.Tensor, face_index: torch.Tensor, camera: PinholeCamera) -> torch.Tensor:
    """Face (N,) long hit by the camera ray through each point's pixel (-1 = none), from a
    rendered face-index map (H, W) of ``camera`` (any resolution with the same field of view)."""
    proj = camera.project(points)
    H, W = face_index.shape
    sx, sy = W / camera.width, H / camera.height
    u = torch.round((proj.pixels[:, 0] + 0.5) * sx - 0.5).long()
    v = torch.round((proj.pixels[:, 1] + 0.5) * sy - 0.5).long()
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (proj.depth > 0)
    f = face_index[v.clamp(0, H - 1), u.clamp(0, W - 1)]
    return torch.where(ok, f, torch.full_like(f, -1))


def _sample(n_total: int, n: int | None, generator: torch.Generator | None, device) -> torch.Tensor:
    """Random subset of range(n_total) of size min(n, n_total) (all when n is None), sorted."""
    if n is None or n >= n_total:
        return torch.arange(n_total, device=device)
    perm = torch.randperm(n_total, generator=generator)[:n]
    return perm.sort().values.to(device)


def find_pairs(vertices: torch.Tensor, surface: VisibleSurface | torch.Tensor, faces: torch.Tensor,
               face_table: torch.Tensor, cloud: CloudIndex, *, num_mesh: int | None = None,
               num_cloud: int | None = None, max_distance: float = float("inf"), tau: float = 0.015,
               mesh_weight: float = 1.0, cloud_weight: float = 1.0, trim: float | None = None,
               observed: torch.Tensor | None = None, generator: torch.Generator | None = None) -> Pairs:
    """Both-way closest-point pairs of one frame (Eq. 5), optionally subsampled.

    vertices (P, 3) posed mesh; surface: its :class:`VisibleSurface` (or just the visible
    (P,) bool mask, then without rendered-face hints); faces (F, 3), face_table (P, D),
    cloud: the frame's :class:`CloudIndex`. ``num_mesh`` visible vertices and
    ``num_cloud`` cloud points are drawn at random (all when None). Pairs farther apart
    than ``max_distance`` are dropped, and with ``trim`` also those farther than
    ``max(trim * median, tau)`` of their direction (adaptive outlier rejection: wrong
    pairings at the edges of visibility, e.g. an inner-thigh vertex paired with the other
    leg, sit far beyond the median); pairs farther apart than ``tau`` use the
    point-to-point distance, the others point-to-plane (Eq. 4). Each direction's weights are ``1 / count`` times
    its direction weight, so the energy is a mean squared distance per direction and
    does not scale with the sampling level. ``observed`` (P,) bool (see
    :func:`observed_vertices`) restricts the mesh -> cloud vertices to those where data
    could be (the cloud -> mesh candidates stay all visible vertices).
    """
    dev = vertices.device
    visible = surface.visible if isinstance(surface, VisibleSurface) else surface
    vis_ids = visible.nonzero().squeeze(1)
    if vis_ids.numel() == 0 or len(cloud) == 0:
        raise ValueError("no visible vertices or an empty cloud: nothing to pair")
    src_ids = vis_ids if observed is None else (visible & observed.to(visible.device)).nonzero().squeeze(1)
    m_ids = src_ids[_sample(src_ids.numel(), num_mesh if mesh_weight > 0 else 0, generator, dev)]
    t_m, d_m = mesh_to_cloud(vertices, m_ids, cloud)
    c_ids = _sample(len(cloud), num_cloud, generator, dev)
    pts = cloud.points[c_ids].to(vertices)
    hint = pixel_faces(pts, surface.face_index, surface.camera) if isinstance(surface, VisibleSurface) else None
    corners_c, bary_c, d_c = cloud_to_mesh(pts, vertices, visible, faces, face_table, hint)
    lim_m = lim_c = max_distance
    if trim is not None:
        lim_m = min(max_distance, max(trim * float(d_m.median()), tau)) if d_m.numel() else max_distance
        lim_c = min(max_distance, max(trim * float(d_c.median()), tau)) if d_c.numel() else max_distance
    keep_m, keep_c = d_m <= lim_m, d_c <= lim_c
    m_ids, t_m, d_m = m_ids[keep_m], t_m[keep_m], d_m[keep_m]
    corners_c, bary_c, pts, c_ids, d_c = (corners_c[keep_c], bary_c[keep_c], pts[keep_c], c_ids[keep_c],
                                          d_c[keep_c])
    nm, nc = m_ids.numel(), c_ids.numel()
    one = torch.zeros(nm, 3, dtype=vertices.dtype, device=dev)
    one[:, 0] = 1
    corners = torch.cat([m_ids[:, None].expand(-1, 3), corners_c])
    vertex_ids, local = torch.unique(corners, return_inverse=True)
    weights = torch.cat([torch.full((nm,), mesh_weight / max(nm, 1), dtype=vertices.dtype, device=dev),
                         torch.full((nc,), cloud_weight / max(nc, 1), dtype=vertices.dtype, device=dev)])
    cloud_ids = torch.cat([torch.full((nm,), -1, dtype=torch.long, device=dev), c_ids])
    return Pairs(vertex_ids, local.reshape(-1, 3), torch.cat([one, bary_c]), torch.cat([t_m, pts]),
                 weights, cloud_ids, torch.cat([d_m, d_c]) > tau)


def concat_pairs(*parts: Pairs) -> Pairs:
    """One :class:`Pairs` holding all pairs of ``parts`` (same frame), vertex ids merged."""
    corners = torch.cat([p.vertex_ids[p.corners] for p in parts])
    vertex_ids, local = torch.unique(corners, return_inverse=True)
    cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
    return Pairs(vertex_ids, local.reshape(-1, 3), cat("bary"), cat("targets"), cat("weights"),
                 cat("cloud_ids"), cat("point"))


def plane_pairs(vertices: torch.Tensor, vertex_ids: torch.Tensor, normal: torch.Tensor, offset: float,
                weight: float, tau: float = 0.015) -> Pairs:
    """Pairs of vertices ``vertex_ids`` (m,) of vertices (P, 3) with their projections onto
    the plane normal . X = offset (e.g. the soles with the floor); weights sum to ``weight``."""
    v = vertices[vertex_ids]
    n = normal.to(v)
    dist = v @ n - offset
    targets = v - dist[:, None] * n
    m = vertex_ids.numel()
    bary = torch.zeros(m, 3, dtype=v.dtype, device=v.device)
    bary[:, 0] = 1
    vids, local = torch.unique(vertex_ids, return_inverse=True)
    return Pairs(vids, local[:, None].expand(m, 3), bary, targets,
                 torch.full((m,), weight / max(m, 1), dtype=v.dtype, device=v.device),
                 torch.full((m,), -1, dtype=torch.long, device=v.device), dist.abs() > tau)

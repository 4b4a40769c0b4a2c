"""Exact closest points on triangle meshes, vectorised in torch.

Per (point, triangle) pair: Ericson's Voronoi-region method ("Real-Time Collision
Detection", 2005, Sect. 5.1.5), written branch-free so that whole blocks of pairs
run as about a hundred element-wise tensor ops: region tests become 0/1 float masks
(sign and clamp), and results are chosen by exact selects ``x (1 - m) + y m``;
Ericson's divisions become products with per-face reciprocals from a face table.

The acceleration is exact (the result equals testing every triangle):

1. triangles larger than ``split_factor`` x the median bounding radius are bisected
   at their longest edge (same surface, so the same closest points) to bound every
   bounding-sphere radius (centre = centroid) by ``r_max``;
2. points are grouped into small cells; each group takes the ``k`` triangles whose
   centres are nearest to the group centre ``g`` and every point its best ``d``
   among them;
3. a triangle outside the candidates has its centre at least ``c_k`` (the k-th
   centre distance) from ``g``, hence its surface at least ``c_k - |p - g| - r_max``
   from the point ``p``: when that is >= ``d`` the answer is certified;
4. groups with uncertified points count the centres within
   ``R = max(d + |p - g|) + r_max`` of ``g`` and take all of them (a kNN query
   with k rounded up to a power of two; brute force when that is most of the mesh).
   Every triangle outside that ball is at least ``d`` away, so the answer is exact.

Candidate search: ``scipy.spatial.cKDTree`` for CPU tensors, chunked ``torch.cdist``
elsewhere. Glossary: N points, P vertices, F faces.

Measured (2-core CPU shared with other jobs, load average ~7, torch 2.13, float32):
N = 10,000 Kinect-like points on a 12,894-face body, 0.27-0.34 s wall (about 0.14 s
CPU) when the mesh fits the points and 0.6 s when arms are off by ~10 cm, versus
0.37-1.35 s for ``trimesh.proximity.closest_point`` in the same runs.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import torch

from ..errors import TorchtrackError
from ..runtime import torch_threads


class ClosestPoints(NamedTuple):
    """Closest points on a mesh for N query points.

    distances (N,) metres; points (N, 3) closest surface points; faces (N,) long
    index of the triangle that holds each closest point.
    """

    distances: torch.Tensor
    points: torch.Tensor
    faces: torch.Tensor


# Branch-free arithmetic masks: on CPU, float sign/clamp run ~10x faster than
# comparisons and torch.where (bool kernels), and this is the inner loop.
def _masks(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(1.0 where x <= 0 else 0.0, 1.0 where x >= 0 else 0.0)."""
    s = x.sign()
    return 1 - s.clamp(min=0), 1 + s.clamp(max=0)


def _region_vw(d1: torch.Tensor, d2: torch.Tensor, tab: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Barycentrics (v, w) of the closest point, q = a + v ab + w ac (Ericson 5.1.5).

    d1 = ab.ap, d2 = ac.ap; tab the face columns (see :func:`face_table`). Ericson's
    d3..d6 and va, vb, vc follow from d1, d2 and per-face constants (d3 = ab.bp =
    d1 - ab.ab, vb = d1 ac.ac - ab.ac d2, va + vb + vc = the Gram determinant, ...),
    and his divisions become products with per-face reciprocals; the region tests and
    their order are his.
    """
    aa, e, cc, inv_aa, inv_cc, inv_bb, det, inv_det = tab[9:17]
    d3, d4, d5, d6 = d1 - aa, d2 - e, d1 - e, d2 - cc
    d43, d56 = d4 - d3, d5 - d6  # bc.bp and bc.cp (with the sign of Ericson's tests)
    vb = torch.addcmul(d1 * cc, e, d2, value=-1)
    vc = torch.addcmul(aa * d2, e, d1, value=-1)
    va = det - vb - vc
    # Face region; the clamps only bite on rounding noise and keep q on the triangle.
    v = (vb * inv_det).clamp_(0, 1)
    w = torch.minimum((vc * inv_det).clamp_(min=0), 1 - v)
    t_bc = d43 * inv_bb
    le1, ge1 = _masks(d1)
    le2, ge2 = _masks(d2)
    le3, ge3 = _masks(d3)
    le6, ge6 = _masks(d6)
    le43, ge43 = _masks(d43)
    le56, ge56 = _masks(d56)
    # Ericson's early returns, in order: vertex A, B, edge AB, vertex C, edge AC, edge BC.
    # (mask, v or None for 0, w or None for 0); applied last-first so the first test wins.
    regions = [
        (le1 * le2, None, None),
        (ge3 * le43, 1, None),
        (_masks(vc)[0] * ge1 * le3, d1 * inv_aa, None),
        (ge6 * le56, None, 1),
        (_masks(vb)[0] * ge2 * le6, None, d2 * inv_cc),
        (_masks(va)[0] * ge43 * ge56, 1 - t_bc, t_bc),
    ]
    for m, rv, rw in reversed(regions):
        # Exact selects (m is exactly 0 or 1): v (1 - m) + rv m, never v + m (rv - v).
        keep = 1 - m
        v, w = _select(v, keep, m, rv), _select(w, keep, m, rw)
    return v, w


def _select(x: torch.Tensor, keep: torch.Tensor, m: torch.Tensor, value) -> torch.Tensor:
    """x where keep = 1, value (a tensor, 1, or None for 0) where m = 1 - keep = 1."""
    if value is None:
        return x * keep
    if isinstance(value, torch.Tensor):
        return torch.addcmul(x * keep, m, value)
    return torch.addcmul(m, x, keep)  # value == 1


def _pair_sqdist(p: Sequence[torch.Tensor], tab: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Squared distance and (v, w) for points p = (px, py, pz) against face columns tab (17, ...)."""
    ap = [p[i] - tab[i] for i in range(3)]
    ab, ac = tab[3:6], tab[6:9]
    d1 = torch.addcmul(torch.addcmul(ab[0] * ap[0], ab[1], ap[1]), ab[2], ap[2])
    d2 = torch.addcmul(torch.addcmul(ac[0] * ap[0], ac[1], ap[1]), ac[2], ap[2])
    v, w = _region_vw(d1, d2, tab)
    r = [torch.addcmul(torch.addcmul(ap[i], v, ab[i], value=-1), w, ac[i], value=-1) for i in range(3)]
    return torch.addcmul(torch.addcmul(r[0] * r[0], r[1], r[1]), r[2], r[2]), v, w


TABLE_ROWS = 17


def _reciprocal(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x > 0, 1 / torch.where(x > 0, x, 1), 0)


def face_table(tri: torch.Tensor, degenerate_tol: float = 1e-12) -> torch.Tensor:
    """Per-face columns (17, F) for triangles tri (F, 3, 3): a (3), ab (3), ac (3),
    ab.ab, ab.ac, ac.ac, 1/ab.ab, 1/ac.ac, 1/bc.bc, det = ab.ab ac.ac - (ab.ac)^2, 1/det.

    Built in float64. Triangles whose corner angle at a has sin^2 below
    ``degenerate_tol`` (slivers, collinear or repeated corners) are stored as their
    longest edge (a, b, a), i.e. ac = 0: every Gram term with ac is then exactly 0
    and the region tests resolve to vertex a, vertex b or edge ab exactly, whereas a
    near-zero area would leave the region tests to rounding noise.
    The surface moves by at most sqrt(degenerate_tol) x the edge length.
    """
    t = tri.double()
    a, ab, ac = t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    aa, e, cc = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
    bad = (aa * cc - e * e) <= degenerate_tol * aa * cc
    if bool(bad.any()):
        tb = t[bad]
        edges = torch.stack([tb[:, 1] - tb[:, 0], tb[:, 2] - tb[:, 1], tb[:, 0] - tb[:, 2]], 1)
        longest = (edges * edges).sum(-1).argmax(dim=1)
        start = tb.gather(1, longest[:, None, None].expand(-1, 1, 3))[:, 0]
        seg = edges.gather(1, longest[:, None, None].expand(-1, 1, 3))[:, 0]
        a, ab, ac = a.clone(), ab.clone(), ac.clone()
        a[bad], ab[bad], ac[bad] = start, seg, 0
        aa, e, cc = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
    det = torch.where(bad, 0, aa * cc - e * e)
    bc = ac - ab
    consts = torch.stack([aa, e, cc, _reciprocal(aa), _reciprocal(cc), _reciprocal((bc * bc).sum(-1)),
                          det, _reciprocal(det)])
    return torch.cat([a.T, ab.T, ac.T, consts]).to(tri.dtype).contiguous()


def closest_point_on_triangle(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                              c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact closest point on triangles ``abc`` (Ericson's Voronoi-region method).

    points, a, b, c (..., 3), broadcastable. Returns (closest (..., 3), squared
    distance (...)). Degenerate triangles (segments, single points) are handled.
    """
    points, a, b, c = torch.broadcast_tensors(points, a, b, c)
    tri = torch.stack([a, b, c], dim=-2).reshape(-1, 3, 3)
    tab = face_table(tri)
    d2, v, w = _pair_sqdist(points.reshape(-1, 3).T, tab)
    closest = tab[0:3].T + v[:, None] * tab[3:6].T + w[:, None] * tab[6:9].T
    return closest.reshape(points.shape), d2.reshape(points.shape[:-1])


def _check_mesh(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor) -> None:
    if points.ndim != 2 or points.shape[-1] != 3:
        raise TorchtrackError(f"points must be (N, 3), got {tuple(points.shape)}")
    if vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise TorchtrackError(f"vertices must be (P, 3), got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.shape[0] == 0:
        raise TorchtrackError(f"faces must be (F, 3) with F > 0, got {tuple(faces.shape)}")


# Blocks of 16 candidate rows x 2000 point columns. Every temporary stays below
# torch's parallel grain (32768 elements) and below the allocator's mmap threshold:
# ops run on the calling thread (no OpenMP barriers, which stall for milliseconds
# when the cores are shared) and reuse freed memory instead of faulting in pages.
# For the same reason the minimum over candidates is a tree of element-wise
# compare-and-blend steps, not a torch reduction.
_BLOCK_ROWS, _BLOCK_COLS, _GPU_BLOCK_COLS = 16, 2000, 1 << 16


def _lt(b: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """1.0 where b < a, else 0.0."""
    return (a - b).sign().clamp_(min=0)


def _argmin_rows(vals: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum over rows of vals (k, r) and the matching entries of idx (k, r); ties keep lower rows."""
    while vals.shape[0] > 1:
        h = vals.shape[0] // 2
        a, b, ia, ib = vals[:h], vals[h:2 * h], idx[:h], idx[h:2 * h]
        # minimum is exact; the ids blend is exact for integer-valued floats below 2**24
        v, i = torch.minimum(a, b), torch.addcmul(ia, _lt(b, a), ib - ia)
        if vals.shape[0] % 2:
            v, i = torch.cat([v, vals[-1:]]), torch.cat([i, idx[-1:]])
        vals, idx = v, i
    return vals[0], idx[0]


def _best_columns(points: torch.Tensor, tab: torch.Tensor, cand: torch.Tensor | None,
                  group: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Best table column per point.

    points (n, 3), tab (17, F); cand (k, G) candidate columns per group and group (n,)
    the group of each point (None: one group per point), or cand None for all F columns.
    Returns (squared distance (n,), column (n,) long).
    """
    pts_t = points.T.contiguous()
    k = tab.shape[1] if cand is None else cand.shape[0]
    cols_per_block = _BLOCK_COLS if points.device.type == "cpu" else _GPU_BLOCK_COLS
    ramp = torch.arange(k, device=points.device, dtype=points.dtype) if cand is None else None
    # Few points: taller blocks, so that each op still covers ~_BLOCK_ROWS x _BLOCK_COLS pairs.
    rows = max(_BLOCK_ROWS, (_BLOCK_ROWS * cols_per_block) // max(1, min(points.shape[0], cols_per_block)))
    d2s, cols = [], []
    for i in range(0, points.shape[0], cols_per_block):
        p = pts_t[:, i:i + cols_per_block]  # (3, r): broadcasts against (kb, r) blocks
        g = None if group is None else group[i:i + cols_per_block]
        best = best_col = None
        for j in range(0, k, rows):
            if cand is None:
                sub, col = tab[:, j:j + rows, None], ramp[j:j + rows, None].expand(-1, p.shape[1])
            else:
                ids = cand[j:j + rows]
                ids = ids[:, i:i + cols_per_block] if g is None else ids.index_select(1, g)
                sub, col = tab.index_select(1, ids.reshape(-1)).view(TABLE_ROWS, *ids.shape), ids.to(points.dtype)
            d2, at = _argmin_rows(_pair_sqdist(p, sub)[0], col)
            if best is None:
                best, best_col = d2, at
            else:
                best_col = torch.addcmul(best_col, _lt(d2, best), at - best_col)
                best = torch.minimum(best, d2)
        d2s.append(best), cols.append(best_col)
    # Column ids travel as floats through the blends: exact below 2**24 (float32).
    return torch.cat(d2s), torch.cat(cols).round().long()


def _best_of(points: torch.Tensor, tab: torch.Tensor, cand: torch.Tensor | None,
             face_ids: torch.Tensor | None = None, group: torch.Tensor | None = None) -> ClosestPoints:
    """Closest points (n, 3) among cand (k, G) columns of tab (17, F) shared by the points of
    each group (group (n,); None: cand is (k, n), one column per point), or all if cand is None.

    face_ids (F,) maps table columns to the caller's face indices.
    """
    if points.shape[0] == 0:
        return _empty(points)
    if tab.shape[1] >= 1 << 24:
        raise TorchtrackError(f"meshes of up to 2**24 faces are supported, got {tab.shape[1]}")
    d2, col = _best_columns(points, tab, cand, group)
    sel = tab[:, col]  # recompute the winners' closest points (n pairs)
    _, v, w = _pair_sqdist(points.T, sel)
    closest = sel[0:3].T + v[:, None] * sel[3:6].T + w[:, None] * sel[6:9].T
    face = col if face_ids is None else face_ids[col]
    return ClosestPoints(d2.clamp_min(0).sqrt(), closest, face)


def _empty(points: torch.Tensor) -> ClosestPoints:
    return ClosestPoints(points.new_zeros(0), points.new_zeros(0, 3),
                         torch.zeros(0, dtype=torch.long, device=points.device))


def closest_points_brute_force(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                               threads: int | None = 1) -> ClosestPoints:
    """Closest points by testing every triangle for every point (O(N F), blocked).

    points (N, 3), vertices (P, 3), faces (F, 3); threads as in :func:`closest_points_on_mesh`.
    """
    _check_mesh(points, vertices, faces)
    with torch_threads(threads if points.device.type == "cpu" else None):
        return _best_of(points, face_table(vertices.to(points.dtype)[faces.long()]), None)


def _centroids(tri: torch.Tensor) -> torch.Tensor:
    return (tri[:, 0] + tri[:, 1] + tri[:, 2]) / 3


def _radii(tri: torch.Tensor) -> torch.Tensor:
    """Bounding-sphere radius (F,) about the centroid of triangles tri (F, 3, 3)."""
    c = _centroids(tri)
    sq = [((tri[:, i] - c) ** 2).sum(-1) for i in range(3)]
    return torch.maximum(torch.maximum(sq[0], sq[1]), sq[2]).sqrt()


def split_large_triangles(tri: torch.Tensor, max_radius: float,
                          max_rounds: int = 40) -> tuple[torch.Tensor, torch.Tensor]:
    """Bisect triangles (F, 3, 3) at their longest edge until every radius <= max_radius.

    The union of the pieces is the original surface, so closest points are unchanged.
    Returns (pieces (F', 3, 3), source face index (F',)).
    """
    src = torch.arange(tri.shape[0], device=tri.device)
    big = _radii(tri) > max_radius
    done, done_src = [tri[~big]], [src[~big]]
    work, work_src = tri[big], src[big]
    for _ in range(max_rounds):
        if work.shape[0] == 0:
            break
        sq = torch.stack([((work[:, (i + 1) % 3] - work[:, i]) ** 2).sum(-1) for i in range(3)], 1)
        longest = sq.argmax(dim=1)  # edge i runs from corner i to corner i+1
        order = (longest[:, None] + torch.arange(3, device=tri.device)) % 3
        t = work.gather(1, order[..., None].expand(-1, 3, 3))  # now the longest edge is (0, 1)
        mid = 0.5 * (t[:, 0] + t[:, 1])
        work = torch.cat([torch.stack([t[:, 0], mid, t[:, 2]], 1), torch.stack([mid, t[:, 1], t[:, 2]], 1)])
        work_src = work_src.repeat(2)
        big = _radii(work) > max_radius
        done.append(work[~big]), done_src.append(work_src[~big])
        work, work_src = work[big], work_src[big]
    done.append(work), done_src.append(work_src)  # whatever max_rounds left (none in practice)
    return torch.cat(done), torch.cat(done_src)


class _CentreIndex:
    """k-nearest and range-count queries over triangle centres (F', 3).

    ``scipy.spatial.cKDTree`` for CPU tensors; chunked ``torch.cdist`` elsewhere.
    """

    def __init__(self, centres: torch.Tensor, search: str = "auto"):
        if search not in ("auto", "kdtree", "torch"):
            raise ValueError(f"search must be 'auto', 'kdtree' or 'torch', got {search!r}")
        self.centres, self.tree = centres, None
        if search == "kdtree" or (search == "auto" and centres.device.type == "cpu"):
            from scipy.spatial import cKDTree

            self.tree = cKDTree(centres.detach().cpu().double().numpy())

    def knn(self, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """ids (G, k) long of the k nearest centres to queries (G, 3), and the k-th distance (G,)."""
        if self.tree is not None:
            dist, ids = self.tree.query(queries.detach().cpu().double().numpy(), k=k, workers=-1)
            g = queries.shape[0]
            ids = torch.from_numpy(np.asarray(ids, dtype=np.int64).reshape(g, k))
            return ids, torch.from_numpy(np.asarray(dist).reshape(g, k)[:, -1]).to(queries.dtype)
        out = [torch.cdist(q, self.centres).topk(k, dim=1, largest=False, sorted=True)
               for q in self._chunks(queries)]
        return torch.cat([o.indices for o in out]), torch.cat([o.values[:, -1] for o in out])

    def count_within(self, queries: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        """Number (G,) of centres within radius (G,) of queries (G, 3)."""
        if self.tree is not None:
            counts = self.tree.query_ball_point(queries.detach().cpu().double().numpy(),
                                                radius.detach().cpu().double().numpy(),
                                                return_length=True, workers=-1)
            return torch.from_numpy(np.asarray(counts, dtype=np.int64).reshape(-1))
        rows = self._rows()
        return torch.cat([(torch.cdist(q, self.centres) <= radius[i:i + rows, None]).sum(1)
                          for i, q in zip(range(0, queries.shape[0], rows), self._chunks(queries))])

    def _rows(self) -> int:
        return max(1, (1 << 24) // self.centres.shape[0])

    def _chunks(self, queries: torch.Tensor) -> list[torch.Tensor]:
        rows = self._rows()
        return [queries[i:i + rows] for i in range(0, queries.shape[0], rows)]


def _group_points(points: torch.Tensor, cell: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bucket points (N, 3) into cubic cells of side ``cell``.

    Returns group (N,) long, group centres (G, 3) (mean of their points) and each
    point's distance to its group centre (N,).
    """
    key = torch.floor(points / cell).long()
    key = key - key.amin(dim=0)
    dims = key.amax(dim=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, group = torch.unique(flat, return_inverse=True)
    num = int(group.max()) + 1
    counts = torch.bincount(group, minlength=num).to(points.dtype)
    centres = points.new_zeros(num, 3).index_add_(0, group, points) / counts[:, None]
    return group, centres, (points - centres[group]).norm(dim=-1)


def closest_points_on_mesh(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                           k: int = 32, split_factor: float = 2.0, cell: float | None = None,
                           search: str = "auto", threads: int | None = 1) -> ClosestPoints:
    """Exact closest points on a triangle mesh, accelerated (see module docstring).

    points (N, 3), vertices (P, 3), faces (F, 3). Triangles larger than ``split_factor``
    times the median bounding radius are bisected first (same surface, tighter bound).
    Points are grouped into cells of side ``cell`` (default: the largest triangle
    radius); each group takes the ``k`` triangles with centres nearest its centre,
    then groups without a certificate take every triangle that can still be closer.
    The result equals :func:`closest_points_brute_force` up to ties between equally
    close triangles and float rounding. Device and dtype follow ``points``. ``search``:
    "kdtree" (scipy, the default on CPU), "torch" (cdist, the default elsewhere) or "auto".

    ``threads``: torch intra-op threads while this runs on CPU (restored afterwards;
    None leaves the setting alone). The pair blocks are sized to run serially anyway,
    and idle OpenMP workers would otherwise compete with the k-d tree's threads (on
    a busy 2-core machine 1 thread measured ~5x faster than 2).
    """
    _check_mesh(points, vertices, faces)
    with torch_threads(threads if points.device.type == "cpu" else None):
        return _closest_points(points, vertices, faces, k, split_factor, cell, search)


def _closest_points(points, vertices, faces, k, split_factor, cell, search) -> ClosestPoints:
    n = points.shape[0]
    tri = vertices.to(points.dtype)[faces.long()]
    if n == 0:
        return _empty(points)
    tri, src = split_large_triangles(tri, float(_radii(tri).median()) * split_factor)
    tab, r_max = face_table(tri), float(_radii(tri).max())
    num = tri.shape[0]
    index = _CentreIndex(_centroids(tri), search)
    group, centres, offset = _group_points(points, cell or max(r_max, 1e-6))
    k = min(k, num)
    ids, kth = index.knn(centres, k)
    ids, kth = ids.to(points.device), kth.to(points.device)
    result = _best_of(points, tab, ids.T.contiguous(), src, group)
    # Any triangle outside a group's candidates has its centre >= kth from the group
    # centre, hence its surface >= kth - offset - r_max from the point. ``need`` is the
    # radius around the group centre that must be searched to prove the best exact.
    need = result.distances + offset + r_max
    todo = (need > kth[group]).nonzero()[:, 0] if k < num else group[:0]
    if todo.numel() > 0:
        _refine(points, tab, src, index, group, centres, need, todo, 2 * k, result)
    return result


def _refine(points, tab, src, index: _CentreIndex, group, centres, need, todo, k_min: int,
            result: ClosestPoints) -> None:
    """Redo points ``todo`` with every triangle whose centre lies within the group's radius."""
    num_groups, num = centres.shape[0], tab.shape[1]
    radius = need.new_zeros(num_groups).scatter_reduce_(0, group[todo], need[todo], "amax")
    groups = torch.unique(group[todo])
    counts = index.count_within(centres[groups], radius[groups]).to(points.device)
    # Candidate counts rounded up to powers of two: a few kNN queries of fixed k.
    k_need = (2 ** torch.log2(counts.clamp_min(k_min).double()).ceil()).long()
    row = torch.full((num_groups,), -1, dtype=torch.long, device=points.device)
    for kk in torch.unique(k_need).tolist():
        sel = groups[k_need == kk]
        pts = todo[torch.isin(group[todo], sel)]
        if kk >= num // 2:
            found = _best_of(points[pts], tab, None, src)
        else:
            ids, _ = index.knn(centres[sel], kk)
            row[sel] = torch.arange(sel.numel(), device=points.device)
            found = _best_of(points[pts], tab, ids.to(points.device).T.contiguous(), src, row[group[pts]])
        _store(result, pts, found, slice(None))


def _store(result: ClosestPoints, where: torch.Tensor, found: ClosestPoints, sel) -> None:
    result.distances[where] = found.distances[sel]
    result.points[where] = found.points[sel]
    result.faces[where] = found.faces[sel]

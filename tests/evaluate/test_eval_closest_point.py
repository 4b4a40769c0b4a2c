import numpy as np
import pytest
import torch
import trimesh

from torchtrack.evaluate import (closest_point_on_triangle, closest_points_brute_force,
                                 closest_points_on_mesh)
from torchtrack.evaluate.closest_point import split_large_triangles


def _segment_sqdist(p, a, b):
    """Squared distance from p (3,) to segments a, b (F, 3)."""
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    return ((p - (a + t[:, None] * ab)) ** 2).sum(-1)


def _slow_twin(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Independent formulation, point by point over all faces: the plane projection if it
    falls inside the triangle, else the nearest of the three edges."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    nn = (n * n).sum(-1)
    out = []
    for p in points:
        d2 = np.minimum(np.minimum(_segment_sqdist(p, a, b), _segment_sqdist(p, b, c)), _segment_sqdist(p, c, a))
        h = ((p - a) * n).sum(-1) / np.maximum(nn, 1e-300)
        q = p - h[:, None] * n
        inside = ((np.cross(b - a, q - a) * n).sum(-1) >= 0) & ((np.cross(c - b, q - b) * n).sum(-1) >= 0) \
            & ((np.cross(a - c, q - c) * n).sum(-1) >= 0) & (nn > 1e-30)
        out.append(np.where(inside, h * h * nn, d2).min())
    return np.sqrt(np.array(out))


def _region_points(tri: np.ndarray, gen: np.random.Generator, per_region: int = 20) -> np.ndarray:
    """Points in every Voronoi region of a triangle: vertex, edge and face regions, off-plane too."""
    a, b, c = tri
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    centroid = tri.mean(0)
    pts = []
    for v in (a, b, c):  # beyond each vertex
        out = v - centroid
        pts.append(v + out * gen.uniform(0.1, 2.0, (per_region, 1)) + n * gen.normal(0, 0.3, (per_region, 1)))
        pts.append(np.repeat(v[None], 2, 0) + n * np.array([[0.0], [0.5]]))  # exactly at / above a vertex
    for p, q in ((a, b), (b, c), (c, a)):  # beyond each edge, projecting onto it
        e = q - p
        out = np.cross(e, n)
        out /= np.linalg.norm(out)
        t = gen.uniform(0, 1, (per_region, 1))
        pts.append(p + t * e + out * gen.uniform(0.01, 1.0, (per_region, 1)) + n * gen.normal(0, 0.3, (per_region, 1)))
        pts.append(p + 0.5 * e + np.zeros((1, 3)))  # exactly on an edge
    w = gen.dirichlet(np.ones(3), per_region)  # above the face
    pts.append(w @ tri + n * gen.normal(0, 0.5, (per_region, 1)))
    return np.concatenate(pts)


def test_single_triangle_regions_match_slow_twin():
    gen = np.random.default_rng(0)
    for _ in range(10):
        tri = gen.normal(size=(3, 3))
        pts = _region_points(tri, gen)
        q, d2 = closest_point_on_triangle(torch.from_numpy(pts), *[torch.from_numpy(v) for v in tri])
        expected = _slow_twin(pts, tri, np.array([[0, 1, 2]]))
        np.testing.assert_allclose(np.sqrt(d2.numpy()), expected, atol=1e-12)
        # The closest point is on the triangle (trimesh's own per-triangle routine agrees).
        ref = trimesh.triangles.closest_point(np.repeat(tri[None], len(pts), 0), pts)
        np.testing.assert_allclose(q.numpy(), ref, atol=1e-9)


def test_degenerate_triangles():
    gen = np.random.default_rng(1)
    a = gen.normal(size=3)
    b = gen.normal(size=3)
    tris = [np.stack([a, a, a]), np.stack([a, b, b]), np.stack([a, b, 0.5 * (a + b)]),
            np.stack([a, 0.3 * a + 0.7 * b, b])]
    pts = gen.normal(size=(200, 3)) * 2
    for tri in tris:
        _, d2 = closest_point_on_triangle(torch.from_numpy(pts), *[torch.from_numpy(v) for v in tri])
        assert torch.isfinite(d2).all()
        expected = np.sqrt([min(_segment_sqdist(p, tri[[0]], tri[[1]])[0], _segment_sqdist(p, tri[[1]], tri[[2]])[0],
                                _segment_sqdist(p, tri[[2]], tri[[0]])[0]) for p in pts])
        np.testing.assert_allclose(np.sqrt(d2.numpy()), expected, atol=1e-9)


def _sphere(subdivisions=3, radius=0.3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return m, torch.from_numpy(m.vertices.copy()), torch.from_numpy(m.faces.copy())


@pytest.mark.parametrize("search", ["kdtree", "torch"])
def test_mesh_matches_brute_force_and_trimesh(search):
    m, V, F = _sphere()
    gen = np.random.default_rng(2)
    # Near the surface (most), far away, inside, and exactly at vertices / edge midpoints.
    pts = np.concatenate([
        trimesh.sample.sample_surface(m, 300, seed=3)[0] * gen.uniform(0.9, 1.1, (300, 1)),
        gen.normal(size=(50, 3)) * 1.5,
        gen.normal(size=(50, 3)) * 0.05,
        m.vertices[:20] * 1.05,
        m.vertices[m.edges_unique[:20]].mean(1) * 1.02,
    ])
    P = torch.from_numpy(pts)
    fast = closest_points_on_mesh(P, V, F, search=search)
    slow = closest_points_brute_force(P, V, F)
    np.testing.assert_allclose(fast.distances.numpy(), slow.distances.numpy(), atol=1e-12)
    np.testing.assert_allclose(fast.distances.numpy(), _slow_twin(pts, m.vertices, m.faces), atol=1e-12)
    _, dist, _ = trimesh.proximity.closest_point(m, pts)
    np.testing.assert_allclose(fast.distances.numpy(), dist, atol=1e-6)
    # Reported points lie on the reported faces and at the reported distance.
    np.testing.assert_allclose((P - fast.points).norm(dim=-1).numpy(), fast.distances.numpy(), atol=1e-12)
    on_face = trimesh.triangles.closest_point(m.vertices[m.faces[fast.faces.numpy()]], fast.points.numpy())
    np.testing.assert_allclose(on_face, fast.points.numpy(), atol=1e-9)


def test_body_mesh_matches_brute_force(body_model):
    # A posed body (uneven triangle sizes, so splitting and every refinement round run)
    V = body_model.template.double()
    F = body_model.faces
    gen = torch.Generator().manual_seed(4)
    idx = torch.randint(0, V.shape[0], (1000,), generator=gen)
    scale = torch.rand(1000, 1, generator=gen, dtype=torch.float64) ** 3 * 0.2  # mostly near, tail far
    P = V[idx] + torch.randn(1000, 3, generator=gen, dtype=torch.float64) * scale
    fast = closest_points_on_mesh(P, V, F)
    sub = slice(0, None, 5)  # the slow twins on every 5th point
    slow = closest_points_brute_force(P[sub], V, F)
    assert (fast.distances[sub] - slow.distances).abs().max() < 1e-12
    twin = _slow_twin(P.numpy()[:40], V.numpy(), F.numpy())
    np.testing.assert_allclose(fast.distances.numpy()[:40], twin, atol=1e-12)
    # trimesh's own exact per-triangle routine on the faces we report
    ref = trimesh.triangles.closest_point(V.numpy()[F.numpy()[fast.faces.numpy()]], P.numpy())
    np.testing.assert_allclose(ref, fast.points.numpy(), atol=1e-9)
    # float32 within float rounding of the float64 answer
    f32 = closest_points_on_mesh(P.float(), V.float(), F)
    assert (f32.distances.double() - fast.distances).abs().max() < 2e-6


def test_points_over_a_quad_mesh_closed_form():
    # Unit square z = 0 as a 10 x 10 grid of quads (200 triangles), points at height h.
    n = 10
    g = np.linspace(0, 1, n + 1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    V = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], -1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]
    i = i.ravel()
    F = np.concatenate([np.stack([i, i + n + 1, i + 1], -1), np.stack([i + 1, i + n + 1, i + n + 2], -1)])
    gen = np.random.default_rng(5)
    h = 0.037
    inside = np.concatenate([gen.uniform(0, 1, (400, 2)), np.full((400, 1), h)], 1)
    dx = 0.2
    outside = np.concatenate([np.full((100, 1), 1 + dx), gen.uniform(0, 1, (100, 1)), np.full((100, 1), -h)], 1)
    P = torch.from_numpy(np.concatenate([inside, outside]))
    d = closest_points_on_mesh(P, torch.from_numpy(V), torch.from_numpy(F)).distances.numpy()
    np.testing.assert_allclose(d[:400], h, atol=1e-12)
    np.testing.assert_allclose(d[400:], np.hypot(h, dx), atol=1e-12)


def test_split_keeps_the_surface():
    gen = np.random.default_rng(6)
    tri = torch.from_numpy(gen.normal(size=(20, 3, 3)))
    tri[0] *= 30  # one huge triangle, one sliver
    tri[1, 2] = tri[1, 0] + 1e-3 * (tri[1, 2] - tri[1, 0]) + 5 * (tri[1, 1] - tri[1, 0])
    pieces, src = split_large_triangles(tri, 0.5)
    assert (pieces.shape[0] > 20) and int(src.max()) == 19
    c = pieces.mean(1)
    r = (pieces - c[:, None]).norm(dim=-1).amax(1)
    assert float(r.max()) <= 0.5
    # Same total area per source face
    area = lambda t: torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]).norm(dim=-1) / 2  # noqa: E731
    per_src = torch.zeros(20, dtype=torch.float64).index_add_(0, src, area(pieces))
    assert torch.allclose(per_src, area(tri), rtol=1e-10)

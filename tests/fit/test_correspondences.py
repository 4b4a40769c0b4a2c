"""Closest points, visibility and pairing against slow twins (brute force, dense sampling)."""

import torch

from torchtrack.fit.correspondences import (CloudIndex, DepthRange, closest_point_on_triangle, cloud_to_mesh,
                                            concat_pairs, find_pairs, observed_vertices, pixel_faces, plane_pairs,
                                            vertex_face_table, visible_surface)
from torchtrack.sensor.camera import camera_preset, look_at

from fit_helpers import calibration_poses


def _dense_closest(p, a, b, c, n=200):
    """Slow twin: minimum over a dense barycentric grid of each triangle."""
    t = torch.linspace(0, 1, n, dtype=torch.float64)
    u, v = torch.meshgrid(t, t, indexing="ij")
    keep = (u + v) <= 1
    u, v = u[keep], v[keep]
    pts = a[:, None] + u[None, :, None] * (b - a)[:, None] + v[None, :, None] * (c - a)[:, None]
    return ((pts - p[:, None]) ** 2).sum(-1).min(1).values


def test_closest_point_on_triangle_matches_dense_sampling():
    g = torch.Generator().manual_seed(0)
    a, b, c, p = (torch.randn(300, 3, generator=g, dtype=torch.float64) for _ in range(4))
    c[:20] = a[:20]  # degenerate: segments
    b[20:30], c[20:30] = a[20:30], a[20:30]  # degenerate: points
    bary, d2 = closest_point_on_triangle(p, a, b, c)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    assert torch.allclose(((q - p) ** 2).sum(-1), d2, atol=1e-10)
    assert bool((bary >= -1e-12).all()) and torch.allclose(bary.sum(-1), torch.ones(300, dtype=torch.float64))
    ref = _dense_closest(p, a, b, c)
    assert bool((d2 <= ref + 1e-12).all()), "never worse than the dense grid"
    assert torch.allclose(d2.sqrt(), ref.sqrt(), atol=0.02)  # grid spacing bound


def test_cloud_to_mesh_exact_on_the_surface(model13, near_camera):
    """Rendered points lie on the mesh: their distance must be ~0 and equal a brute-force search."""
    out = model13(torch.zeros(1, 13), calibration_poses()[:1])
    v, n = out.vertices[0], out.normals[0]
    surf = visible_surface(v, n, model13.faces, near_camera, facing=False)
    from torchtrack.sensor.render import render_depth

    depth = render_depth(v, model13.faces, near_camera).depth
    pts = near_camera.backproject_world(depth)[depth > 0][::7]
    table = vertex_face_table(model13.faces, model13.num_vertices)
    hint = pixel_faces(pts, surf.face_index, surf.camera)
    corners, bary, dist = cloud_to_mesh(pts, v, torch.ones_like(surf.visible), model13.faces, table, hint)
    assert float(dist.max()) < 2e-5
    q = (bary[..., None] * v[corners]).sum(1)
    assert torch.allclose((q - pts).norm(dim=-1), dist, atol=1e-6)
    # brute force over all faces on a subset (slow twin)
    sub = pts[:300]
    tri = v[model13.faces]
    _, d2 = closest_point_on_triangle(sub[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    assert torch.allclose(dist[:300], d2.min(1).values.sqrt(), atol=1e-5)


def test_cloud_to_mesh_without_hint_is_an_upper_bound(model13):
    """Off-surface points: the result is a true point on a visible face, never closer than brute force."""
    g = torch.Generator().manual_seed(1)
    out = model13(torch.zeros(1, 13), calibration_poses()[:1])
    v = out.vertices[0]
    pts = v[torch.randint(0, v.shape[0], (400,), generator=g)] + 0.01 * torch.randn(400, 3, generator=g)
    table = vertex_face_table(model13.faces, model13.num_vertices)
    vis = torch.ones(v.shape[0], dtype=torch.bool)
    corners, bary, dist = cloud_to_mesh(pts, v, vis, model13.faces, table)
    tri = v[model13.faces]
    _, d2 = closest_point_on_triangle(pts[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    exact = d2.min(1).values.sqrt()
    assert bool((dist >= exact - 1e-6).all())
    assert float((dist - exact).median()) < 1e-6  # right for most points


def test_visibility_front_back_and_facing(model13, near_camera):
    out = model13(torch.zeros(2, 13), calibration_poses())
    front = visible_surface(out.vertices[0], out.normals[0], model13.faces, near_camera)
    back = visible_surface(out.vertices[1], out.normals[1], model13.faces, near_camera)
    # the body faces -Y, the camera stands at -Y: the front view sees vertices with normals towards -Y
    ny = out.normals[0, front.visible, 1]
    assert float((ny < 0).float().mean()) > 0.9
    assert float((out.normals[1, back.visible, 1] < 0).float().mean()) > 0.9  # turned: world normals flip too
    assert 1500 < int(front.visible.sum()) < 4500
    no_facing = visible_surface(out.vertices[0], out.normals[0], model13.faces, near_camera, facing=False)
    assert bool((front.visible <= no_facing.visible).all())


def test_find_pairs_directions_and_weights(model13, near_camera):
    out = model13(torch.zeros(1, 13), calibration_poses()[:1])
    v, n = out.vertices[0], out.normals[0]
    surf = visible_surface(v, n, model13.faces, near_camera)
    cloud = CloudIndex(v[surf.visible][::2] + torch.tensor([0.0, 0.0, 0.03]))  # shifted up 3 cm
    table = vertex_face_table(model13.faces, model13.num_vertices)
    p = find_pairs(v, surf, model13.faces, table, cloud, num_mesh=200, num_cloud=100, mesh_weight=0.25,
                   generator=torch.Generator().manual_seed(0))
    mesh = p.cloud_ids < 0
    assert int(mesh.sum()) == 200 and int((~mesh).sum()) == 100
    assert abs(float(p.weights[mesh].sum()) - 0.25) < 1e-6 and abs(float(p.weights[~mesh].sum()) - 1) < 1e-6
    M = (p.bary[..., None] * v[p.vertex_ids][p.corners]).sum(1)
    assert torch.equal(p.point, (M - p.targets).norm(dim=-1) > 0.015), "Eq. 4: point mode beyond tau"
    assert bool(p.point.any()) and bool((~p.point).any())
    floor = plane_pairs(v, torch.arange(5), torch.tensor([0.0, 0.0, 1.0]), 0.0, 0.5)
    both = concat_pairs(p, floor)
    assert both.num_pairs == p.num_pairs + 5
    assert torch.allclose(both.vertex_ids[both.corners[-5:, 0]], torch.arange(5))
    assert torch.allclose(both.targets[-5:, 2], torch.zeros(5))


def test_observed_vertices_border_and_range():
    """Slow twin: per-point loop over the documented rule (pixel centres at integers)."""
    cam = camera_preset("kinect_v1_320", look_at((0.0, -2.0, 1.0), (0.0, 0.0, 1.0)))
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(400, 3, generator=g) * torch.tensor([3.0, 4.0, 3.0]) - torch.tensor([1.5, 1.9, 0.5])
    rng = DepthRange(0.4, 3.0)
    got = observed_vertices(pts, cam, border_px=3.0, depth_range=rng, range_margin=0.05)
    proj = cam.project(pts)
    for (u, v), z, ok in zip(proj.pixels.tolist(), proj.depth.tolist(), got.tolist()):
        want = (z > 0 and 2.5 <= u < cam.width - 3.5 and 2.5 <= v < cam.height - 3.5 and 0.45 <= z <= 2.95)
        assert ok == want
    assert 0 < int(got.sum()) < 400
    plain = observed_vertices(pts, cam)  # no margins, no range: the image itself
    assert torch.equal(plain, cam.in_image(proj.pixels) & (proj.depth > 0))


def test_depth_range_of_segmentation():
    assert DepthRange.of_segmentation() == DepthRange(0.4, 4.5)  # segment_foreground's defaults
    assert DepthRange.of_segmentation({"max_depth": 3.0}) == DepthRange(0.4, 3.0)


def test_find_pairs_observed_masks_only_mesh_to_cloud(model13):
    """Feet below the image border: no mesh -> cloud pair reaches them, every cloud point keeps its pair."""
    cam = camera_preset("kinect_v1", look_at((0.0, -2.2, 1.0), (0.0, 0.0, 1.3)))  # pitched up: feet cut
    out = model13(torch.zeros(1, 13), calibration_poses()[:1])
    v, n = out.vertices[0], out.normals[0]
    surf = visible_surface(v, n, model13.faces, cam)
    observed = observed_vertices(v, cam, border_px=3.0)
    assert int((surf.visible & ~observed).sum()) > 0  # visible vertices in the border band
    table = vertex_face_table(model13.faces, model13.num_vertices)
    cloud = CloudIndex(v[surf.visible & observed][::3])
    p = find_pairs(v, surf, model13.faces, table, cloud, observed=observed)
    mesh = p.cloud_ids < 0
    m_ids = p.vertex_ids[p.corners[mesh, 0]]
    assert int(mesh.sum()) == int((surf.visible & observed).sum())
    assert bool(observed[m_ids].all())
    assert int((~mesh).sum()) == len(cloud)
    everything = find_pairs(v, surf, model13.faces, table, cloud)
    assert int((everything.cloud_ids < 0).sum()) == int(surf.visible.sum())


def test_visible_vertices_match_ray_casting(model13, near_camera):
    """``visible_vertices`` against an independent slow twin: one Embree ray from the camera centre to
    every vertex; a vertex is visible when it projects into the image, the first hit along its ray
    is not nearer than the vertex by more than the tolerance (camera depth), and its normal faces
    the camera. Measured agreement 98.1 % (front) and 98.8 % (back) of the 6,449 vertices: the
    z-buffer test looks at the 2 x 2 pixel centres around a projection, so vertices just behind an
    occluding silhouette pass it; the bound allows twice the measured disagreement."""
    import numpy as np
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from torchtrack.fit import visible_vertices

    g = torch.Generator().manual_seed(5)
    out = model13(torch.randn(2, 13, generator=g), calibration_poses())
    vis = visible_vertices(out.vertices, out.normals, model13.faces, near_camera, tol=0.01)
    assert vis.shape == (2, model13.num_vertices) and vis.dtype == torch.bool
    c = near_camera.position.double().numpy()
    R = near_camera.T_cam_from_world[:3, :3].double().numpy()
    for k in range(2):
        V = out.vertices[k].double().numpy()
        d = V - c
        dist = np.linalg.norm(d, axis=1)
        caster = RayMeshIntersector(trimesh.Trimesh(V, model13.faces.numpy(), process=False))
        loc, ray, _ = caster.intersects_location(np.repeat(c[None], len(V), 0), d / dist[:, None],
                                                 multiple_hits=False)
        first = np.full(len(V), np.inf)
        first[ray] = np.linalg.norm(loc - c, axis=1)
        z = (d @ R.T)[:, 2]
        unoccluded = first * z / dist >= z - 0.01
        facing = (-d * out.normals[k].double().numpy()).sum(1) > 0
        pix = near_camera.project(out.vertices[k]).pixels.double().numpy()
        inside = ((pix > -0.5) & (pix < np.array([near_camera.width, near_camera.height]) - 0.5)).all(1)
        ref = unoccluded & facing & inside
        fast = vis[k].numpy()
        assert ref.sum() > 1500  # a good part of the body is seen (the head is above the image)
        assert (ref != fast).mean() < 0.04, (ref != fast).mean()
        assert (ref & ~fast).sum() < 0.03 * ref.sum()
    # without the facing test the visible set can only grow
    no_facing = visible_vertices(out.vertices[:1], out.normals[:1], model13.faces, near_camera, facing=False)
    assert bool((no_facing[0] | ~vis[0]).all()) and int(no_facing.sum()) >= int(vis[0].sum())

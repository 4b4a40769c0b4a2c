"""The fast rasteriser against independent references: Embree/trimesh ray casting,
a naive Moller-Trumbore z-buffer, analytic planes, autograd finite differences."""

import numpy as np
import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.sensor.camera import PinholeCamera, camera_preset, look_at
from torchtrack.sensor.reference import raycast_depth, render_depth_naive
from torchtrack.sensor.render import render_depth
from torchtrack.sensor.scene import Plane, render_planes


def compare(fast: torch.Tensor, ref: np.ndarray):
    """(median |dz| m on pixels both hit, 99th percentile, silhouette IoU)."""
    d = fast.detach().double().numpy()
    both = (d > 0) & (ref > 0)
    union = (d > 0) | (ref > 0)
    diff = np.abs(d - ref)[both]
    return float(np.median(diff)), float(np.quantile(diff, 0.99)), both.sum() / union.sum()


def test_posed_bodies_match_ray_caster(posed_bodies, bench_camera_320):
    V, F = posed_bodies
    result = render_depth(V, F, bench_camera_320)
    for b in range(V.shape[0]):
        ref, _ = raycast_depth(V[b], F, bench_camera_320)
        assert (ref > 0).sum() > 2000                       # the body is in view
        median, p99, iou = compare(result.depth[b], ref)
        assert median < 0.5e-3 and p99 < 0.5e-3
        assert iou > 0.99


def test_mannequin_vga_matches_ray_caster(mannequin, bench_camera_640):
    V, F = mannequin
    result = render_depth(V, F, bench_camera_640)
    ref, ref_face = raycast_depth(V, F, bench_camera_640)
    median, p99, iou = compare(result.depth, ref)
    assert median < 0.5e-3 and p99 < 0.5e-3 and iou > 0.99
    hit = (ref_face >= 0) & (result.face_index.numpy() >= 0)
    assert (ref_face[hit] == result.face_index.numpy()[hit]).mean() > 0.99


def test_naive_twin_agrees(posed_bodies):
    V, F = posed_bodies
    cam = camera_preset("kinect_v1", look_at((0.5, -2.4, 1.2), (0.0, 0.0, 0.9))).resized(128, 96)
    fast = render_depth(V[0], F, cam)
    ref, ref_face = render_depth_naive(V[0], F, cam)
    d = fast.depth.double().numpy()
    assert ((d > 0) != (ref > 0)).sum() <= 2              # only centres exactly on an edge may differ
    both = (d > 0) & (ref > 0)
    assert np.abs(d - ref)[both].max() < 1e-5
    assert (fast.face_index.numpy()[both] == ref_face[both]).mean() > 0.99


def test_batched_equals_per_item_and_chunking(posed_bodies, bench_camera_320):
    V, F = posed_bodies
    full = render_depth(V, F, bench_camera_320)
    chunked = render_depth(V, F, bench_camera_320, chunk=3)
    for a, b in zip(full, chunked, strict=True):
        assert torch.equal(a, b)
    for i in (0, V.shape[0] - 1):
        single = render_depth(V[i], F, bench_camera_320)
        assert torch.equal(single.depth, full.depth[i])
        assert torch.equal(single.face_index, full.face_index[i])
        assert torch.equal(single.vertex_visible, full.vertex_visible[i])


def test_backface_culling_is_exact_on_closed_body(posed_bodies, bench_camera_320):
    V, F = posed_bodies
    a = render_depth(V, F, bench_camera_320)
    b = render_depth(V, F, bench_camera_320, cull_backfaces=True)
    assert torch.equal(a.depth, b.depth)


def test_backface_convention():
    cam = PinholeCamera(100.0, 100.0, 15.5, 15.5, 32, 32)
    # Counter-clockwise seen from the camera (outward normal towards -z, the camera).
    front = torch.tensor([[-1.0, -1.0, 2.0], [-1.0, 1.0, 2.0], [1.0, -1.0, 2.0]])
    assert torch.linalg.cross(front[1] - front[0], front[2] - front[0])[2] < 0
    faces = torch.tensor([[0, 1, 2]])
    assert (render_depth(front, faces, cam, cull_backfaces=True).depth > 0).any()
    assert not (render_depth(front, faces.flip(1), cam, cull_backfaces=True).depth > 0).any()
    assert (render_depth(front, faces.flip(1), cam).depth > 0).any()


def grid_mesh(n: int, origin, du, dv):
    """A flat (n+1) x (n+1) vertex grid (float64), 2 n^2 triangles: vertices (V, 3), faces (F, 3)."""
    f64 = dict(dtype=torch.float64)
    i, j = torch.meshgrid(torch.arange(n + 1.0, **f64), torch.arange(n + 1.0, **f64), indexing="ij")
    V = (torch.tensor(origin, **f64) + i.reshape(-1, 1) / n * torch.tensor(du, **f64)
         + j.reshape(-1, 1) / n * torch.tensor(dv, **f64))
    k = torch.arange(n)
    a = (k[:, None] * (n + 1) + k[None, :]).reshape(-1)
    F = torch.cat([torch.stack([a, a + 1, a + n + 1], 1), torch.stack([a + 1, a + n + 2, a + n + 1], 1)])
    return V, F


def test_tessellated_plane_is_watertight_and_exact():
    # Vertices land exactly on pixel centres and pixel edges: the hardest case for coverage.
    cam = PinholeCamera(40.0, 40.0, 31.5, 23.5, 64, 48)
    V, F = grid_mesh(40, (-2.0, -1.5, 2.0), (4.0, 0.0, 0.0), (0.0, 3.0, 1.0))
    got = render_depth(V, F, cam).depth
    # Closed form: the same plane, intersected analytically per pixel.
    n = torch.linalg.cross(V[1] - V[0], V[41] - V[0])
    exact, _ = render_planes(cam, [Plane(tuple(n.tolist()), float(n @ V[0]))], dtype=torch.float64)
    # Pixels whose analytic hit lies inside the grid (parameters s, t in (0.02, 0.98)).
    X = exact[..., None] * cam.pixel_rays(dtype=torch.float64)
    basis = torch.stack([torch.tensor([4.0, 0.0, 0.0]), torch.tensor([0.0, 3.0, 1.0])], 1).double()
    st = torch.linalg.lstsq(basis, (X - torch.tensor([-2.0, -1.5, 2.0]).double()).reshape(-1, 3).T).solution
    st = st.T.reshape(48, 64, 2)
    inside = ((st > 0.02) & (st < 0.98)).all(-1) & (exact > 0)
    assert inside.sum() > 1000
    assert (got[inside] > 0).all()                        # no cracks
    assert (got[inside] - exact[inside]).abs().max() < 1e-9


def test_each_centre_covered_once():
    """Half-open coverage: a centre on a shared edge goes to exactly one triangle."""
    from torchtrack.sensor import render as R

    cam = PinholeCamera(10.0, 10.0, 3.5, 3.5, 8, 8)
    V, F = grid_mesh(4, (-0.35, -0.35, 1.0), (0.8, 0.0, 0.0), (0.0, 0.8, 0.0))   # vertices on centres
    V = V.float()
    proj = cam.project_camera(V).pixels
    assert torch.allclose(proj[0], torch.tensor([0.0, 0.0]), atol=1e-5)   # corner on a centre
    corners = [F[:, k].contiguous() for k in range(3)]
    counts = torch.zeros(64, dtype=torch.long)
    for f in range(len(F)):                                # rasterise each triangle alone
        key = R._rasterise_keys(V, [c[f:f + 1] for c in corners], 1, 1, cam, False, 0.05)
        counts += (key >= 0).long()
    assert counts.max() == 1
    assert (counts.view(8, 8)[1:7, 1:7] == 1).all()       # centres strictly inside the outline


def test_near_plane_and_empty():
    cam = camera_preset("kinect_v1_320")
    tri = torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0], [0.0, 0.1, -1.0]])   # behind the camera
    out = render_depth(tri, torch.tensor([[0, 1, 2]]), cam)
    assert (out.depth == 0).all() and (out.face_index == -1).all() and not out.vertex_visible.any()
    crossing = torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.0, 2.0], [0.0, 0.1, 2.0]])
    out = render_depth(crossing, torch.tensor([[0, 1, 2]]), cam)
    assert torch.isfinite(out.depth).all() and (out.depth == 0).all()   # dropped, not clipped


def test_float64_and_grad(mannequin, bench_camera_320):
    V, F = mannequin
    a = render_depth(V, F, bench_camera_320).depth
    b = render_depth(V.double(), F, bench_camera_320).depth
    assert b.dtype == torch.float64
    assert torch.allclose(a.double(), b, atol=1e-5)
    # Depth is differentiable w.r.t. vertices for a fixed face assignment.
    cam = PinholeCamera(20.0, 20.0, 7.5, 7.5, 16, 16)
    tri = torch.tensor([[-1.0, -1.0, 2.0], [1.2, -0.9, 2.5], [-0.8, 1.1, 3.0]], dtype=torch.float64,
                       requires_grad=True)
    mask = render_depth(tri, torch.tensor([[0, 1, 2]]), cam).depth.detach() > 0
    inner = torch.zeros_like(mask)                        # covered pixels whose 4 neighbours are too
    inner[1:-1, 1:-1] = (mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1]
                         & mask[1:-1, :-2] & mask[1:-1, 2:])
    assert inner.sum() > 50
    fn = lambda t: render_depth(t, torch.tensor([[0, 1, 2]]), cam).depth[inner]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (tri,), eps=1e-7, atol=1e-6)


def test_vertex_visibility_matches_ray_casting(posed_bodies, bench_camera_640):
    """Pixel-based visibility vs per-vertex ray casting. They differ by definition at
    vertices next to silhouettes (a neighbouring pixel centre sees past an edge), so
    the check is statistical; vertices hidden deep behind another surface must be
    invisible and vertices seen clearly must be visible."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    V, F = posed_bodies
    tol = 0.02
    for b in range(2):
        out = render_depth(V[b], F, bench_camera_640, visibility_tol=tol)
        mesh = trimesh.Trimesh(V[b].double().numpy(), F.numpy(), process=False)
        eye = bench_camera_640.position.numpy()
        dirs = mesh.vertices - eye
        dist = np.linalg.norm(dirs, axis=1)
        loc, idx, _ = RayMeshIntersector(mesh).intersects_location(
            np.repeat(eye[None], len(dirs), 0), dirs / dist[:, None], multiple_hits=False)
        first = np.full(len(dirs), np.inf)
        first[idx] = np.linalg.norm(loc - eye, axis=1)
        truth = first >= dist - tol                       # nothing more than tol in front of it
        ours = out.vertex_visible.numpy()
        assert 0.2 < truth.mean() < 0.8
        assert (ours == truth).mean() > 0.93
        deep = first < dist - 0.10                        # hidden by more than 10 cm
        assert ours[deep].mean() < 0.03
        clear = first >= dist - 0.002                     # the first hit is the vertex itself
        assert ours[clear].mean() > 0.9


def test_bad_inputs():
    cam = camera_preset("kinect_v1_320")
    with pytest.raises(TorchtrackError, match="vertices"):
        render_depth(torch.zeros(2, 3, 2), torch.tensor([[0, 1, 2]]), cam)
    with pytest.raises(TorchtrackError, match="out of range"):
        render_depth(torch.zeros(3, 3), torch.tensor([[0, 1, 3]]), cam)


def test_device_and_dtype_match_ray_caster(posed_bodies, bench_camera_320, device, dtype):
    """The rasteriser on ``device`` in ``dtype``: depth and dtype follow the vertices, and the image
    matches the Embree ray caster like the float32 CPU render does."""
    V, F = posed_bodies
    out = render_depth(V[:1].to(device, dtype), F.to(device), bench_camera_320)
    assert out.depth.dtype == dtype and out.depth.device.type == device.type
    ref, _ = raycast_depth(V[0], F, bench_camera_320)
    median, p99, iou = compare(out.depth[0].cpu(), ref)
    assert median < 0.5e-3 and p99 < 0.5e-3 and iou > 0.99
    cpu32 = render_depth(V[:1], F, bench_camera_320)
    assert (out.face_index[0].cpu() == cpu32.face_index[0]).float().mean() > 0.999
    assert (out.vertex_visible[0].cpu() == cpu32.vertex_visible[0]).float().mean() > 0.999

"""Depth descriptor: closed forms (planes), a slow per-cell twin, frames, LBS of the vertex subset."""

import math

import pytest
import torch

from torchtrack.track import depth_descriptor as dd
from torchtrack.track.features import posed_effectors

pytestmark = pytest.mark.usefixtures("one_thread")
G = dd.DEFAULT_GRID


def _patch(x0, x1, z0, z1, y_of, step=0.01):
    """Points (N, 3) on a grid over x in [x0, x1), z in [z0, z1) (half a step inside), y = y_of(x, z)."""
    x = torch.arange(x0 + step / 2, x1, step)
    z = torch.arange(z0 + step / 2, z1, step)
    X, Z = torch.meshgrid(x, z, indexing="ij")
    return torch.stack([X.reshape(-1), y_of(X, Z).reshape(-1), Z.reshape(-1)], 1)


def test_fronto_parallel_patch_gives_known_cells():
    pts = _patch(-0.3, 0.3, 0.5, 1.5, lambda x, z: torch.full_like(x, 1.3))
    d = dd.cloud_descriptor(pts, torch.zeros(3), 0.0).reshape(G.rows, G.cols)
    filled = torch.zeros(G.rows, G.cols, dtype=torch.bool)
    filled[5:15, 7:13] = True                       # rows z 0.5..1.5, columns x -0.3..0.3
    assert torch.equal(d != G.empty, filled)
    assert float(d[filled].abs().max()) < 1e-6       # all at the median depth
    assert bool((d[~filled] == G.empty).all())


def test_nearest_surface_wins_and_depths_are_relative_to_the_median():
    front = _patch(-0.2, 0.2, 1.0, 1.4, lambda x, z: 1.0 + 0.5 * (z - 1.0))    # tilted, rows 10..13
    behind = _patch(-0.2, 0.2, 1.0, 1.4, lambda x, z: torch.full_like(x, 2.0))  # hidden behind it
    d = dd.cloud_descriptor(torch.cat([behind, front]), torch.zeros(3), 0.0).reshape(G.rows, G.cols)
    # per row r the nearest point is at z = z_r + 0.005: y = 1.0025 + 0.05 * (r - 10); median of the
    # 4 rows' values (16 cells) is the lower middle one (torch's median), row 11's
    y = 1.0025 + 0.05 * torch.arange(4.0)
    expect = (y - y[1])[:, None].expand(4, 4)
    torch.testing.assert_close(d[10:14, 8:12], expect, atol=1e-5, rtol=0)


def test_splat_matches_a_per_cell_loop(gen):
    local = torch.rand(3, 400, 3, generator=gen) * torch.tensor([2.4, 1.0, 2.6]) - torch.tensor([1.2, 0.5, 0.2])
    valid = torch.rand(3, 400, generator=gen) > 0.2
    got = dd.splat_min_depth(local, G, valid)
    ref = torch.full((3, G.size), math.inf)
    for b in range(3):
        for p, ok in zip(local[b], valid[b]):
            c, r = math.floor((p[0] - G.x_range[0]) / G.cell), math.floor((p[2] - G.z_range[0]) / G.cell)
            if ok and 0 <= c < G.cols and 0 <= r < G.rows:
                ref[b, r * G.cols + c] = min(ref[b, r * G.cols + c], float(p[1]))
    assert torch.equal(torch.isinf(got), torch.isinf(ref))
    torch.testing.assert_close(got[torch.isfinite(ref)], ref[torch.isfinite(ref)])


def test_footprint_splat_equals_splatting_the_offset_points(gen):
    local = torch.rand(2, 300, 3, generator=gen) * torch.tensor([2.4, 1.0, 2.6]) - torch.tensor([1.2, 0.5, 0.2])
    valid = torch.rand(2, 300, generator=gen) > 0.2
    off = dd._footprint(0.02, local.dtype, local.device)                                 # (S, 2)
    copies = local[:, :, None].repeat(1, 1, off.shape[0], 1)
    copies[..., 0] += off[:, 0]
    copies[..., 2] += off[:, 1]
    ref = dd.splat_min_depth(copies.reshape(2, -1, 3), G, valid[..., None].expand(-1, -1, off.shape[0]).reshape(2, -1))
    assert torch.equal(dd.splat_min_depth(local, G, valid, radius=0.02), ref)


def test_descriptor_follows_the_frame(gen):
    pts = _patch(-0.3, 0.3, 0.2, 1.8, lambda x, z: 1.0 + 0.1 * torch.sin(4 * x) + 0.05 * z, step=0.02)
    base = dd.cloud_descriptor(pts, torch.zeros(3), 0.0)
    yaw, shift = 0.7, torch.tensor([0.4, -0.3, 0.0])
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    moved = (pts + torch.tensor([0.013, 0.0, 0.0])) @ R.T + shift   # a lateral offset is centred away
    torch.testing.assert_close(dd.cloud_descriptor(moved, shift, yaw), base, atol=1e-4, rtol=0)


def test_truncated_distance_and_quantisation():
    a, b = torch.zeros(4), torch.tensor([0.01, 0.0, 0.3, -0.02])
    assert float(dd.descriptor_distance(a, b)) == pytest.approx(math.sqrt((1e-4 + 0.05 ** 2 + 4e-4) / 4), rel=1e-5)
    assert float(dd.descriptor_distance(a, b, tau=None)) == pytest.approx(math.sqrt((1e-4 + 0.09 + 4e-4) / 4), rel=1e-5)
    x = torch.linspace(-G.clip, G.empty, 997)
    assert float((dd.dequantise(dd.quantise(x)) - x).abs().max()) <= dd.QUANT_STEP / 2 + 1e-7


def test_vertex_subset_lbs_equals_full_skinning(body_model, m1, gen):
    from torchtrack.track.database import sample_poses

    ids = dd.descriptor_vertex_ids(body_model, 300)
    assert ids.unique().numel() == 300
    q = sample_poses(4, gen)
    q[:, :3] = torch.tensor([0.2, -0.1, 0.05])
    full = body_model.pose_rest(m1.rest_vertices[None], q, normals=False).vertices[:, ids]
    torch.testing.assert_close(posed_effectors(body_model, m1.rest_vertices[None], q, ids)[0], full,
                               atol=1e-5, rtol=0)


def test_cloud_descriptors_reuse_repeated_rows_exactly():
    g = torch.Generator().manual_seed(5)
    a = torch.rand(500, 3, generator=g) * torch.tensor([0.5, 0.1, 1.7])
    b = torch.rand(400, 3, generator=g) * torch.tensor([0.6, 0.1, 1.5])
    origins = torch.tensor([[0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.05, 0.0], [0.1, 0.0, 0.0]])
    got = dd.cloud_descriptors([a, a, a, b], origins, 0.0)
    ref = torch.stack([dd.cloud_descriptor(c, o, torch.tensor(0.0)) for c, o in zip([a, a, a, b], origins)])
    assert torch.equal(got, ref)
    assert not torch.equal(got[0], got[2])  # another origin is computed afresh, not reused

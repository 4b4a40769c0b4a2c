import math

import numpy as np
import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.evaluate import surface_error_frame, surface_tracking_error


def _cube(half: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-aligned cube [-half, half]^3 with 12 outward-facing triangles."""
    v = torch.tensor([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)],
                     dtype=torch.float64)
    f = torch.tensor([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def test_points_on_a_plane_at_known_distances():
    # Points above the cube's top face (z = 0.5) at heights 0 .. 99 mm: the distance map
    # is exactly the heights, and its quantile is numpy's linear-interpolation quantile.
    V, F = _cube()
    gen = np.random.default_rng(0)
    heights = np.arange(100) * 0.001
    xy = gen.uniform(-0.45, 0.45, (100, 2))
    P = torch.from_numpy(np.concatenate([xy, 0.5 + heights[:, None]], 1))
    out = surface_error_frame(P, V, F)
    np.testing.assert_allclose(out.distances.numpy(), heights, atol=1e-12)
    assert math.isclose(float(out.quantile), float(np.quantile(heights, 0.97)), rel_tol=1e-12)
    assert math.isclose(float(out.quantile), 0.09603, rel_tol=1e-9)  # 0.97 * 99 = 96.03 mm
    # Point-to-triangle, not point-to-vertex: above the face centre the nearest vertex is
    # 0.707 m away but the surface only 10 mm.
    c = surface_error_frame(torch.tensor([[0.0, 0.0, 0.51]], dtype=torch.float64), V, F)
    assert math.isclose(float(c.distances[0]), 0.01, rel_tol=1e-12)


def test_sequence_mean_of_quantiles():
    V, F = _cube()
    T = 4
    gen = np.random.default_rng(1)
    clouds, expected = [], []
    for t in range(T):
        h = gen.uniform(0, 0.05, 50 + 10 * t)
        xy = gen.uniform(-0.4, 0.4, (h.size, 2))
        # frame t: the mesh is shifted by t * 0.1 along x, the points with it
        clouds.append(torch.from_numpy(np.concatenate([xy + [0.1 * t, 0], 0.5 + h[:, None]], 1)))
        expected.append(np.quantile(h, 0.97))
    verts = torch.stack([V + torch.tensor([0.1 * t, 0, 0], dtype=torch.float64) for t in range(T)])
    err = surface_tracking_error(clouds, verts, F)
    np.testing.assert_allclose(err.per_frame.numpy(), expected, atol=1e-12)
    assert math.isclose(float(err.mean), float(np.mean(expected)), rel_tol=1e-12)
    # An empty frame is NaN and is left out of the mean.
    err2 = surface_tracking_error(clouds + [torch.zeros(0, 3, dtype=torch.float64)],
                                  torch.cat([verts, verts[:1]]), F, q=0.5)
    assert torch.isnan(err2.per_frame[-1])
    assert math.isclose(float(err2.mean), float(np.mean([np.quantile(c[:, 2].numpy() - 0.5, 0.5) for c in clouds])),
                        rel_tol=1e-9)


def test_float32_and_bad_shapes():
    V, F = _cube()
    P = torch.tensor([[0.0, 0.0, 0.6], [0.7, 0.0, 0.0]], dtype=torch.float32)
    out = surface_error_frame(P, V.float(), F)
    assert out.distances.dtype == torch.float32
    np.testing.assert_allclose(out.distances.numpy(), [0.1, 0.2], atol=1e-6)
    with pytest.raises(TorchtrackError):
        surface_tracking_error([P], V[None].float().expand(2, -1, -1), F)

"""A stand-in human mesh for tests and benchmarks when the body model is absent.

Closed capsules and ellipsoids (head, torso, pelvis, arms, legs, feet) in the
project's world frame: metres, +Z up, facing -Y, soles at z = 0, about 1.75 m
tall, arms in an A-pose. Each part is a closed, outward-oriented surface; parts
overlap (the whole is not one manifold), which is harmless for depth rendering.
It is decimated to a chosen face count (default 12,894, the body model's) so
timings are comparable.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

__all__ = ["mannequin_mesh", "BODY_FACE_COUNT"]

BODY_FACE_COUNT = 12894


def _segment(p0, p1, radius: float, count: int = 32):
    import trimesh

    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    mesh = trimesh.creation.capsule(height=length, radius=radius, count=[count, count])
    # trimesh's capsule runs along +Z from 0 to height.
    T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length)
    T[:3, 3] = p0
    mesh.apply_transform(T)
    return mesh


def _ellipsoid(centre, radii, subdivisions: int = 4):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh.vertices = mesh.vertices * np.asarray(radii, float) + np.asarray(centre, float)
    return mesh


def _parts():
    parts = [
        _ellipsoid((0.0, 0.0, 1.63), (0.085, 0.095, 0.115)),              # head
        _segment((0.0, 0.0, 1.43), (0.0, 0.0, 1.55), 0.05),                # neck
        _ellipsoid((0.0, 0.0, 1.22), (0.17, 0.11, 0.24)),                  # chest and belly
        _ellipsoid((0.0, 0.0, 0.95), (0.16, 0.10, 0.13)),                  # pelvis
    ]
    for side in (1.0, -1.0):
        sh = np.array([0.19 * side, 0.0, 1.40])
        el = sh + 0.29 * np.array([math.sin(math.radians(35)) * side, 0.0, -math.cos(math.radians(35))])
        wr = el + 0.26 * np.array([math.sin(math.radians(30)) * side, -0.05, -math.cos(math.radians(30))])
        hand = wr + 0.09 * (wr - el) / np.linalg.norm(wr - el)
        hip = np.array([0.09 * side, 0.0, 0.90])
        knee = np.array([0.10 * side, 0.01, 0.50])
        ankle = np.array([0.10 * side, 0.03, 0.09])
        parts += [
            _segment(sh, el, 0.045), _segment(el, wr, 0.037), _segment(wr, hand, 0.03, 16),
            _segment(hip, knee, 0.075), _segment(knee, ankle, 0.05),
            _ellipsoid(ankle + np.array([0.0, -0.06, -0.045]), (0.045, 0.12, 0.045), 3),  # foot
        ]
    return parts


@lru_cache(maxsize=4)
def _mannequin_arrays(face_count: int) -> tuple[np.ndarray, np.ndarray]:
    import fast_simplification
    import trimesh

    mesh = trimesh.util.concatenate(_parts())
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if face_count < len(F):
        V, F = fast_simplification.simplify(V, F, target_count=face_count)
    # Closed surfaces have an even face count; pad or trim with hidden slivers
    # inside the torso so the count is exact (they cost rasterisation like any face).
    missing = face_count - len(F)
    if missing > 0:
        base = len(V)
        centre = np.array([0.0, 0.0, 1.2])
        extra_v = centre + 0.01 * np.random.default_rng(0).standard_normal((3 * missing, 3))
        V = np.vstack([V, extra_v])
        F = np.vstack([F, base + np.arange(3 * missing).reshape(missing, 3)])
    elif missing < 0:
        F = F[:face_count]
    return V.astype(np.float32), F.astype(np.int64)


def mannequin_mesh(face_count: int = BODY_FACE_COUNT, device=None,
                   dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(vertices (P, 3), faces (F, 3) int64) of the stand-in body, with F == face_count."""
    V, F = _mannequin_arrays(int(face_count))
    return (torch.as_tensor(V, device=device, dtype=dtype),
            torch.as_tensor(F, device=device, dtype=torch.long))

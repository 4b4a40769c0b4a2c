"""Surface tracking error (paper Sect. IV-B): depth points to the tracked mesh surface.

Per frame, every foreground depth point gets its exact Euclidean distance to the
closest point on the tracked triangle mesh (point-to-triangle, not point-to-vertex,
see :mod:`torchtrack.evaluate.closest_point`): the *distance map*. Its 97% quantile
is the frame's error (the maximum is too sensitive to depth noise and segmentation
errors); the sequence error is the mean of the per-frame quantiles.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import torch

from ..errors import TorchtrackError
from .closest_point import closest_points_on_mesh

DEFAULT_QUANTILE = 0.97


class SurfaceFrameError(NamedTuple):
    """One frame: distances (N,) = the distance map, quantile () its q-quantile (metres)."""

    distances: torch.Tensor
    quantile: torch.Tensor


@dataclass(frozen=True)
class SurfaceError:
    """A sequence's surface tracking error.

    mean () mean of the per-frame quantiles (metres); per_frame (T,) quantile of each
    frame's distance map (NaN for a frame without foreground points); q the quantile used.
    """

    mean: torch.Tensor
    per_frame: torch.Tensor
    q: float


def distance_map(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Distance (N,) from every foreground point (N, 3) to the mesh surface (P, 3)/(F, 3), metres."""
    return closest_points_on_mesh(points, vertices, faces).distances


def surface_error_frame(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                        q: float = DEFAULT_QUANTILE) -> SurfaceFrameError:
    """One frame's distance map (N,) and its ``q``-quantile (linear interpolation; NaN if N = 0).

    points (N, 3) foreground depth points, vertices (P, 3) tracked mesh, faces (F, 3).
    """
    d = distance_map(points, vertices, faces)
    if d.numel() == 0:
        return SurfaceFrameError(d, d.new_tensor(float("nan")))
    return SurfaceFrameError(d, torch.quantile(d, q))


def surface_tracking_error(point_clouds: Sequence[torch.Tensor], vertices: torch.Tensor,
                           faces: torch.Tensor, q: float = DEFAULT_QUANTILE,
                           progress: bool = False) -> SurfaceError:
    """Surface tracking error of a sequence.

    point_clouds: T tensors (N_t, 3) of foreground depth points (world or camera frame,
    the same frame as the mesh); vertices (T, P, 3) tracked meshes; faces (F, 3).
    Frames without points are NaN in ``per_frame`` and left out of ``mean``.
    """
    if vertices.ndim != 3 or vertices.shape[0] != len(point_clouds):
        raise TorchtrackError(f"vertices must be (T, P, 3) with T = {len(point_clouds)} frames, "
                              f"got {tuple(vertices.shape)}")
    frames = range(len(point_clouds))
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc="surface error", unit="frame")
    per_frame = torch.stack([surface_error_frame(point_clouds[t].to(vertices), vertices[t], faces, q).quantile
                             for t in frames]) if len(point_clouds) else vertices.new_zeros(0)
    return SurfaceError(mean=per_frame.nanmean(), per_frame=per_frame, q=q)

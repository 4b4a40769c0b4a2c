"""The targets of a shape fit (step 1 of :func:`~.shape_fit.fit_shape`): depth frames or
clouds -> :class:`FrameCloud` records in the world frame (segmentation, floor, depth range),
and camera poses from the floor for cameras without extrinsics."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from ..errors import TorchtrackError
from ..sensor.camera import PinholeCamera, look_at
from ..sensor.segment import SegmentConfig
from .correspondences import DepthRange

__all__ = ["FrameCloud", "level_camera", "frame_cloud", "cameras_with_floor"]


@dataclass(frozen=True)
class FrameCloud:
    """One frame's target: points (N, 3) world frame, its camera (with extrinsics), the
    pixel (row, col) of every point (N, 2) long, or None for cloud input; the floor the
    segmentation removed (world frame: floor_normal (3,) . X = floor_offset) or None, and
    the band above it (metres) in which points were removed with it; depth_range: the
    camera-z range the segmentation kept (None for cloud input: unknown)."""

    points: torch.Tensor
    camera: PinholeCamera
    pixels: torch.Tensor | None
    floor_normal: torch.Tensor | None = None
    floor_offset: float = 0.0
    floor_band: float = 0.0
    depth_range: DepthRange | None = None


def level_camera(camera: PinholeCamera) -> PinholeCamera:
    """``camera`` itself if it has extrinsics, else a level camera at the origin looking along +Y."""
    if camera.has_extrinsics:
        return camera
    return camera.with_extrinsics(look_at((0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))


def frame_cloud(frame, camera: PinholeCamera | None, index: int = 0, segment: SegmentConfig | None = None,
                min_points: int = 300) -> FrameCloud:
    """A depth frame (H, W) metres or a cloud (N, 3) -> :class:`FrameCloud` (world frame).

    Raises TorchtrackError for frames without a camera, a size mismatch, or too few points.
    """
    if camera is None:
        raise TorchtrackError(f"frame {index}: no camera intrinsics given (fx, fy, cx, cy, width, height); "
                              "shape fitting needs them to back-project depth and test visibility")
    t = torch.as_tensor(np.asarray(frame) if not isinstance(frame, torch.Tensor) else frame)
    world_cam = level_camera(camera)
    if t.ndim == 2 and t.shape[-1] == 3 and tuple(t.shape) != camera.shape:
        pts = t.to(torch.float32)
        if not camera.has_extrinsics:  # identity extrinsics: the cloud is in the camera frame
            pts = world_cam.camera_to_world(pts)
        cloud = FrameCloud(pts, world_cam, None)
    elif t.ndim == 2:
        if tuple(t.shape) != camera.shape:
            raise TorchtrackError(f"frame {index}: depth image is {t.shape[1]}x{t.shape[0]} (WxH) but the "
                                  f"camera is {camera.width}x{camera.height}")
        from ..sensor.segment import segment_foreground

        seg_cfg = segment
        if seg_cfg is None:  # without extrinsics no floor was found for this camera (fit_shape looked)
            seg_cfg = SegmentConfig() if camera.has_extrinsics else SegmentConfig(floor=None)
        seg = segment_foreground(t.to(torch.float32), camera, seg_cfg)
        if not seg.person_found:
            raise TorchtrackError(f"frame {index}: {seg.reason}; is anybody in view?")
        floor = [p for p in seg.planes if p.name == "floor"]
        pts = world_cam.camera_to_world(seg.points.to(torch.float32))
        cloud = FrameCloud(pts, world_cam, seg.mask.nonzero(), depth_range=DepthRange.of_segmentation(seg_cfg))
        if floor:
            # the segmentation removed points within max(plane_tol, plane_tol_rel z^2) of the floor
            z = float(seg.points[:, 2].max()) if seg.points.numel() else 0.0
            band = max(seg_cfg.plane_tol, seg_cfg.plane_tol_rel * z * z)
            n, d = _plane_to_world(floor[0], world_cam)
            cloud = replace(cloud, floor_normal=n, floor_offset=d, floor_band=band)
    else:
        raise TorchtrackError(f"frame {index}: expected a depth image (H, W) or a point cloud (N, 3), "
                              f"got shape {tuple(t.shape)}")
    _check_cloud(cloud.points, index, min_points)
    return cloud


def _plane_to_world(plane, camera: PinholeCamera) -> tuple[torch.Tensor, float]:
    """A camera-frame plane n_c . X_c = d_c as (n_w (3,), d_w) in the world frame, normal up."""
    R, t = camera.T_cam_from_world[:3, :3], camera.T_cam_from_world[:3, 3]
    n_c = torch.tensor(plane.normal, dtype=torch.float64)
    n_w, d_w = R.T @ n_c, plane.offset - float(n_c @ t)
    if float(n_w[2]) < 0:
        n_w, d_w = -n_w, -d_w
    return n_w.float(), d_w


def _check_cloud(points: torch.Tensor, index: int, min_points: int) -> None:
    n = points.shape[0]
    if n < min_points:
        raise TorchtrackError(f"frame {index}: only {n} foreground points (need at least {min_points}); "
                              "is anybody in view?")
    if not bool(torch.isfinite(points).all()):
        raise TorchtrackError(f"frame {index}: the point cloud contains NaN or inf values")
    ext = (points.quantile(0.99, 0) - points.quantile(0.01, 0)) if n < 2 ** 24 else None
    size = float(ext.max()) if ext is not None else 1.0
    if size < 0.3 or size > 3.0:
        raise TorchtrackError(f"frame {index}: the foreground is {size:.2f} m across; a person is "
                              "0.3-3 m (is this a person in the calibration pose?)")


def cameras_with_floor(frames: list, cams: list) -> list:
    """Depth frames whose camera lacks extrinsics get the camera pose from their floor
    (:func:`torchtrack.sensor.camera_pose.cameras_with_pose`, as ``calibrate`` and ``track``);
    without a floor in view they keep a level camera and no floor."""
    from ..sensor.camera_pose import cameras_with_pose

    todo = [i for i, (f, c) in enumerate(zip(frames, cams)) if c is not None and not c.has_extrinsics
            and tuple(np.shape(f)) == c.shape]
    if not todo or any(cams[i] != cams[todo[0]] for i in todo):
        return cams
    fixed, _ = cameras_with_pose([torch.as_tensor(np.asarray(frames[i]) if not isinstance(frames[i], torch.Tensor)
                                                  else frames[i]) for i in todo], [cams[i] for i in todo])
    out = list(cams)
    for i, c in zip(todo, fixed):
        out[i] = c
    return out

"""Rerun logging of a tracked depth stream (see :mod:`torchtrack.viz`).

Entity layout (world frame of torchtrack: metres, z up)::

    world/camera              Transform3D (camera pose, per frame) + Pinhole (intrinsics, static)
    world/camera/depth        DepthImage (uint16 millimetres, meter = 1000)
    world/cloud               Points3D: the foreground, depth points near the tracked body
    world/skeleton/joints     Points3D (J joints; grey when lost)
    world/skeleton/bones      LineStrips3D (child -> parent)
    world/mesh                Mesh3D, every ``mesh_every`` frames
    tracking/confidence       Scalars
    tracking/lost             Scalars (0 or 1)
    tracking/events           TextLog: why a frame was lost

The .rrd is written to a temporary file beside the target and renamed into place on
:meth:`RerunLogger.close`, so a reader never sees a half-written recording.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import TorchtrackError

__all__ = ["RerunConfig", "RerunLogger", "foreground_points"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RerunConfig:
    """What is logged.

    mesh_every: log the tracked mesh every N frames (0: never).
    cloud_stride: keep every k-th pixel in both directions for the point cloud (1: all).
    cloud_radius: metres; a depth point is foreground when it lies this close to a tracked joint.
    depth_every: log the depth image every N frames (1: every frame; 0: never).
    """

    mesh_every: int = 10
    cloud_stride: int = 2
    cloud_radius: float = 0.3
    depth_every: int = 1


def _rerun():
    from ..sensor.sources import require

    return require("rerun", "Rerun output (--rerun / --rerun-spawn)")


def foreground_points(depth: torch.Tensor, camera, joints_camera: np.ndarray, stride: int = 2,
                      radius: float = 0.3, rays: np.ndarray | None = None) -> np.ndarray:
    """Depth points (N, 3) camera frame, metres, within ``radius`` of a joint (J, 3) camera frame:
    the person's part of the frame, without a second segmentation. Every ``stride``-th pixel;
    ``rays`` (H', W', 3): ``camera.pixel_rays()`` at that stride, when the caller keeps them."""
    from scipy.spatial import cKDTree

    if rays is None:
        rays = camera.pixel_rays().numpy()[::stride, ::stride]
    z = depth.detach().cpu().numpy()[::stride, ::stride].reshape(-1)
    j = np.asarray(joints_camera, np.float32)
    lo, hi = j.min(0) - radius, j.max(0) + radius
    idx = np.flatnonzero((z > max(lo[2], 0.0)) & (z < hi[2]))  # the depth range first: cheap
    pts = z[idx, None] * rays.reshape(-1, 3)[idx]
    pts = pts[((pts[:, :2] >= lo[:2]) & (pts[:, :2] <= hi[:2])).all(1)]
    if not len(pts):
        return pts.reshape(0, 3)
    d, _ = cKDTree(j).query(pts, k=1, distance_upper_bound=radius)
    return pts[np.isfinite(d)]


class RerunLogger:
    """Log frames of one tracked stream to an .rrd file (``path``) and/or a spawned viewer.

    ``camera``: the depth camera (intrinsics); ``faces`` (F, 3) of the body mesh; ``bones``:
    (child, parent) joint index pairs drawn as the skeleton."""

    def __init__(self, camera, faces, bones, path: str | Path | None = None, spawn: bool = False,
                 config: RerunConfig = RerunConfig(), name: str = "torchtrack"):
        if path is None and not spawn:
            raise TorchtrackError("RerunLogger needs an output path or spawn=True")
        rr = _rerun()
        self.rr, self.camera, self.config = rr, camera, config
        self.faces = np.asarray(faces.cpu() if isinstance(faces, torch.Tensor) else faces, np.uint32)
        self.bones = np.asarray(bones, np.int64).reshape(-1, 2)
        self.rec = rr.RecordingStream(name)
        self.path, self._tmp = (Path(path), None) if path is not None else (None, None)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
            os.close(fd)
            self._tmp = Path(tmp)
        if spawn and self._tmp is not None:
            self.rec.spawn(connect=False)  # start a viewer, then stream to it and to the file
            self.rec.set_sinks(rr.FileSink(str(self._tmp)), rr.GrpcSink())
        elif spawn:
            self.rec.spawn()
        else:
            self.rec.save(str(self._tmp))
        self._static()
        self._rays = camera.pixel_rays().numpy()[::config.cloud_stride, ::config.cloud_stride]
        self.frames = 0

    def _static(self) -> None:
        rr, cam = self.rr, self.camera
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
        self.rec.log("world/camera", rr.Pinhole(image_from_camera=K, resolution=[cam.width, cam.height],
                                                camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def log_frame(self, index: int, timestamp: float, depth: torch.Tensor | None, result=None,
                  lost_reason: str = "") -> None:
        """One frame: depth (H, W) metres (None: unreadable frame), the tracker's
        :class:`~torchtrack.track.tracker_records.TrackResult` (None: not tracked) and, when lost, why."""
        rr, rec, cfg = self.rr, self.rec, self.config
        rec.set_time("frame", sequence=int(index))
        if np.isfinite(timestamp):
            rec.set_time("time", duration=float(timestamp))
        T = None if result is None or result.T_cam_from_world is None else result.T_cam_from_world.double().cpu().numpy()
        if T is not None:
            Tw = np.linalg.inv(T)
            rec.log("world/camera", rr.Transform3D(translation=Tw[:3, 3], mat3x3=Tw[:3, :3]))
        if depth is not None and cfg.depth_every and index % cfg.depth_every == 0:
            mm = np.clip(np.round(depth.detach().cpu().numpy() * 1000.0), 0, 65535).astype(np.uint16)
            rec.log("world/camera/depth", rr.DepthImage(mm, meter=1000.0))
        lost = result is None or bool(result.lost)
        rec.log("tracking/lost", rr.Scalars([float(lost)]))
        rec.log("tracking/confidence", rr.Scalars([0.0 if result is None else float(result.confidence)]))
        if lost_reason:
            rec.log("tracking/events", rr.TextLog(f"frame {index} lost: {lost_reason}", level="WARN"))
        if result is not None and T is not None:
            self._body(index, depth, result, T, lost)
        self.frames += 1

    def _body(self, index: int, depth, result, T: np.ndarray, lost: bool) -> None:
        rr, rec, cfg = self.rr, self.rec, self.config
        joints = result.joints.detach().float().cpu().numpy()
        colour = [128, 128, 128] if lost else [255, 0, 255]
        rec.log("world/skeleton/joints", rr.Points3D(joints, radii=0.02, colors=colour))
        strips = np.stack([joints[self.bones[:, 0]], joints[self.bones[:, 1]]], axis=1)
        rec.log("world/skeleton/bones", rr.LineStrips3D(strips, radii=0.01, colors=colour))
        if depth is not None and not lost:
            jc = joints @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
            pts = foreground_points(depth, self.camera, jc, cfg.cloud_stride, cfg.cloud_radius, self._rays)
            Tw = np.linalg.inv(T).astype(np.float32)
            rec.log("world/cloud", rr.Points3D(pts @ Tw[:3, :3].T + Tw[:3, 3], radii=0.005, colors=[80, 180, 255]))
        else:
            rec.log("world/cloud", rr.Clear(recursive=False))
        if cfg.mesh_every and index % cfg.mesh_every == 0 and result.vertices is not None:
            v = result.vertices.detach().float().cpu().numpy()
            rec.log("world/mesh", rr.Mesh3D(vertex_positions=v, triangle_indices=self.faces,
                                            albedo_factor=[200, 200, 200, 160]))

    def close(self) -> Path | None:
        """Flush and move the .rrd into place; returns its path (None when only spawned)."""
        if self.rec is None:
            return self.path
        self.rec.flush()
        self.rec.disconnect()
        self.rec = None
        if self._tmp is not None:
            os.replace(self._tmp, self.path)
            os.chmod(self.path, 0o644)
        return self.path

    def abort(self) -> None:
        """Stop logging and drop the partial file."""
        if self.rec is not None:
            self.rec.disconnect()
            self.rec = None
        if self._tmp is not None and self._tmp.exists():
            self._tmp.unlink()

    def __enter__(self) -> "RerunLogger":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close() if exc_type is None else self.abort()

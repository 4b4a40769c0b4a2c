"""Pinhole depth cameras in the OpenCV convention.

Camera frame: x right, y down, z forward (the optical axis); metres. Depth is the
camera-frame z of the surface point, not the length of the ray.

Pixel convention (OpenCV's): pixel ``(u, v)`` is column ``u``, row ``v``, and its
*centre* sits at image coordinate ``(u, v)`` exactly, so a camera-frame point
``(x, y, z)`` projects to ``u = fx * x / z + cx``, ``v = fy * y / z + cy`` and the
ray through the centre of pixel ``(u, v)`` has direction
``((u - cx) / fx, (v - cy) / fy, 1)``. The image spans ``[-0.5, W - 0.5]``
horizontally; a centred principal point is therefore ``cx = (W - 1) / 2``.

Extrinsics are the rigid transform ``T_cam_from_world`` (4, 4): a world point
``X`` maps to ``R @ X + t`` in the camera frame. It is stored as a float64 CPU
tensor and cast to the device and dtype of whatever it is applied to.

Shapes: B batch, N points, H x W image.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np
import torch

from ..errors import DataFileError, TorchtrackError

__all__ = [
    "PinholeCamera", "Projection", "CAMERA_PRESETS", "camera_preset", "look_at",
    "transform_points", "BENCHMARK_EYE", "BENCHMARK_TARGET",
]

#: The project's typical benchmark camera: 2.6 m in front of the body, 1 m high, looking along +Y.
BENCHMARK_EYE = (0.0, -2.6, 1.0)
BENCHMARK_TARGET = (0.0, 0.0, 1.0)


def _as_transform(T: Any) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(T.detach().cpu() if isinstance(T, torch.Tensor) else T,
                                   dtype=np.float64))
    if t.shape != (4, 4) or not bool(torch.isfinite(t).all()):
        raise TorchtrackError(f"T_cam_from_world must be a finite (4, 4) matrix, got shape {tuple(t.shape)}")
    return t


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a rigid transform T (4, 4) to points (..., 3); T is cast to the points' device/dtype."""
    T = T.to(device=points.device, dtype=points.dtype)
    return points @ T[:3, :3].T + T[:3, 3]


class Projection(NamedTuple):
    """pixels (..., N, 2) as (u, v) image coordinates; depth (..., N) camera-frame z in metres."""

    pixels: torch.Tensor
    depth: torch.Tensor


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """A pinhole camera: intrinsics in pixels, image size, extrinsics T_cam_from_world (4, 4).

    ``T_cam_from_world`` accepts a tensor, an array or nested lists; it is kept as a
    float64 CPU tensor. ``name`` is informational (the preset it came from).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    T_cam_from_world: torch.Tensor = field(default_factory=lambda: torch.eye(4, dtype=torch.float64))
    name: str = ""

    def __post_init__(self) -> None:
        for key in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, key))
            if not math.isfinite(value):
                raise TorchtrackError(f"camera {key} must be finite, got {value}")
            object.__setattr__(self, key, value)
        if self.fx <= 0 or self.fy <= 0:
            raise TorchtrackError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.width <= 0 or self.height <= 0:
            raise TorchtrackError(f"camera image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "T_cam_from_world", _as_transform(self.T_cam_from_world))
        R, t = self.T_cam_from_world[:3, :3], self.T_cam_from_world[:3, 3]
        inverse = torch.eye(4, dtype=torch.float64)
        inverse[:3, :3] = R.T
        inverse[:3, 3] = -R.T @ t
        object.__setattr__(self, "_world_from_cam", inverse)  # the tracker asks for it every frame

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PinholeCamera):
            return NotImplemented
        return (self.intrinsics_tuple() == other.intrinsics_tuple()
                and bool(torch.equal(self.T_cam_from_world, other.T_cam_from_world)))

    def __hash__(self) -> int:
        return hash((self.intrinsics_tuple(), tuple(self.T_cam_from_world.flatten().tolist())))

    # ------------------------------------------------------------------ basics
    def intrinsics_tuple(self) -> tuple[float, float, float, float, int, int]:
        return (self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the depth image."""
        return (self.height, self.width)

    @property
    def T_world_from_cam(self) -> torch.Tensor:
        """Inverse extrinsics (4, 4), float64 (a copy)."""
        return self._world_from_cam.clone()

    @property
    def position(self) -> torch.Tensor:
        """Camera centre in the world frame (3,), float64."""
        return self._world_from_cam[:3, 3].clone()

    @property
    def has_extrinsics(self) -> bool:
        """False when T_cam_from_world is the identity (no calibration known)."""
        return not bool(torch.equal(self.T_cam_from_world, torch.eye(4, dtype=torch.float64)))

    def K(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """Intrinsic matrix (3, 3)."""
        return torch.tensor([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
                            device=device, dtype=dtype)

    def with_extrinsics(self, T_cam_from_world: Any) -> "PinholeCamera":
        return replace(self, T_cam_from_world=T_cam_from_world)

    def resized(self, width: int, height: int) -> "PinholeCamera":
        """The same camera sampled at another resolution (same field of view).

        Pixel centres at integers mean ``u' = (u + 0.5) * s - 0.5`` with ``s = W' / W``.
        """
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                       cy=(self.cy + 0.5) * sy - 0.5, width=width, height=height)

    # ------------------------------------------------------------- transforms
    def world_to_camera(self, points_world: torch.Tensor) -> torch.Tensor:
        """points_world (..., 3) -> camera frame (..., 3)."""
        return transform_points(self.T_cam_from_world, points_world)

    def camera_to_world(self, points_cam: torch.Tensor) -> torch.Tensor:
        """points_cam (..., 3) -> world frame (..., 3)."""
        return transform_points(self._world_from_cam, points_cam)

    def project_camera(self, points_cam: torch.Tensor) -> Projection:
        """Camera-frame points (..., N, 3) -> Projection(pixels (..., N, 2), depth (..., N)).

        Points at or behind the camera (z <= 0) get non-finite or meaningless pixels;
        callers mask them with ``depth > 0``.
        """
        z = points_cam[..., 2]
        u = self.fx * points_cam[..., 0] / z + self.cx
        v = self.fy * points_cam[..., 1] / z + self.cy
        return Projection(torch.stack((u, v), dim=-1), z)

    def project(self, points_world: torch.Tensor) -> Projection:
        """World points (B, N, 3) (any leading dims) -> Projection(pixels (B, N, 2), depth (B, N))."""
        return self.project_camera(self.world_to_camera(points_world))

    def in_image(self, pixels: torch.Tensor) -> torch.Tensor:
        """pixels (..., 2) -> bool (...): inside [-0.5, W - 0.5) x [-0.5, H - 0.5)."""
        u, v = pixels[..., 0], pixels[..., 1]
        return (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)

    def pixel_rays(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """Ray directions through pixel centres (H, W, 3), scaled so that z = 1."""
        rays = torch.ones((self.height, self.width, 3), device=device, dtype=dtype)
        rays[..., 0] = ((torch.arange(self.width, device=device, dtype=dtype) - self.cx) / self.fx)[None, :]
        rays[..., 1] = ((torch.arange(self.height, device=device, dtype=dtype) - self.cy) / self.fy)[:, None]
        return rays

    def backproject(self, depth: torch.Tensor) -> torch.Tensor:
        """depth (B, H, W) or (H, W), metres -> camera-frame points (B, H, W, 3) or (H, W, 3).

        A pixel with depth 0 (no return) maps to the origin.
        """
        self.check_image(depth)
        rays = self.pixel_rays(device=depth.device, dtype=depth.dtype)
        return depth[..., None] * rays

    def backproject_world(self, depth: torch.Tensor) -> torch.Tensor:
        """depth (B, H, W) or (H, W) -> world-frame points (..., H, W, 3)."""
        return self.camera_to_world(self.backproject(depth))

    def check_image(self, depth: torch.Tensor) -> None:
        """Raise a clear error unless depth (..., H, W) matches the camera's image size."""
        if tuple(depth.shape[-2:]) != self.shape:
            raise TorchtrackError(f"depth image is {tuple(depth.shape[-2:])} (H, W) but the camera "
                                  f"is {self.height}x{self.width}")

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the ``intrinsics``/``camera.json`` layout)."""
        return {"model": "pinhole", "convention": "opencv", "name": self.name,
                "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "T_cam_from_world": self.T_cam_from_world.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str | Path = "camera dict") -> "PinholeCamera":
        """Inverse of :meth:`to_dict`; ``source`` names the file in error messages."""
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise DataFileError(source, f"camera entry lacks {', '.join(missing)}")
        try:
            return cls(fx=d["fx"], fy=d["fy"], cx=d["cx"], cy=d["cy"], width=d["width"],
                       height=d["height"], name=str(d.get("name", "")),
                       T_cam_from_world=d.get("T_cam_from_world", np.eye(4)))
        except (TorchtrackError, TypeError, ValueError) as exc:
            raise DataFileError(source, f"invalid camera: {exc}") from None

    def save_json(self, path: str | Path) -> Path:
        from ..io_utils import atomic_write_text
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load_json(cls, path: str | Path) -> "PinholeCamera":
        path = Path(path)
        if not path.exists():
            raise DataFileError(path, "camera file not found")
        try:
            d = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataFileError(path, f"not a readable JSON camera file ({exc})") from None
        if isinstance(d, dict) and "camera" in d and isinstance(d["camera"], dict):
            d = d["camera"]
        if not isinstance(d, dict):
            raise DataFileError(path, "camera file must hold a JSON object")
        return cls.from_dict(d, source=path)

    def __repr__(self) -> str:
        return (f"PinholeCamera({self.name or 'custom'}, {self.width}x{self.height}, fx={self.fx:g}, "
                f"fy={self.fy:g}, cx={self.cx:g}, cy={self.cy:g})")


def look_at(eye: Sequence[float], target: Sequence[float],
            up: Sequence[float] = (0.0, 0.0, 1.0)) -> torch.Tensor:
    """T_cam_from_world (4, 4) float64 of a camera at ``eye`` looking at ``target``.

    The camera's y axis (image down) points along ``-up`` as far as possible; x is right.
    """
    eye_t = torch.as_tensor(eye, dtype=torch.float64)
    z = torch.as_tensor(target, dtype=torch.float64) - eye_t
    if float(z.norm()) < 1e-12:
        raise TorchtrackError("look_at: eye and target coincide")
    z = z / z.norm()
    x = torch.linalg.cross(z, torch.as_tensor(up, dtype=torch.float64))
    if float(x.norm()) < 1e-9:
        raise TorchtrackError("look_at: viewing direction is parallel to up")
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.stack((x, y, z))
    T[:3, 3] = -T[:3, :3] @ eye_t
    return T


def _centred(name: str, width: int, height: int, f: float) -> dict[str, Any]:
    return dict(name=name, width=width, height=height, fx=f, fy=f,
                cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)


#: Nominal depth-camera intrinsics (principal point at the image centre).
CAMERA_PRESETS: dict[str, dict[str, Any]] = {
    "kinect_v1": _centred("kinect_v1", 640, 480, 580.0),
    "kinect_v1_320": _centred("kinect_v1_320", 320, 240, 290.0),
    "kinect_v2": _centred("kinect_v2", 512, 424, 365.0),
    "azure_kinect_nfov": _centred("azure_kinect_nfov", 640, 576, 504.0),
    "realsense_d435": _centred("realsense_d435", 848, 480, 421.0),
}


def camera_preset(name: str, T_cam_from_world: Any = None) -> PinholeCamera:
    """A preset camera by name (see :data:`CAMERA_PRESETS`), optionally with extrinsics (4, 4)."""
    if name not in CAMERA_PRESETS:
        raise TorchtrackError(f"unknown camera preset {name!r}; choose one of {sorted(CAMERA_PRESETS)}")
    T = np.eye(4) if T_cam_from_world is None else T_cam_from_world
    return PinholeCamera(T_cam_from_world=T, **CAMERA_PRESETS[name])

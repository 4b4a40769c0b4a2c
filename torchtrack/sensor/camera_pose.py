"""The camera pose from the depth itself: floor plane -> ``T_cam_from_world``.

Real recordings carry intrinsics only. The project's world frame is z up with the
floor at z = 0, so a floor seen by the camera fixes everything but the heading:

* **floor**: a RANSAC plane (:func:`.segment.fit_plane_ransac`) whose normal lies within
  ``max_tilt_deg`` of the camera's -y axis (a level camera's "up"), refined by least
  squares, accepted when its inliers cover ``min_fraction`` of the in-range pixels and
  span ``min_extent`` metres both ways, and when almost nothing lies below it (a table
  top has the floor under it: its inliers are removed and the search repeated). The
  world +Z is the plane normal, z = 0 the plane, world +Y the optical axis projected
  onto the floor, and the camera stands above the world origin.
* **level-fallback**: no floor in view. Gravity is taken from a level camera (pitch and
  roll 0) and the world is anchored under the person: origin below the centroid of the
  foreground, z = 0 at its lowest point, or, when the person is cut by the bottom of
  the image and a ``stature`` is given, ``stature`` below the top of the person. Nothing
  downstream may assume a floor at z = 0 for this source (:attr:`CameraPose.floor_known`).
* **given**: the camera already had extrinsics (:func:`camera_pose_of`).

Angles: ``pitch`` is the elevation of the optical axis above the horizon (negative when
looking down), ``roll`` the rotation about the optical axis, ``atan2(-u_x, -u_y)`` for
the world up direction ``u`` in camera coordinates (0 for a level camera). See
:func:`camera_from_angles` for the inverse. Units: metres, radians (degrees only in
:meth:`CameraPose.to_dict`).

Shapes: depth (H, W) or (K, H, W) metres (0 = no return).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from ..errors import TorchtrackError
from .camera import PinholeCamera
from .scene import Plane

__all__ = ["CameraPose", "CameraPoseConfig", "estimate_camera_pose", "camera_pose_of",
           "camera_from_angles", "cameras_with_pose", "camera_moved", "refresh_camera_pose", "floor_transform", "up_in_camera", "pitch_roll", "SOURCES"]

#: Where a camera pose came from.
SOURCES = ("given", "floor", "level-fallback")

# A level camera looking along world +Y: rows are the camera axes in world coordinates.
_LEVEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class CameraPoseConfig:
    """Settings of :func:`estimate_camera_pose`."""

    #: depth range used for the floor search (metres)
    min_depth: float = 0.4
    max_depth: float = 6.0
    #: largest angle (degrees) between the floor normal and the camera's -y axis; 40 covers
    #: pitch -35..+15 deg combined with roll +-10 deg (36.2 deg at the corner)
    max_tilt_deg: float = 40.0
    #: plane inlier distance max(plane_tol, plane_tol_rel z^2) metres (Kinect noise grows with z^2)
    plane_tol: float = 0.02
    plane_tol_rel: float = 0.004
    #: the floor's inliers must cover this fraction of the in-range pixels ...
    min_fraction: float = 0.03
    #: ... and span this many metres in both in-plane directions
    min_extent: float = 0.5
    #: at most this fraction of the in-range pixels may lie below the plane (beyond 3 tol)
    max_below: float = 0.02
    #: planes tried per frame (a table top is removed and the search repeated)
    attempts: int = 3
    #: RANSAC hypotheses and points used per attempt
    iterations: int = 400
    fit_points: int = 30000
    #: pixel step of the central differences that give surface normals, and the largest angle
    #: (degrees) between a floor point's own normal and the plane's in the refinement
    normal_step: int = 3
    normal_agree_deg: float = 25.0
    #: frames whose floors differ from the best by more than this (degrees) are ignored
    agree_deg: float = 3.0
    seed: int = 0
    #: frames wider than this are searched at an integer stride (speed; at half the Kinect v1
    #: width the height error of a floor seen only beyond 3 m doubles, 1.7 -> 3.2 cm)
    process_width: int = 640


@dataclass(frozen=True, eq=False)
class CameraPose:
    """A camera pose in the project's world frame (z up; floor at z = 0 when one was found).

    T_cam_from_world (4, 4) float64; source: one of :data:`SOURCES`; height: the camera
    centre above world z = 0 (metres; above the floor for "floor", above the anchor under
    the person for "level-fallback"); pitch, roll (radians); confidence in [0, 1] (the
    floor's support; 0 for the level fallback, 1 for a given pose); floor: the floor plane
    in the camera frame (normal towards the camera) or None; frames: how many frames the
    estimate used; note: a human-readable account.
    """

    T_cam_from_world: torch.Tensor
    source: str
    height: float
    pitch: float
    roll: float
    confidence: float
    floor: Plane | None = None
    frames: int = 0
    note: str = ""

    @property
    def floor_known(self) -> bool:
        """True when world z = 0 is a real floor (given extrinsics or a fitted floor)."""
        return self.source in ("given", "floor")

    def apply(self, camera: PinholeCamera) -> PinholeCamera:
        """``camera`` with these extrinsics."""
        return camera.with_extrinsics(self.T_cam_from_world)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (degrees for the angles)."""
        return {"source": self.source, "height_m": round(self.height, 4),
                "pitch_deg": round(math.degrees(self.pitch), 3), "roll_deg": round(math.degrees(self.roll), 3),
                "confidence": round(self.confidence, 3), "frames": self.frames, "note": self.note,
                "T_cam_from_world": self.T_cam_from_world.tolist()}


# ----------------------------------------------------------------------------- geometry
def up_in_camera(T_cam_from_world: torch.Tensor) -> np.ndarray:
    """World +Z expressed in the camera frame (3,)."""
    return np.asarray(T_cam_from_world[:3, 2].tolist())


def pitch_roll(up_cam: np.ndarray) -> tuple[float, float]:
    """(pitch, roll) radians of a camera whose world up is ``up_cam`` (3,) in camera coordinates."""
    u = np.asarray(up_cam, dtype=np.float64)
    u = u / np.linalg.norm(u)
    return math.asin(float(np.clip(u[2], -1.0, 1.0))), math.atan2(-float(u[0]), -float(u[1]))


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_from_angles(height: float, pitch: float = 0.0, roll: float = 0.0, yaw: float = 0.0,
                       position_xy: tuple[float, float] = (0.0, 0.0)) -> torch.Tensor:
    """T_cam_from_world (4, 4) float64 of a camera at (x, y, ``height``) whose optical axis has
    elevation ``pitch`` and heading ``yaw`` (0: along world +Y, positive turns towards -X),
    rolled by ``roll`` about the optical axis (radians; conventions of this module)."""
    R_wc = _rot_z(yaw) @ _rot_x(pitch) @ _LEVEL.T @ _rot_z(roll)
    centre = np.array([position_xy[0], position_xy[1], height], dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ centre
    return torch.from_numpy(T)


def floor_transform(normal: np.ndarray, offset: float) -> torch.Tensor:
    """T_cam_from_world (4, 4) float64 for a camera-frame floor ``normal . X = offset``.

    World +Z is the normal turned towards the camera, z = 0 the plane, world +Y the optical
    axis projected onto the floor (any heading when looking straight down), the camera
    above the world origin."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    d = float(offset)
    if d > 0:  # the camera (origin) is on the positive side: n . 0 - d = -d > 0
        n, d = -n, -d
    y = np.array([0.0, 0.0, 1.0]) - n[2] * n
    if np.linalg.norm(y) < 1e-6:
        y = np.array([0.0, 1.0, 0.0]) - n[1] * n
    y = y / np.linalg.norm(y)
    x = np.cross(y, n)
    R_cam_from_world = np.stack([x, y, n], axis=1)  # columns: world axes in camera coordinates
    T = np.eye(4)
    T[:3, :3] = R_cam_from_world
    T[:3, 3] = -R_cam_from_world @ np.array([0.0, 0.0, -d])
    return torch.from_numpy(T)


def camera_pose_of(camera: PinholeCamera) -> CameraPose:
    """The pose of a camera that already has extrinsics (source "given")."""
    if not camera.has_extrinsics:
        raise TorchtrackError("camera_pose_of: the camera has no extrinsics; use estimate_camera_pose")
    T = camera.T_cam_from_world
    pitch, roll = pitch_roll(up_in_camera(T))
    return CameraPose(T.clone(), "given", float(camera.position[2]), pitch, roll, 1.0, None, 0,
                      "extrinsics given with the camera")


# ----------------------------------------------------------------------------- floor search
@dataclass(frozen=True)
class _FloorFit:
    normal: np.ndarray  # (3,) camera frame, towards the camera
    offset: float
    inliers: int
    valid: int


def _frame_points(depth: np.ndarray, camera: PinholeCamera, cfg: CameraPoseConfig):
    """In-range points (M, 3) camera frame, their inlier tolerances (M,) and surface normals (M, 3)
    (central differences over ``cfg.normal_step`` pixels; NaN where a neighbour is missing)."""
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth >= cfg.min_depth) & (depth <= cfg.max_depth)
    rays = camera.pixel_rays().numpy().astype(np.float64)
    z = np.where(valid, depth, np.nan).astype(np.float64)
    img = z[..., None] * rays                                              # (H, W, 3), NaN off range
    s = cfg.normal_step
    du = np.full_like(img, np.nan)
    dv = np.full_like(img, np.nan)
    du[:, s:-s] = img[:, 2 * s:] - img[:, :-2 * s]
    dv[s:-s] = img[2 * s:] - img[:-2 * s]
    nrm = np.cross(du, dv)
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm = nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)
    pts = img[valid]
    tol = np.maximum(cfg.plane_tol, cfg.plane_tol_rel * pts[:, 2] ** 2)
    return pts, tol, nrm[valid]


def _refine_plane(pts: np.ndarray, tol: np.ndarray, nrm: np.ndarray, n: np.ndarray, d: float,
                  cos_normal: float, rounds: int = 3) -> tuple[np.ndarray, float, np.ndarray]:
    """Weighted least-squares plane over the points near (n, d) whose own normal agrees with n
    (points of a wall meeting the floor are near the plane but not parallel to it); weights
    1 / tol^2 follow the depth noise, which grows like z^2."""
    inl = np.abs(pts @ n - d) < tol
    for _ in range(rounds):
        with np.errstate(invalid="ignore"):
            flat = inl & (np.abs(nrm @ n) >= cos_normal)
        if flat.sum() < 3:
            break
        w = 1.0 / tol[flat] ** 2
        c = (w[:, None] * pts[flat]).sum(0) / w.sum()
        x = pts[flat] - c
        cand = np.linalg.eigh((w[:, None] * x).T @ x)[1][:, 0]
        cand = cand if cand @ n >= 0 else -cand
        n, d = cand, float(cand @ c)
        inl = np.abs(pts @ n - d) < tol
    return n, d, inl


def _floor_in_frame(depth: np.ndarray, camera: PinholeCamera, cfg: CameraPoseConfig,
                    rng: np.random.Generator) -> _FloorFit | None:
    """The lowest large near-horizontal plane of one frame, or None."""
    from .segment import plane_extent, fit_plane_ransac

    pts, tol, nrm = _frame_points(depth, camera, cfg)
    total = len(pts)
    if total < 500:
        return None
    up = np.array([0.0, -1.0, 0.0])
    cos_normal = math.cos(math.radians(cfg.normal_agree_deg))
    with np.errstate(invalid="ignore"):
        keep = np.abs(nrm @ up) >= math.cos(math.radians(cfg.max_tilt_deg + cfg.normal_agree_deg))
    for _ in range(cfg.attempts):
        idx = np.flatnonzero(keep)
        if len(idx) < 500:
            return None
        sub = idx if len(idx) <= cfg.fit_points else idx[rng.choice(len(idx), cfg.fit_points, replace=False)]
        fit = fit_plane_ransac(pts[sub], tol[sub], rng, iters=cfg.iterations, sample=2000, up=up,
                               max_tilt_deg=cfg.max_tilt_deg)
        if fit is None:
            return None
        n, d, inl = _refine_plane(pts, tol, nrm, fit[0], fit[1], cos_normal)
        if n @ up < math.cos(math.radians(cfg.max_tilt_deg)) or d > 0:
            keep &= ~inl
            continue
        if inl.sum() < cfg.min_fraction * total:
            return None
        below = np.count_nonzero(pts @ n - d < -3 * tol) / total
        spans = plane_extent(pts[inl][:: max(1, int(inl.sum()) // 20000)], n)
        if below <= cfg.max_below and spans[0] >= cfg.min_extent:
            return _FloorFit(n, d, int(inl.sum()), total)
        keep &= ~inl                            # a table top or a wall patch: look further
    return None


def _combine(fits: list[_FloorFit], agree_deg: float) -> tuple[np.ndarray, float, list[_FloorFit]]:
    """Inlier-weighted mean floor of the fits that agree with the best-supported one."""
    best = max(fits, key=lambda f: f.inliers)
    cos = math.cos(math.radians(agree_deg))
    used = [f for f in fits if float(f.normal @ best.normal) >= cos and abs(f.offset - best.offset) < 0.05]
    w = np.array([f.inliers for f in used], dtype=np.float64)
    n = (w[:, None] * np.stack([f.normal for f in used])).sum(0)
    n = n / np.linalg.norm(n)
    d = float((w * np.array([f.offset for f in used])).sum() / w.sum())
    return n, d, used


def _as_frames(depth) -> np.ndarray:
    t = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
    if t.ndim == 2:
        t = t[None]
    if t.ndim != 3:
        raise TorchtrackError(f"estimate_camera_pose takes depth (H, W) or (K, H, W), got shape {t.shape}")
    return t.astype(np.float32)


def estimate_camera_pose(depth, camera: PinholeCamera, *, stature: float | None = None,
                         config: CameraPoseConfig = CameraPoseConfig()) -> CameraPose:
    """The camera pose of depth (H, W) or (K, H, W) metres seen by ``camera`` (intrinsics used).

    Finds the floor in every frame and averages the frames that agree; without a floor,
    falls back to a level camera with the world anchored under the person (see the module
    docstring; ``stature`` metres, the person's standing height, anchors a person cut by
    the bottom of the image). Never raises for empty or person-free frames: the result's
    ``source`` and ``note`` say what was found.
    """
    frames = _as_frames(depth)
    if tuple(frames.shape[1:]) != camera.shape:
        raise TorchtrackError(f"depth frames are {frames.shape[2]}x{frames.shape[1]} (WxH) but the camera is "
                              f"{camera.width}x{camera.height}")
    rng = np.random.default_rng(config.seed)
    step = max(1, math.ceil(camera.width / config.process_width))
    frames = frames[:, ::step, ::step]  # pixel i of the strided image is pixel i * step of the frame
    intr = replace(camera.with_extrinsics(np.eye(4)), fx=camera.fx / step, fy=camera.fy / step,
                   cx=camera.cx / step, cy=camera.cy / step, width=frames.shape[2], height=frames.shape[1])
    fits = [f for f in (_floor_in_frame(z, intr, config, rng) for z in frames) if f is not None]
    if fits:
        n, d, used = _combine(fits, config.agree_deg)
        T = floor_transform(n, d)
        pitch, roll = pitch_roll(up_in_camera(T))
        frac = float(np.mean([f.inliers / f.valid for f in used]))
        conf = min(1.0, frac / 0.10) * len(used) / len(frames)
        if d > 0:  # orient towards the camera (fit_plane_ransac does; the mean keeps it)
            n, d = -n, -d
        return CameraPose(T, "floor", -d, pitch, roll, conf, Plane(tuple(n.tolist()), d, "floor"), len(used),
                          f"floor found in {len(used)} of {len(frames)} frames ({100 * frac:.0f} % of the pixels)")
    return _level_fallback(frames, intr, stature)


def _level_fallback(frames: np.ndarray, camera: PinholeCamera, stature: float | None) -> CameraPose:
    """Level camera, world origin under the person (see the module docstring)."""
    from .segment import segment_foreground

    T_level = camera_from_angles(0.0)
    level = camera.with_extrinsics(T_level)
    for z in frames:
        seg = segment_foreground(torch.from_numpy(z), camera, floor=None)
        if not seg.person_found:
            continue
        world = level.camera_to_world(seg.points.double())
        top, low = float(world[:, 2].quantile(0.995)), float(world[:, 2].quantile(0.005))
        cut = bool(seg.mask[-2:].any())
        anchor = top - stature if (cut and stature is not None) else low
        origin = world[:, :2].mean(0)
        T = T_level.clone()
        T[:3, 3] = T_level[:3, :3] @ torch.tensor([float(origin[0]), float(origin[1]), anchor],
                                                    dtype=torch.float64)
        how = f"{stature:.2f} m below the top of the person (cut by the image)" if (cut and stature) else \
            "at the lowest point of the person"
        return CameraPose(T, "level-fallback", -anchor, 0.0, 0.0, 0.0, None, 1,
                          f"no floor in view: a level camera is assumed, the world anchored under the person, "
                          f"z = 0 {how}")
    return CameraPose(T_level, "level-fallback", 0.0, 0.0, 0.0, 0.0, None, 0,
                      "no floor and nobody in view: a level camera at the world origin is assumed")


def cameras_with_pose(frames, cameras: list[PinholeCamera], *, stature: float | None = None,
                      config: CameraPoseConfig = CameraPoseConfig()):
    """Cameras for frames (each (H, W) metres) of one recording, and the pose used (None when
    every camera came with extrinsics). The cameras without extrinsics must be one camera; they
    share one estimate from all their frames. A floor found gives them its extrinsics; without a
    floor they stay without (the shape fit then assumes a level camera and no floor), as
    ``calibrate`` and ``track`` do alike."""
    todo = [i for i, c in enumerate(cameras) if not c.has_extrinsics]
    if not todo:
        return list(cameras), None
    if any(cameras[i] != cameras[todo[0]] for i in todo):
        raise TorchtrackError("frames without extrinsics must come from one camera (give one camera for all)")
    pose = estimate_camera_pose(torch.stack([torch.as_tensor(frames[i]) for i in todo]), cameras[todo[0]],
                                stature=stature, config=config)
    if not pose.floor_known:
        return list(cameras), pose
    return [pose.apply(c) if i in todo else c for i, c in enumerate(cameras)], pose


def camera_moved(a: CameraPose, b: CameraPose, max_deg: float, max_m: float) -> bool:
    """Whether pose ``a`` disagrees with ``b`` on the floor: the angle between their world up
    directions (camera frame) above ``max_deg`` or their heights apart by more than ``max_m``;
    a floor found where ``b`` had none counts as a change."""
    if not b.floor_known:
        return True
    ua, ub = up_in_camera(a.T_cam_from_world), up_in_camera(b.T_cam_from_world)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, float(ua @ ub)))))
    return angle > max_deg or abs(a.height - b.height) > max_m


def refresh_camera_pose(current: CameraPose | None, depth, camera: PinholeCamera, frame: int, *,
                        stature: float | None = None, every: int = 30, check_width: int = 160,
                        change_deg: float = 3.0, change_m: float = 0.08) -> CameraPose | None:
    """The camera pose a stream should switch to at ``frame``, or None to keep ``current``.

    No pose yet: the estimate of this frame. A fallback that saw nobody and no floor: the full
    estimate as soon as a quick one (at ``check_width`` pixels) sees something. Every ``every``
    frames (0: never) an estimated pose is checked at ``check_width`` pixels and replaced when
    the quick and then the full estimate both find a floor that moved (:func:`camera_moved`);
    a given pose is never replaced."""
    quick_cfg = CameraPoseConfig(process_width=check_width)
    if current is None:
        return estimate_camera_pose(depth, camera, stature=stature)
    if current.source == "given":
        return None
    if current.frames == 0:  # nobody and no floor seen yet
        quick = estimate_camera_pose(depth, camera, stature=stature, config=quick_cfg)
        return estimate_camera_pose(depth, camera, stature=stature) if quick.frames > 0 else None
    if every <= 0 or frame % every:
        return None
    quick = estimate_camera_pose(depth, camera, stature=stature, config=quick_cfg)
    if quick.source != "floor" or not camera_moved(quick, current, change_deg, change_m):
        return None
    new = estimate_camera_pose(depth, camera, stature=stature)
    return new if new.source == "floor" and camera_moved(new, current, change_deg, change_m) else None

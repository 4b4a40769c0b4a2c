"""The synthetic tracking benchmark (paper Sect. IV-B, Table I, Figs. 6-7).

Clips: actors M1-M3, F1-F2 (ground-truth rest meshes held out of the shape space)
x difficulties D1-D4 x two takes. Take 1 is for building pose databases (its
poses are exposed through :meth:`ClipInfo.database_motions`, nothing is rendered);
take 2 is rendered and evaluated. Every frame is the actor, posed by a procedural
motion (:mod:`torchtrack.synth.motions`, re-grounded for the actor), in a room (floor
z = 0, back wall at y = 1 m), seen by a Kinect v1 camera (640x480, or any preset) at
(0, -2.6, 1.0) looking along +Y, with the Kinect v1 noise model
(:class:`torchtrack.sensor.noise.KinectV1Noise`) and depth stored in whole millimetres.

Tracker interface (the benchmark never imports a tracker's internals):

* a **factory** ``make(clip: ClipInfo) -> tracker`` builds a tracker for one clip.
  ``ClipInfo`` carries the actor's name, difficulty, take, ground-truth body
  (:class:`~torchtrack.body.Actor`), camera, fps, the empty room's depth, the take-1
  motions and calibration depth images, and the ground truth of the clip.
  **Reference trackers (the oracle) may read ``clip.ground_truth``; real trackers
  must not.** A personalised tracker either uses ``clip.actor`` (ground-truth body)
  or estimates the shape from :meth:`ClipInfo.calibration_depth`; a baseline may use
  the mean body.
* ``tracker.reset(actor, camera)`` is called once before the first frame with the
  clip's ground-truth actor and camera (a tracker may ignore the actor and track
  with its own body: then it exposes that body as ``tracker.actor``).
* ``tracker.step(depth)`` takes one depth frame (H, W) float32 metres (0 = no return;
  floor and wall included: segmentation is the tracker's job) and returns a result
  with ``.pose`` (31,), ``.joints`` (51, 3) world metres and ``.vertices`` (P, 3)
  world metres or None. For None the benchmark poses the tracker's body
  (``tracker.actor`` if the tracker has that attribute, else the actor given to
  ``reset``) with ``.pose`` by :meth:`BodyModel.pose_rest`.

Metrics per clip (:mod:`.joint_error`, :mod:`.surface_error`): joint tracking error
over the 20 evaluation joints, offset-normalised in the ground-truth joints' local
frames (and plain), per frame and per joint; surface tracking error: per frame the
97% quantile of the distances from the clip's foreground points (every pixel whose
noisy depth belongs to the body, known from the renderer: no segmentation errors)
to the tracked mesh, averaged over the evaluated frames (every ``surface_every``-th
frame: the exact point-to-triangle distances cost about a second per 640x480 frame
here); the tracker's frame rate (time in ``step`` only).

Clips are cached as checksummed npz files (uint16 mm depth, body mask, poses) keyed
by actor, difficulty, take, seed, length, resolution, noise settings, body model and
the motion's poses; reruns only evaluate.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import json
import logging
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from tqdm.auto import tqdm

from ..body import Actor, BodyModel
from ..body import poses as named_poses
from ..body import skeleton as sk
from ..errors import DataFileError, TorchtrackError
from ..io_utils import load_npz_checked, save_npz_checked
from ..sensor.camera import BENCHMARK_EYE, PinholeCamera, camera_preset
from ..sensor.camera_pose import camera_from_angles
from ..sensor.noise import KinectV1Noise
from ..sensor.scene import LABEL_BODY, default_room, render_planes
from ..synth.dataset import benchmark_camera, scene_chunks
from ..synth.motions import Motion, generate_motion, ground_poses, posed_joints, take_seed
from .joint_error import JointError, joint_tracking_error
from .surface_error import DEFAULT_QUANTILE, surface_error_frame

log = logging.getLogger(__name__)

ACTORS = ("M1", "M2", "M3", "F1", "F2")
DIFFICULTIES = ("D1", "D2", "D3", "D4")
DATABASE_TAKE, EVAL_TAKE = 1, 2
CLIP_FORMAT_VERSION = 1
#: Bump when the synthesis or noise code changes what a clip looks like for the same settings.
SYNTH_VERSION = 1
DEFAULT_SECONDS, QUICK_SECONDS = 20.0, 2.0
DEFAULT_CACHE = ".cache/benchmark"  # relative to the working directory (git-ignored in the repo)
_CHUNK = 16  # frames rendered (and noised with one generator) at a time; part of the clip definition

#: Trackers by name: "module:callable"; the callable takes keywords quick (bool), device (str)
#: and returns a factory. Imported only when the tracker is asked for.
TRACKERS: dict[str, str] = {
    "oracle": "torchtrack.evaluate.reference_trackers:oracle_builder",
    "trivial": "torchtrack.evaluate.reference_trackers:trivial_builder",
    "ours": "torchtrack.track.builders:personalised_builder",
    "ours-fit": "torchtrack.track.builders:fitted_builder",
    "baak": "torchtrack.track.builders:baseline_builder",
    "local-only": "torchtrack.track.builders:local_only_builder",
    "db-only": "torchtrack.track.builders:db_only_builder",
}


#: Camera placements of the benchmark, name -> (height m, pitch deg, roll deg); the camera stands
#: 2.6 m in front of the actor's start position, heading along +Y. "level" is the paper-style
#: camera (1 m high, looking horizontally); the tilted views aim near the body centre (0.9 m
#: high at 2.6 m), the heights span a table-top to a wall-mounted sensor.
CAMERA_VIEWS: dict[str, tuple[float, float, float]] = {
    "level": (1.0, 0.0, 0.0),
    "pitch-15": (1.6, -15.0, 0.0),
    "pitch-30": (2.4, -30.0, 0.0),
    "roll5": (1.0, 0.0, 5.0),
    "h0.6": (0.6, 6.6, 0.0),
    "h1.8": (1.8, -19.1, 0.0),
}


# ------------------------------------------------------------------------ interface
@runtime_checkable
class TrackResult(Protocol):
    """What ``step`` returns: pose (31,), joints (51, 3) world metres, vertices (P, 3) world or None."""

    pose: torch.Tensor
    joints: torch.Tensor
    vertices: torch.Tensor | None


class Tracker(Protocol):
    """A depth tracker as the benchmark drives it (see the module docstring)."""

    def reset(self, actor: Actor, camera: PinholeCamera) -> None: ...

    def step(self, depth: torch.Tensor) -> TrackResult: ...


class FrameResult(NamedTuple):
    """A ready-made :class:`TrackResult`: pose (31,), joints (51, 3), vertices (P, 3) or None, and
    the T_cam_from_world (4, 4) its world frame refers to (needed with the camera unknown)."""

    pose: torch.Tensor
    joints: torch.Tensor
    vertices: torch.Tensor | None = None
    T_cam_from_world: torch.Tensor | None = None


class ClipTruth(NamedTuple):
    """A benchmark clip's truth in memory (torch, the fields named as in the sequence format's
    :class:`torchtrack.sensor.depth_io.GroundTruth`): pose (T, 31), joints (T, 51, 3), joint
    rotations (T, 51, 3, 3) world-from-local, and the motion labels (T,)."""

    pose: torch.Tensor
    joints: torch.Tensor
    rotations: torch.Tensor
    labels: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class ClipInfo:
    """One evaluation clip as a tracker factory sees it.

    ``ground_truth`` is for reference trackers only. ``background`` (H, W) metres is the
    noise-free depth of the empty room (as a background-subtraction setup records it).
    """

    actor_name: str
    difficulty: str
    take: int
    actor: Actor
    camera: PinholeCamera
    fps: float
    num_frames: int
    ground_truth: ClipTruth
    background: torch.Tensor
    model: BodyModel
    config: BenchmarkConfig

    def database_motions(self, seconds: float | None = None) -> dict[str, Motion]:
        """Take 1 of this actor, one motion per difficulty, grounded for the actor: poses (T, 31)."""
        return {d: actor_motion(self.model, self.actor, d, DATABASE_TAKE, seconds or self.config.seconds,
                                self.config.seed, self.fps) for d in DIFFICULTIES}

    def calibration_depth(self) -> torch.Tensor:
        """Noisy depth (2, H, W) metres of the actor in the calibration pose, front and back view."""
        return calibration_depth(self.model, self.actor, self.camera, self.config)


TrackerFactory = Callable[[ClipInfo], Tracker]


# ------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class BenchmarkConfig:
    """What to render and evaluate. ``surface_every``: the surface error is evaluated on
    every n-th frame (joint errors on all). ``image_clips``: clips (in order) that get
    distance-map images."""

    actors: tuple[str, ...] = ACTORS
    difficulties: tuple[str, ...] = DIFFICULTIES
    seconds: float = DEFAULT_SECONDS
    fps: float = 30.0
    preset: str = "kinect_v1"
    seed: int = 0
    noise: KinectV1Noise = field(default_factory=KinectV1Noise)
    surface_every: int = 10
    quantile: float = DEFAULT_QUANTILE
    wall_y: float = 1.0
    image_clips: int = 4
    #: camera placement, a key of :data:`CAMERA_VIEWS`
    view: str = "level"
    #: False: trackers are reset with the camera's intrinsics only (extrinsics withheld) and
    #: their outputs are compared in the camera frame (``T_cam_from_world`` of each result)
    camera_known: bool = True

    @classmethod
    def quick(cls, **overrides) -> BenchmarkConfig:
        """CI size: actor M1, D1-D4, 2 s clips, 320x240, distance-map images of two clips."""
        base = dict(actors=("M1",), seconds=QUICK_SECONDS, preset="kinect_v1_320", image_clips=2)
        return cls(**{**base, **overrides})

    def __post_init__(self) -> None:
        for a in self.actors:
            if a not in ACTORS:
                raise TorchtrackError(f"unknown actor {a!r}; choose from {', '.join(ACTORS)}")
        for d in self.difficulties:
            if d not in DIFFICULTIES:
                raise TorchtrackError(f"unknown difficulty {d!r}; choose from {', '.join(DIFFICULTIES)}")
        if not self.seconds > 0 or not self.fps > 0 or self.surface_every < 1:
            raise TorchtrackError("seconds and fps must be positive and surface_every >= 1")
        if self.view not in CAMERA_VIEWS:
            raise TorchtrackError(f"unknown camera view {self.view!r}; choose from {', '.join(CAMERA_VIEWS)}")
        self.camera()  # unknown presets fail here, with the list of known ones

    def camera(self) -> PinholeCamera:
        """The clip camera with its true extrinsics (what the renderer and the metrics use)."""
        if self.view == "level":  # the historical placement, bit for bit (cached clips stay valid)
            return benchmark_camera(self.preset)
        h, pitch, roll = CAMERA_VIEWS[self.view]
        T = camera_from_angles(h, np.radians(pitch), np.radians(roll), position_xy=BENCHMARK_EYE[:2])
        return camera_preset(self.preset, T)

    def tracker_camera(self) -> PinholeCamera:
        """The camera handed to trackers: intrinsics only when ``camera_known`` is False."""
        cam = self.camera()
        return cam if self.camera_known else cam.with_extrinsics(np.eye(4))

    @property
    def condition(self) -> str:
        """A label of the camera condition, e.g. "level, camera known"."""
        return f"{self.view}, camera {'known' if self.camera_known else 'unknown'}"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["noise"] = dataclasses.asdict(self.noise)
        return d


# ------------------------------------------------------------------------ clips
class ClipData(NamedTuple):
    """A rendered clip: depth_mm (T, H, W) uint16, body (T, H, W) bool (noisy pixels of the
    body), poses (T, 31) float32, labels (T,), the cache file (or None) and whether it was a hit."""

    depth_mm: np.ndarray
    body: np.ndarray
    poses: torch.Tensor
    labels: tuple[str, ...]
    path: Path | None
    cache_hit: bool


def _actor_code(name: str) -> int:
    return zlib.crc32(name.encode()) & 0xFFFF


def actor_motion(model: BodyModel, actor: Actor, difficulty: str, take: int, seconds: float, seed: int,
                 fps: float) -> Motion:
    """The motion actor ``actor.name`` performs in take ``take`` of ``difficulty``, grounded for its body."""
    s = take_seed(seed * 65536 + _actor_code(actor.name), take, difficulty)
    m = generate_motion(difficulty, seconds, s, fps, model)
    with torch.no_grad():
        q = ground_poses(model, actor.rest_vertices.to(model.template), m.poses.to(model.template), m.lift)
    return Motion(q, m.fps, m.labels, m.lift, difficulty, s, f"{actor.name}_{difficulty}_take{take}")


def _clip_digest(cfg: BenchmarkConfig, model: BodyModel, actor: Actor, difficulty: str,
                 poses: torch.Tensor) -> str:
    spec = {"format": CLIP_FORMAT_VERSION, "synth": SYNTH_VERSION, "chunk": _CHUNK, "actor": actor.name,
            "difficulty": difficulty, "take": EVAL_TAKE, "seed": cfg.seed, "seconds": cfg.seconds,
            "fps": cfg.fps, "camera": cfg.camera().to_dict(), "noise": dataclasses.asdict(cfg.noise),
            "wall_y": cfg.wall_y, "model": model.model_checksum}
    h = hashlib.sha256(json.dumps(spec, sort_keys=True).encode())
    h.update(np.ascontiguousarray(poses.detach().cpu().numpy(), dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(actor.rest_vertices.detach().cpu().numpy(), dtype=np.float32).tobytes())
    return h.hexdigest()


def render_clip(model: BodyModel, actor: Actor, poses: torch.Tensor, cfg: BenchmarkConfig, digest: str,
                progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Render poses (T, 31) of ``actor`` with noise: depth_mm (T, H, W) uint16, body (T, H, W) bool."""
    cam = cfg.camera()
    H, W = cam.shape
    T = poses.shape[0]
    depth_mm, body = np.zeros((T, H, W), np.uint16), np.zeros((T, H, W), bool)
    chunks = scene_chunks(model, actor, poses, cam, planes=default_room(cfg.wall_y), chunk=_CHUNK)
    seed0 = int(digest[:12], 16) * 1000  # noise of chunk c: one generator seeded seed0 + c
    for c, (t0, scene) in enumerate(tqdm(chunks, total=-(-T // _CHUNK), desc=f"render {actor.name} {digest[:6]}",
                                         unit="chunk", disable=not progress, leave=False)):
        with torch.no_grad():
            z, lab = cfg.noise.apply_with_labels(scene.depth, scene.labels, cam,
                                                 generator=torch.Generator().manual_seed(seed0 + c))
        depth_mm[t0:t0 + _CHUNK] = np.clip(np.round(z.cpu().numpy() * 1000.0), 0, 65535).astype(np.uint16)
        body[t0:t0 + _CHUNK] = ((lab == LABEL_BODY) & (z > 0)).cpu().numpy()
    return depth_mm, body


def load_clip(path: Path, digest: str | None = None) -> ClipData:
    """Read a cached clip; with ``digest``, refuse a file made from other settings."""
    a = load_npz_checked(path, {"depth_mm": 3, "body": 3, "poses": 2}, what="benchmark clip")
    if int(a.get("format_version", -1)) != CLIP_FORMAT_VERSION:
        raise DataFileError(path, f"clip format {int(a.get('format_version', -1))}, expected {CLIP_FORMAT_VERSION}")
    if digest is not None and str(a.get("digest", "")) != digest:
        raise DataFileError(path, "clip was made from other settings (digest mismatch)")
    return ClipData(a["depth_mm"], a["body"].astype(bool), torch.from_numpy(a["poses"].copy()),
                    tuple(str(s) for s in a["labels"]), path, True)


def get_clip(model: BodyModel, actor: Actor, difficulty: str, cfg: BenchmarkConfig,
             cache_dir: Path | None, progress: bool = True) -> ClipData:
    """Take 2 of (actor, difficulty): from the cache when present, else rendered (and cached)."""
    motion = actor_motion(model, actor, difficulty, EVAL_TAKE, cfg.seconds, cfg.seed, cfg.fps)
    digest = _clip_digest(cfg, model, actor, difficulty, motion.poses)
    cam = cfg.camera()
    name = (f"{actor.name}_{difficulty}_take{EVAL_TAKE}_seed{cfg.seed}_{cam.width}x{cam.height}_"
            f"{cfg.seconds:g}s_{digest[:12]}.npz")
    path = None if cache_dir is None else Path(cache_dir) / name
    if path is not None and path.exists():
        try:
            return load_clip(path, digest)
        except DataFileError as exc:
            log.warning("re-rendering: %s", exc)
    depth_mm, body = render_clip(model, actor, motion.poses, cfg, digest, progress)
    if path is not None:
        save_npz_checked(path, {"format_version": np.array(CLIP_FORMAT_VERSION), "digest": np.array(digest),
                                "depth_mm": depth_mm, "body": body, "poses": motion.poses.cpu().numpy(),
                                "labels": np.array(motion.labels, dtype=str),
                                "camera": np.array(json.dumps(cam.to_dict())),
                                "meta": np.array(json.dumps({"actor": actor.name, "difficulty": difficulty,
                                                             "config": cfg.to_dict()}))})
    return ClipData(depth_mm, body, motion.poses, motion.labels, path, False)


def ground_truth(model: BodyModel, actor: Actor, poses: torch.Tensor, labels: Sequence[str],
                 chunk: int = 256) -> ClipTruth:
    """Joints (T, 51, 3) and joint rotations (T, 51, 3, 3) of the actor posed by poses (T, 31)
    (:func:`torchtrack.synth.motions.posed_joints`, as ``synth.dataset``'s ground truth)."""
    with torch.no_grad():
        joints, rots = posed_joints(model, actor.rest_vertices, poses, chunk)
    return ClipTruth(poses, joints, rots, tuple(labels))


def calibration_depth(model: BodyModel, actor: Actor, camera: PinholeCamera, cfg: BenchmarkConfig) -> torch.Tensor:
    """Noisy depth (2, H, W) metres: the actor in the calibration pose, facing the camera and turned away."""
    q = torch.cat([named_poses.calibration_pose(v) for v in ("front", "back")]).to(model.template)
    with torch.no_grad():
        q = ground_poses(model, actor.rest_vertices.to(model.template), q, torch.zeros(2))
        _, scene = next(scene_chunks(model, actor, q, camera, planes=default_room(cfg.wall_y), chunk=2))
        gen = torch.Generator().manual_seed(_actor_code(actor.name) + 7 * cfg.seed)
        z = cfg.noise.apply(scene.depth, camera, generator=gen)
    return torch.round(z * 1000.0) / 1000.0


# ------------------------------------------------------------------------ evaluation
@dataclass
class ClipResult:
    """One tracker on one clip (metres, seconds).

    surface_per_frame (T,) is NaN on frames that were not evaluated; joint is the full
    :class:`JointError`; tracked_poses (T, 31); fps counts time inside ``step`` only;
    setup_time_s is the factory call plus ``reset`` (e.g. building a pose database).
    """

    tracker: str
    actor: str
    difficulty: str
    num_frames: int
    joint: JointError
    surface_mean: float
    surface_per_frame: torch.Tensor
    tracked_poses: torch.Tensor
    step_time_s: float
    fps: float
    setup_time_s: float
    eval_time_s: float
    lost_frames: int = 0


def _frame_points(clip: ClipData, t: int, camera: PinholeCamera) -> torch.Tensor:
    """World foreground points (N, 3) of frame t (body pixels with a return)."""
    depth = torch.from_numpy(clip.depth_mm[t].astype(np.float32)) / 1000.0
    return camera.backproject_world(depth)[torch.from_numpy(clip.body[t])]


def _tracker_body(tracker, actor: Actor) -> Actor:
    body = getattr(tracker, "actor", None)
    return body if isinstance(body, Actor) else actor


def _true_world(r, t: int, camera: PinholeCamera):
    """Rigid transform (4, 4) float64 from a result's own world frame into the clip's true one,
    through the camera frame: T_world_from_cam (true) @ T_cam_from_world (the tracker's)."""
    T = getattr(r, "T_cam_from_world", None)
    if T is None:
        raise TorchtrackError(f"frame {t}: the tracker reports no T_cam_from_world, so it cannot be "
                              "evaluated with the camera unknown")
    return camera.T_world_from_cam @ torch.as_tensor(T, dtype=torch.float64).cpu()


def _as_result(r, t: int, camera: PinholeCamera | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """pose (31,), joints (51, 3), vertices (P, 3) or None of a result; with ``camera`` (the true
    one, camera unknown to the tracker) joints and vertices are mapped into the true world."""
    pose, joints = getattr(r, "pose", None), getattr(r, "joints", None)
    if pose is None or joints is None:
        raise TorchtrackError(f"frame {t}: tracker result lacks .pose or .joints")
    if camera is not None:
        from ..sensor.camera import transform_points

        M = _true_world(r, t, camera)
        joints = transform_points(M, torch.as_tensor(joints).detach().double().cpu())
        v = getattr(r, "vertices", None)
        verts = None if v is None else transform_points(M, torch.as_tensor(v).detach().double().cpu())
        r = FrameResult(pose, joints, verts)
    pose = torch.as_tensor(pose).detach().reshape(-1).float().cpu()
    joints = torch.as_tensor(joints).detach().float().cpu()
    if pose.shape != (sk.NUM_DOF,) or joints.shape != (sk.NUM_JOINTS, 3):
        raise TorchtrackError(f"frame {t}: tracker returned pose {tuple(pose.shape)}, joints "
                              f"{tuple(joints.shape)}; expected ({sk.NUM_DOF},) and ({sk.NUM_JOINTS}, 3)")
    v = getattr(r, "vertices", None)
    return pose, joints, None if v is None else torch.as_tensor(v).detach().float().cpu()


def evaluate_clip(name: str, factory: TrackerFactory, info: ClipInfo, clip: ClipData,
                  progress: bool = True) -> tuple[ClipResult, dict[int, torch.Tensor]]:
    """Run one tracker over one clip; returns its :class:`ClipResult` and the tracked
    vertices (P, 3) of every surface-evaluated frame (for images)."""
    cfg, model, cam = info.config, info.model, info.camera
    t_start = time.perf_counter()
    tracker = factory(info)
    tracker.reset(info.actor, cfg.tracker_camera())
    unknown = None if cfg.camera_known else cam
    lost = 0
    setup_time = time.perf_counter() - t_start
    T = info.num_frames
    poses, joints = torch.zeros(T, sk.NUM_DOF), torch.zeros(T, sk.NUM_JOINTS, 3)
    surface = torch.full((T,), float("nan"))
    kept: dict[int, torch.Tensor] = {}
    step_time = 0.0
    frames = tqdm(range(T), desc=f"{name} {info.actor_name} {info.difficulty}", unit="frame",
                  disable=not progress, leave=False)
    for t in frames:
        depth = torch.from_numpy(clip.depth_mm[t].astype(np.float32)) / 1000.0
        t0 = time.perf_counter()
        r = tracker.step(depth)
        step_time += time.perf_counter() - t0
        poses[t], joints[t], verts = _as_result(r, t, unknown)
        lost += int(bool(getattr(r, "lost", False)))
        if t % cfg.surface_every:
            continue
        if verts is None:
            rest = _tracker_body(tracker, info.actor).rest_vertices.to(model.template)[None]
            with torch.no_grad():
                verts = model.pose_rest(rest, poses[t][None].to(model.template), normals=False).vertices[0]
            if unknown is not None:  # the pose is in the tracker's own world frame
                from ..sensor.camera import transform_points

                verts = transform_points(_true_world(r, t, unknown), verts.double().cpu()).float()
        kept[t] = verts
        surface[t] = surface_error_frame(_frame_points(clip, t, cam), verts, model.faces, cfg.quantile).quantile
    gt = info.ground_truth
    jerr = joint_tracking_error(joints, gt.joints.float(), gt.rotations.float())
    result = ClipResult(name, info.actor_name, info.difficulty, T, jerr, float(surface.nanmean()), surface, poses,
                        step_time, T / max(step_time, 1e-9), setup_time, time.perf_counter() - t_start, lost)
    return result, kept


def _distance_image(clip: ClipData, t: int, info: ClipInfo, kept: Mapping[str, Mapping[int, torch.Tensor]]) -> dict:
    """Arrays for a Fig. 7-style figure at frame t: depth (H, W) m, body mask, per-tracker
    distance map (H, W) m (NaN off the body) and the tracked vertices (P, 3)."""
    points = _frame_points(clip, t, info.camera)
    mask = clip.body[t]
    maps = {}
    for name, frames in kept.items():
        d = surface_error_frame(points, frames[t], info.model.faces, info.config.quantile).distances
        m = np.full(mask.shape, np.nan, np.float32)
        m[mask] = d.numpy()
        maps[name] = m
    return {"frame": t, "depth": clip.depth_mm[t].astype(np.float32) / 1000.0, "mask": mask, "maps": maps,
            "vertices": {n: f[t] for n, f in kept.items()}}


def _pick_image_frame(results: Sequence[ClipResult]) -> int:
    """The evaluated frame where the trackers' surface errors differ most (or the worst, for one)."""
    curves = torch.stack([r.surface_per_frame for r in results])
    spread = curves.amax(0) - (curves.amin(0) if len(results) > 1 else 0)
    return int(torch.nan_to_num(spread, nan=-1.0).argmax())


def clip_image(clip: ClipData, results: Sequence[ClipResult], info: ClipInfo,
               kept: Mapping[str, Mapping[int, torch.Tensor]]) -> dict:
    """The distance-image arrays of a clip (see :func:`_distance_image`) at the frame where the
    trackers' surface errors differ most: what :func:`run_benchmark` keeps for the first clips."""
    return _distance_image(clip, _pick_image_frame(results), info, kept)


# ------------------------------------------------------------------------ orchestration
@dataclass
class BenchmarkResult:
    """Everything measured: config, per-clip results, timings (seconds), the report folder."""

    config: BenchmarkConfig
    results: list[ClipResult]
    timings: dict[str, float]
    clips: list[dict]
    trackers: tuple[str, ...]
    images: list[dict] = field(default_factory=list)
    out: Path | None = None


@functools.lru_cache(maxsize=2)
def _model(device: str = "cpu") -> BodyModel:
    return BodyModel.load().to(device)


def load_tracker_builder(name: str) -> Callable[..., TrackerFactory]:
    """The builder registered as ``name`` in :data:`TRACKERS` (imported now), with a clear error."""
    if name not in TRACKERS:
        raise TorchtrackError(f"unknown tracker {name!r}; registered: {', '.join(sorted(TRACKERS))}")
    module, _, attr = TRACKERS[name].partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise TorchtrackError(f"tracker {name!r} is registered as {TRACKERS[name]!r}, which cannot be "
                              f"imported: {exc}") from exc


def tracker_factories(names: Sequence[str], quick: bool = False, device: str = "cpu") -> dict[str, TrackerFactory]:
    """Factories of registered trackers by name (each builder called with quick, device)."""
    return {n: load_tracker_builder(n)(quick=quick, device=device) for n in names}


def run_benchmark(trackers: Mapping[str, TrackerFactory], actors: Sequence[str] | None = None,
                  difficulties: Sequence[str] | None = None, seconds: float | None = None, quick: bool = False,
                  cache_dir: str | Path | None = DEFAULT_CACHE, out: str | Path | None = None,
                  config: BenchmarkConfig | None = None, progress: bool = True) -> BenchmarkResult:
    """Render (or load) the clips and evaluate every tracker on each; write the report to ``out``.

    trackers: name -> factory. Defaults: all five actors, D1-D4, 20 s clips at 30 fps,
    640x480 (``quick``: M1, 2 s, 320x240; see :meth:`BenchmarkConfig.quick`). ``config``
    overrides the settings wholesale (then actors/difficulties/seconds still apply when given).
    """
    if not trackers:
        raise TorchtrackError("no trackers to benchmark")
    cfg = config or (BenchmarkConfig.quick() if quick else BenchmarkConfig())
    overrides = {k: tuple(v) if k != "seconds" else float(v) for k, v in
                 (("actors", actors), ("difficulties", difficulties), ("seconds", seconds)) if v is not None}
    cfg = dataclasses.replace(cfg, **overrides)
    model, cam = _model(), cfg.camera()
    background = render_planes(cam, default_room(cfg.wall_y))[0]
    results, clips, images = [], [], []
    timings = {"render_s": 0.0, "load_s": 0.0, "evaluate_s": 0.0}
    t_all = time.perf_counter()
    pairs = [(a, d) for a in cfg.actors for d in cfg.difficulties]
    for i, (a, d) in enumerate(tqdm(pairs, desc="benchmark", unit="clip", disable=not progress)):
        actor = Actor.benchmark(model, a)
        t0 = time.perf_counter()
        clip = get_clip(model, actor, d, cfg, None if cache_dir is None else Path(cache_dir), progress)
        timings["load_s" if clip.cache_hit else "render_s"] += time.perf_counter() - t0
        info = ClipInfo(a, d, EVAL_TAKE, actor, cam, cfg.fps, clip.poses.shape[0],
                        ground_truth(model, actor, clip.poses, clip.labels), background, model, cfg)
        clips.append({"actor": a, "difficulty": d, "frames": info.num_frames, "cache_hit": clip.cache_hit,
                      "file": None if clip.path is None else str(clip.path),
                      "foreground_points_mean": float(clip.body.reshape(info.num_frames, -1).sum(1).mean())})
        t0 = time.perf_counter()
        kept, clip_results = {}, []
        for name, factory in trackers.items():
            r, kept[name] = evaluate_clip(name, factory, info, clip, progress)
            clip_results.append(r)
            log.info("%s %s %s: surface %.1f mm, joints %.1f mm, %.1f fps", name, a, d, 1e3 * r.surface_mean,
                     1e3 * float(r.joint.mean), r.fps)
        results.extend(clip_results)
        if i < cfg.image_clips:
            img = clip_image(clip, clip_results, info, kept)
            images.append({"actor": a, "difficulty": d, **img})
        timings["evaluate_s"] += time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all
    bench = BenchmarkResult(cfg, results, timings, clips, tuple(trackers), images)
    if out is not None:
        from .report import write_report

        bench.out = write_report(bench, out, model.faces)
    return bench

"""The real-motion benchmark track: real mocap of held-out subjects, split by subject.

The paper protocol (:mod:`.benchmark`) tests the tracker on the motion generator it was
built from. This track renders *real* human motion of subjects that never enter a pose
database: CMU subject 131 (``cmu-mocap``: walks and a hop) and CMU subject 7
(``cmu-cc``: slow and brisk walks, CC_Base rig), each retargeted onto every benchmark
actor's own skeleton (:func:`torchtrack.synth.retarget.import_bvh`), a window of
``seconds`` re-centred horizontally so that the subject stays in view, rendered with
Kinect v1 noise in the benchmark room through :func:`torchtrack.synth.dataset.render_clip`,
seen from one of :data:`.benchmark.CAMERA_VIEWS`. The database of every tracker is the
default database of :meth:`torchtrack.track.database.PoseDatabase.build` with the test
subjects excluded (:data:`TEST_SUBJECTS`).

Metrics per clip and tracker: joint error (20 joints, offset-normalised and plain),
surface error (97 % quantile, every ``surface_every``-th frame), frames reported lost,
per-joint errors. With ``camera_known=False`` trackers get intrinsics only and their
outputs are compared through the ``T_cam_from_world`` they report.

Data: ``../shared/data`` (or ``data_root``); a missing folder gives a clear error.
"""

from __future__ import annotations

import logging
import time
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..body import Actor, BodyModel
from ..errors import TorchtrackError
from ..sensor.camera import PinholeCamera, transform_points
from ..sensor.noise import KinectV1Noise
from ..sensor.scene import default_room
from .joint_error import joint_tracking_error
from .surface_error import surface_error_frame

log = logging.getLogger(__name__)

__all__ = ["TEST_SUBJECTS", "RealMotionConfig", "RealClip", "real_motion_clips", "run_real_motion",
           "summary_tables", "failure_table"]

#: CMU subjects held out of every database: their motion is only ever a test clip.
TEST_SUBJECTS = (131, 7)


@dataclass(frozen=True)
class RealMotionConfig:
    """Settings of the real-motion track (metres, seconds)."""

    actors: tuple[str, ...] = ("M1", "M2", "M3", "F1", "F2")
    seconds: float = 4.0
    #: where each window starts in its trial (seconds; trials start standing still)
    start: float = 1.0
    fps: float = 30.0
    preset: str = "kinect_v1_320"
    view: str = "level"
    camera_known: bool = True
    db_size: int = 20_000
    surface_every: int = 5
    max_trials: int | None = None
    #: only these trials (file stems, e.g. "006_10"), None: every trial of ``subjects``
    trials: tuple[str, ...] | None = None
    #: largest distance (metres) of a window's root from its mean before the drift is removed
    max_extent: float = 0.9
    data_root: Path | None = None
    seed: int = 0
    trackers: tuple[str, ...] = ("personalised", "baseline")
    #: the CMU subjects whose trials are the clips (default: the test subjects); a training
    #: subject here (a validation run) is left out of the databases as well
    subjects: tuple[int, ...] = (131, 7)
    #: databases with the shipped mocap pose set (test subjects excluded); False for an A/B
    mocap: bool = True
    #: the trackers' free-space weight (:class:`torchtrack.track.fusion.FusionConfig`); None: default
    free_space_weight: float | None = None
    #: the weight of the local optimisation's free-space term (:mod:`torchtrack.track.free_space`); None: default
    local_free_space_weight: float | None = None
    #: the trackers' per-limb hypotheses (:class:`torchtrack.track.fusion.FusionConfig`); None: default
    limb_candidates: int | None = None
    #: the trackers' depth-reflected twins (:mod:`torchtrack.track.continuity`): a subset of
    #: ("init", "local") switching ``TrackerConfig.reflect_init`` / ``reflect_local`` on; None: default
    reflect: tuple[str, ...] | None = None
    #: ``TrackerConfig.reflect_min_turn`` and ``flip_margin`` (radians, metres); None: default
    reflect_min_turn: float | None = None
    flip_margin: float | None = None
    #: further ``TrackerConfig`` fields, "field=value" (:func:`torchtrack.track.tracker_records.with_overrides`)
    tracker_overrides: tuple[str, ...] = ()
    #: every clip is tracked once per tracker seed (``TrackerConfig.seed``: the random pair and
    #: cloud samples); the tables average over them and give the spread of the seeds' means.
    #: None: once, with the seed of the tracker config (after ``tracker_overrides``)
    tracker_seeds: tuple[int, ...] | None = None


@dataclass(frozen=True)
class RealClip:
    """One test clip: trial name, subject, actor; poses (T, 31) on the actor; joints (T, 51, 3),
    rotations (T, 51, 3, 3) ground truth; depth (T, H, W) metres; body (T, H, W) bool; treadmill:
    whether the window's drift was removed (see :func:`_window`)."""

    trial: str
    subject: str
    actor: str
    poses: torch.Tensor
    joints: torch.Tensor
    rotations: torch.Tensor
    depth: torch.Tensor
    body: torch.Tensor
    treadmill: bool = False


def _data_root(cfg: RealMotionConfig) -> Path:
    root = cfg.data_root or Path(__file__).resolve().parents[2].parent / "shared" / "data"
    if not root.is_dir():
        raise TorchtrackError(f"{root}: the real-motion benchmark needs the CMU BVH files (cmu-mocap/, cmu-cc/) "
                              "there; pass data_root / --data")
    return root


def test_trial_files(cfg: RealMotionConfig) -> list[Path]:
    """The BVH files of the clip subjects (``cfg.subjects``), sorted: ``cmu-mocap/<s>_*.bvh`` and
    ``cmu-cc/<sss>_*.bvh``."""
    root = _data_root(cfg)
    patterns = [(folder, f"{s}_*.bvh" if folder == "cmu-mocap" else f"{s:03d}_*.bvh")
                for s in cfg.subjects for folder in ("cmu-mocap", "cmu-cc")]
    files = [p for folder, pattern in patterns for p in sorted((root / folder).glob(pattern))]
    if cfg.trials is not None:
        files = [p for p in files if p.stem in set(cfg.trials)]
    if not files:
        raise TorchtrackError(f"{root}: no trials of subjects {list(cfg.subjects)} found")
    return files[: cfg.max_trials] if cfg.max_trials else files


def _window(poses: torch.Tensor, cfg: RealMotionConfig) -> tuple[torch.Tensor, bool]:
    """``seconds`` of poses (T, 31), and whether the walk was put on a treadmill.

    The window is the one (after ``start``) whose horizontal root path is most compact, moved so
    that its mean root position is at the benchmark spot. The camera sees about 2.5 m across
    at 2.6 m, so a window whose root still strays more than ``max_extent`` from its mean
    loses its linear drift (the walk on a treadmill: the feet slide, the poses stay real)."""
    n = int(round(cfg.seconds * cfg.fps))
    a0 = min(int(round(cfg.start * cfg.fps)), max(0, poses.shape[0] - n))
    xy = poses[:, :2]
    starts = range(a0, max(a0, poses.shape[0] - n) + 1, max(1, int(cfg.fps // 2)))
    spread = [float((xy[a:a + n] - xy[a:a + n].mean(0)).norm(dim=1).max()) for a in starts]
    a = list(starts)[int(np.argmin(spread))]
    q = poses[a:a + n].clone()
    q[:, :2] -= q[:, :2].mean(0)
    if float(q[:, :2].norm(dim=1).max()) <= cfg.max_extent:
        return q, False
    t = torch.linspace(-1.0, 1.0, q.shape[0], dtype=q.dtype)[:, None]
    slope = (t * q[:, :2]).sum(0) / (t * t).sum()
    q[:, :2] -= t * slope
    return q, True


def real_motion_clips(model: BodyModel, cfg: RealMotionConfig, camera: PinholeCamera):
    """Yield :class:`RealClip` for every test trial and actor."""
    from ..synth.dataset import posed_joints, render_clip
    from ..synth.retarget import import_bvh

    for path in test_trial_files(cfg):
        subject = str(int(path.stem.split("_")[0]))
        for a in cfg.actors:
            actor = Actor.benchmark(model, a)
            imp = import_bvh(path, model, actor.rest_vertices, fps=cfg.fps)
            q, treadmill = _window(imp.motion.poses.to(model.template), cfg)
            with torch.no_grad():
                joints, rots = posed_joints(model, actor.rest_vertices, q)
            seed = cfg.seed * 1000 + (zlib.crc32(f"{path.stem}/{a}".encode()) & 0xFFF)
            render = render_clip(model, actor, q, camera, noise=KinectV1Noise(), planes=default_room(), seed=seed)
            yield RealClip(path.stem, subject, a, q, joints, rots, render.depth, render.body_mask, treadmill)


def _databases(model: BodyModel, cfg: RealMotionConfig):
    """The default database for each actor and for the mean body (the baseline), test subjects out."""
    from ..track.database import PoseDatabase, PoseSet

    t0 = time.perf_counter()
    first = PoseDatabase.build(model, Actor.benchmark(model, cfg.actors[0]), size=cfg.db_size, seed=cfg.seed,
                               progress=False, mocap=cfg.mocap,
                               exclude_subjects=tuple(sorted({*TEST_SUBJECTS, *cfg.subjects})))
    pose_set = PoseSet(first.poses, first.lift, first.source)
    dbs = {cfg.actors[0]: first}
    for a in cfg.actors[1:]:
        dbs[a] = PoseDatabase.from_poses(model, Actor.benchmark(model, a), pose_set, progress=False)
    dbs["mean"] = PoseDatabase.from_poses(model, Actor.mean(model), pose_set, progress=False)
    return dbs, time.perf_counter() - t0


def _track(kind: str, model, clip: RealClip, db, camera: PinholeCamera, cfg: RealMotionConfig,
           seed: int | None = None) -> tuple[dict, torch.Tensor]:
    """One tracker over one clip: (row of joint/surface errors (mm), lost frames, fps; the tracked
    joints (T, 51, 3) in the true world)."""
    from ..track.tracker import TrackerConfig, create_tracker
    from ..track.tracker_records import with_overrides

    actor = Actor.benchmark(model, clip.actor)
    given = camera if cfg.camera_known else camera.with_extrinsics(np.eye(4))
    tc = TrackerConfig()
    if cfg.free_space_weight is not None:
        tc = replace(tc, fusion=replace(tc.fusion, free_space_weight=cfg.free_space_weight))
    if cfg.local_free_space_weight is not None:
        tc = replace(tc, local=replace(tc.local, free_space=replace(tc.local.free_space,
                                                                    weight=cfg.local_free_space_weight)))
    if cfg.limb_candidates is not None:
        tc = replace(tc, fusion=replace(tc.fusion, limb_candidates=cfg.limb_candidates))
    if cfg.reflect is not None:
        tc = replace(tc, reflect_init="init" in cfg.reflect, reflect_local="local" in cfg.reflect)
    if cfg.reflect_min_turn is not None:
        tc = replace(tc, reflect_min_turn=cfg.reflect_min_turn)
    if cfg.flip_margin is not None:
        tc = replace(tc, flip_margin=cfg.flip_margin)
    tc = with_overrides(tc, cfg.tracker_overrides)
    if seed is not None:
        tc = replace(tc, seed=seed)
    tracker = create_tracker(kind, model, actor, db, given, tc)
    T = clip.depth.shape[0]
    joints = torch.zeros(T, 51, 3)
    surface, lost, step = [], 0, 0.0
    for t in range(T):
        t0 = time.perf_counter()
        r = tracker.step(clip.depth[t])
        step += time.perf_counter() - t0
        M = camera.T_world_from_cam @ r.T_cam_from_world.double()  # the tracker's world -> the true one
        joints[t] = transform_points(M, r.joints.double()).float()
        lost += int(r.lost)
        if t % cfg.surface_every == 0:
            verts = r.vertices if r.vertices is not None else model.pose_rest(
                tracker.actor.rest_vertices[None], r.pose[None], normals=False).vertices[0]
            pts = camera.backproject_world(clip.depth[t])[clip.body[t] & (clip.depth[t] > 0)]
            surface.append(float(surface_error_frame(pts.float(), transform_points(M, verts.double()).float(),
                                                     model.faces).quantile))
    err = joint_tracking_error(joints, clip.joints.float(), clip.rotations.float())
    return {"joint_mm": 1e3 * float(err.mean), "joint_plain_mm": 1e3 * float(err.mean_plain),
            "surface_p97_mm": 1e3 * float(np.mean(surface)), "lost_frames": lost, "frames": T, "fps": T / step,
            "per_joint_mm": dict(zip(err.joint_names, (1e3 * err.per_joint).tolist())),
            "per_frame_joint_mm": (1e3 * err.per_frame).tolist()}, joints


@dataclass
class RealMotionResult:
    """Rows (one per clip and tracker), the per-frame conditions of every clip ("trial/actor" ->
    {condition: [bool] * T}, see :mod:`.failure_modes`), the pictures written, the database
    build time and the total run time (s)."""

    config: RealMotionConfig
    rows: list[dict] = field(default_factory=list)
    conditions: dict[str, dict[str, list[bool]]] = field(default_factory=dict)
    pictures: list[str] = field(default_factory=list)
    db_build_s: float = 0.0
    total_s: float = 0.0


def _worst_frame_picture(folder: Path, clip: RealClip, camera: PinholeCamera, tracked: dict[str, torch.Tensor],
                         rows: list[dict]) -> Path:
    """A picture of the frame where the first tracker's joint error is largest: the depth with the
    true and every tracker's skeleton, top and side views (:func:`.plots.plot_skeleton_frame`)."""
    from .plots import plot_skeleton_frame

    errors = np.asarray(rows[0]["per_frame_joint_mm"])
    t = int(np.argmax(errors))
    skeletons = {"truth": clip.joints[t], **{k: j[t] for k, j in tracked.items()}}
    label = ", ".join(f"{r['tracker']} {r['per_frame_joint_mm'][t]:.0f} mm" for r in rows)
    return plot_skeleton_frame(folder / f"{clip.trial}_{clip.actor}_f{t:03d}.png", clip.depth[t], camera, skeletons,
                               title=f"{clip.trial} on {clip.actor}, frame {t} (worst of {rows[0]['tracker']}): {label}")


def run_real_motion(cfg: RealMotionConfig = RealMotionConfig(), model: BodyModel | None = None,
                    progress: bool = True, pictures: str | Path | None = None) -> RealMotionResult:
    """Track every held-out clip with every tracker (see the module docstring); with ``pictures``
    a folder gets one picture per clip of its worst frame."""
    from tqdm.auto import tqdm

    from ..track.tracker import TrackerConfig
    from ..track.tracker_records import with_overrides
    from .failure_modes import frame_conditions

    from .benchmark import BenchmarkConfig

    t_all = time.perf_counter()
    model = model or BodyModel.load()
    camera = BenchmarkConfig(preset=cfg.preset, view=cfg.view).camera()
    dbs, build_s = _databases(model, cfg)
    out = RealMotionResult(cfg, db_build_s=build_s)
    seeds = cfg.tracker_seeds or (None,)
    default_seed = with_overrides(TrackerConfig(), cfg.tracker_overrides).seed
    clips = list(real_motion_clips(model, cfg, camera))
    for clip in tqdm(clips, desc="real motion", unit="clip", disable=not progress):
        tracked, mine = {}, []
        for kind in cfg.trackers:
            db = dbs["mean"] if kind == "baseline" else dbs[clip.actor]
            for i, seed in enumerate(seeds):
                errors, joints = _track(kind, model, clip, db, camera, cfg, seed)
                row = {"trial": clip.trial, "subject": clip.subject, "actor": clip.actor, "tracker": kind,
                       "tracker_seed": default_seed if seed is None else seed, "treadmill": clip.treadmill,
                       "min_body_pixels": int(clip.body.flatten(1).sum(1).min()), **errors}
                out.rows.append(row)
                if i == 0:
                    tracked[kind] = joints
                    mine.append(row)
                log.info("%s %s %s seed %s: joints %.1f mm, surface p97 %.1f mm, lost %d", kind, clip.trial,
                         clip.actor, seed, row["joint_mm"], row["surface_p97_mm"], row["lost_frames"])
        conds = frame_conditions(clip.joints, camera, cfg.fps)
        out.conditions[f"{clip.trial}/{clip.actor}"] = {k: v.tolist() for k, v in conds.items()}
        if pictures is not None:
            out.pictures.append(str(_worst_frame_picture(Path(pictures), clip, camera, tracked, mine)))
    out.total_s = time.perf_counter() - t_all
    return out


def summary_tables(result: RealMotionResult) -> tuple[list[dict], list[dict]]:
    """(per-clip rows: trial, then per tracker joint / surface / lost, mean over actors (and
    tracker seeds; lost frames per seed), and with several seeds the standard deviation of the
    seeds' mean joint errors; per-joint rows: joint, then per tracker the mean error over every
    clip), millimetres."""
    rows, trackers = result.rows, result.config.trackers
    seeds = sorted({r.get("tracker_seed", 0) for r in rows})
    trials = sorted({r["trial"] for r in rows})
    clips = []
    for trial in [*trials, "mean"]:
        sel = rows if trial == "mean" else [r for r in rows if r["trial"] == trial]
        row = {"trial": trial}
        for k in trackers:
            mine = [r for r in sel if r["tracker"] == k]
            row[f"{k}_joint_mm"] = round(float(np.mean([r["joint_mm"] for r in mine])), 1)
            row[f"{k}_plain_mm"] = round(float(np.mean([r["joint_plain_mm"] for r in mine])), 1)
            row[f"{k}_surface_mm"] = round(float(np.mean([r["surface_p97_mm"] for r in mine])), 1)
            row[f"{k}_lost"] = round(sum(r["lost_frames"] for r in mine) / len(seeds), 1)
            if len(seeds) > 1:
                per_seed = [np.mean([r["joint_mm"] for r in mine if r.get("tracker_seed", 0) == s]) for s in seeds]
                row[f"{k}_seed_sd_mm"] = round(float(np.std(per_seed, ddof=1)), 1)
        clips.append(row)
    names = list(rows[0]["per_joint_mm"]) if rows else []
    joints = [{"joint": j, **{f"{k}_mm": round(float(np.mean([r["per_joint_mm"][j] for r in rows
                                                              if r["tracker"] == k])), 1) for k in trackers}}
              for j in names]
    return clips, joints


def failure_table(result: RealMotionResult) -> list[dict]:
    """Per condition of :mod:`.failure_modes` (and "all"): frames, share, and per tracker the mean
    per-frame joint error (mm, offset-normalised) on those frames and on the others, over every clip."""
    from .failure_modes import error_breakdown

    trackers = result.config.trackers
    keys = [k for k in result.conditions]
    if not keys:
        return []
    first = [r for r in result.rows if r["tracker"] == trackers[0]]
    order = [(f"{r['trial']}/{r['actor']}", r.get("tracker_seed", 0)) for r in first]
    conds = {c: torch.tensor([f for k, _ in order for f in result.conditions[k][c]])
             for c in result.conditions[keys[0]]}
    per_frame = {}
    for kind in trackers:
        by_run = {(f"{r['trial']}/{r['actor']}", r.get("tracker_seed", 0)): r["per_frame_joint_mm"]
                  for r in result.rows if r["tracker"] == kind}
        per_frame[kind] = 1e-3 * torch.tensor([e for key in order for e in by_run[key]], dtype=torch.float64)
    return error_breakdown(per_frame, conds)

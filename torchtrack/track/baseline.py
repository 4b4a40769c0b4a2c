"""The un-personalised baseline (Baak et al. 2011, as described in Helten et al. 2013, Sect. IV).

Baak's tracker uses one body for everybody: here the model's mean body
(:meth:`Actor.mean`) poses the database and drives the local optimisation, and the
depth point cloud is *scaled along fixed axes* to that body, "a crude heuristic":

* vertical (world +Z, about the floor z = 0): the ratio of the top of the cloud above
  the floor to the height of the mean body (its visible top above its soles);
* horizontal (both floor axes alike): the ratio of the cloud's width to the mean body's
  visible width along the camera's horizontal image axis;

both measured once, at the first frame with a person, after an unscaled fit of the
mean body to that frame (so the comparison is between the same pose), using the
1st-99th (width) and 99.5th (top) percentiles. The first frame is then tracked again
in the scaled space. Results are mapped back (un-scaled) into the world for
evaluation: joints and vertices by the inverse scaling, the pose's translation so that
the pelvis lands on its un-scaled position (angles are unchanged).

The database passed in must be built for ``Actor.mean(model)``; the actor given to the
tracker is ignored for modelling (the baseline does not know the person's shape).
Everything else is the personalised tracker's machinery, the database's depth-descriptor
re-ranking included (not part of Baak et al.), so that a comparison isolates the body.

The module also holds the benchmark runner's factories for every tracker kind
(:func:`tracker_builder` and the registry builders ``personalised_builder``,
``fitted_builder``, ``baseline_builder``, ``local_only_builder``, ``db_only_builder``).
"""

from __future__ import annotations

import logging

import torch

from ..body import Actor
from . import local_opt as lo
from .tracker import BatchTracker, Tracker, TrackerConfig, TrackResult

log = logging.getLogger(__name__)

__all__ = ["BENCHMARK_DB_SIZE", "QUICK_DB_SIZE", "SCALE_RANGE", "BaselineBatchTracker", "BaselineTracker", "baseline_builder",
           "clip_database", "db_only_builder", "local_only_builder", "personalised_builder", "scale_between",
           "tracker_builder"]

#: Scale factors outside this range are clamped (a person is not 30 % taller than the mean body).
SCALE_RANGE = (0.75, 1.35)


def _width_axis(camera) -> torch.Tensor:
    """The camera's horizontal image axis projected on the floor (3,), unit."""
    x = camera.T_cam_from_world[0, :3].clone().float()
    x[2] = 0.0
    return x / x.norm().clamp_min(1e-9)


def _width(points: torch.Tensor, axis: torch.Tensor) -> float:
    """Robust width (1st-99th percentile) of points (N, 3) along ``axis`` (3,)."""
    w = points @ axis.to(points)
    return float(torch.quantile(w, 0.99) - torch.quantile(w, 0.01))


def scale_between(cloud: torch.Tensor, visible: torch.Tensor, body: torch.Tensor, camera) -> torch.Tensor:
    """Model-space scale (3,) that maps the cloud (N, 3) onto the fitted mean body: (s_h, s_h, s_z),
    clamped to :data:`SCALE_RANGE`.

    Vertical: the cloud's top above the floor (z = 0, 99.5th percentile) against the body's
    height (top of its visible vertices (V, 3) above its lowest vertex of all (P, 3)), so a
    fit that floats the smaller body up to the cloud's head does not hide the difference.
    Horizontal: widths along the camera's horizontal axis, visible vertices against the cloud.
    """
    axis = _width_axis(camera)
    top_c = float(torch.quantile(cloud[:, 2], 0.995))
    top_b = float(torch.quantile(visible[:, 2], 0.995)) - float(body[:, 2].min())
    s_z = top_b / max(top_c, 1e-6)
    s_h = _width(visible, axis) / max(_width(cloud, axis), 1e-6)
    out = torch.tensor([s_h, s_h, s_z], dtype=cloud.dtype)
    return out.clamp(*SCALE_RANGE)


class BaselineBatchTracker(BatchTracker):
    """Baak-style tracker of B streams: mean body, cloud scaled to it (see the module docstring).

    Same constructor and interface as :class:`BatchTracker`; ``databases`` are built for
    ``Actor.mean(model)``.
    """

    def _model_actor(self, actor: Actor) -> Actor:
        return Actor.mean(self.model)

    def _new_stream(self, actor, database, camera):
        s = super()._new_stream(actor, database, camera)
        s.calibrated = False
        return s

    def _camera_changed(self, s) -> None:
        """A new world frame: the cloud-to-body scaling is measured again."""
        s.space, s.calibrated = lo.SpaceMap.identity(s.space.scale.dtype), False

    def scales(self) -> list[torch.Tensor]:
        """Current model-space scale (3,) of every stream."""
        return [s.space.scale.clone() for s in self.streams]

    def _step(self, depths, only=None):
        results = super()._step(depths, only)
        need = [b for b, r in enumerate(results) if r is not None and not self.streams[b].calibrated and not r.lost]
        for b in need:
            self._calibrate(b, results[b])
        if need:
            redo = super()._step(depths, need)
            for b in need:
                results[b] = redo[b]
        return results

    def _calibrate(self, b: int, result: TrackResult) -> None:
        s = self.streams[b]
        ob = s.observation
        with torch.no_grad():
            out = self.model.pose_rest(s.rest_vertices[None], s.pose[None])
        vis = lo.visible_mask(out.vertices[0], out.normals[0], ob, self.config.local.occlusion_tol)
        cloud = ob.space.to_world(ob.points)
        scale = scale_between(cloud, out.vertices[0][vis], out.vertices[0], s.camera)
        origin = torch.tensor([float(ob.centroid[0]), float(ob.centroid[1]), 0.0], dtype=cloud.dtype)
        s.space = lo.SpaceMap(origin, scale)
        s.calibrated = True
        s.pose, s.before, s.held, s.bad = None, None, None, 0
        s.frame -= 1
        s.filter.reset()
        log.info("baseline stream %d: cloud scale horizontal %.3f, vertical %.3f", b, float(scale[0]), float(scale[2]))


class BaselineTracker(Tracker):
    """Single-stream Baak-style baseline: ``BaselineTracker(model, actor, database_of_mean_body, camera)``."""

    batch_class = BaselineBatchTracker

    @property
    def scale(self) -> torch.Tensor:
        """The model-space scale (3,) in use (ones before calibration)."""
        return self.batch.scales()[0]


# ----------------------------------------------------------- benchmark factories
#: Pose-database sizes used by the benchmark factories (paper: 50,000 poses).
BENCHMARK_DB_SIZE, QUICK_DB_SIZE = 50_000, 2_000
_POSE_SETS: dict = {}
_DATABASES: dict = {}


def _clip_pose_set(clip, size: int, seed: int):
    """Thinned pose set (cached per actor) from the clip's take-1 motions of every difficulty, their
    mirror images and the sampler (:func:`~.database.candidate_poses`)."""
    from .database import PoseSet, candidate_poses

    key = (clip.actor_name, size, seed, clip.config.seconds, clip.model.model_checksum)
    if key not in _POSE_SETS:
        motions = list(clip.database_motions().values())
        lib = PoseSet(torch.cat([m.poses for m in motions]).float(), torch.cat([m.lift for m in motions]).float(),
                      torch.zeros(sum(m.num_frames for m in motions), dtype=torch.int8))
        if len(_POSE_SETS) > 8:
            _POSE_SETS.clear()
        _POSE_SETS[key] = candidate_poses(clip.model, size, seed, "view", lib, progress=False)
    return _POSE_SETS[key]


def clip_database(clip, actor: Actor, size: int, seed: int = 0, device: str = "cpu"):
    """The pose database of ``actor`` (the clip's body, or the mean body for the baseline) from the
    clip's take-1 motions, cached per (clip actor, body, size)."""
    from .database import PoseDatabase, rest_checksum

    key = (clip.actor_name, actor.name, rest_checksum(actor.rest_vertices), size, seed, str(device))
    if key not in _DATABASES:
        if len(_DATABASES) > 8:
            _DATABASES.clear()
        _DATABASES[key] = PoseDatabase.from_poses(clip.model, actor, _clip_pose_set(clip, size, seed),
                                                  device=device, progress=False)
    return _DATABASES[key]


def tracker_builder(kind: str, quick: bool = False, device: str = "cpu", config: TrackerConfig | None = None,
                    db_size: int | None = None):
    """A benchmark factory ``make(clip) -> tracker`` for tracker kind ``kind`` (see
    :func:`~.tracker.create_tracker`). The personalised kinds use the clip's actor (its
    ground-truth body) and a database built for it from the clip's take-1 motions; the
    baseline uses the mean body and a mean-body database of the same poses."""
    from .tracker import create_tracker

    size = db_size or (QUICK_DB_SIZE if quick else BENCHMARK_DB_SIZE)

    def make(clip):
        body = Actor.mean(clip.model) if kind == "baseline" else clip.actor
        db = None if kind == "local_only" else clip_database(clip, body, size, clip.config.seed, device)
        return create_tracker(kind, clip.model, clip.actor, db, clip.camera, config)

    return make


_FITTED: dict = {}


def fitted_actor(clip) -> Actor:
    """The clip actor's body as :func:`~torchtrack.fit.fit_shape` estimates it from the clip's
    calibration pair (front and back, noisy), cached per actor: the end-to-end personalised setting."""
    from ..fit import fit_shape

    from ..sensor.camera_pose import cameras_with_pose

    cfg = clip.config
    key = (clip.actor_name, cfg.seed, cfg.preset, cfg.view, cfg.camera_known, clip.model.model_checksum)
    if key not in _FITTED:
        depth = clip.calibration_depth()
        cams, _ = cameras_with_pose(list(depth), [cfg.tracker_camera()] * len(depth))
        fit = fit_shape(list(depth), cams, views=["front", "back"], model=clip.model)
        _FITTED[key] = fit.actor(clip.model, f"{clip.actor_name}-fit")
        log.info("fitted %s: %.1f s", clip.actor_name, fit.fit_time_s)
    return _FITTED[key]


class OwnBodyTracker:
    """Benchmark adapter for a tracker that keeps its own body: ``reset`` passes the camera
    on and ignores the ground-truth actor; ``actor`` is the body the benchmark poses."""

    def __init__(self, tracker, actor: Actor):
        self._tracker, self.actor = tracker, actor

    def reset(self, actor: Actor | None = None, camera=None) -> None:
        self._tracker.reset(camera=camera)

    def step(self, depth):
        return self._tracker.step(depth)


def fitted_builder(quick: bool = False, device: str = "cpu", config: TrackerConfig | None = None,
                   db_size: int | None = None):
    """Registry builder: the personalised tracker with the shape estimated from the clip's
    calibration pair (:func:`fitted_actor`) and a database rebuilt for that body; it never
    sees the ground-truth body."""
    from .tracker import create_tracker

    size = db_size or (QUICK_DB_SIZE if quick else BENCHMARK_DB_SIZE)

    def make(clip):
        body = fitted_actor(clip)
        db = clip_database(clip, body, size, clip.config.seed, device)
        return OwnBodyTracker(create_tracker("personalised", clip.model, body, db, clip.camera, config), body)

    return make


def personalised_builder(quick: bool = False, device: str = "cpu"):
    """Registry builder (keywords quick, device): the personalised tracker."""
    return tracker_builder("personalised", quick, device)


def baseline_builder(quick: bool = False, device: str = "cpu"):
    """Registry builder: the Baak-style mean-body baseline."""
    return tracker_builder("baseline", quick, device)


def local_only_builder(quick: bool = False, device: str = "cpu"):
    """Registry builder: ablation (c), local optimisation alone."""
    return tracker_builder("local_only", quick, device)


def db_only_builder(quick: bool = False, device: str = "cpu"):
    """Registry builder: ablation (d), database lookup alone."""
    return tracker_builder("db_only", quick, device)

"""Trackers by name: :func:`create_tracker` and the benchmark runner's factories for every
tracker kind (:func:`tracker_builder` and the registry builders ``personalised_builder``,
``fitted_builder``, ``baseline_builder``, ``local_only_builder``, ``db_only_builder``, named in
:data:`torchtrack.evaluate.benchmark.TRACKERS`).

The builders sit above both the tracker (:mod:`.tracker_core`) and the baseline
(:mod:`.baseline`), so neither imports the other's module to make the other kind.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import torch

from ..body import Actor
from ..errors import TorchtrackError
from ..sensor.camera import PinholeCamera
from ..sensor.camera_pose import cameras_with_pose
from .baseline import BaselineTracker
from .database import PoseDatabase, PoseSet, candidate_poses, rest_checksum
from .tracker_core import Tracker
from .tracker_records import TrackerConfig

log = logging.getLogger(__name__)

__all__ = ["BENCHMARK_DB_SIZE", "QUICK_DB_SIZE", "TRACKER_KINDS", "OwnBodyTracker", "baseline_builder",
           "clip_database", "create_tracker", "db_only_builder", "fitted_actor", "fitted_builder",
           "local_only_builder", "personalised_builder", "tracker_builder"]

TRACKER_KINDS = ("personalised", "baseline", "local_only", "db_only")


def create_tracker(kind: str, model, actor: Actor, database, camera: PinholeCamera,
                   config: TrackerConfig | None = None, **overrides):
    """A tracker by name: "personalised" (full), "baseline" (Baak-style mean body, database of the
    mean body), "local_only" (ablation c), "db_only" (ablation d). ``overrides`` replace config fields."""
    cfg = config or TrackerConfig()
    if kind == "baseline":
        return BaselineTracker(model, actor, database, camera, replace(cfg, **overrides))
    modes = {"personalised": "full", "local_only": "local", "db_only": "database"}
    if kind not in modes:
        raise TorchtrackError(f"tracker kind must be one of {TRACKER_KINDS}, got {kind!r}")
    return Tracker(model, actor, database, camera, replace(cfg, mode=modes[kind], **overrides))


#: Pose-database sizes used by the benchmark factories (paper: 50,000 poses).
BENCHMARK_DB_SIZE, QUICK_DB_SIZE = 50_000, 2_000
_POSE_SETS: dict = {}
_DATABASES: dict = {}


def _clip_pose_set(clip, size: int, seed: int):
    """Thinned pose set (cached per actor) from the clip's take-1 motions of every difficulty, their
    mirror images and the sampler (:func:`~.database.candidate_poses`)."""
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
    :func:`create_tracker`). The personalised kinds use the clip's actor (its
    ground-truth body) and a database built for it from the clip's take-1 motions; the
    baseline uses the mean body and a mean-body database of the same poses."""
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

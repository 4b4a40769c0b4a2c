"""Typed records of the tracker: its settings (:class:`TrackerConfig`), the per-stage
timings of a step (:class:`StageTimings`, measured by a :class:`StageClock`), what the
stages hand on (:class:`LocalResult`, :class:`Candidate`, :class:`Selection`), one
stream's result (:class:`TrackResult`) and its state between frames (:class:`StreamState`).
The stages are described in :mod:`.tracker_core`."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from ..body import Actor
from ..errors import TorchtrackError
from ..sensor.camera import PinholeCamera
from ..sensor.camera_pose import CameraPose
from ..sensor.segment import SegmentConfig
from . import fusion as fu
from . import local_opt as lo
from .smoothing import OneEuroConfig, OneEuroFilter

__all__ = ["MODES", "STAGES", "Candidate", "LocalResult", "Selection", "StageClock", "StageTimings", "StreamState",
           "TrackResult", "TrackerConfig", "with_overrides"]

MODES = ("full", "local", "database")
STAGES = ("segment", "features", "lookup", "local", "fusion", "refine", "output")


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (metres, seconds). The stages are described in :mod:`.tracker`."""

    #: "full"; ablations "local" (local optimisation alone, from a standing pose) and "database"
    #: (database lookup and scoring alone)
    mode: str = "full"
    #: database poses kept per stream and lookup
    k: int = 8
    #: tracking vertices (farthest-point order on the template) the local optimisation poses
    num_tracking_vertices: int = 600
    #: Gauss-Newton iterations: of the local optimisation per frame; then of the refinement for
    #: the local result, for database poses, and when (re-)initialising
    local_iterations: int = 2
    refine_iterations: int = 1
    database_iterations: int = 3
    init_iterations: int = 6
    #: headings (radians) of the extra standing poses tried on (re-)initialisation, besides facing
    #: the camera
    init_yaws: tuple[float, ...] = (1.5708, -1.5708, 3.1416)
    #: on (re-)initialisation the database is also queried as if seen from these headings further
    #: round (radians; k poses more for all of them together; (): off)
    init_lookup_yaws: tuple[float, ...] = (1.5708, -1.5708)
    #: the constant-velocity prediction adds this fraction of the last frame's motion
    prediction_gain: float = 0.5
    #: depth is decimated to at most this width (pixels) before segmenting (None: full size)
    process_width: int | None = 320
    #: at most this many cloud points (an even spread) go into the k-d tree
    max_cloud_points: int = 2500
    #: geodesic extrema: at most this many pixels in the graph; edges longer than this (metres) cut
    geodesic_max_pixels: int = 1200
    geodesic_max_edge: float = 0.06
    #: ambiguous left/right sides are queried with swapped labels too
    side_swaps: bool = True
    #: front/back ambiguity (:mod:`.continuity`): on (re-)initialisation every hypothesis also
    #: competes as its depth-reflected twin (same silhouette, facing mirrored) and the best of the
    #: other facing is refined too; with ``reflect_local`` the twin of the local result is refined
    #: as a further candidate on every lookup frame (off: worse on the validation clips)
    reflect_init: bool = True
    reflect_local: bool = False
    #: while tracking, the database poses of a lookup compete as their twins too (a database pose
    #: of the wrong facing explains the silhouette as well as its twin; with ``flip_margin`` the
    #: twin that keeps the tracked facing is preferred)
    reflect_lookup: bool = True
    #: only twins facing more than this (radians) away from their originals are tried (a body seen
    #: side-on has a same-facing twin with near and far limbs swapped; 0: every twin)
    reflect_min_turn: float = 1.5708
    #: a hypothesis facing more than 90 degrees away from the tracked pose must score better than
    #: the local result by this much more (metres; 0: no facing prior; :func:`.continuity.flip_penalty`).
    #: With ``reflect_lookup`` the twin that keeps the facing then wins over a flipped database pose
    flip_margin: float = 0.005
    #: deferred front/back decision (:mod:`.continuity`): after a (re-)initialisation the best
    #: refined start of the other facing is tracked alongside as a rival for ``rival_frames``
    #: frames (local optimisation only); if its mean local score is then lower than the track's
    #: by more than ``rival_margin`` (metres) the track continues from it (0 frames: off). A
    #: depth silhouette hardly tells front from back in one frame; knee and elbow bends and the
    #: feet over several frames do. The rival exists only when a start of the other facing was
    #: refined (``reflect_init``); a database pose that wins meanwhile ends it undecided; it gets
    #: the local iterations only, the track also its refinement (a bias towards the track)
    rival_frames: int = 10
    rival_margin: float = 0.0
    #: re-rank ``rerank_candidates`` poses per query by the cloud's depth descriptor (databases with
    #: descriptors)
    depth_rerank: bool = True
    rerank_candidates: int = 32
    #: a tracked stream queries the database at least every ``lookup_every`` frames, and whenever its
    #: local result scores worse than ``lookup_ratio`` times its running level (None: every frame)
    lookup_every: int = 6
    lookup_ratio: float | None = 1.25
    #: a final score (metres) above ``lost_score`` for ``lost_after`` frames in a row reports lost
    lost_score: float = 0.05
    lost_after: int = 3
    #: results carry the posed mesh (P, 3)
    return_vertices: bool = True
    #: torch intra-op threads while stepping (None: leave torch's setting)
    threads: int | None = 1
    #: frame rate of the stream (the output smoothing's time step)
    fps: float = 30.0
    #: seed of each stream's random pair sampling
    seed: int = 0
    #: the local optimisation, the late fusion and the output smoothing
    local: lo.LocalOptConfig = field(default_factory=lo.LocalOptConfig)
    fusion: fu.FusionConfig = field(default_factory=fu.FusionConfig)
    smoothing: OneEuroConfig = field(default_factory=OneEuroConfig)
    #: the full segmentation (first frame, no track); a camera whose floor is unknown searches
    #: for one (``floor="ransac"`` instead of "auto")
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    #: the fast segmentation while tracking
    gate: fu.GateConfig = field(default_factory=fu.GateConfig)
    #: a camera without extrinsics gets its pose from the depth
    #: (:func:`torchtrack.sensor.camera_pose.estimate_camera_pose`) on the first frame with
    #: somebody or a floor in view; every ``camera_check_every`` frames (0: never) the floor is
    #: searched again at ``camera_check_width`` pixels, and a floor that differs by more than
    #: ``camera_change_deg`` or ``camera_change_m`` from the pose in use (a bumped camera, or a
    #: floor that came into view) replaces it and restarts the track
    camera_check_every: int = 30
    camera_check_width: int = 160
    camera_change_deg: float = 3.0
    camera_change_m: float = 0.08

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise TorchtrackError(f"tracker mode must be one of {MODES}, got {self.mode!r}")


def with_overrides(config, assignments: Sequence[str]):
    """A copy of the frozen dataclass ``config`` (e.g. a :class:`TrackerConfig`) with
    ``"field=value"`` assignments applied, dotted for nested configs (``"fusion.cap=0.1"``,
    ``"reflect_init=false"``, ``"init_yaws=[1.57, -1.57]"``, ``"lookup_ratio=null"``).

    Values are JSON and must fit the field's current value: ``true``/``false`` for a flag, an
    integer for an int, a number for a float, a list for a tuple, ``null`` where None is allowed
    (the field is None now, or documented so), a bare word for a string. Anything else, or an
    unknown field, raises :class:`~torchtrack.errors.TorchtrackError` naming the assignment."""
    for text in assignments:
        name, sep, raw = text.partition("=")
        if not sep or not name.strip():
            raise TorchtrackError(f"config override {text!r}: expected FIELD=VALUE")
        config = _assign(config, name.strip().split("."), raw.strip(), text)
    return config


def _assign(obj, path: list[str], raw: str, text: str):
    fields = {f.name: f for f in dataclasses.fields(obj)}
    if path[0] not in fields:
        raise TorchtrackError(f"config override {text!r}: {type(obj).__name__} has no field {path[0]!r} "
                              f"(fields: {', '.join(fields)})")
    old = getattr(obj, path[0])
    if dataclasses.is_dataclass(old):
        if len(path) == 1:
            raise TorchtrackError(f"config override {text!r}: {path[0]!r} is a nested config; set its fields "
                                  f"({path[0]}.FIELD=VALUE)")
        return dataclasses.replace(obj, **{path[0]: _assign(old, path[1:], raw, text)})
    if len(path) > 1:
        raise TorchtrackError(f"config override {text!r}: {path[0]!r} is not a nested config")
    value = _typed_value(raw, old, "None" in str(fields[path[0]].type), text)
    return dataclasses.replace(obj, **{path[0]: value})


def _typed_value(raw: str, old, optional: bool, text: str):
    """``raw`` parsed as JSON and checked against the type of the field's current value ``old``."""
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        if isinstance(old, str) or (old is None and optional):
            return raw  # a bare word for a string field
        raise TorchtrackError(f"config override {text!r}: {raw!r} is not a JSON value "
                              f"(the field holds {type(old).__name__})") from None
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if value is None and (optional or old is None):
        return None
    if old is None and optional:
        return value
    if isinstance(old, bool) and isinstance(value, bool):
        return value
    if isinstance(old, int) and not isinstance(old, bool) and number and isinstance(value, int):
        return value
    if isinstance(old, float) and number:
        return float(value)
    if isinstance(old, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(old, str) and isinstance(value, str):
        return value
    raise TorchtrackError(f"config override {text!r}: {raw!r} does not fit the field, which holds "
                          f"{type(old).__name__} ({old!r})")


@dataclass(frozen=True)
class StageTimings:
    """Wall time per stage in milliseconds (for a batch: the whole batch's time)."""

    segment_ms: float = 0.0
    features_ms: float = 0.0
    lookup_ms: float = 0.0
    local_ms: float = 0.0
    fusion_ms: float = 0.0
    refine_ms: float = 0.0
    output_ms: float = 0.0
    total_ms: float = 0.0


class StageClock:
    """Wall time of one step per stage: ``lap(stage)`` adds the time since the previous lap."""

    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.ms = {k: 0.0 for k in STAGES}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.ms[stage] += (now - self.last) * 1e3
        self.last = now

    def timings(self) -> StageTimings:
        """The stage times so far and the total since the clock started."""
        total = (time.perf_counter() - self.start) * 1e3
        return StageTimings(**{f"{k}_ms": v for k, v in self.ms.items()}, total_ms=total)


class LocalResult(NamedTuple):
    """The local optimisation of the tracked streams: streams (L,) their ids; state, their
    :class:`~.local_opt.GNState` (L,) with Jacobians, ready to continue; scores (L,) metres."""

    streams: list[int]
    state: lo.GNState
    scores: torch.Tensor


class Candidate(NamedTuple):
    """A hypothesis that the refinement continues: stream id; kind "local" (the local result),
    "database" (a database pose) or "init" (no track: database or standing pose); pose (31,)
    model space; local_row, its row in :class:`LocalResult` (-1 for the others)."""

    stream: int
    kind: str
    pose: torch.Tensor
    local_row: int


class Selection(NamedTuple):
    """The refined hypothesis kept per stream: streams (F,) ids; poses (F, 31); posed, the
    :class:`~.local_opt.Posed` tracking vertices (F,); scores (F,) metres; kinds {stream: kind}.
    Without candidates: no streams and None for the tensors."""

    streams: list[int]
    poses: torch.Tensor | None
    posed: lo.Posed | None
    scores: torch.Tensor | None
    kinds: dict[int, str]
    #: {stream: pose (31,)} the best refined start of the other facing, for streams that (re-)initialised
    rivals: dict | None = None


@dataclass(frozen=True)
class TrackResult:
    """One stream's frame: pose (31,) world; joints (J, 3) world; vertices (P, 3) world or None;
    confidence in [0, 1]; lost; score (metres, the fused symmetric distance; nan when lost);
    source ("local", "database", "init", "lost"); num_points in the segmented cloud; timings;
    T_cam_from_world (4, 4) float64, the extrinsics in use (given or estimated from the depth);
    camera_source: "given", "floor" or "level-fallback" (see :mod:`torchtrack.sensor.camera_pose`)."""

    frame: int
    pose: torch.Tensor
    joints: torch.Tensor
    vertices: torch.Tensor | None
    confidence: float
    lost: bool
    score: float
    source: str
    num_points: int
    timings: StageTimings
    T_cam_from_world: torch.Tensor | None = None
    camera_source: str = ""

    @property
    def joints_camera(self) -> torch.Tensor:
        """joints (J, 3) in the depth camera's frame (OpenCV axes, metres), as depth-camera SDKs
        report them."""
        if self.T_cam_from_world is None:
            raise TorchtrackError("this result carries no camera pose")
        T = self.T_cam_from_world.to(self.joints)
        return self.joints @ T[:3, :3].T + T[:3, 3]


@dataclass
class StreamState:
    """Tracking state of one stream (small, fixed size: memory stays flat). Subclasses of the
    tracker change it through the methods below."""

    actor: Actor
    database: object | None
    camera: PinholeCamera
    template: lo.BodyTemplate
    rest_vertices: torch.Tensor
    space: lo.SpaceMap
    generator: torch.Generator
    gate: fu.SceneGate | None = None
    bbox: tuple | None = None
    pose: torch.Tensor | None = None  # (31,) model space, unfiltered
    before: torch.Tensor | None = None
    held: TrackResult | None = None
    frame: int = 0
    bad: int = 0
    centre: torch.Tensor | None = None  # (3,) world pelvis of the last tracked frame
    observation: lo.Observation | None = None
    filter: OneEuroFilter = field(default_factory=OneEuroFilter)
    calibrated: bool = True
    score_level: float | None = None  # running level of the final score while tracked (metres)
    since_lookup: int = 0
    intrinsics: PinholeCamera | None = None  # the camera as given
    camera_pose: CameraPose | None = None  # None until estimated from the depth
    rival: torch.Tensor | None = None  # (31,) the other-facing start tracked alongside, model space
    rival_before: torch.Tensor | None = None
    rival_lead: float = 0.0  # sum over the rival's frames of (track's local score - rival's), metres
    rival_age: int = 0

    def forget_track(self) -> None:
        """No track any more: the next frame with somebody re-initialises."""
        self.pose, self.before, self.bad, self.score_level = None, None, 0, None
        self.drop_rival()

    def start_rival(self, pose: torch.Tensor | None) -> None:
        self.rival, self.rival_before, self.rival_lead, self.rival_age = pose, None, 0.0, 0

    def drop_rival(self) -> None:
        self.start_rival(None)

    def set_camera_pose(self, pose: CameraPose) -> None:
        """A new camera pose, so a new world frame: everything that lives in the old one goes."""
        self.camera_pose, self.camera = pose, pose.apply(self.intrinsics)
        self.gate, self.bbox, self.centre = None, None, None
        self.forget_track()
        self.held = None  # a held result lives in the old world frame
        self.filter.reset()

    def set_space(self, space: lo.SpaceMap, calibrated: bool) -> None:
        """Work in the model space ``space`` from now on (``calibrated``: its scale is measured)."""
        self.space, self.calibrated = space, calibrated

    def retrack_frame(self) -> None:
        """Undo the last frame's result so that the same frame is tracked again from scratch."""
        self.pose, self.before, self.held, self.bad = None, None, None, 0
        self.drop_rival()
        self.frame -= 1
        self.filter.reset()

"""Checkpoints of a tracker's state, pickle-free, so that a run can stop and resume exactly.

:func:`tracker_state` turns the state of every stream of a :class:`~.tracker.Tracker` (or
:class:`~.tracker.BatchTracker`, the baseline included) into arrays (name -> ndarray) and a
JSON-ready description; :func:`restore_tracker_state` puts it into a tracker built with the
same model, actor(s), database(s), camera(s) and config. The restored tracker continues
bit for bit as the original would have: every tensor is stored with its dtype, the random
generator's state is kept, floats go through JSON exactly (``repr`` round-trips float64)
and the scene gate is rebuilt from its camera and planes (a pure function of them).

What is stored, per stream (the fields of the tracker's ``StreamState``):

* saved: the camera pose in use and the extrinsics, the world <-> model space map, the
  random generator, the scene gate's planes and camera, the last bounding box, pose,
  previous pose, held result, frame counter, bad-score run, pelvis centre, smoothing
  filter, baseline calibration flag, score level, frames since the last lookup and the
  other-facing rival (pose, previous pose, lead, age);
* not stored: what the inputs re-create (actor, database, body template, rest vertices,
  the camera as given) and the segmented frame (``observation``, rebuilt every frame
  before it is read).

A stream field this module does not know makes :func:`tracker_state` refuse (a tracker
that grew new state must be taught here, or resumed runs would silently differ); the
tests check the list against the tracker.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any

import numpy as np
import torch

from ..errors import TorchtrackError
from ..sensor.camera import PinholeCamera
from ..sensor.camera_pose import CameraPose
from ..sensor.scene import Plane
from . import fusion as fu
from . import local_opt as lo
from .tracker_records import StageTimings, TrackResult

__all__ = ["STATE_VERSION", "CONSTANT_FIELDS", "SAVED_FIELDS", "TRANSIENT_FIELDS", "restore_tracker_state",
           "tracker_state"]

STATE_VERSION = 2
#: Stream fields re-created from the run's inputs when the tracker is built again.
CONSTANT_FIELDS = ("actor", "database", "template", "rest_vertices", "intrinsics")
#: Stream fields rebuilt on every frame before they are read.
TRANSIENT_FIELDS = ("observation",)
#: Stream fields a checkpoint stores.
SAVED_FIELDS = ("camera", "space", "generator", "gate", "bbox", "pose", "before", "held", "frame", "bad", "centre",
                "filter", "calibrated", "score_level", "since_lookup", "camera_pose", "rival", "rival_before",
                "rival_lead", "rival_age")
_BATCH_ATTRS = {"model", "config", "ids", "vertex_spacing", "streams"}
_FILTER_ATTRS = ("value", "deriv", "fresh")
_RECORDS = {"TrackResult": TrackResult, "StageTimings": StageTimings, "CameraPose": CameraPose}


def _batch(tracker):
    return getattr(tracker, "batch", tracker)


def config_digest(tracker) -> str:
    """SHA-256 of the tracker's config (its repr): a checkpoint only fits the same settings."""
    return hashlib.sha256(repr(_batch(tracker).config).encode()).hexdigest()


def _check_layout(batch) -> None:
    extra = set(vars(batch)) - _BATCH_ATTRS
    if extra:
        raise TorchtrackError(f"cannot checkpoint {type(batch).__name__}: it holds state {sorted(extra)} that "
                              "torchtrack.track.checkpoint does not know")
    for s in batch.streams:
        names = {f.name for f in dataclasses.fields(s)}
        known = set(CONSTANT_FIELDS + TRANSIENT_FIELDS + SAVED_FIELDS)
        if names != known:
            raise TorchtrackError(f"cannot checkpoint the tracker: its stream state has fields "
                                  f"{sorted(names - known)} unknown to torchtrack.track.checkpoint (and lacks "
                                  f"{sorted(known - names)}); teach the checkpoint about them")
        if set(vars(s.filter)) - {"config", *_FILTER_ATTRS}:
            raise TorchtrackError("cannot checkpoint the tracker: its smoothing filter holds unknown state")


# --------------------------------------------------------------------------- encoding
class _Encoder:
    """Values -> JSON-ready descriptions; tensors and generator states go to ``arrays``."""

    def __init__(self, prefix: str):
        self.prefix, self.arrays = prefix, {}

    def tensor(self, key: str, t: torch.Tensor) -> dict:
        self.arrays[self.prefix + key] = t.detach().cpu().numpy().copy()
        return {"t": "tensor", "k": key, "device": str(t.device)}

    def __call__(self, key: str, v: Any) -> Any:
        if v is None or isinstance(v, (bool, str)):
            return {"t": "json", "v": v}
        if isinstance(v, (int, float, np.integer, np.floating)):
            return {"t": "json", "v": v.item() if isinstance(v, np.generic) else v}
        if isinstance(v, torch.Tensor):
            return self.tensor(key, v)
        if isinstance(v, Plane):
            return {"t": "plane", "normal": list(v.normal), "offset": v.offset, "name": v.name}
        if isinstance(v, tuple):
            return {"t": "tuple", "v": [self(f"{key}.{i}", x) for i, x in enumerate(v)]}
        if dataclasses.is_dataclass(v) and type(v).__name__ in _RECORDS:
            return {"t": "record", "cls": type(v).__name__,
                    "v": {f.name: self(f"{key}.{f.name}", getattr(v, f.name)) for f in dataclasses.fields(v)}}
        raise TorchtrackError(f"cannot checkpoint tracker state {key!r} of type {type(v).__name__}")


def _decode(d: Any, arrays, prefix: str) -> Any:
    t = d["t"]
    if t == "json":
        return d["v"]
    if t == "tensor":
        return torch.from_numpy(np.array(arrays[prefix + d["k"]])).to(d.get("device", "cpu"))
    if t == "plane":
        return _plane(d)
    if t == "tuple":
        return tuple(_decode(x, arrays, prefix) for x in d["v"])
    if t == "record":
        cls = _RECORDS[d["cls"]]
        return cls(**{k: _decode(v, arrays, prefix) for k, v in d["v"].items()})
    raise TorchtrackError(f"unknown entry {t!r} in a tracker checkpoint")


def _plane(d: dict) -> Plane:
    """The stored plane exactly: Plane() re-normalises, which may move the last bit."""
    p = Plane(tuple(d["normal"]), d["offset"], d["name"])
    object.__setattr__(p, "normal", tuple(float(x) for x in d["normal"]))
    object.__setattr__(p, "offset", float(d["offset"]))
    return p


# --------------------------------------------------------------------------- streams
def _stream_state(s, enc: _Encoder) -> dict:
    out = {name: enc(name, getattr(s, name)) for name in SAVED_FIELDS
           if name not in ("camera", "space", "generator", "gate", "filter")}
    out["camera"] = enc.tensor("camera.T", s.camera.T_cam_from_world)
    out["space"] = [enc.tensor("space.origin", s.space.origin), enc.tensor("space.scale", s.space.scale)]
    out["generator"] = enc.tensor("generator", s.generator.get_state())
    out["filter"] = {k: enc(f"filter.{k}", getattr(s.filter, k)) for k in _FILTER_ATTRS}
    if s.gate is None:
        out["gate"] = None
    else:
        intr, T, planes = s.gate.key
        out["gate"] = {"camera": list(intr), "T": enc.tensor("gate.T", torch.tensor(T, dtype=torch.float64)),
                       "planes": [enc(f"gate.plane{i}", p) for i, p in enumerate(planes)]}
    return out


def _restore_stream(s, d: dict, arrays, prefix: str) -> None:
    dec = lambda x: _decode(x, arrays, prefix)  # noqa: E731
    for name in SAVED_FIELDS:
        if name not in ("camera", "space", "generator", "gate", "filter"):
            setattr(s, name, dec(d[name]))
    s.camera = s.intrinsics.with_extrinsics(dec(d["camera"]))
    s.space = lo.SpaceMap(dec(d["space"][0]), dec(d["space"][1]))
    s.generator.set_state(dec(d["generator"]))
    for k in _FILTER_ATTRS:
        setattr(s.filter, k, dec(d["filter"][k]))
    g = d["gate"]
    if g is None:
        s.gate = None
    else:
        fx, fy, cx, cy, w, h = g["camera"]
        cam = PinholeCamera(fx, fy, cx, cy, w, h, dec(g["T"]).reshape(4, 4))
        s.gate = fu.SceneGate(cam, tuple(dec(p) for p in g["planes"]))
    if isinstance(s.bbox, list):
        s.bbox = tuple(s.bbox)
    s.observation = None


# --------------------------------------------------------------------------- public
def tracker_state(tracker) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays name -> ndarray, JSON-ready description) of every stream's tracking state."""
    batch = _batch(tracker)
    _check_layout(batch)
    arrays, streams = {}, []
    for b, s in enumerate(batch.streams):
        enc = _Encoder(f"s{b}.")
        streams.append(_stream_state(s, enc))
        arrays.update(enc.arrays)
    meta = {"version": STATE_VERSION, "tracker": type(batch).__name__, "config_sha256": config_digest(tracker),
            "streams": streams}
    return arrays, meta


def restore_tracker_state(tracker, arrays, meta: dict) -> None:
    """Put a state from :func:`tracker_state` into ``tracker`` (built like the original);
    refuses a state of another version, tracker class, config or number of streams."""
    batch = _batch(tracker)
    _check_layout(batch)
    if meta.get("version") != STATE_VERSION:
        raise TorchtrackError(f"tracker checkpoint version {meta.get('version')}, this torchtrack reads "
                              f"{STATE_VERSION}")
    if meta.get("tracker") != type(batch).__name__ or meta.get("config_sha256") != config_digest(tracker):
        raise TorchtrackError(f"the tracker checkpoint was made by a {meta.get('tracker')} with other settings; "
                              "it cannot be restored into this tracker")
    if len(meta["streams"]) != len(batch.streams):
        raise TorchtrackError(f"the tracker checkpoint has {len(meta['streams'])} streams, the tracker "
                              f"{len(batch.streams)}")
    for b, (s, d) in enumerate(zip(batch.streams, meta["streams"])):
        _restore_stream(s, d, arrays, f"s{b}.")

"""Checks of depth inputs: per-frame faults (:class:`FrameError` with a reason code,
:func:`check_depth_frame`) and validated camera files (:func:`read_camera_json`,
:func:`camera_from_json`). Used by :mod:`.depth_io` (which re-exports them) and the CLI.

Every problem is a :class:`~torchtrack.errors.DataFileError` naming the file and what is wrong.
"""

from __future__ import annotations

import difflib
import json
import logging
import math
from pathlib import Path
from typing import Sequence as SequenceT

import numpy as np
import torch

from ..errors import DataFileError
from .camera import PinholeCamera

__all__ = ["FRAME_FAULTS", "MAX_DEPTH_M", "MAX_IMAGE_SIDE", "FrameError", "camera_from_json", "check_depth_frame",
           "read_camera_json"]

log = logging.getLogger(__name__)

#: Depth beyond this (metres) is no sensor's reading: a frame with nothing nearer is unusable.
MAX_DEPTH_M = 20.0
#: Image sides above this (pixels) are taken for a corrupt camera file, not a camera.
MAX_IMAGE_SIDE = 16384

#: Reason codes of :class:`FrameError` (what a lost frame's ``lost_reason`` says).
FRAME_FAULTS = {
    "unreadable": "the frame's file cannot be read (missing, a folder, no permission)",
    "truncated": "the file is empty or cut short",
    "corrupt": "the file is not a decodable depth image",
    "bit_depth": "not a 16-bit single-channel image",
    "wrong_size": "the frame's size differs from the camera's",
    "non_finite": "NaN or inf depth values",
    "negative": "negative depth values",
    "empty": "no depth at all (every pixel 0)",
    "out_of_range": f"no depth within {MAX_DEPTH_M:g} m (wrong depth_scale, or a saturated frame)",
}


class FrameError(DataFileError):
    """One frame cannot be used; ``reason`` is a key of :data:`FRAME_FAULTS`, ``frame`` its
    index when known. The rest of the sequence may be fine."""

    def __init__(self, path, problem: str, reason: str, frame: int | None = None):
        if reason not in FRAME_FAULTS:
            raise ValueError(f"unknown frame fault {reason!r}")
        super().__init__(path, problem)
        self.reason, self.frame = reason, frame


def check_depth_frame(depth, source: str | Path = "depth frame", frame: int | None = None,
                      max_depth: float = MAX_DEPTH_M) -> None:
    """Raise :class:`FrameError` naming ``source`` when depth (H, W) metres cannot be tracked:
    NaN/inf, negative values, no depth at all, or none within ``max_depth`` metres."""
    d = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
    where = "" if frame is None else f"frame {frame}: "
    bad = int(d.size - np.isfinite(d).sum())
    if bad:
        raise FrameError(source, f"{where}{bad} NaN/inf depth values; missing depth must be 0", "non_finite", frame)
    if (d < 0).any():
        raise FrameError(source, f"{where}{int((d < 0).sum())} negative depth values", "negative", frame)
    valid = d > 0
    if not valid.any():
        raise FrameError(source, f"{where}no depth at all (every pixel is 0)", "empty", frame)
    if not (d[valid] <= max_depth).any():
        raise FrameError(source, f"{where}no depth within {max_depth:g} m (median {float(np.median(d[valid])):.1f} m): "
                                 "a saturated frame, or the wrong depth_scale", "out_of_range", frame)


# ---------------------------------------------------------------------- stacks
def check_npy_size(path: Path) -> None:
    """A truncated .npy names its declared and actual sizes (numpy's own error does not)."""
    with open(path, "rb") as f:
        try:
            fmt = np.lib.format
            version = fmt.read_magic(f)
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, _, dtype = read(f)
        except (ValueError, EOFError, SyntaxError, UnicodeDecodeError):
            raise DataFileError(path, "not an .npy array (bad header)") from None
        start = f.tell()
    need = int(np.prod(shape)) * dtype.itemsize
    have = path.stat().st_size - start
    if dtype.hasobject:
        raise DataFileError(path, "holds pickled Python objects, not a numeric depth array")
    if have < need:
        raise DataFileError(path, f"truncated: the header declares {shape} {dtype} ({need} bytes of data), "
                                  f"the file holds {have}")


def frame_values(a: np.ndarray, source, frame: int | None) -> None:
    """FrameError for NaN/inf or negative values in a raw frame or stack ``a``."""
    where = "" if frame is None else f"frame {frame}: "
    if np.issubdtype(a.dtype, np.floating):
        bad = int(a.size - np.isfinite(a).sum())
        if bad:
            raise FrameError(source, f"{where}depth contains {bad} NaN/inf values; mark missing depth with 0",
                             "non_finite", frame)
    if not np.issubdtype(a.dtype, np.unsignedinteger) and (a < 0).any():
        raise FrameError(source, f"{where}depth contains {int((a < 0).sum())} negative values", "negative", frame)


def frame_ok(a: np.ndarray) -> bool:
    try:
        frame_values(a, "", None)
    except FrameError:
        return False
    return True


# ---------------------------------------------------------------------- camera files
_CAMERA_KEYS = ("model", "convention", "name", "width", "height", "fx", "fy", "cx", "cy", "T_cam_from_world")
_MANIFEST_KEYS = ("format", "version", "num_frames", "depth_scale", "fps", "timestamps")


def _check_fields(d: dict, source, known: SequenceT[str]) -> None:
    """A field close to a known one is a typo (an error); other unknown fields are logged."""
    unknown = [k for k in d if k not in known]
    for k in unknown:
        close = difflib.get_close_matches(str(k), known, n=1, cutoff=0.8)
        if close:
            raise DataFileError(source, f"unknown field {k!r}; did you mean {close[0]!r}?")
    if unknown:
        log.warning("%s: ignoring unknown fields %s", source, ", ".join(map(repr, unknown)))


def number_field(d: dict, key: str, source, *, integer: bool = False, low: float | None = None,
            high: float | None = None, default=None):
    """d[key] as a finite number (an int with ``integer``) within [low, high]."""
    v = d.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DataFileError(source, f"field {key!r} must be a finite number, got {v!r}")
    if integer and float(v) != int(v):
        raise DataFileError(source, f"field {key!r} must be a whole number, got {v!r}")
    if (low is not None and v < low) or (high is not None and v > high):
        raise DataFileError(source, f"field {key!r} = {v!r} is out of range [{low}, {high}]")
    return int(v) if integer else float(v)


def camera_from_json(d: dict, source, known: SequenceT[str] = _CAMERA_KEYS + _MANIFEST_KEYS) -> PinholeCamera:
    """A :class:`PinholeCamera` from a camera.json object, every field checked (types, ranges,
    a rotation in the extrinsics); ``source`` names the file in errors."""
    _check_fields(d, source, known)
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
    if missing:
        raise DataFileError(source, f"camera entry lacks {', '.join(missing)}")
    if d.get("model", "pinhole") != "pinhole" or d.get("convention", "opencv") != "opencv":
        raise DataFileError(source, f"camera model {d.get('model')!r}, convention {d.get('convention')!r}: only "
                                    "'pinhole' with the 'opencv' convention (no distortion) is supported")
    w = number_field(d, "width", source, integer=True, low=1, high=MAX_IMAGE_SIDE)
    h = number_field(d, "height", source, integer=True, low=1, high=MAX_IMAGE_SIDE)
    for key, side in (("fx", w), ("fy", w)):
        number_field(d, key, source, low=side / 20, high=side * 20)  # fields of view ~3-170 degrees
    number_field(d, "cx", source, low=-1, high=w)
    number_field(d, "cy", source, low=-1, high=h)
    camera = PinholeCamera.from_dict(d, source=source)
    R, t = camera.T_cam_from_world[:3, :3], camera.T_cam_from_world[:3, 3]
    if float((R.T @ R - torch.eye(4, dtype=R.dtype)[:3, :3]).abs().max()) > 1e-4 or float(torch.det(R)) <= 0:
        raise DataFileError(source, "T_cam_from_world is not a rigid transform (its 3x3 part is not a rotation)")
    if float(t.abs().max()) > 1000.0 or camera.T_cam_from_world[3].tolist() != [0.0, 0.0, 0.0, 1.0]:
        raise DataFileError(source, "T_cam_from_world: last row must be 0 0 0 1 and the translation within 1 km "
                                    "(metres)")
    return camera


def read_camera_json(path: str | Path) -> PinholeCamera:
    """A camera.json file (the :meth:`PinholeCamera.to_dict` layout, a sequence manifest, or an
    object with a ``camera`` entry) -> PinholeCamera, with every problem named."""
    path = Path(path)
    d = read_json_object(path, "camera file")
    if "camera" in d and isinstance(d["camera"], dict):
        d = d["camera"]
    return camera_from_json(d, path)


def read_json_object(path: Path, what: str) -> dict:
    if not path.exists():
        raise DataFileError(path, f"{what} not found")
    if path.is_dir():
        raise DataFileError(path, f"is a folder, expected a JSON {what}")
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        if isinstance(exc, json.JSONDecodeError) and not exc.doc.strip():
            raise DataFileError(path, f"{what} is empty") from None
        raise DataFileError(path, f"not a readable JSON {what} ({exc})") from None
    if not isinstance(d, dict):
        raise DataFileError(path, f"{what} must hold a JSON object")
    return d

"""Depth sources beyond sequence folders and stacks: RealSense recordings (.db3, .bag), Azure
Kinect / Orbbec Femto recordings (.mkv) and live cameras (``realsense:``, ``k4a:``).

:func:`open_source` picks the reader from a source string or path; it returns None for
anything else. It is registered in ``depth_io.SOURCE_OPENERS`` (importing :mod:`torchtrack.sensor`
does it), so :func:`torchtrack.sensor.depth_io.open_sequence` reads every source.
Every source is a :class:`~torchtrack.sensor.depth_io.DepthSequence` (float32 metres, a
camera with the recording's intrinsics, timestamps in seconds). The optional packages are
imported only when a source needs them (:class:`MissingExtraError` names the extra).
"""

from __future__ import annotations

from pathlib import Path

from ..depth_io import SOURCE_OPENERS
from ._common import MissingExtraError, RecordedSequence, require
from .live import LIVE_PREFIXES, LiveSequence, open_live

__all__ = ["open_source", "is_source", "is_live", "MissingExtraError", "RecordedSequence", "LiveSequence",
           "require", "SOURCE_SUFFIXES"]

SOURCE_SUFFIXES = (".bag", ".db3", ".mkv")


def is_live(spec) -> bool:
    return isinstance(spec, str) and spec.startswith(LIVE_PREFIXES)


def is_source(spec) -> bool:
    """Whether ``spec`` names a recording or a live camera that :func:`open_source` reads."""
    return is_live(spec) or Path(str(spec)).suffix.lower() in SOURCE_SUFFIXES


def open_source(spec, camera=None, max_frames: int | None = None):
    """A recording path or live spec -> DepthSequence; None when ``spec`` is neither.
    ``camera`` overrides an .mkv's calibration; ``max_frames`` is a live capture's length."""
    if is_live(spec):
        return open_live(spec, max_frames)
    path = Path(str(spec))
    suffix = path.suffix.lower()
    if suffix in (".bag", ".db3"):
        from .realsense import read_realsense_recording

        seq = read_realsense_recording(path)
        if camera is not None:
            seq.camera = camera
        return seq
    if suffix == ".mkv":
        from .k4a_mkv import read_k4a_mkv

        return read_k4a_mkv(path, camera)
    return None


if open_source not in SOURCE_OPENERS:
    SOURCE_OPENERS.append(open_source)

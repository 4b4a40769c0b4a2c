"""Shared pieces of the recording and camera sources: optional-extra imports with a clear
message, and :class:`RecordedSequence`, a :class:`~torchtrack.sensor.depth_io.DepthSequence`
over raw 16-bit depth frames kept in a temporary file (memory stays flat for long recordings).
"""

from __future__ import annotations

import importlib
import os
import tempfile
import weakref
from pathlib import Path

import numpy as np
import torch

from ...errors import DataFileError, TorchtrackError
from ..camera import PinholeCamera
from ..depth_io import DepthSequence

__all__ = ["MissingExtraError", "require", "clean_scale", "FrameStore", "RecordedSequence"]

#: What each optional module needs, for the message when it is missing.
_HINTS = {
    "pyrealsense2": ("realsense", "pyrealsense2 also needs the system library libusb-1.0 "
                                  "(Debian/Ubuntu: apt-get install libusb-1.0-0)"),
    "av": ("k4a", "PyAV reads Azure Kinect / Orbbec Femto .mkv recordings without the native SDK"),
    "pyk4a": (None, "pyk4a is not in the k4a extra: it compiles against the Azure Kinect Sensor SDK "
                    "(libk4a, libk4arecord) or Orbbec's K4A wrapper for a Femto camera, so install one of "
                    "those first; recordings (.mkv) need only torchtrack[k4a]"),
    "rerun": ("viewer", "rerun-sdk needs Python >= 3.11"),
}


class MissingExtraError(TorchtrackError):
    """An optional dependency is not installed; the message names the extra to install."""


def require(module: str, what: str):
    """Import ``module`` for ``what`` (e.g. "reading RealSense recordings"), or raise
    :class:`MissingExtraError` naming the pip extra and any system library it needs."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        extra, note = _HINTS.get(module, (None, ""))
        install = f"pip install 'torchtrack[{extra}]'" if extra else f"pip install {module}"
        cause = str(exc).strip()
        raise MissingExtraError(f"{what} needs the Python package {module!r} ({install}); {note}. "
                                f"Import failed: {cause}") from None


def clean_scale(scale: float) -> float:
    """A depth unit stored as float32 by the device (0.0010000000474974513) -> the decimal it
    stands for (0.001): the nearest 7-significant-digit number, exact when the float32 came
    from it, so frames convert to metres exactly as a millimetre sequence folder does."""
    return float(f"{float(scale):.7g}")


class FrameStore:
    """Append-only raw uint16 frames (H, W) in an anonymous temporary file, read back by index
    through a memory map. The file is removed when the store is garbage-collected."""

    def __init__(self, shape: tuple[int, int]):
        self.shape = (int(shape[0]), int(shape[1]))
        fd, name = tempfile.mkstemp(prefix="torchtrack-frames-", suffix=".u16")
        self._file = os.fdopen(fd, "w+b")
        self._path = name
        self._count, self._map = 0, None
        weakref.finalize(self, FrameStore._remove, self._file, name)

    @staticmethod
    def _remove(file, name: str) -> None:
        file.close()
        if os.path.exists(name):
            os.unlink(name)

    def __len__(self) -> int:
        return self._count

    def append(self, frame: np.ndarray) -> None:
        a = np.ascontiguousarray(frame, dtype="<u2")
        if a.shape != self.shape:
            raise TorchtrackError(f"frame {self._count} is {a.shape}, the stream is {self.shape}")
        self._file.seek(self._count * a.nbytes)
        self._file.write(a.tobytes())
        self._count, self._map = self._count + 1, None

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the frames where ``mask`` (len(self),) is true (rewrites the file)."""
        if mask.all():
            return
        size = self.shape[0] * self.shape[1] * 2
        self._file.flush()
        for k, i in enumerate(np.flatnonzero(mask)):  # compacted in place: k <= i, nothing is overwritten early
            if k != i:
                self._file.seek(int(i) * size)
                data = self._file.read(size)
                self._file.seek(k * size)
                self._file.write(data)
        self._count, self._map = int(mask.sum()), None
        self._file.truncate(self._count * size)

    def __getitem__(self, index: int) -> np.ndarray:
        if self._map is None:
            self._file.flush()
            self._map = np.memmap(self._path, dtype="<u2", mode="r", shape=(self._count, *self.shape))
        return self._map[index]


class RecordedSequence(DepthSequence):
    """A recording decoded into a :class:`FrameStore`: raw uint16 depth times ``depth_scale``
    (metres per unit) -> float32 metres, exactly as :func:`~torchtrack.sensor.depth_io.read_depth_png`
    converts a PNG. ``timestamps`` (T,) seconds from the device; ``source`` the file;
    ``metadata`` what the recording says about itself (device, serial, depth mode, ...)."""

    def __init__(self, source: str | Path, camera: PinholeCamera, frames: FrameStore, timestamps,
                 depth_scale: float, metadata: dict | None = None):
        self.source, self.camera, self._frames = Path(source), camera, frames
        self.depth_scale = float(depth_scale)
        self.timestamps = np.asarray(timestamps, dtype=np.float64)
        self.metadata = dict(metadata or {})
        if len(self.timestamps) != len(frames):
            raise DataFileError(source, f"{len(self.timestamps)} timestamps for {len(frames)} frames")

    def raw(self, index: int) -> np.ndarray:
        """The frame's depth units (H, W) uint16 as recorded (0 = no reading)."""
        return np.asarray(self._frames[self._index(int(index))])

    def depth(self, index: int) -> torch.Tensor:
        return torch.from_numpy(self.raw(index).astype(np.float32) * np.float32(self.depth_scale))


def increasing(timestamps: np.ndarray) -> np.ndarray:
    """Mask (T,) of the frames to keep so that timestamps strictly increase (a repeated or
    backwards device timestamp drops that frame, as a duplicate delivery would be)."""
    keep = np.ones(len(timestamps), bool)
    last = -np.inf
    for i, t in enumerate(timestamps):
        keep[i] = t > last
        last = max(last, t) if keep[i] else last
    return keep

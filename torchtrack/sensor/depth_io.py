"""Depth sequences on disk: the torchtrack sequence format, plus npy/npz stacks and raw frames.

Sequence format (a folder; real recordings can be converted to it)::

    <name>/
      camera.json         manifest, written last (see below)
      depth/000000.png    one 16-bit single-channel PNG per frame; metres = value * depth_scale;
      depth/000001.png    0 = no return. Frames are ordered by file name.
      ...
      timestamps.txt      optional: one time per line, seconds, as many lines as frames
      ground_truth.npz    optional, pickle-free, with a checksum (torchtrack.io_utils):
                          pose (T, 31), joints (T, 51, 3), rest_vertices (P, 3) or shape (S,)

``camera.json`` holds the pinhole intrinsics and extrinsics in the layout of
:meth:`PinholeCamera.to_dict` (``width``, ``height``, ``fx``, ``fy``, ``cx``,
``cy``, ``T_cam_from_world`` as 4 x 4 nested lists, OpenCV convention) plus
``format`` = ``"torchtrack-depth-sequence"``, ``version`` = 1, ``num_frames``,
``depth_scale`` (metres per PNG unit, default 0.001 = millimetres) and optionally
``fps`` or ``timestamps`` (a list) when there is no ``timestamps.txt``. Without
any timing, frames are 1/30 s apart.

:class:`SequenceWriter` writes into a hidden temporary folder beside the target
and renames it into place after the manifest is written, so a reader never sees
a half-written sequence.

Other readers: :func:`load_depth_array` for .npy/.npz stacks (T, H, W)
(integer arrays are depth units times ``depth_scale``, float arrays metres),
:func:`read_raw_depth` for headerless little-endian uint16 frames such as the
Kinect v1 recordings (millimetres), and :func:`open_sequence`, which picks the
reader. Every sequence returns float32 metres tensors; bad files raise
:class:`DataFileError` naming the file. A fault confined to one frame (a truncated or
corrupt PNG, the wrong bit depth or size, NaN/inf or negative values in one frame of a
stack) raises :class:`FrameError`, a :class:`DataFileError` with a short ``reason`` code
(:data:`FRAME_FAULTS`), so that a tracker can mark that frame lost and carry on;
:func:`check_depth_frame` adds the checks of a frame that reads but cannot be used (all
zero, or no depth within :data:`MAX_DEPTH_M`). Whole-file faults (a bad manifest,
timestamps that do not increase, a stack of the wrong shape) stay :class:`DataFileError`.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence as SequenceT

import numpy as np
import torch

from ..errors import DataFileError, TorchtrackError
from ..io_utils import load_npz_checked, save_npz_checked
from .camera import PinholeCamera
from .depth_files import (encode_depth_png, load_depth_array, read_depth_png, read_raw_depth, read_stack,
                          stack_scale, to_metres)
from .input_checks import (FRAME_FAULTS, MAX_DEPTH_M, MAX_IMAGE_SIDE, FrameError, camera_from_json,
                           check_depth_frame, frame_values, number_field, read_camera_json, read_json_object)

__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "Frame", "GroundTruth", "DepthSequence", "Sequence",
    "ArraySequence", "RawSequence", "SequenceWriter", "write_sequence", "open_sequence",
    "read_depth_png", "encode_depth_png", "load_depth_array", "read_raw_depth",
    "FrameError", "FRAME_FAULTS", "MAX_DEPTH_M", "MAX_IMAGE_SIDE", "check_depth_frame", "read_camera_json",
    "StackSequence",
]

log = logging.getLogger(__name__)

FORMAT_NAME = "torchtrack-depth-sequence"
FORMAT_VERSION = 1
DEFAULT_FPS = 30.0


class Frame(NamedTuple):
    """index; timestamp seconds; depth (H, W) float32 metres, 0 = no return."""

    index: int
    timestamp: float
    depth: torch.Tensor


GROUND_TRUTH_KEYS = ("pose", "joints", "rest_vertices", "shape", "rotations")


@dataclass(frozen=True)
class GroundTruth:
    """Optional per-sequence truth: pose (T, 31), joints (T, 51, 3), rest_vertices (P, 3), shape (S,),
    rotations (T, 51, 3, 3) global joint rotations (world from local)."""

    pose: np.ndarray | None = None
    joints: np.ndarray | None = None
    rest_vertices: np.ndarray | None = None
    shape: np.ndarray | None = None
    rotations: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=np.float32) for k, v in self.__dict__.items() if v is not None}

    def check(self, num_frames: int, source: str | Path) -> None:
        expect = {"pose": (num_frames, 31), "joints": (num_frames, 51, 3), "rotations": (num_frames, 51, 3, 3)}
        for key, shape in expect.items():
            a = getattr(self, key)
            if a is not None and tuple(a.shape) != shape:
                raise DataFileError(source, f"ground truth {key} has shape {tuple(a.shape)}, expected {shape}")
        if self.rest_vertices is not None and (self.rest_vertices.ndim != 2 or self.rest_vertices.shape[1] != 3):
            raise DataFileError(source, f"ground truth rest_vertices has shape {self.rest_vertices.shape}, "
                                        "expected (P, 3)")
        if self.shape is not None and self.shape.ndim != 1:
            raise DataFileError(source, f"ground truth shape has shape {self.shape.shape}, expected (S,)")


# --------------------------------------------------------------------------- frames
class DepthSequence(ABC):
    """Common interface: len, integer indexing (negative allowed) -> Frame, iteration,
    ``camera``, ``timestamps`` (T,) seconds, ``stack(start, stop)`` -> (T', H, W)."""

    camera: PinholeCamera
    timestamps: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamps)

    @abstractmethod
    def depth(self, index: int) -> torch.Tensor:
        """Depth (H, W) float32 metres of frame ``index`` (0 = no reading)."""

    def _index(self, index: int) -> int:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame {index} out of range for a sequence of {n} frames")
        return index % n

    def __getitem__(self, index: int) -> Frame:
        i = self._index(int(index))
        return Frame(i, float(self.timestamps[i]), self.depth(i))

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def stack(self, start: int = 0, stop: int | None = None) -> torch.Tensor:
        """Depth of frames start..stop-1 as (T', H, W) float32 metres."""
        idx = range(len(self))[start:stop]
        H, W = self.camera.shape
        if len(idx) == 0:
            return torch.zeros((0, H, W))
        return torch.stack([self.depth(i) for i in idx])


def _default_timestamps(n: int, fps: float) -> np.ndarray:
    return np.arange(n, dtype=np.float64) / fps


class Sequence(DepthSequence):
    """A folder in the torchtrack sequence format (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        manifest_path = self.path / "camera.json"
        if not self.path.is_dir():
            raise DataFileError(self.path, "sequence folder not found" if not self.path.exists() else
                                "is a file, expected a sequence folder (camera.json + depth/*.png)")
        if not manifest_path.exists():
            raise DataFileError(manifest_path, "missing camera.json (intrinsics); a sequence folder "
                                               "needs one, or open raw frames with camera=...")
        manifest = self._read_manifest(manifest_path)
        self.camera = camera_from_json(manifest, manifest_path)
        self.depth_scale = number_field(manifest, "depth_scale", manifest_path, low=1e-7, high=1.0, default=0.001)
        depth_dir = self.path / "depth"
        if not depth_dir.is_dir():
            raise DataFileError(depth_dir, "missing depth/ folder of 16-bit PNG frames" if not depth_dir.exists()
                                else "is a file, expected the depth/ folder of 16-bit PNG frames")
        self.files = sorted(depth_dir.glob("*.png"))
        declared = number_field(manifest, "num_frames", manifest_path, integer=True, low=0)
        if declared is not None and declared != len(self.files):
            raise DataFileError(depth_dir, f"camera.json declares {declared} frames but "
                                           f"{len(self.files)} PNGs are present")
        self.timestamps = self._read_timestamps(manifest, manifest_path)
        self._gt_path = self.path / "ground_truth.npz"

    @staticmethod
    def _read_manifest(path: Path) -> dict:
        manifest = read_json_object(path, "sequence manifest")
        if manifest.get("format", FORMAT_NAME) != FORMAT_NAME:
            raise DataFileError(path, f"format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
        version = number_field(manifest, "version", path, integer=True, low=1, default=FORMAT_VERSION)
        if version > FORMAT_VERSION:
            raise DataFileError(path, f"format version {version} is newer than this reader ({FORMAT_VERSION})")
        return manifest

    def _read_timestamps(self, manifest: dict, manifest_path: Path) -> np.ndarray:
        n = len(self.files)
        ts_path = self.path / "timestamps.txt"
        if ts_path.exists():
            try:
                ts = np.atleast_1d(np.loadtxt(ts_path, dtype=np.float64, ndmin=1))
            except (ValueError, OSError) as exc:
                raise DataFileError(ts_path, f"timestamps must be one number (seconds) per line ({exc})") from None
            source: Path = ts_path
        elif "timestamps" in manifest:
            try:
                ts = np.asarray(manifest["timestamps"], dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise DataFileError(manifest_path, "field 'timestamps' must be a list of numbers (seconds)") from None
            source = manifest_path
        else:
            return _default_timestamps(n, number_field(manifest, "fps", manifest_path, low=1e-3, high=1e4,
                                                  default=DEFAULT_FPS))
        if len(ts) != n:
            raise DataFileError(source, f"{len(ts)} timestamps for {n} frames")
        if not np.isfinite(ts).all():
            raise DataFileError(source, "timestamps contain NaN/inf")
        back = np.flatnonzero(np.diff(ts) <= 0)
        if len(back):
            k = int(back[0])
            raise DataFileError(source, f"timestamps must increase: frame {k + 1} ({ts[k + 1]:.6f} s) is not after "
                                        f"frame {k} ({ts[k]:.6f} s); {len(back)} such steps")
        return ts

    def depth(self, index: int) -> torch.Tensor:
        i = self._index(int(index))
        return torch.from_numpy(_with_frame(read_depth_png, i, self.files[i], self.depth_scale, self.camera.shape))

    @property
    def ground_truth(self) -> GroundTruth | None:
        """The optional ground_truth.npz, validated; None when absent."""
        if not self._gt_path.exists():
            return None
        arrays = load_npz_checked(self._gt_path, what="ground truth")
        gt = GroundTruth(**{k: arrays[k] for k in GROUND_TRUTH_KEYS if k in arrays})
        gt.check(len(self), self._gt_path)
        return gt


class ArraySequence(DepthSequence):
    """An in-memory stack depth (T, H, W) metres with a camera (and optional timestamps (T,))."""

    def __init__(self, depth: torch.Tensor, camera: PinholeCamera, timestamps=None,
                 fps: float = DEFAULT_FPS, source: str | Path = "depth array"):
        depth = torch.as_tensor(depth, dtype=torch.float32)
        if depth.ndim != 3 or tuple(depth.shape[1:]) != camera.shape:
            raise DataFileError(source, f"depth stack is {tuple(depth.shape)}, expected (T, "
                                        f"{camera.height}, {camera.width}) for the camera")
        self.camera, self._depth = camera, depth
        self.timestamps = (_default_timestamps(len(depth), fps) if timestamps is None
                           else np.asarray(timestamps, dtype=np.float64))
        if len(self.timestamps) != len(depth):
            raise DataFileError(source, f"{len(self.timestamps)} timestamps for {len(depth)} frames")

    def depth(self, index: int) -> torch.Tensor:
        return self._depth[self._index(int(index))]


class StackSequence(ArraySequence):
    """An .npy/.npz depth stack on disk: the raw array (T, H, W) (an .npy memory-mapped) is
    converted one frame at a time, so a frame with NaN/inf or negative values raises
    :class:`FrameError` for that frame only. ``scale``: metres per unit."""

    def __init__(self, array: np.ndarray, camera: PinholeCamera, scale: float, source: str | Path,
                 timestamps=None, fps: float = DEFAULT_FPS):
        if tuple(array.shape[1:]) != camera.shape:
            raise DataFileError(source, f"depth stack is {tuple(array.shape)}, expected (T, "
                                        f"{camera.height}, {camera.width}) for the camera")
        self.camera, self._array, self.scale, self.source = camera, array, float(scale), Path(source)
        self.timestamps = (_default_timestamps(len(array), fps) if timestamps is None
                           else np.asarray(timestamps, dtype=np.float64))
        if len(self.timestamps) != len(array):
            raise DataFileError(source, f"{len(self.timestamps)} timestamps for {len(array)} frames")

    def depth(self, index: int) -> torch.Tensor:
        i = self._index(int(index))
        a = np.asarray(self._array[i])
        frame_values(a, self.source, i)
        return to_metres(a, self.scale)


_DOCUMENTATION_SUFFIXES = {".txt", ".md", ".rst", ".json", ".csv", ".yaml", ".yml", ".html", ".pdf"}


def _is_documentation(path: Path) -> bool:
    """A file that travels with raw frames but is not one: COPYING, LICENSE, README, *.txt, camera.json, ..."""
    stem = path.stem
    return path.suffix.lower() in _DOCUMENTATION_SUFFIXES or (stem.isalpha() and stem.isupper())


class RawSequence(DepthSequence):
    """Headerless raw frames (one file each, sorted by name) with a given camera."""

    def __init__(self, files: SequenceT[str | Path], camera: PinholeCamera, *, fps: float = DEFAULT_FPS,
                 depth_scale: float = 0.001, dtype: str = "<u2"):
        self.files = [Path(f) for f in files]
        self.camera, self.depth_scale, self.dtype = camera, depth_scale, dtype
        self.timestamps = _default_timestamps(len(self.files), fps)

    @classmethod
    def from_folder(cls, folder: str | Path, camera: PinholeCamera, pattern: str = "*",
                    **kwargs) -> "RawSequence":
        folder = Path(folder)
        if not folder.is_dir():
            raise DataFileError(folder, "raw frame folder not found")
        files = sorted(p for p in folder.glob(pattern) if p.is_file() and not p.name.startswith(".")
                       and not _is_documentation(p))
        if not files:
            raise DataFileError(folder, f"no files match {pattern!r}")
        return cls(files, camera, **kwargs)

    def depth(self, index: int) -> torch.Tensor:
        i = self._index(int(index))
        return _with_frame(read_raw_depth, i, self.files[i], self.camera.width, self.camera.height,
                           self.depth_scale, self.dtype)


def _with_frame(read, index: int, *args):
    """``read(*args)``, its FrameError tagged with the frame index."""
    try:
        return read(*args)
    except FrameError as exc:
        exc.frame = index
        raise


SOURCE_OPENERS: list = []  # filled by torchtrack.sensor.sources (RealSense, Azure Kinect, live)


def open_sequence(path: str | Path, camera: PinholeCamera | None = None, **kwargs) -> DepthSequence:
    """Open a sequence folder (camera.json inside), an .npy/.npz stack, a single 16-bit depth PNG
    (one frame) or a folder of raw frames.

    Stacks, PNGs and raw frames carry no intrinsics: pass ``camera`` (or put a camera.json beside them).
    Recordings and live cameras go to the openers in :data:`SOURCE_OPENERS` (:mod:`.sources`).
    """
    for opener in SOURCE_OPENERS:  # (spec, camera, max_frames) -> DepthSequence or None
        if (source := opener(path, camera, kwargs.get("max_frames"))) is not None:
            return source
    kwargs.pop("max_frames", None)
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, "not found (expected a sequence folder, an .npy/.npz stack, a 16-bit depth PNG "
                                  "or a folder of raw frames)")
    if path.is_dir() and (path / "camera.json").exists():
        return Sequence(path)
    is_stack, is_png = path.suffix in (".npy", ".npz"), path.suffix.lower() == ".png"
    if path.is_file() and not (is_stack or is_png):
        raise DataFileError(path, "not a sequence folder, an .npy/.npz stack, a 16-bit depth PNG or a folder of "
                                  "raw frames")
    if camera is None:
        sidecar = (path.parent if path.is_file() else path) / "camera.json"
        if not sidecar.exists():
            raise DataFileError(sidecar, "missing camera.json (intrinsics); pass camera=... for "
                                         "raw frames and npy/npz stacks")
        camera = read_camera_json(sidecar)
    if is_stack:
        a = read_stack(path, mmap=path.suffix == ".npy")
        return StackSequence(a, camera, stack_scale(a, kwargs.pop("depth_scale", None)), path, **kwargs)
    if is_png and path.is_file():
        scale = kwargs.pop("depth_scale", None)
        depth = read_depth_png(path, 0.001 if scale is None else scale, shape=camera.shape)
        return ArraySequence(torch.from_numpy(depth)[None], camera, source=path, **kwargs)
    return RawSequence.from_folder(path, camera, **kwargs)


# --------------------------------------------------------------------------- writing
class SequenceWriter:
    """Write a sequence atomically: frames go to a hidden temp folder, renamed into place on close.

    Use as a context manager; an exception inside discards the partial sequence::

        with SequenceWriter(path, camera) as w:
            for t, depth in enumerate(frames):
                w.append(depth, timestamp=t / 30)
    """

    def __init__(self, path: str | Path, camera: PinholeCamera, *, depth_scale: float = 0.001,
                 overwrite: bool = False, fps: float | None = None):
        self.path, self.camera, self.depth_scale = Path(path), camera, float(depth_scale)
        if self.path.exists() and not overwrite:
            raise TorchtrackError(f"{self.path} exists; pass overwrite=True to replace it")
        self.overwrite, self.fps = overwrite, fps
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"))
        (self._tmp / "depth").mkdir()
        self._timestamps: list[float | None] = []
        self._gt: GroundTruth | None = None
        self._closed = False

    def __enter__(self) -> "SequenceWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __len__(self) -> int:
        return len(self._timestamps)

    def append(self, depth_m, timestamp: float | None = None) -> None:
        """Add one frame: depth (H, W) metres (tensor or array), timestamp seconds."""
        if self._closed:
            raise TorchtrackError("SequenceWriter is closed")
        shape = tuple(depth_m.shape)
        if shape != self.camera.shape:
            raise TorchtrackError(f"frame {len(self)} is {shape}, camera is {self.camera.shape}")
        name = self._tmp / "depth" / f"{len(self):06d}.png"
        name.write_bytes(encode_depth_png(depth_m, self.depth_scale))
        self._timestamps.append(None if timestamp is None else float(timestamp))

    def set_ground_truth(self, ground_truth: GroundTruth) -> None:
        self._gt = ground_truth

    def abort(self) -> None:
        """Discard everything written so far."""
        self._closed = True
        shutil.rmtree(self._tmp, ignore_errors=True)

    def close(self) -> Path:
        """Write timestamps, ground truth and the manifest, then move the folder into place."""
        if self._closed:
            return self.path
        try:
            self._finish()
        except BaseException:
            self.abort()
            raise
        return self.path

    def _finish(self) -> None:
        n = len(self)
        given = [t for t in self._timestamps if t is not None]
        if given and len(given) != n:
            raise TorchtrackError("give a timestamp for every frame or for none")
        if given:
            (self._tmp / "timestamps.txt").write_text("".join(f"{t:.9f}\n" for t in given))
        if self._gt is not None:
            self._gt.check(n, self.path / "ground_truth.npz")
            save_npz_checked(self._tmp / "ground_truth.npz", self._gt.arrays())
        manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "num_frames": n,
                    "depth_scale": self.depth_scale, **self.camera.to_dict()}
        if self.fps is not None and not given:
            manifest["fps"] = float(self.fps)
        (self._tmp / "camera.json").write_text(json.dumps(manifest, indent=2) + "\n")
        self._closed = True
        self._move_into_place()

    def _move_into_place(self) -> None:
        old = None
        if self.path.exists():
            if not self.overwrite:
                shutil.rmtree(self._tmp, ignore_errors=True)
                raise TorchtrackError(f"{self.path} appeared while writing; not replacing it")
            old = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".old"))
            os.rmdir(old)
            os.replace(self.path, old)
        os.replace(self._tmp, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def write_sequence(path: str | Path, depth, camera: PinholeCamera, *, timestamps=None,
                   ground_truth: GroundTruth | None = None, depth_scale: float = 0.001,
                   overwrite: bool = False, fps: float | None = None) -> Path:
    """Write depth (T, H, W) metres as a sequence folder; returns its path."""
    with SequenceWriter(path, camera, depth_scale=depth_scale, overwrite=overwrite, fps=fps) as w:
        for i in range(len(depth)):
            w.append(depth[i], None if timestamps is None else float(timestamps[i]))
        if ground_truth is not None:
            w.set_ground_truth(ground_truth)
    return Path(path)

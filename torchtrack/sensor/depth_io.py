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
:class:`DataFileError` naming the file.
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

__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "Frame", "GroundTruth", "DepthSequence", "Sequence",
    "ArraySequence", "RawSequence", "SequenceWriter", "write_sequence", "open_sequence",
    "read_depth_png", "encode_depth_png", "load_depth_array", "read_raw_depth",
]

log = logging.getLogger(__name__)

FORMAT_NAME = "torchtrack-depth-sequence"
FORMAT_VERSION = 1
DEFAULT_FPS = 30.0
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


class Frame(NamedTuple):
    """index; timestamp seconds; depth (H, W) float32 metres, 0 = no return."""

    index: int
    timestamp: float
    depth: torch.Tensor


@dataclass(frozen=True)
class GroundTruth:
    """Optional per-sequence truth: pose (T, 31), joints (T, 51, 3), rest_vertices (P, 3), shape (S,)."""

    pose: np.ndarray | None = None
    joints: np.ndarray | None = None
    rest_vertices: np.ndarray | None = None
    shape: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=np.float32) for k, v in self.__dict__.items() if v is not None}

    def check(self, num_frames: int, source: str | Path) -> None:
        expect = {"pose": (num_frames, 31), "joints": (num_frames, 51, 3)}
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
def encode_depth_png(depth_m, depth_scale: float = 0.001) -> bytes:
    """depth (H, W) metres (tensor or array; <= 0 or non-finite = no return) -> 16-bit PNG bytes.

    Depths beyond 65535 * depth_scale cannot be stored and become 0 (no return).
    """
    import cv2

    d = depth_m.detach().cpu().double().numpy() if isinstance(depth_m, torch.Tensor) else np.asarray(depth_m, float)
    if d.ndim != 2:
        raise TorchtrackError(f"a depth frame must be (H, W), got {d.shape}")
    units = np.round(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0) / depth_scale)
    units[(units < 0) | (units > 65535)] = 0
    ok, buf = cv2.imencode(".png", units.astype(np.uint16))
    if not ok:
        raise TorchtrackError("OpenCV failed to encode a depth PNG")
    return buf.tobytes()


def read_depth_png(path: str | Path, depth_scale: float = 0.001,
                   shape: tuple[int, int] | None = None) -> np.ndarray:
    """A 16-bit depth PNG -> (H, W) float32 metres; checks signature, completeness, bit depth, size."""
    import cv2

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataFileError(path, f"cannot read depth PNG ({exc.strerror or exc})") from None
    if not data.startswith(_PNG_SIGNATURE):
        raise DataFileError(path, "not a PNG file (bad signature)")
    if _PNG_END not in data[-16:]:
        raise DataFileError(path, "PNG is truncated (no IEND chunk at the end)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataFileError(path, "PNG could not be decoded (corrupted data)")
    if img.dtype != np.uint16:
        bits = 8 * img.dtype.itemsize
        raise DataFileError(path, f"PNG is {bits}-bit; depth frames must be 16-bit single-channel "
                                  f"(value * depth_scale = metres)")
    if img.ndim != 2:
        raise DataFileError(path, f"PNG has {img.shape[2]} channels; depth frames must be single-channel")
    if shape is not None and img.shape != tuple(shape):
        raise DataFileError(path, f"frame is {img.shape[1]}x{img.shape[0]} (WxH) but the camera is "
                                  f"{shape[1]}x{shape[0]}")
    return (img.astype(np.float32) * np.float32(depth_scale))


def read_raw_depth(path: str | Path, width: int, height: int, depth_scale: float = 0.001,
                   dtype: str = "<u2") -> torch.Tensor:
    """A headerless raw frame (row-major, little-endian uint16 by default) -> (H, W) float32 metres."""
    path = Path(path)
    itemsize = np.dtype(dtype).itemsize
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DataFileError(path, f"cannot read raw depth frame ({exc.strerror or exc})") from None
    expected = width * height * itemsize
    if size != expected:
        raise DataFileError(path, f"raw frame has {size} bytes, expected {width}x{height}x{itemsize} = "
                                  f"{expected}; check width, height and dtype")
    a = np.fromfile(path, dtype=dtype).reshape(height, width)
    return torch.from_numpy(a.astype(np.float32) * np.float32(depth_scale))


def load_depth_array(path: str | Path, depth_scale: float | None = None,
                     key: str | None = None) -> torch.Tensor:
    """A .npy/.npz depth stack (T, H, W) or single frame (H, W) -> (T, H, W) float32 metres.

    Integer arrays are depth units times ``depth_scale`` (default 0.001: millimetres);
    float arrays are metres unless ``depth_scale`` is given. An .npz holds the stack
    under ``key`` (default: ``depth``, or its only array). Missing depth must be 0;
    NaN, inf or negative values are rejected.
    """
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, "depth array file not found")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                names = list(z.files)
                name = key or ("depth" if "depth" in names else (names[0] if len(names) == 1 else None))
                if name is None or name not in names:
                    raise DataFileError(path, f"npz holds {names}; say which is the depth stack (key=...)")
                a = z[name]
        else:
            a = np.load(path, allow_pickle=False)
    except DataFileError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise DataFileError(path, f"not a readable npy/npz array ({exc})") from None
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise DataFileError(path, f"depth stack must be (T, H, W) or (H, W), got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise DataFileError(path, f"depth stack has dtype {a.dtype}; expected integers or floats")
    if np.issubdtype(a.dtype, np.floating):
        bad = int((~np.isfinite(a)).sum())
        if bad:
            raise DataFileError(path, f"depth stack contains {bad} NaN/inf values; mark missing depth with 0")
    if (a < 0).any():
        raise DataFileError(path, "depth stack contains negative values")
    scale = depth_scale if depth_scale is not None else (0.001 if np.issubdtype(a.dtype, np.integer) else 1.0)
    return torch.from_numpy((a.astype(np.float64) * scale).astype(np.float32))


# ------------------------------------------------------------------------ sequences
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
            raise DataFileError(self.path, "sequence folder not found")
        if not manifest_path.exists():
            raise DataFileError(manifest_path, "missing camera.json (intrinsics); a sequence folder "
                                               "needs one, or open raw frames with camera=...")
        manifest = self._read_manifest(manifest_path)
        self.camera = PinholeCamera.from_dict(manifest, source=manifest_path)
        self.depth_scale = float(manifest.get("depth_scale", 0.001))
        self.files = sorted((self.path / "depth").glob("*.png"))
        declared = manifest.get("num_frames")
        if declared is not None and int(declared) != len(self.files):
            raise DataFileError(self.path / "depth", f"camera.json declares {declared} frames but "
                                                     f"{len(self.files)} PNGs are present")
        self.timestamps = self._read_timestamps(manifest, manifest_path)
        self._gt_path = self.path / "ground_truth.npz"

    @staticmethod
    def _read_manifest(path: Path) -> dict:
        try:
            manifest = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataFileError(path, f"not a readable JSON manifest ({exc})") from None
        if not isinstance(manifest, dict):
            raise DataFileError(path, "camera.json must hold a JSON object")
        if manifest.get("format", FORMAT_NAME) != FORMAT_NAME:
            raise DataFileError(path, f"format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
        if int(manifest.get("version", FORMAT_VERSION)) > FORMAT_VERSION:
            raise DataFileError(path, f"format version {manifest['version']} is newer than this reader "
                                      f"({FORMAT_VERSION})")
        return manifest

    def _read_timestamps(self, manifest: dict, manifest_path: Path) -> np.ndarray:
        n = len(self.files)
        ts_path = self.path / "timestamps.txt"
        if ts_path.exists():
            try:
                ts = np.atleast_1d(np.loadtxt(ts_path, dtype=np.float64, ndmin=1))
            except ValueError as exc:
                raise DataFileError(ts_path, f"timestamps must be one number (seconds) per line ({exc})") from None
            source: Path = ts_path
        elif "timestamps" in manifest:
            ts, source = np.asarray(manifest["timestamps"], dtype=np.float64), manifest_path
        else:
            return _default_timestamps(n, float(manifest.get("fps", DEFAULT_FPS)))
        if len(ts) != n:
            raise DataFileError(source, f"{len(ts)} timestamps for {n} frames")
        if not np.isfinite(ts).all():
            raise DataFileError(source, "timestamps contain NaN/inf")
        return ts

    def depth(self, index: int) -> torch.Tensor:
        i = self._index(int(index))
        return torch.from_numpy(read_depth_png(self.files[i], self.depth_scale, self.camera.shape))

    @property
    def ground_truth(self) -> GroundTruth | None:
        """The optional ground_truth.npz, validated; None when absent."""
        if not self._gt_path.exists():
            return None
        arrays = load_npz_checked(self._gt_path, what="ground truth")
        gt = GroundTruth(**{k: arrays[k] for k in ("pose", "joints", "rest_vertices", "shape") if k in arrays})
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
        files = sorted(p for p in folder.glob(pattern) if p.is_file() and not p.name.startswith("."))
        if not files:
            raise DataFileError(folder, f"no files match {pattern!r}")
        return cls(files, camera, **kwargs)

    def depth(self, index: int) -> torch.Tensor:
        i = self._index(int(index))
        return read_raw_depth(self.files[i], self.camera.width, self.camera.height,
                              self.depth_scale, self.dtype)


def open_sequence(path: str | Path, camera: PinholeCamera | None = None, **kwargs) -> DepthSequence:
    """Open a sequence folder (camera.json inside), an .npy/.npz stack, a single 16-bit depth PNG
    (one frame) or a folder of raw frames.

    Stacks, PNGs and raw frames carry no intrinsics: pass ``camera`` (or put a camera.json beside them).
    """
    path = Path(path)
    if path.is_dir() and (path / "camera.json").exists():
        return Sequence(path)
    if camera is None:
        sidecar = (path.parent if path.is_file() else path) / "camera.json"
        if not sidecar.exists():
            raise DataFileError(sidecar, "missing camera.json (intrinsics); pass camera=... for "
                                         "raw frames and npy/npz stacks")
        camera = PinholeCamera.load_json(sidecar)
    if path.suffix in (".npy", ".npz"):
        return ArraySequence(load_depth_array(path, kwargs.pop("depth_scale", None)), camera,
                             source=path, **kwargs)
    if path.suffix.lower() == ".png" and path.is_file():
        scale = kwargs.pop("depth_scale", None)
        depth = read_depth_png(path, 0.001 if scale is None else scale, shape=camera.shape)
        return ArraySequence(torch.from_numpy(depth)[None], camera, source=path, **kwargs)
    if path.is_dir():
        return RawSequence.from_folder(path, camera, **kwargs)
    raise DataFileError(path, "not a sequence folder, an .npy/.npz stack, a 16-bit depth PNG or a folder of "
                              "raw frames")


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

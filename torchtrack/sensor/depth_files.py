"""Single depth files: 16-bit PNG frames, headerless raw uint16 frames and npy/npz stacks,
read into float32 metres (the readers :mod:`.depth_io`'s sequences are made of).

A fault confined to one frame raises :class:`~.input_checks.FrameError`; a file that cannot be
used at all raises :class:`~torchtrack.errors.DataFileError`, both naming the file.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from ..errors import DataFileError, TorchtrackError
from .input_checks import FrameError, check_npy_size, frame_ok, frame_values

__all__ = ["encode_depth_png", "read_depth_png", "read_raw_depth", "read_stack", "stack_scale", "to_metres",
           "load_depth_array"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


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
    """A 16-bit depth PNG -> (H, W) float32 metres; checks signature, completeness, bit depth, size.

    Every problem raises :class:`FrameError` naming the file (and a reason code)."""
    path = Path(path)
    if path.is_dir():
        raise FrameError(path, "is a folder, expected a 16-bit depth PNG file", "unreadable")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameError(path, f"cannot read depth PNG ({exc.strerror or exc})", "unreadable") from None
    if not data:
        raise FrameError(path, "PNG file is empty (0 bytes)", "truncated")
    if not data.startswith(_PNG_SIGNATURE):
        raise FrameError(path, "not a PNG file (bad signature)", "corrupt")
    if _PNG_END not in data[-16:]:
        raise FrameError(path, "PNG is truncated (no IEND chunk at the end)", "truncated")
    img = _quiet_decode(data)
    if img is None:
        raise FrameError(path, "PNG could not be decoded (corrupted data)", "corrupt")
    if img.dtype != np.uint16:
        bits = 8 * img.dtype.itemsize
        raise FrameError(path, f"PNG is {bits}-bit; depth frames must be 16-bit single-channel "
                               f"(value * depth_scale = metres)", "bit_depth")
    if img.ndim != 2:
        raise FrameError(path, f"PNG has {img.shape[2]} channels; depth frames must be single-channel",
                         "bit_depth")
    if shape is not None and img.shape != tuple(shape):
        raise FrameError(path, f"frame is {img.shape[1]}x{img.shape[0]} (WxH) but the camera is "
                               f"{shape[1]}x{shape[0]}", "wrong_size")
    return (img.astype(np.float32) * np.float32(depth_scale))


def _quiet_decode(data: bytes):
    """cv2.imdecode without OpenCV's own log lines for broken data (the error says it)."""
    import cv2

    log_ = getattr(getattr(cv2, "utils", None), "logging", None)
    level = log_.getLogLevel() if log_ is not None else None
    try:
        if log_ is not None:
            log_.setLogLevel(log_.LOG_LEVEL_SILENT)
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    finally:
        if log_ is not None:
            log_.setLogLevel(level)


def read_raw_depth(path: str | Path, width: int, height: int, depth_scale: float = 0.001,
                   dtype: str = "<u2") -> torch.Tensor:
    """A headerless raw frame (row-major, little-endian uint16 by default) -> (H, W) float32 metres."""
    path = Path(path)
    itemsize = np.dtype(dtype).itemsize
    if path.is_dir():
        raise FrameError(path, "is a folder, expected a raw depth frame file", "unreadable")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise FrameError(path, f"cannot read raw depth frame ({exc.strerror or exc})", "unreadable") from None
    expected = width * height * itemsize
    if size != expected:
        raise FrameError(path, f"raw frame has {size} bytes, expected {width}x{height}x{itemsize} = "
                               f"{expected}; check width, height and dtype",
                         "truncated" if size < expected else "wrong_size")
    try:
        a = np.fromfile(path, dtype=dtype).reshape(height, width)
    except (OSError, ValueError) as exc:
        raise FrameError(path, f"cannot read raw depth frame ({exc})", "unreadable") from None
    return torch.from_numpy(a.astype(np.float32) * np.float32(depth_scale))


def read_stack(path: str | Path, key: str | None = None, mmap: bool = False) -> np.ndarray:
    """The raw depth stack (T, H, W) (or (1, H, W)) of an .npy/.npz file, structure checked
    (readable, no pickle, integer or float dtype, 2 or 3 dims); values are not looked at.
    ``mmap``: map an .npy instead of reading it (frames are read when used)."""
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, "depth array file not found")
    if path.is_dir():
        raise DataFileError(path, "is a folder, expected an .npy/.npz depth stack file")
    if path.stat().st_size == 0:
        raise DataFileError(path, "depth array file is empty (0 bytes)")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                names = list(z.files)
                name = key or ("depth" if "depth" in names else (names[0] if len(names) == 1 else None))
                if name is None or name not in names:
                    raise DataFileError(path, f"npz holds {names}; say which is the depth stack (key=...)")
                a = z[name]
        else:
            check_npy_size(path)
            a = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except DataFileError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        if "allow_pickle" in str(exc):
            raise DataFileError(path, "holds pickled Python objects, not a numeric depth array") from None
        raise DataFileError(path, f"not a readable npy/npz array ({exc})") from None
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise DataFileError(path, f"depth stack must be (T, H, W) or (H, W), got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise DataFileError(path, f"depth stack has dtype {a.dtype}; expected integers or floats")
    return a


def stack_scale(a: np.ndarray, depth_scale: float | None) -> float:
    return depth_scale if depth_scale is not None else (0.001 if np.issubdtype(a.dtype, np.integer) else 1.0)


def to_metres(a: np.ndarray, scale: float) -> torch.Tensor:
    return torch.from_numpy((np.asarray(a).astype(np.float64) * scale).astype(np.float32))


def load_depth_array(path: str | Path, depth_scale: float | None = None,
                     key: str | None = None) -> torch.Tensor:
    """A .npy/.npz depth stack (T, H, W) or single frame (H, W) -> (T, H, W) float32 metres.

    Integer arrays are depth units times ``depth_scale`` (default 0.001: millimetres);
    float arrays are metres unless ``depth_scale`` is given. An .npz holds the stack
    under ``key`` (default: ``depth``, or its only array). Missing depth must be 0;
    NaN, inf or negative values are rejected, naming the frames (:func:`open_sequence`
    instead loses only the frames that hold them).
    """
    a = read_stack(path, key)
    try:
        frame_values(a, path, None)
    except FrameError as exc:
        frames = [t for t in range(len(a)) if not frame_ok(a[t])]
        shown = ", ".join(map(str, frames[:10])) + (", ..." if len(frames) > 10 else "")
        raise DataFileError(path, f"{exc.problem} (frames {shown})") from None
    return to_metres(a, stack_scale(a, depth_scale))


# ------------------------------------------------------------------------ sequences

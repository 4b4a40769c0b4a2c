"""Atomic, pickle-free file writing and checked npz loading."""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import IO, Iterator, Mapping

import numpy as np

from .errors import DataFileError

CHECKSUM_KEY = "checksum_sha256"


def array_checksum(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes, in sorted key order."""
    h = hashlib.sha256()
    for key in sorted(k for k in arrays if k != CHECKSUM_KEY):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype.str).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temp file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; give them the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Stream a file into place: yields a handle on a temp file in the same folder, renamed to
    ``path`` when the block ends without an exception (removed otherwise). ``mode`` "w" or "wb"."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": "\n"})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_npz_checked(path: str | os.PathLike, arrays: Mapping[str, np.ndarray],
                     compressed: bool = True) -> Path:
    """Save arrays (no object dtypes) plus a content checksum, atomically."""
    import io

    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in arrays.items():
        if v.dtype == object:
            raise TypeError(f"array {k!r} has object dtype; npz files here load without pickle")
    arrays[CHECKSUM_KEY] = np.array(array_checksum(arrays))
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def load_npz_checked(path: str | os.PathLike, required: Mapping[str, int] | None = None,
                     what: str = "data file") -> dict[str, np.ndarray]:
    """Load an npz written by :func:`save_npz_checked`, verifying its checksum.

    ``required`` maps array names to their expected number of dimensions.
    Raises :class:`DataFileError` naming the file for every problem.
    """
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, f"{what} not found")
    if path.is_dir():
        raise DataFileError(path, f"is a folder, expected a {what} (.npz)")
    if path.stat().st_size == 0:
        raise DataFileError(path, f"{what} is empty (0 bytes)")
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic.startswith(b"\x93NUMPY"):
        raise DataFileError(path, f"{what} is a single .npy array, not an npz archive")
    if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        raise DataFileError(path, f"{what} is not an npz archive (unknown file format; truncated or corrupted?)")
    try:
        z = np.load(path, allow_pickle=False)
        with z:
            arrays = {k: z[k] for k in z.files}
    except DataFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, zlib.error, KeyError) as exc:
        if "allow_pickle" in str(exc):
            raise DataFileError(path, f"{what} holds pickled Python objects; torchtrack files load without "
                                      "pickle") from None
        raise DataFileError(path, f"{what} is truncated or not an npz archive ({exc})") from None
    if CHECKSUM_KEY not in arrays:
        raise DataFileError(path, f"{what} carries no checksum")
    stored = str(arrays[CHECKSUM_KEY])
    if array_checksum(arrays) != stored:
        raise DataFileError(path, f"{what} is corrupted: checksum mismatch")
    for key, ndim in (required or {}).items():
        if key not in arrays:
            raise DataFileError(path, f"{what} lacks array {key!r}")
        if arrays[key].ndim != ndim:
            raise DataFileError(path, f"{what}: array {key!r} has {arrays[key].ndim} dims, expected {ndim}")
    return arrays


def write_ply(path: str | os.PathLike, vertices, faces, vertex_colors=None) -> Path:
    """Write a triangle mesh as binary PLY, atomically. vertices (P, 3) metres, faces (F, 3),
    optional vertex_colors (P, 3|4) uint8."""
    import trimesh

    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces, dtype=np.int64)
    mesh = trimesh.Trimesh(v, f, vertex_colors=vertex_colors, process=False)
    return atomic_write_bytes(path, mesh.export(file_type="ply"))


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an image (H, W) or (H, W, 3) RGB uint8/uint16 as PNG, atomically."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> BGR for OpenCV
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ValueError(f"could not encode {path} as PNG")
    return atomic_write_bytes(path, buf.tobytes())


def colorize_depth(depth: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """Depth (H, W) metres -> RGB uint8 (red near, blue far, black = no return)."""
    import cv2

    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = d[valid].min() if near is None else near
    hi = d[valid].max() if far is None else far
    t = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = cv2.applyColorMap((255 * (1 - t)).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    rgb[~valid] = 0
    return rgb

"""What ``torchtrack track`` keeps on disk while it runs, and how a run resumes.

Layout of ``--out`` during a run::

    run.json                 the run's settings and input fingerprints (written first)
    chunks/chunk_00000.npz   frames 0..C-1 of the run, C = --chunk (default 50)
    chunks/chunk_00001.npz   ...

Every chunk is one pickle-free, checksummed npz written atomically (temp file, then
rename) as soon as its last frame is tracked. It holds the same per-frame arrays as
``tracking.npz`` for its frames (:data:`PER_FRAME`), the stage times and wall time spent
on them, ``complete`` (all its frames are in), and for a complete chunk a checkpoint of
the tracker's state after its last frame (:mod:`torchtrack.track.checkpoint`, arrays
prefixed ``state.`` and ``state_json``). On Ctrl-C, ``--strict`` or an error the frames
of the chunk being filled are written too, as an incomplete chunk. After a kill or a full
disk every chunk written is readable on its own (``numpy.load(path, allow_pickle=False)``),
so at most C - 1 tracked frames are lost.

``--resume`` reads ``run.json`` (the settings must match), keeps the complete chunks that
follow each other and verify, restores the tracker from the last one's checkpoint and
continues with the next frame (the frames of an incomplete chunk are tracked again: the
tracker may have been stopped inside a frame). The tracker's state is restored exactly, so
a resumed run writes the same results as an uninterrupted one (bit for bit on the same
machine and thread count; tested).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataFileError, TorchtrackError
from ..io_utils import atomic_write_text, load_npz_checked, save_npz_checked
from ..sensor.input_checks import FRAME_FAULTS
from . import UsageError

log = logging.getLogger(__name__)

RUN_FORMAT = "torchtrack-track-run"
RUN_VERSION = 1
#: Per-frame arrays of a chunk and of tracking.npz, in this order.
PER_FRAME = ("frames", "timestamps", "pose", "joints", "joints_camera", "T_cam_from_world_per_frame",
             "confidence", "lost", "score", "source", "lost_reason", "lost_problem", "joint_confidence")
#: Why a frame is lost: the readers' faults plus the tracker's own two.
LOST_REASONS = {**FRAME_FAULTS,
                "no_person": "nobody in view (the tracker found no person in the frame)",
                "poor_fit": "the fit stayed poor for several frames in a row (the track may be wrong)"}


@dataclass
class FrameRow:
    """One frame of the run: frame index, time (s), pose (31,), joints and joints_camera (51, 3)
    metres, T (4, 4) T_cam_from_world, confidence, lost, score (m), source, and for a lost frame
    its reason (a key of :data:`LOST_REASONS`) and the problem in words (empty when tracked), and
    the per-joint confidence (51,) (:mod:`torchtrack.export.joint_confidence`; None: zeros)."""

    frame: int
    time: float
    pose: np.ndarray
    joints: np.ndarray
    joints_camera: np.ndarray
    T: np.ndarray
    confidence: float
    lost: bool
    score: float
    source: str
    lost_reason: str = ""
    lost_problem: str = ""
    joint_confidence: np.ndarray | None = None


def _joint_confidence(r: FrameRow) -> np.ndarray:
    return np.zeros(51, np.float32) if r.joint_confidence is None else np.asarray(r.joint_confidence, np.float32)


def rows_to_arrays(rows: list[FrameRow]) -> dict[str, np.ndarray]:
    """The :data:`PER_FRAME` arrays of ``rows``."""
    return {"frames": np.asarray([r.frame for r in rows], np.int64),
            "timestamps": np.asarray([r.time for r in rows], np.float64),
            "pose": np.stack([r.pose for r in rows]).astype(np.float32),
            "joints": np.stack([r.joints for r in rows]).astype(np.float32),
            "joints_camera": np.stack([r.joints_camera for r in rows]).astype(np.float32),
            "T_cam_from_world_per_frame": np.stack([r.T for r in rows]).astype(np.float64),
            "confidence": np.asarray([r.confidence for r in rows], np.float32),
            "lost": np.asarray([r.lost for r in rows], bool),
            "score": np.asarray([r.score for r in rows], np.float32),
            "source": np.asarray([r.source for r in rows], dtype=str),
            "lost_reason": np.asarray([r.lost_reason for r in rows], dtype=str),
            "lost_problem": np.asarray([r.lost_problem for r in rows], dtype=str),
            "joint_confidence": np.stack([_joint_confidence(r) for r in rows])}


def arrays_to_rows(arrays: dict[str, np.ndarray]) -> list[FrameRow]:
    """The frames of a chunk's arrays as :class:`FrameRow` (to continue a partial chunk)."""
    return [FrameRow(int(arrays["frames"][i]), float(arrays["timestamps"][i]), arrays["pose"][i],
                     arrays["joints"][i], arrays["joints_camera"][i], arrays["T_cam_from_world_per_frame"][i],
                     float(arrays["confidence"][i]), bool(arrays["lost"][i]), float(arrays["score"][i]),
                     str(arrays["source"][i]), str(arrays["lost_reason"][i]), str(arrays["lost_problem"][i]),
                     arrays["joint_confidence"][i] if "joint_confidence" in arrays else None)
            for i in range(len(arrays["frames"]))]


def fingerprint(*parts) -> str:
    """SHA-256 over the bytes / text of ``parts`` (arrays, tensors, strings)."""
    h = hashlib.sha256()
    for p in parts:
        if hasattr(p, "detach"):
            p = p.detach().cpu().numpy()
        h.update(np.ascontiguousarray(p).tobytes() if isinstance(p, np.ndarray) else str(p).encode())
    return h.hexdigest()


class RunStore:
    """The chunk files and run manifest of one ``--out`` folder (see the module docstring)."""

    def __init__(self, out: Path, chunk: int):
        self.out, self.chunk = Path(out), int(chunk)
        self.dir = self.out / "chunks"
        self.manifest = self.out / "run.json"

    def path(self, k: int) -> Path:
        return self.dir / f"chunk_{k:05d}.npz"

    def files(self) -> list[Path]:
        return sorted(self.dir.glob("chunk_*.npz")) if self.dir.is_dir() else []

    # ------------------------------------------------------------------ start / resume
    def start(self, settings: dict) -> None:
        """A fresh run: remove a previous run's chunks, write the manifest."""
        self.remove_temporaries()
        old = self.files()
        if old:
            log.warning("%s: removing %d chunks of a previous run (use --resume to continue it)", self.dir, len(old))
        for p in old:
            p.unlink()
        self._write_manifest(settings)

    def _write_manifest(self, settings: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        doc = {"format": RUN_FORMAT, "version": RUN_VERSION, "settings": settings}
        atomic_write_text(self.manifest, json.dumps(doc, indent=2) + "\n")

    def resume(self, settings: dict) -> tuple[int, dict | None]:
        """(number of chunks kept, the last kept chunk's arrays or None) for ``--resume``;
        :class:`UsageError` when there is nothing to resume or the settings differ. Chunks
        after the first gap, bad file or partial chunk are removed."""
        self.remove_temporaries()
        if not self.manifest.is_file():
            raise UsageError(f"nothing to resume in {self.out}: no run.json (run without --resume)")
        try:
            doc = json.loads(self.manifest.read_text())
            old = doc["settings"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DataFileError(self.manifest, f"not a readable run manifest ({exc})") from None
        if doc.get("format") != RUN_FORMAT or doc.get("version") != RUN_VERSION:
            raise DataFileError(self.manifest, f"not a {RUN_FORMAT} manifest of version {RUN_VERSION}")
        differ = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
        if differ:
            shown = "; ".join(f"{k}: was {old.get(k)!r}, now {settings.get(k)!r}" for k in differ)
            raise UsageError(f"--resume: the run in {self.out} was made with other settings or inputs ({shown}); "
                             "give the same options, or run without --resume to start over")
        kept, last = 0, None
        for k, p in enumerate(self.files()):
            if p != self.path(k):
                break
            try:
                arrays = load_npz_checked(p, what="track chunk")
            except DataFileError as exc:
                log.warning("%s; resuming before it", exc)
                break
            full = last is None or len(last["frames"]) == self.chunk
            if int(arrays["first_position"]) != k * self.chunk or not bool(arrays["complete"]) or not full:
                break
            kept, last = k + 1, arrays
        for p in self.files()[kept:]:
            p.unlink()
        return kept, last

    def remove_temporaries(self) -> None:
        """Temp files of writes that a kill interrupted."""
        for p in self.dir.glob(".chunk_*.tmp") if self.dir.is_dir() else ():
            p.unlink()

    # ------------------------------------------------------------------ chunks
    def write(self, k: int, rows: list[FrameRow], stage_ms: dict[str, float], wall_s: float,
              state: tuple[dict, dict] | None) -> Path:
        """Chunk ``k``: rows, the stage-time sums (ms) and wall time spent on them, and the
        tracker state after its last frame (None: an incomplete chunk), atomically; a failed
        write names the file and the frames that are safe."""
        arrays = rows_to_arrays(rows)
        arrays.update({"first_position": np.array(k * self.chunk), "wall_s": np.array(wall_s),
                       "stage_names": np.asarray(list(stage_ms), dtype=str),
                       "stage_ms_sum": np.asarray(list(stage_ms.values()), np.float64),
                       "complete": np.array(state is not None)})
        if state is not None:
            arrays["state_json"] = np.array(json.dumps(state[1]))
            arrays.update({f"state.{key}": v for key, v in state[0].items()})
        path = self.path(k)
        try:
            return save_npz_checked(path, arrays)
        except OSError as exc:
            raise TorchtrackError(f"{path}: cannot write the results of frames {rows[0].frame}-{rows[-1].frame} "
                                  f"({exc.strerror or exc}); the {k * self.chunk} frames before them are on disk "
                                  "in complete chunks: free space and run again with --resume") from None

    def load(self, k: int) -> dict[str, np.ndarray]:
        return load_npz_checked(self.path(k), what="track chunk")


def chunk_state(arrays: dict[str, np.ndarray]) -> tuple[dict, dict]:
    """The tracker checkpoint (arrays, description) stored in a chunk."""
    state = {k[len("state."):]: v for k, v in arrays.items() if k.startswith("state.")}
    return state, json.loads(str(arrays["state_json"]))

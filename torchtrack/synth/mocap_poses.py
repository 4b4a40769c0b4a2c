"""The shipped real-motion pose set: CMU mocap retargeted onto our 31 DoF and thinned in pose space.

The asset ``torchtrack/assets/mocap_poses.npz`` is package data (it ships inside the
package, so it is found the same way in an editable install, a wheel or a source tree:
next to this package, via :mod:`importlib.resources`); ``$TORCHTRACK_MOCAP_POSES`` or the
``path`` argument point elsewhere. It is rebuilt from ``../shared/data`` by
``scripts/build_mocap_poses.py``; provenance, licence and the CMU acknowledgement are in
``torchtrack/assets/README.md``.

Every pose records its CMU subject, so that benchmarks can keep test subjects out of a
database (the shipped set holds subjects 1, 3 and 6; 7 and 131 are held out for testing).

npz format (pickle-free, checksummed by :func:`torchtrack.io_utils.save_npz_checked`):

==================== =========== ============================================================
 poses                (N, 31) f4  31-DoF poses (:mod:`torchtrack.body.skeleton`), root_tx/ty = 0,
                                  root_tz grounded on the mean body, root_yaw in [-pi, pi)
 lift                 (N,) f4     the source's jump lift above its standing level, metres
 subject              (N,) i2     CMU subject number
 trial                (N,) i2     index into trial_names
 frame                (N,) i4     frame of the pose in its imported trial (at ``fps``)
 trial_names          (K,) str    e.g. "006_01"
 trial_descriptions   (K,) str    CMU's description of each trial
 trial_frames         (K,) i4     frames imported from each trial (before thinning)
 dof_names            (31,) str   the DoF layout the poses were made for
 fps                  () f8       import rate, frames per second
 min_distance         () f8       thinning radius: RMS over nine mean-body joints, metres
 format_version       () i4       :data:`FORMAT_VERSION`
==================== =========== ============================================================

Shapes: N poses, K trials.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from ..body import skeleton as sk
from ..errors import DataFileError
from ..io_utils import load_npz_checked, save_npz_checked

FORMAT_VERSION = 1
ASSET_NAME = "mocap_poses.npz"
_REQUIRED = {"poses": 2, "lift": 1, "subject": 1, "trial": 1, "frame": 1, "trial_names": 1,
             "trial_descriptions": 1, "trial_frames": 1, "dof_names": 1, "fps": 0, "min_distance": 0,
             "format_version": 0}


@dataclass(frozen=True)
class MocapPoses:
    """A real-motion pose set: poses (N, 31) float32 radians/metres, lift (N,) metres, subject (N,)
    int64 CMU subject, trial (N,) int64 index into ``trial_names``, frame (N,) int64 frame in the
    imported trial; trial_names, trial_descriptions (K,); fps (import rate); min_distance (the
    thinning radius, metres); path (the file it came from)."""

    poses: torch.Tensor
    lift: torch.Tensor
    subject: torch.Tensor
    trial: torch.Tensor
    frame: torch.Tensor
    trial_names: tuple[str, ...]
    trial_descriptions: tuple[str, ...]
    fps: float
    min_distance: float
    path: str = ""

    @property
    def num_poses(self) -> int:
        return int(self.poses.shape[0])

    @property
    def subjects(self) -> tuple[int, ...]:
        """The distinct subjects present, ascending."""
        return tuple(int(s) for s in torch.unique(self.subject).tolist())

    def select(self, keep: torch.Tensor) -> "MocapPoses":
        """The poses at indices or mask ``keep`` (trial names kept whole)."""
        return MocapPoses(self.poses[keep], self.lift[keep], self.subject[keep], self.trial[keep], self.frame[keep],
                          self.trial_names, self.trial_descriptions, self.fps, self.min_distance, self.path)


def asset_path() -> Path:
    """``$TORCHTRACK_MOCAP_POSES`` if set, else the packaged ``torchtrack/assets/mocap_poses.npz``."""
    env = os.environ.get("TORCHTRACK_MOCAP_POSES")
    if env:
        return Path(env)
    return Path(str(resources.files("torchtrack") / "assets" / ASSET_NAME))


def load_mocap_poses(subjects: Iterable[int] | None = None, path: str | os.PathLike | None = None) -> MocapPoses:
    """The shipped pose set (or ``path``), optionally only the poses of CMU ``subjects``.

    Raises :class:`DataFileError` naming the file when it is missing, corrupted, made for another
    DoF layout or format version, or when a requested subject is not in it.
    """
    path = Path(path) if path is not None else asset_path()
    a = load_npz_checked(path, _REQUIRED, what="mocap pose set")
    _validate(a, path)
    out = MocapPoses(torch.from_numpy(a["poses"].astype(np.float32)), torch.from_numpy(a["lift"].astype(np.float32)),
                     torch.from_numpy(a["subject"].astype(np.int64)), torch.from_numpy(a["trial"].astype(np.int64)),
                     torch.from_numpy(a["frame"].astype(np.int64)), tuple(str(s) for s in a["trial_names"]),
                     tuple(str(s) for s in a["trial_descriptions"]), float(a["fps"]), float(a["min_distance"]),
                     str(path))
    if subjects is None:
        return out
    wanted = sorted({int(s) for s in subjects})
    absent = [s for s in wanted if s not in out.subjects]
    if absent:
        raise DataFileError(path, f"mocap pose set holds subjects {list(out.subjects)}, not {absent}")
    return out.select(torch.isin(out.subject, torch.tensor(wanted, dtype=torch.int64)))


def _validate(a: dict[str, np.ndarray], path: Path) -> None:
    def fail(problem: str):
        raise DataFileError(path, f"mocap pose set: {problem}")

    if int(a["format_version"]) != FORMAT_VERSION:
        fail(f"format version {int(a['format_version'])}, this torchtrack reads {FORMAT_VERSION}")
    if tuple(str(s) for s in a["dof_names"]) != sk.DOF_NAMES:
        fail("made for another DoF layout (dof_names differ from torchtrack.body.skeleton); rebuild it with "
             "scripts/build_mocap_poses.py")
    n, k = a["poses"].shape[0], a["trial_names"].shape[0]
    if a["poses"].shape[1] != sk.NUM_DOF:
        fail(f"poses have {a['poses'].shape[1]} columns, expected {sk.NUM_DOF}")
    for key in ("lift", "subject", "trial", "frame"):
        if a[key].shape[0] != n:
            fail(f"{key} has {a[key].shape[0]} rows, poses {n}")
    for key in ("trial_descriptions", "trial_frames"):
        if a[key].shape[0] != k:
            fail(f"{key} has {a[key].shape[0]} rows, trial_names {k}")
    if n and (a["trial"].min() < 0 or a["trial"].max() >= k):
        fail("trial index out of range")
    if not np.isfinite(a["poses"]).all() or not np.isfinite(a["lift"]).all():
        fail("poses or lift contain NaN or inf")


def save_mocap_poses(path: str | os.PathLike, poses: MocapPoses, trial_frames: np.ndarray) -> Path:
    """Write ``poses`` (the format of the module docstring) atomically; trial_frames (K,) int."""
    return save_npz_checked(path, {
        "poses": poses.poses.numpy().astype(np.float32), "lift": poses.lift.numpy().astype(np.float32),
        "subject": poses.subject.numpy().astype(np.int16), "trial": poses.trial.numpy().astype(np.int16),
        "frame": poses.frame.numpy().astype(np.int32), "trial_names": np.array(poses.trial_names, dtype=str),
        "trial_descriptions": np.array(poses.trial_descriptions, dtype=str),
        "trial_frames": np.asarray(trial_frames, dtype=np.int32), "dof_names": np.array(sk.DOF_NAMES, dtype=str),
        "fps": np.float64(poses.fps), "min_distance": np.float64(poses.min_distance),
        "format_version": np.int32(FORMAT_VERSION)})

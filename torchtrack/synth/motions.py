"""Procedural motion library: 31-DoF pose sequences for the benchmark's four difficulty classes.

A motion is built from *primitives* (see :mod:`torchtrack.synth.primitives`, where
every motion is documented): each writes keyframes into a :class:`~.keytrack.KeyTrack`, the
keyframes of a whole sequence are interpolated with a shape-preserving cubic
(PCHIP: C1, never overshoots its keyframes, so every frame stays within the
keyframes' range and hence within :func:`skeleton.dof_limits`), and the result
is *grounded*: the pelvis height ``root_tz`` is set so that the lowest foot joint
stands at its rest height above the floor (z = 0), plus an explicit ``lift``
channel for jumps, and the pelvis is moved horizontally so that planted feet do
not slide (``anchor_l``/``anchor_r`` channels, 0..1).

Classes (paper Sect. IV-B): D1 easy (standing, slow arm raises, bending), D2
simple arm and leg motions (waving, arm circles, leg raises, squats), D3 fast
(kicking, jumping jack, punching, jumping), D4 very hard (sitting down on a box
and standing up, walking in a circle, rotating in place, facing away). A seed
varies amplitudes, speeds, pauses, sides and the order of the primitives, so
take 1 and take 2 of a class differ.

World frame: metres, +Z up, the person stands at the origin facing -Y (towards
a camera at (0, -2.6, 1)); ``root_yaw = pi`` faces away. Frame rate 30 fps by
default. Shapes: T frames, C channels (31 DoF + lift + two anchors).
"""

from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..body import skeleton as sk
from ..errors import DataFileError, TorchtrackError
from ..io_utils import load_npz_checked, save_npz_checked
from .keytrack import CHANNELS, EXTRA_CHANNELS, KeyTrack  # noqa: F401  (re-exported: the motion API)
from .primitives import CLASS_DESCRIPTIONS, CLASS_PRIMITIVES, build_keytrack

log = logging.getLogger(__name__)

FOOT_JOINTS = ("foot_l", "ball_l", "foot_r", "ball_r")
MOTION_FORMAT_VERSION = 1


@dataclass(frozen=True)
class Motion:
    """A pose sequence: poses (T, 31) float32, fps, one label per frame (T,), lift (T,) metres.

    ``lift`` is the height of the lowest foot joint above its grounded height (jumps):
    :func:`ground_poses` re-grounds the poses for another body with it.
    """

    poses: torch.Tensor
    fps: float
    labels: tuple[str, ...]
    lift: torch.Tensor
    difficulty: str = ""
    seed: int | None = None
    name: str = ""

    def __post_init__(self) -> None:
        T = self.poses.shape[0]
        if self.poses.ndim != 2 or self.poses.shape[1] != sk.NUM_DOF:
            raise TorchtrackError(f"motion poses must be (T, {sk.NUM_DOF}), got {tuple(self.poses.shape)}")
        if len(self.labels) != T or tuple(self.lift.shape) != (T,):
            raise TorchtrackError(f"motion of {T} frames has {len(self.labels)} labels, lift {tuple(self.lift.shape)}")

    @property
    def num_frames(self) -> int:
        return self.poses.shape[0]

    @property
    def duration(self) -> float:
        """Seconds covered by the frames (T / fps)."""
        return self.num_frames / self.fps

    def segments(self) -> list[tuple[str, int, int]]:
        """Runs of equal labels as (label, start, stop) frame ranges (stop exclusive)."""
        out: list[tuple[str, int, int]] = []
        for t, lab in enumerate(self.labels):
            if out and out[-1][0] == lab:
                out[-1] = (lab, out[-1][1], t + 1)
            else:
                out.append((lab, t, t + 1))
        return out

    def save(self, path: str | os.PathLike) -> Path:
        """Write a ``.motion.npz`` file (pickle-free, checksummed)."""
        return save_npz_checked(path, {
            "format_version": np.array(MOTION_FORMAT_VERSION), "poses": self.poses.detach().cpu().float().numpy(),
            "fps": np.array(float(self.fps)), "labels": np.array(self.labels, dtype=str),
            "lift": self.lift.detach().cpu().float().numpy(), "difficulty": np.array(self.difficulty),
            "seed": np.array(-1 if self.seed is None else int(self.seed)), "name": np.array(self.name)})

    @classmethod
    def load(cls, path: str | os.PathLike) -> Motion:
        a = load_npz_checked(path, {"poses": 2, "fps": 0, "labels": 1, "lift": 1}, what="motion file")
        if int(a.get("format_version", -1)) != MOTION_FORMAT_VERSION:
            raise DataFileError(path, f"motion file version {int(a.get('format_version', -1))}, "
                                      f"this torchtrack reads {MOTION_FORMAT_VERSION}")
        if a["poses"].shape[1:] != (sk.NUM_DOF,):
            raise DataFileError(path, f"motion poses are {a['poses'].shape}, expected (T, {sk.NUM_DOF})")
        seed = int(a["seed"])
        return cls(torch.from_numpy(a["poses"].copy()), float(a["fps"]), tuple(str(s) for s in a["labels"]),
                   torch.from_numpy(a["lift"].copy()), str(a["difficulty"]), None if seed < 0 else seed,
                   str(a["name"]))


# ---------------------------------------------------------------------------- grounding
def posed_joints(model, rest_vertices: torch.Tensor, poses: torch.Tensor, chunk: int = 1024,
                 rest_joints: torch.Tensor | None = None):
    """Joints (T, 51, 3) and global joint rotations (T, 51, 3, 3) of rest vertices (P, 3) posed by (T, 31).

    Joints-only forward kinematics (no skinning), from the rest joints the model regresses
    (or ``rest_joints`` (1, 51, 3) when given).
    """
    if rest_joints is None:
        rest_joints = model.rest_joints(rest_vertices.to(model.template)[None])
    joints, rots = [], []
    for i in range(0, poses.shape[0], chunk):
        q = poses[i:i + chunk].to(model.template)
        k = model.pose_joints(rest_joints, q)
        joints.append(k.positions)
        rots.append(k.rotations)
    return torch.cat(joints), torch.cat(rots)


def ground_height(model, rest_vertices: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """root_tz (T,) that puts the lowest foot joint of each pose (T, 31) at its rest height above z = 0.

    A foot joint's rest height is its rest z minus the rest mesh's lowest z (the sole),
    so the grounded rest pose stands with its soles on the floor.
    """
    q = poses.clone()
    q[:, 2] = 0.0
    joints, _ = posed_joints(model, rest_vertices, q)
    rest = model.rest_joints(rest_vertices.to(model.template)[None])[0]
    idx = [sk.JOINT_NAMES.index(n) for n in FOOT_JOINTS]
    floor = rest_vertices[:, 2].min().to(rest)
    clearance = joints[:, idx, 2] - (rest[idx, 2] - floor)
    return -clearance.min(dim=1).values.to(poses)


def ground_poses(model, rest_vertices: torch.Tensor, poses: torch.Tensor, lift: torch.Tensor) -> torch.Tensor:
    """Poses (T, 31) with root_tz re-grounded for the body ``rest_vertices`` (P, 3), plus ``lift`` (T,)."""
    out = poses.clone()
    out[:, 2] = ground_height(model, rest_vertices, poses) + lift.to(poses)
    return out


def lift_of(model, rest_vertices: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """Height (T,) of each pose (T, 31) above its grounded height (negative: feet below the floor)."""
    return poses[:, 2] - ground_height(model, rest_vertices, poses)


def _foot_points(joints: torch.Tensor) -> torch.Tensor:
    """Per side, the midpoint of ankle and ball joints (T, 2, 3) (left, right)."""
    ix = lambda n: sk.JOINT_NAMES.index(n)
    left = 0.5 * (joints[:, ix("foot_l")] + joints[:, ix("ball_l")])
    right = 0.5 * (joints[:, ix("foot_r")] + joints[:, ix("ball_r")])
    return torch.stack([left, right], 1)


def anchor_feet(model, rest_vertices: torch.Tensor, poses: torch.Tensor, anchors: torch.Tensor,
                neutral: torch.Tensor | None = None) -> torch.Tensor:
    """Shift the pelvis horizontally so that anchored feet stay where the neutral stance puts them.

    anchors (T, 2) weights of the left and right foot (sum <= 1): the root moves by
    ``sum_s w_s (g_s - f_s)`` where f_s is foot s of the pose and g_s that of the
    neutral stance ``neutral`` (31,) (default zeros) with the frame's root_tx, root_ty
    and root_yaw. Returns poses (T, 31).
    """
    ref = torch.zeros_like(poses) if neutral is None else neutral.to(poses).expand_as(poses).clone()
    ref[:, [0, 1, 3]] = poses[:, [0, 1, 3]]
    f = _foot_points(posed_joints(model, rest_vertices, poses)[0])
    g = _foot_points(posed_joints(model, rest_vertices, ref)[0])
    delta = (anchors.to(f)[..., None] * (g - f)).sum(1)
    out = poses.clone()
    out[:, :2] += delta[:, :2].to(poses)
    return out


# ---------------------------------------------------------------------------- generation
@functools.lru_cache(maxsize=1)
def default_model():
    """The packaged body model, loaded once (what motions are grounded with by default)."""
    from ..body import BodyModel
    return BodyModel.load()


@dataclass(frozen=True)
class MotionClass:
    """A difficulty class: name ("D1".."D4"), description, names of its primitives."""

    name: str
    description: str
    primitives: tuple[str, ...] = field(default_factory=tuple)


def _classes() -> dict[str, MotionClass]:
    return {d: MotionClass(d, CLASS_DESCRIPTIONS[d], tuple(p)) for d, p in CLASS_PRIMITIVES.items()}


MOTION_CLASSES: dict[str, MotionClass] = _classes()


def generate_motion(difficulty: str, seconds: float, seed: int, fps: float = 30.0, model=None,
                    rest_vertices: torch.Tensor | None = None, primitives=None) -> Motion:
    """A procedural motion of class ``difficulty`` ("D1".."D4"), ``seconds`` long, at ``fps``.

    Deterministic per ``(difficulty, seconds, seed, fps)``. ``primitives`` restricts the
    class's primitives to the named ones (e.g. ``("walk_circle",)``). Grounding and foot anchoring use
    ``rest_vertices`` (P, 3) (default: the model's mean body); :func:`ground_poses`
    re-grounds the result for another body. Returns :class:`Motion` with poses (T, 31),
    T = round(seconds * fps).
    """
    if difficulty not in MOTION_CLASSES:
        raise TorchtrackError(f"unknown difficulty {difficulty!r}; choose one of {', '.join(MOTION_CLASSES)}")
    if not seconds > 0 or not fps > 0:
        raise TorchtrackError(f"seconds and fps must be positive, got {seconds}, {fps}")
    T = max(1, round(seconds * fps))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(difficulty[1:])]))
    if primitives is not None:
        unknown = set(primitives) - set(MOTION_CLASSES[difficulty].primitives)
        if unknown or not primitives:
            raise TorchtrackError(f"class {difficulty} has primitives {', '.join(MOTION_CLASSES[difficulty].primitives)}; "
                                  f"got {', '.join(sorted(unknown)) or 'none'}")
    track = build_keytrack(difficulty, T / fps, rng, primitives)
    channels, labels = track.sample(fps, T)
    model = default_model() if model is None else model
    rest = model.template if rest_vertices is None else rest_vertices
    ch = torch.as_tensor(channels, dtype=torch.float32)
    poses, lift, anchors = ch[:, :sk.NUM_DOF], ch[:, sk.NUM_DOF], ch[:, sk.NUM_DOF + 1:]
    with torch.no_grad():
        neutral = torch.as_tensor(track.neutral[:sk.NUM_DOF], dtype=torch.float32)
        poses = anchor_feet(model, rest, poses, anchors, neutral)
        poses = ground_poses(model, rest, poses, lift)
    lo, hi = sk.dof_limits()
    poses = torch.maximum(torch.minimum(poses, hi), lo)
    return Motion(poses.contiguous(), float(fps), labels, lift.contiguous(), difficulty, int(seed),
                  f"{difficulty}_s{seed}")


def take_seed(seed: int, take: int, difficulty: str) -> int:
    """The seed of take ``take`` of a class (distinct per take and class)."""
    ss = np.random.SeedSequence([int(seed), int(take), int(difficulty[1:]), 7919])
    return int(ss.generate_state(1)[0] & 0x7FFFFFFF)


def motion_library(take: int, seconds_per_class: float = 20.0, seed: int = 0, fps: float = 30.0,
                   model=None) -> dict[str, Motion]:
    """One motion per class for take ``take`` (1 = database, 2 = evaluation in the paper's split)."""
    out = {}
    for d in MOTION_CLASSES:
        m = generate_motion(d, seconds_per_class, take_seed(seed, take, d), fps, model)
        out[d] = Motion(m.poses, m.fps, m.labels, m.lift, d, m.seed, f"{d}_take{take}")
    return out

"""BVH motion capture files: reader (any channel order), forward kinematics, writer for 31-DoF motions.

Reading: ``HIERARCHY`` (one ``ROOT``, ``JOINT``s, ``End Site``s, ``OFFSET``,
``CHANNELS`` with any order of ``X/Y/Zposition`` and ``X/Y/Zrotation``) and
``MOTION`` (``Frames:``, ``Frame Time:``, one line of channel values per frame).
Conventions used by :func:`forward_kinematics` (the common ones, e.g. CMU, Blender):

* a joint's local rotation is the product of its rotation channels in the listed
  order, ``Zrotation Xrotation Yrotation`` meaning ``R = Rz @ Rx @ Ry`` (degrees);
* a joint with position channels uses them as its local translation (axes without
  a channel keep the ``OFFSET`` value); other joints are translated by ``OFFSET``;
* ``g_j = g_parent + R_parent @ t_j`` and ``R_j = R_parent @ L_j``, in the file's frame and units.

Writing (:func:`write_bvh`): the 51 joints of :mod:`torchtrack.body.skeleton` with
the body's rest offsets, Y up (BVH custom; our +Z up becomes +Y, our -Y front
becomes +Z), centimetres; the pelvis has 6 channels, every other joint 3
rotation channels (``ZXY`` order by default) holding its local rotation, the
product of its coupled DoF rotations, as Euler angles. End sites continue the
leaf bones. Importing any BVH onto the 31 DoF: :mod:`torchtrack.synth.retarget`.

Shapes: T frames, J joints (of the file), C channels.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..body import skeleton as sk
from ..errors import DataFileError, TorchtrackError
from ..io_utils import atomic_write_text

_CHANNEL_NAMES = {"xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition",
                  "xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation"}

#: Our world (x, y, z; +Z up, facing -Y) -> BVH frame (X, Y, Z; +Y up, facing +Z).
OURS_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
WRITER_UNITS_PER_METRE = 100.0  # write_bvh writes centimetres


@dataclass(frozen=True)
class BvhJoint:
    """One node: name, parent index (-1 root), offset (3,), channel names, end-site flag."""

    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: tuple[str, ...]
    is_end: bool = False


@dataclass(frozen=True)
class BvhData:
    """A parsed BVH file: joints (J), motion (T, C) float64 channel values, frame_time seconds."""

    joints: tuple[BvhJoint, ...]
    motion: np.ndarray
    frame_time: float
    path: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def parents(self) -> tuple[int, ...]:
        return tuple(j.parent for j in self.joints)

    @property
    def offsets(self) -> np.ndarray:
        """(J, 3) rest offsets from the parent, file units."""
        return np.array([j.offset for j in self.joints], dtype=np.float64).reshape(-1, 3)

    @property
    def num_frames(self) -> int:
        return self.motion.shape[0]

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def channel_start(self) -> list[int]:
        """Column of each joint's first channel in :attr:`motion`."""
        starts, c = [], 0
        for j in self.joints:
            starts.append(c)
            c += len(j.channels)
        return starts

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.path or 'BVH'}: no joint {name!r}") from None


# ------------------------------------------------------------------------------ reading
class _Tokens:
    """Whitespace tokens of the hierarchy with their line numbers, for error messages."""

    def __init__(self, lines: list[str], path: str):
        self.items = [(tok, n + 1) for n, line in enumerate(lines) for tok in line.split()]
        self.pos, self.path = 0, path

    def line(self) -> int:
        return self.items[min(self.pos, len(self.items) - 1)][1] if self.items else 0

    def fail(self, problem: str) -> DataFileError:
        return DataFileError(self.path, f"line {self.line()}: {problem}")

    def next(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise DataFileError(self.path, f"truncated BVH hierarchy: expected {what} at the end of the file")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str) -> None:
        tok = self.next(repr(word))
        if tok.upper() != word.upper():
            self.pos -= 1
            raise self.fail(f"expected {word!r}, found {tok!r}")

    def floats(self, n: int, what: str) -> tuple[float, ...]:
        out = []
        for _ in range(n):
            tok = self.next(what)
            try:
                out.append(float(tok))
            except ValueError:
                self.pos -= 1
                raise self.fail(f"{what}: {tok!r} is not a number") from None
        return tuple(out)


def _parse_node(tok: _Tokens, name: str, parent: int, joints: list[BvhJoint]) -> None:
    tok.expect("{")
    tok.expect("OFFSET")
    offset = tok.floats(3, f"OFFSET of {name!r}")
    channels: tuple[str, ...] = ()
    if tok.pos < len(tok.items) and tok.items[tok.pos][0].upper() == "CHANNELS":
        tok.next("CHANNELS")
        count = tok.next("channel count")
        if not count.isdigit():
            tok.pos -= 1
            raise tok.fail(f"CHANNELS of {name!r}: count {count!r} is not an integer")
        names = []
        for _ in range(int(count)):
            c = tok.next("a channel name")
            if c.lower() not in _CHANNEL_NAMES:
                tok.pos -= 1
                raise tok.fail(f"joint {name!r}: unknown channel {c!r}")
            names.append(_CHANNEL_NAMES[c.lower()])
        channels = tuple(names)
    me = len(joints)
    joints.append(BvhJoint(name, parent, offset, channels))  # type: ignore[arg-type]
    while True:
        word = tok.next("'JOINT', 'End Site' or '}'")
        w = word.upper()
        if w == "}":
            return
        if w == "JOINT":
            _parse_node(tok, tok.next("a joint name"), me, joints)
        elif w == "END":
            tok.expect("Site")
            tok.expect("{")
            tok.expect("OFFSET")
            end_offset = tok.floats(3, f"OFFSET of the end site of {name!r}")
            tok.expect("}")
            joints.append(BvhJoint(f"{name}_end", me, end_offset, (), True))  # type: ignore[arg-type]
        else:
            tok.pos -= 1
            raise tok.fail(f"in joint {name!r}: expected 'JOINT', 'End Site' or '}}', found {word!r}")


def _find_motion(lines: list[str], path: str) -> int:
    for n, line in enumerate(lines):
        if line.strip().upper() == "MOTION":
            return n
    raise DataFileError(path, "no MOTION section (truncated or not a BVH file)")


def _header_value(line: str, key: str, path: str, lineno: int) -> str:
    head, _, value = line.partition(":")
    if " ".join(head.split()).lower() != key.lower() or not value.strip():
        raise DataFileError(path, f"line {lineno}: expected '{key}: <value>', found {line.strip()!r}")
    return value.strip()


def parse_bvh(text: str, path: str = "<string>") -> BvhData:
    """Parse BVH text; errors are :class:`DataFileError` naming ``path`` and the line."""
    lines = text.splitlines()
    m = _find_motion(lines, path)
    tok = _Tokens(lines[:m], path)
    tok.expect("HIERARCHY")
    tok.expect("ROOT")
    joints: list[BvhJoint] = []
    _parse_node(tok, tok.next("the root's name"), -1, joints)
    if tok.pos < len(tok.items):
        raise tok.fail(f"unexpected {tok.items[tok.pos][0]!r} after the root joint (one ROOT supported)")
    if len(lines) < m + 3:
        raise DataFileError(path, "truncated MOTION section: expected 'Frames:' and 'Frame Time:' lines")
    frames_s = _header_value(lines[m + 1], "Frames", path, m + 2)
    time_s = _header_value(lines[m + 2], "Frame Time", path, m + 3)
    try:
        frames, frame_time = int(frames_s), float(time_s)
    except ValueError:
        raise DataFileError(path, f"line {m + 2}: bad frame count {frames_s!r} or frame time {time_s!r}") from None
    if frames < 0 or not frame_time > 0:
        raise DataFileError(path, f"line {m + 2}: frame count {frames} and frame time {frame_time} must be positive")
    motion = _parse_frames(lines, m + 3, frames, sum(len(j.channels) for j in joints), path)
    return BvhData(tuple(joints), motion, frame_time, path)


def _parse_frames(lines: list[str], first: int, frames: int, width: int, path: str) -> np.ndarray:
    rows = [ln for ln in range(first, len(lines)) if lines[ln].strip()]
    if len(rows) < frames:
        raise DataFileError(path, f"truncated: the header declares {frames} frames, the file holds "
                                  f"{len(rows)} frame lines")
    out = np.empty((frames, width), dtype=np.float64)
    for k, ln in enumerate(rows[:frames]):
        values = lines[ln].split()
        if len(values) != width:
            raise DataFileError(path, f"line {ln + 1}: frame {k} has {len(values)} values, the hierarchy "
                                      f"declares {width} channels (truncated or corrupted)")
        try:
            out[k] = [float(v) for v in values]
        except ValueError:
            raise DataFileError(path, f"line {ln + 1}: frame {k} holds a value that is not a number") from None
    if not np.isfinite(out).all():
        raise DataFileError(path, "motion data contains NaN or inf")
    return out


def read_bvh(path: str | os.PathLike) -> BvhData:
    """Read a BVH file (see :func:`parse_bvh`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DataFileError(path, f"cannot read BVH file ({exc.strerror or exc})") from None
    return parse_bvh(text, str(path))


# ------------------------------------------------------------------------------ kinematics
def _axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Rotations (T, 3, 3) about x, y or z by ``degrees`` (T,)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rows = {"x": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            "y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            "z": [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def forward_kinematics(bvh: BvhData, motion: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions (T, J, 3) and rotations (T, J, 3, 3) in the file's frame and units.

    ``motion`` (T, C) defaults to the file's frames; pass zeros for the rest pose.
    """
    motion = bvh.motion if motion is None else np.asarray(motion, dtype=np.float64)
    T, J = motion.shape[0], len(bvh.joints)
    pos = np.zeros((T, J, 3))
    rot = np.zeros((T, J, 3, 3))
    for j, (joint, start) in enumerate(zip(bvh.joints, bvh.channel_start())):
        local = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        trans = np.broadcast_to(np.asarray(joint.offset, dtype=np.float64), (T, 3)).copy()
        for k, ch in enumerate(joint.channels):
            axis, kind = ch[0].lower(), ch[1:]
            values = motion[:, start + k]
            if kind == "position":
                trans[:, "xyz".index(axis)] = values
            else:
                local = local @ _axis_rotation(axis, values)
        if joint.parent < 0:
            rot[:, j], pos[:, j] = local, trans
        else:
            Rp = rot[:, joint.parent]
            rot[:, j] = Rp @ local
            pos[:, j] = pos[:, joint.parent] + np.einsum("tij,tj->ti", Rp, trans)
    return pos, rot


def rest_positions(bvh: BvhData) -> np.ndarray:
    """Joint positions (J, 3) with every channel zero (the file's rest pose)."""
    width = sum(len(j.channels) for j in bvh.joints)
    return forward_kinematics(bvh, np.zeros((1, width)))[0][0]


# ------------------------------------------------------------------------------ writing
def _leaf_end_offsets(rest: np.ndarray) -> dict[int, np.ndarray]:
    """End-site offsets (our frame, metres) continuing each leaf bone by half its length."""
    parents = sk.JOINT_PARENTS
    out = {}
    for j in range(sk.NUM_JOINTS):
        if j in parents:
            continue
        if sk.JOINT_NAMES[j] == "head":
            out[j] = np.array([0.0, 0.0, 0.12])
        else:
            out[j] = 0.5 * (rest[j] - rest[parents[j]])
    return out


def _euler(local: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (N, 3) in degrees with R = R_order[0] @ R_order[1] @ R_order[2]."""
    return Rotation.from_matrix(local.reshape(-1, 3, 3)).as_euler(order.upper(), degrees=True)


def bvh_text(rest_joints: np.ndarray, positions: np.ndarray, rotations: np.ndarray, fps: float,
             order: str = "ZXY") -> str:
    """BVH text of our skeleton: rest joints (51, 3), posed joints (T, 51, 3), rotations (T, 51, 3, 3).

    Inputs in our frame and metres; the text is Y up, centimetres.
    """
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise TorchtrackError(f"rotation order must be a permutation of XYZ, got {order!r}")
    C, s = OURS_TO_YUP, WRITER_UNITS_PER_METRE
    rest = np.asarray(rest_joints, dtype=np.float64)
    R = np.asarray(rotations, dtype=np.float64)
    T = R.shape[0]
    parents = sk.JOINT_PARENTS
    local = R.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            local[:, j] = np.swapaxes(R[:, p], -1, -2) @ R[:, j]
    local = C @ local @ C.T
    angles = _euler(local, order).reshape(T, sk.NUM_JOINTS, 3)
    root_pos = (np.asarray(positions, dtype=np.float64)[:, 0] @ C.T) * s
    rot_channels = " ".join(f"{a}rotation" for a in order)
    ends = _leaf_end_offsets(rest)
    children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(sk.NUM_JOINTS)}
    fmt = lambda v: " ".join(f"{x:.6f}" for x in v)
    out = ["HIERARCHY"]

    def node(j: int, depth: int) -> None:
        ind = "  " * depth
        p = parents[j]
        offset = np.zeros(3) if p < 0 else C @ (rest[j] - rest[p]) * s
        out.append(f"{ind}{'ROOT' if p < 0 else 'JOINT'} {sk.JOINT_NAMES[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}  OFFSET {fmt(offset)}")
        pos = "Xposition Yposition Zposition " if p < 0 else ""
        out.append(f"{ind}  CHANNELS {6 if p < 0 else 3} {pos}{rot_channels}")
        for c in children[j]:
            node(c, depth + 1)
        if not children[j]:
            out.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {fmt(C @ ends[j] * s)}", f"{ind}  }}"])
        out.append(f"{ind}}}")

    node(0, 0)
    out += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / fps:.8f}"]
    order_idx = _depth_first(children)
    for t in range(T):
        row = [fmt(root_pos[t])] + [fmt(angles[t, j]) for j in order_idx]
        out.append(" ".join(row))
    return "\n".join(out) + "\n"


def _depth_first(children: dict[int, list[int]]) -> list[int]:
    order, stack = [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def write_bvh(path: str | os.PathLike, model, poses: torch.Tensor, fps: float = 30.0,
              rest_vertices: torch.Tensor | None = None, order: str = "ZXY") -> Path:
    """Write poses (T, 31) of the body ``rest_vertices`` (P, 3) (default: mean) as BVH, atomically."""
    from .motions import posed_joints

    rest_v = model.template if rest_vertices is None else rest_vertices
    with torch.no_grad():
        positions, rotations = posed_joints(model, rest_v, poses.to(model.template))
        rest = model.rest_joints(rest_v.to(model.template)[None])[0]
    text = bvh_text(rest.double().cpu().numpy(), positions.double().cpu().numpy(),
                    rotations.double().cpu().numpy(), fps, order)
    return atomic_write_text(path, text)

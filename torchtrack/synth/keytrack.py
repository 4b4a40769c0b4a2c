"""Keyframe tracks under construction: the channels of a procedural motion and :class:`KeyTrack`,
into which the primitives of :mod:`.primitives` write and which :mod:`.motions` interpolates.

Channels: the 31 DoF of :mod:`torchtrack.body.skeleton`, then ``lift`` (metres) and the foot
anchors ``anchor_l``, ``anchor_r`` (0..1).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..body import skeleton as sk

__all__ = ["CHANNELS", "EXTRA_CHANNELS", "KeyTrack"]

EXTRA_CHANNELS = ("lift", "anchor_l", "anchor_r")
CHANNELS: tuple[str, ...] = sk.DOF_NAMES + EXTRA_CHANNELS
_TRANSLATIONS = {"root_tx", "root_ty", "root_tz"}


class KeyTrack:
    """Keyframes under construction: times (K,), channel values (K, C), labels (K,).

    Angles are given in **degrees** to :meth:`key` (readability of the motion
    scripts), translations and ``lift`` in metres, anchors in 0..1. ``root_yaw`` is
    relative to :attr:`base_yaw`, which :meth:`settle_yaw` advances after full turns.
    Every value is clipped into the DoF limits (with a small margin).
    """

    def __init__(self, neutral: np.ndarray, margin_deg: float = 0.5):
        lo, hi = (t.double().numpy() for t in sk.dof_limits())
        m = math.radians(margin_deg)
        self.lo = np.concatenate([lo + m, [0.0, 0.0, 0.0]])
        self.hi = np.concatenate([hi - m, [np.inf, 1.0, 1.0]])
        self.neutral = np.clip(neutral.astype(np.float64), self.lo, self.hi)
        self.times: list[float] = [0.0]
        self.values: list[np.ndarray] = [self.neutral.copy()]
        self.labels: list[str] = ["neutral"]
        self.base_yaw = 0.0

    @property
    def now(self) -> float:
        return self.times[-1]

    @property
    def last(self) -> np.ndarray:
        return self.values[-1]

    def _set(self, values: np.ndarray, changes: dict[str, float]) -> np.ndarray:
        for name, v in changes.items():
            k = CHANNELS.index(name)
            if name == "root_yaw":
                v = self.base_yaw + math.radians(v)
            elif k < sk.NUM_DOF and name not in _TRANSLATIONS:
                v = math.radians(v)
            values[k] = v
        return np.clip(values, self.lo, self.hi)

    def key(self, dt: float, label: str, **changes: float) -> None:
        """Append a keyframe ``dt`` seconds after the last one: the last values with ``changes``."""
        if dt <= 0:
            raise ValueError(f"keyframe spacing must be positive, got {dt}")
        self.times.append(self.now + dt)
        self.values.append(self._set(self.last.copy(), changes))
        self.labels.append(label)

    def home(self, dt: float, label: str, **changes: float) -> None:
        """Append a keyframe of the neutral pose (at the current base yaw) with ``changes``."""
        values = self.neutral.copy()
        values[sk.dof_index("root_yaw")] = self.base_yaw
        self.times.append(self.now + dt)
        self.values.append(self._set(values, changes))
        self.labels.append(label)

    def hold(self, dt: float, label: str) -> None:
        self.key(dt, label)

    def neutral_value(self, name: str) -> float:
        """The neutral pose's value of a channel, in the units :meth:`key` takes."""
        v = float(self.neutral[CHANNELS.index(name)])
        k = CHANNELS.index(name)
        return math.degrees(v) if k < sk.NUM_DOF and name not in _TRANSLATIONS else v

    def current(self, name: str) -> float:
        """The last keyframe's value of a channel, in the units :meth:`key` takes."""
        v = float(self.last[CHANNELS.index(name)])
        if name == "root_yaw":
            return math.degrees(v - self.base_yaw)
        k = CHANNELS.index(name)
        return math.degrees(v) if k < sk.NUM_DOF and name not in _TRANSLATIONS else v

    def settle_yaw(self) -> None:
        """After a primitive that turned by whole revolutions: make its end yaw the new base."""
        yaw = float(self.last[sk.dof_index("root_yaw")])
        self.base_yaw = 2 * math.pi * round(yaw / (2 * math.pi))

    def sample(self, fps: float, num_frames: int) -> tuple[np.ndarray, tuple[str, ...]]:
        """Channel values (T, C) at t = k / fps by PCHIP, and the label of each frame's key interval."""
        times = np.asarray(self.times)
        values = np.stack(self.values)
        t = np.arange(num_frames) / fps
        if t[-1] > times[-1] + 1e-9:
            raise ValueError(f"keyframes end at {times[-1]:.2f} s, {num_frames} frames need {t[-1]:.2f} s")
        channels = PchipInterpolator(times, values, axis=0)(t)
        k = np.clip(np.searchsorted(times, t, side="left"), 0, len(times) - 1)
        return channels, tuple(self.labels[i] for i in k)

"""Temporal filtering for tracking that adds (almost) no lag.

* :class:`OneEuroFilter` (Casiez, Roussel and Vogel, CHI 2012): a first-order low-pass
  whose cut-off frequency rises with the signal's speed, ``fc = min_cutoff + beta |dx/dt|``;
  slow jitter is smoothed, fast motion passes with little lag. Batched over streams and
  channels, state in a small dataclass; ``reset`` per stream after a jump (re-initialisation,
  a switch to a database pose) so the filter never drags the old pose along.
* :func:`constant_velocity` predicts the next pose from the last two; the tracker uses it
  only as the initial guess of the local optimisation (the output is not extrapolated).
* :func:`unwrap_yaw` keeps the root yaw continuous when a hypothesis arrives 2 pi away.

Shapes: B streams, C channels (31 pose DoF).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["OneEuroConfig", "OneEuroFilter", "constant_velocity", "unwrap_yaw"]


@dataclass(frozen=True)
class OneEuroConfig:
    """min_cutoff Hz (jitter at rest), beta s/unit (speed coefficient), d_cutoff Hz (derivative)."""

    enabled: bool = False
    min_cutoff: float = 3.0
    beta: float = 1.0
    d_cutoff: float = 2.0


def _alpha(cutoff: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


class OneEuroFilter:
    """One-euro filter over values (B, C); ``dt`` seconds per call (scalar or (B,))."""

    def __init__(self, config: OneEuroConfig = OneEuroConfig()):
        self.config = config
        self.value: torch.Tensor | None = None  # (B, C) last filtered value
        self.deriv: torch.Tensor | None = None  # (B, C) filtered derivative
        self.fresh: torch.Tensor | None = None  # (B,) bool: no history

    def reset(self, streams: torch.Tensor | None = None) -> None:
        """Forget the history of all streams or of ``streams`` (B,) bool."""
        if streams is None or self.fresh is None:
            self.value = self.deriv = self.fresh = None
        else:
            self.fresh = self.fresh | streams.to(self.fresh.device)

    def __call__(self, x: torch.Tensor, dt: float | torch.Tensor) -> torch.Tensor:
        cfg = self.config
        if not cfg.enabled:
            return x
        dt_t = torch.as_tensor(dt, dtype=x.dtype, device=x.device).clamp_min(1e-4)
        dt_t = dt_t.reshape(-1, 1) if dt_t.ndim else dt_t
        if self.value is None or self.value.shape != x.shape:
            self.value, self.deriv = x.clone(), torch.zeros_like(x)
            self.fresh = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
            return x
        dx = (x - self.value) / dt_t
        a_d = _alpha(torch.as_tensor(cfg.d_cutoff, dtype=x.dtype, device=x.device), dt_t)
        deriv = a_d * dx + (1 - a_d) * self.deriv
        cutoff = cfg.min_cutoff + cfg.beta * deriv.abs()
        a = _alpha(cutoff, dt_t)
        out = a * x + (1 - a) * self.value
        fresh = self.fresh[:, None]
        out = torch.where(fresh, x, out)
        self.deriv = torch.where(fresh, torch.zeros_like(deriv), deriv)
        self.value = out
        self.fresh = torch.zeros_like(self.fresh)
        return out


def constant_velocity(previous: torch.Tensor, before: torch.Tensor | None, gain: float = 0.5) -> torch.Tensor:
    """Predicted poses (B, 31): previous + gain * (previous - before); ``before`` None -> previous."""
    if before is None or gain == 0.0:
        return previous.clone()
    return previous + gain * (previous - before)


def unwrap_yaw(poses: torch.Tensor, reference: torch.Tensor, index: int = 3) -> torch.Tensor:
    """Poses (B, 31) with DoF ``index`` moved by multiples of 2 pi to lie within pi of reference (B, 31)."""
    out = poses.clone()
    d = out[:, index] - reference[:, index]
    out[:, index] = out[:, index] - 2 * math.pi * torch.round(d / (2 * math.pi))
    return out

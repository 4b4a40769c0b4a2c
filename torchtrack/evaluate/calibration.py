"""Temporal and spatial calibration between two recordings (paper Sect. IV-B).

Temporal: the two systems are not synchronised. A feature that does not depend on
the spatial frame, the absolute velocity (speed) of corresponding trajectories, is
cross-correlated over integer lags; the lag with the highest correlation is refined
to sub-frame precision by a parabola through the peak and its two neighbours.

Spatial: the rigid transform that maps corresponding trajectory samples from one
system onto the other (weighted Kabsch / Umeyama without scale, reflection-safe).

Lag convention: ``lag > 0`` means an event shows up ``lag`` frames *later* in
``other`` than in ``reference``: ``other[t + lag] ~ reference[t]``.
Glossary: T frames, J trajectories (joints, markers), N samples.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..errors import TorchtrackError


class TemporalCalibration(NamedTuple):
    """Lag of ``other`` behind ``reference``: lag_frames (sub-frame), lag_seconds,
    integer_lag (frames), peak_correlation (Pearson, in [-1, 1]), and the scanned
    lags (L,) long with their correlation (L,)."""

    lag_frames: float
    lag_seconds: float
    integer_lag: int
    peak_correlation: float
    lags: torch.Tensor
    correlation: torch.Tensor


class RigidTransform(NamedTuple):
    """target ~ rotation @ source + translation: rotation (3, 3), translation (3,),
    rms () root-mean-square residual (metres), num_samples used."""

    rotation: torch.Tensor
    translation: torch.Tensor
    rms: torch.Tensor
    num_samples: int

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """Map points (..., 3) from the source frame into the target frame."""
        return points @ self.rotation.T.to(points) + self.translation.to(points)

    def matrix(self) -> torch.Tensor:
        """The homogeneous transform T_target_from_source (4, 4)."""
        T = torch.eye(4, dtype=self.rotation.dtype, device=self.rotation.device)
        T[:3, :3], T[:3, 3] = self.rotation, self.translation
        return T


class Calibration(NamedTuple):
    """Both calibrations: temporal (other behind reference) and spatial (other -> reference)."""

    temporal: TemporalCalibration
    spatial: RigidTransform


def speeds(trajectory: torch.Tensor, fps: float = 1.0) -> torch.Tensor:
    """Absolute velocities (T-1, J) of trajectories (T, 3) or (T, J, 3), in units/second."""
    x = trajectory[:, None] if trajectory.ndim == 2 else trajectory
    if x.ndim != 3 or x.shape[-1] != 3:
        raise TorchtrackError(f"trajectory must be (T, 3) or (T, J, 3), got {tuple(trajectory.shape)}")
    return (x[1:] - x[:-1]).norm(dim=-1) * fps


def _smooth(x: torch.Tensor, window: int) -> torch.Tensor:
    """Centred moving average of x (T, J) over ``window`` frames (edges use the valid part)."""
    if window <= 1:
        return x
    kernel = torch.ones(1, 1, window, dtype=x.dtype, device=x.device)
    pad = window // 2
    num = torch.nn.functional.conv1d(x.T[:, None], kernel, padding=pad)[:, 0, : x.shape[0]]
    den = torch.nn.functional.conv1d(torch.ones_like(x.T[:1, None]), kernel, padding=pad)[:, 0, : x.shape[0]]
    return (num / den).T


def _correlation_at(a: torch.Tensor, b: torch.Tensor, lag: int) -> torch.Tensor:
    """Pearson correlation of a[t] and b[t + lag] over their overlap, pooled over columns (T, J)."""
    T = a.shape[0]
    lo, hi = max(0, -lag), min(T, b.shape[0] - lag)
    x, y = a[lo:hi], b[lo + lag:hi + lag]
    # Nonfinite samples (tracking gaps) are dropped pairwise.
    ok = torch.isfinite(x) & torch.isfinite(y)
    w = ok.to(a.dtype)
    x, y = torch.where(ok, x, 0), torch.where(ok, y, 0)
    n = w.sum(0).clamp_min(1)
    x = (x - x.sum(0) / n) * w
    y = (y - y.sum(0) / n) * w
    return (x * y).sum() / ((x * x).sum() * (y * y).sum()).sqrt().clamp_min(1e-300)


def temporal_calibration(reference: torch.Tensor, other: torch.Tensor, fps: float,
                         max_lag: int | None = None, smooth: int = 1,
                         min_overlap: float = 0.5) -> TemporalCalibration:
    """Lag of ``other`` behind ``reference`` from the cross-correlation of speeds.

    reference (T1, 3) or (T1, J, 3), other (T2, 3) or (T2, J, 3): corresponding
    trajectories sampled at the same rate ``fps`` (resample first otherwise), each in
    its own spatial frame. ``max_lag`` bounds the scanned lags (default: a third of the
    shorter sequence); lags whose overlap is below ``min_overlap`` x the shorter length
    are skipped. ``smooth`` > 1 averages the speeds over that many frames first (helps
    with noisy positions). Lags come out in frames (sub-frame) and seconds.
    """
    a, b = speeds(reference, fps).double(), speeds(other, fps).double()
    if a.shape[1] != b.shape[1]:
        raise TorchtrackError(f"reference has {a.shape[1]} trajectories, other {b.shape[1]}")
    a, b = _smooth(a, smooth), _smooth(b, smooth)
    shorter = min(a.shape[0], b.shape[0])
    if shorter < 3:
        raise TorchtrackError("temporal calibration needs trajectories of at least 4 frames")
    max_lag = shorter // 3 if max_lag is None else max_lag
    need = max(2, int(math.ceil(min_overlap * shorter)))
    lags = [s for s in range(-max_lag, max_lag + 1) if min(a.shape[0], b.shape[0] - s) - max(0, -s) >= need]
    if not lags:
        raise TorchtrackError("no lag leaves enough overlap; lower min_overlap or max_lag")
    corr = torch.stack([_correlation_at(a, b, s) for s in lags])
    best = int(corr.argmax())
    frac = _parabolic_offset(corr, best)
    lag = lags[best] + frac
    return TemporalCalibration(lag_frames=lag, lag_seconds=lag / fps, integer_lag=lags[best],
                               peak_correlation=float(corr[best]),
                               lags=torch.tensor(lags), correlation=corr.to(reference.dtype))


def _parabolic_offset(c: torch.Tensor, i: int) -> float:
    """Sub-sample offset in [-0.5, 0.5] of the vertex of the parabola through c[i-1], c[i], c[i+1]."""
    if i == 0 or i == c.shape[0] - 1:
        return 0.0
    lo, mid, hi = float(c[i - 1]), float(c[i]), float(c[i + 1])
    den = lo - 2 * mid + hi
    if den >= 0:  # not a strict maximum (flat or numerically degenerate)
        return 0.0
    return max(-0.5, min(0.5, 0.5 * (lo - hi) / den))


def shift_trajectory(trajectory: torch.Tensor, lag: float,
                     num_frames: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``trajectory`` (T, ...) at frames t + lag, t = 0 .. num_frames-1 (default T),
    by linear interpolation.

    Returns (shifted (num_frames, ...), valid (num_frames,) bool: t + lag inside
    [0, T-1]; outside, the end samples are repeated). With the lag from
    :func:`temporal_calibration`, ``shift_trajectory(other, lag, len(reference))``
    lines up with ``reference``.
    """
    T = trajectory.shape[0]
    n = T if num_frames is None else num_frames
    t = torch.arange(n, dtype=torch.float64, device=trajectory.device) + lag
    valid = (t >= 0) & (t <= T - 1)
    t = t.clamp(0, T - 1)
    i0 = t.floor().long().clamp(max=max(T - 2, 0))
    frac = (t - i0).to(trajectory.dtype).reshape(-1, *([1] * (trajectory.ndim - 1)))
    i1 = (i0 + 1).clamp(max=T - 1)
    return trajectory[i0] * (1 - frac) + trajectory[i1] * frac, valid


def rigid_transform(source: torch.Tensor, target: torch.Tensor,
                    weights: torch.Tensor | None = None) -> RigidTransform:
    """Weighted least-squares rigid transform with target ~ R @ source + t.

    source, target (..., 3) corresponding samples (e.g. (T, 3) trajectories or
    (T, J, 3)); weights (...) >= 0 (default 1). Non-finite samples get weight 0.
    Kabsch in float64 with the reflection fix (det R = +1); outputs in the input dtype.
    """
    if source.shape != target.shape or source.shape[-1] != 3:
        raise TorchtrackError(f"source and target must be matching (..., 3), got "
                              f"{tuple(source.shape)} and {tuple(target.shape)}")
    s, t = source.reshape(-1, 3).double(), target.reshape(-1, 3).double()
    w = torch.ones(s.shape[0], dtype=torch.float64, device=s.device) if weights is None \
        else weights.reshape(-1).double().clamp_min(0)
    ok = torch.isfinite(s).all(-1) & torch.isfinite(t).all(-1) & torch.isfinite(w)
    w = torch.where(ok, w, 0)
    s, t = torch.where(ok[:, None], s, 0), torch.where(ok[:, None], t, 0)
    if int((w > 0).sum()) < 3:
        raise TorchtrackError("rigid_transform needs at least 3 samples with positive weight")
    wsum = w.sum()
    cs, ct = (w[:, None] * s).sum(0) / wsum, (w[:, None] * t).sum(0) / wsum
    H = ((s - cs) * w[:, None]).T @ (t - ct)  # (3, 3) = sum w (s - cs)(t - ct)^T
    U, _, Vh = torch.linalg.svd(H)
    D = torch.ones(3, dtype=torch.float64, device=s.device)
    D[2] = torch.sign(torch.linalg.det(Vh.T @ U.T))
    if D[2] == 0:
        D[2] = 1.0
    R = Vh.T @ torch.diag(D) @ U.T
    trans = ct - R @ cs
    res = ((s @ R.T + trans - t) ** 2).sum(-1)
    rms = ((w * res).sum() / wsum).sqrt()
    dt = source.dtype if source.is_floating_point() else torch.float64
    return RigidTransform(R.to(dt), trans.to(dt), rms.to(dt), int((w > 0).sum()))


def calibrate(reference: torch.Tensor, other: torch.Tensor, fps: float,
              max_lag: int | None = None, smooth: int = 1) -> Calibration:
    """Temporal, then spatial calibration of ``other`` to ``reference``.

    reference (T1, 3) / (T1, J, 3) and other (T2, 3) / (T2, J, 3), same ``fps``. The
    spatial transform maps ``other`` (shifted by the lag) into ``reference``'s frame,
    fitted over the frames both cover.
    """
    temporal = temporal_calibration(reference, other, fps, max_lag=max_lag, smooth=smooth)
    shifted, valid = shift_trajectory(other, temporal.lag_frames, reference.shape[0])
    w = valid.to(reference.dtype).reshape(-1, *([1] * (reference.ndim - 2))).expand(reference.shape[:-1])
    return Calibration(temporal, rigid_transform(shifted, reference, w))

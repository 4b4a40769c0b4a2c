"""Output smoothing as a choice: a causal one-euro filter on the tracker's output pose.

:class:`OutputSmoother` runs :class:`torchtrack.track.smoothing.OneEuroFilter` on the pose a
tracker returns, *outside* the tracker, so its tracking state is never smoothed. (The tracker's
own ``TrackerConfig.smoothing`` is not used: it hands the filtered pose back to the tracker as
the next frame's starting point.) The filter restarts whenever a result is not a continuation
of the local track (source other than "local": a database pose, a re-initialisation, a lost
frame), so it never drags an old pose along. Joints and mesh follow the filtered pose: the
change the filter makes to the posed body is added to the tracker's joints and vertices
(:func:`smooth_outputs`). Presets for ``track --smooth``:

=======  ==========  =====  ========  =============================================
preset   min_cutoff  beta   d_cutoff  lag at rest (1 / (2 pi min_cutoff), a first-order low-pass)
=======  ==========  =====  ========  =============================================
off      -           -      -         0
default  3.0 Hz      1.0    2.0 Hz    53 ms (less when moving: the cut-off rises with speed)
strong   1.0 Hz      0.5    1.0 Hz    159 ms
=======  ==========  =====  ========  =============================================

The measured lag and the effect on jitter and joint error are in the README
(``scripts/bench_export.py``).
"""

from __future__ import annotations

import math

import torch

from ..errors import TorchtrackError
from ..track.smoothing import OneEuroConfig, OneEuroFilter

__all__ = ["SMOOTHING_PRESETS", "OutputSmoother", "rest_lag_s", "smooth_outputs", "smooth_sequence",
           "smoothing_preset"]

SMOOTHING_PRESETS: dict[str, OneEuroConfig] = {
    "off": OneEuroConfig(enabled=False),
    "default": OneEuroConfig(enabled=True, min_cutoff=3.0, beta=1.0, d_cutoff=2.0),
    "strong": OneEuroConfig(enabled=True, min_cutoff=1.0, beta=0.5, d_cutoff=1.0),
}


def smoothing_preset(name: str) -> OneEuroConfig:
    """The filter settings of preset ``name`` (a key of :data:`SMOOTHING_PRESETS`)."""
    if name not in SMOOTHING_PRESETS:
        raise TorchtrackError(f"unknown smoothing {name!r}; choose from {', '.join(SMOOTHING_PRESETS)}")
    return SMOOTHING_PRESETS[name]


def rest_lag_s(config: OneEuroConfig) -> float:
    """Lag (s) of the filter on a slow ramp: the time constant 1 / (2 pi min_cutoff); 0 when off."""
    return 1.0 / (2.0 * math.pi * config.min_cutoff) if config.enabled else 0.0


class OutputSmoother:
    """Causal smoothing of one stream of output poses: ``smoother(pose (31,), source, dt)`` ->
    filtered pose (31,); ``source`` is the result's source ("local" continues the filter)."""

    def __init__(self, config: OneEuroConfig):
        self.config = config
        self.filter = OneEuroFilter(config)

    def __call__(self, pose: torch.Tensor, source: str, dt: float) -> torch.Tensor:
        if not self.config.enabled:
            return pose
        if source != "local":
            self.filter.reset()
        return self.filter(pose.reshape(1, -1), max(float(dt), 1e-4))[0]


def smooth_outputs(model, rest_vertices: torch.Tensor, poses: torch.Tensor, smoothed: torch.Tensor,
                   joints: torch.Tensor, vertices: torch.Tensor | None = None):
    """Joints (B, J, 3) and vertices (B, P, 3) or None moved by what smoothing changed: the
    tracker's outputs plus (body posed by ``smoothed`` (B, 31)) - (body posed by ``poses`` (B, 31)),
    on the tracker's body ``rest_vertices`` (P, 3)."""
    rest = rest_vertices.to(model.template)[None].expand(poses.shape[0], -1, -1)
    with torch.no_grad():
        if vertices is None:
            rj = model.rest_joints(rest[:1]).expand(poses.shape[0], -1, -1)
            a = model.pose_joints(rj, smoothed.to(model.template)).positions
            b = model.pose_joints(rj, poses.to(model.template)).positions
            return joints + (a - b).to(joints), None
        a = model.pose_rest(rest, smoothed.to(model.template), normals=False)
        b = model.pose_rest(rest, poses.to(model.template), normals=False)
    return joints + (a.joints - b.joints).to(joints), vertices + (a.vertices - b.vertices).to(vertices)


def smooth_sequence(model, rest_vertices: torch.Tensor, poses: torch.Tensor, sources, times,
                    config: OneEuroConfig, joints: torch.Tensor):
    """A whole tracked sequence smoothed after the fact (what ``track --smooth`` gives frame by
    frame): poses (T, 31), sources (T,), times (T,) s, joints (T, J, 3) -> (poses, joints)."""
    sm = OutputSmoother(config)
    out, prev = [], None
    for t in range(poses.shape[0]):
        dt = 1.0 / 30.0 if prev is None else float(times[t]) - prev
        out.append(sm(poses[t], str(sources[t]), dt))
        prev = float(times[t])
    q = torch.stack(out)
    return q, smooth_outputs(model, rest_vertices, poses, q, joints)[0]

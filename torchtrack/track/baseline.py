"""The un-personalised baseline (Baak et al. 2011, as described in Helten et al. 2013, Sect. IV).

Baak's tracker uses one body for everybody: here the model's mean body
(:meth:`Actor.mean`) poses the database and drives the local optimisation, and the
depth point cloud is *scaled along fixed axes* to that body, "a crude heuristic":

* vertical (world +Z, about the floor z = 0): the ratio of the top of the cloud above
  the floor to the height of the mean body (its visible top above its soles);
* horizontal (both floor axes alike): the ratio of the cloud's width to the mean body's
  visible width along the camera's horizontal image axis;

both measured once, at the first frame with a person, after an unscaled fit of the
mean body to that frame (so the comparison is between the same pose), using the
1st-99th (width) and 99.5th (top) percentiles. The first frame is then tracked again
in the scaled space. Results are mapped back (un-scaled) into the world for
evaluation: joints and vertices by the inverse scaling, the pose's translation so that
the pelvis lands on its un-scaled position (angles are unchanged).

The database passed in must be built for ``Actor.mean(model)``; the actor given to the
tracker is ignored for modelling (the baseline does not know the person's shape).
Everything else is the personalised tracker's machinery, the database's depth-descriptor
re-ranking included (not part of Baak et al.), so that a comparison isolates the body.
"""

from __future__ import annotations

import logging

import torch

from ..body import Actor
from . import local_opt as lo
from .tracker_core import BatchTracker, Tracker, TrackResult

log = logging.getLogger(__name__)

__all__ = ["SCALE_RANGE", "BaselineBatchTracker", "BaselineTracker", "scale_between"]

#: Scale factors outside this range are clamped (a person is not 30 % taller than the mean body).
SCALE_RANGE = (0.75, 1.35)


def _width_axis(camera) -> torch.Tensor:
    """The camera's horizontal image axis projected on the floor (3,), unit."""
    x = camera.T_cam_from_world[0, :3].clone().float()
    x[2] = 0.0
    return x / x.norm().clamp_min(1e-9)


def _width(points: torch.Tensor, axis: torch.Tensor) -> float:
    """Robust width (1st-99th percentile) of points (N, 3) along ``axis`` (3,)."""
    w = points @ axis.to(points)
    return float(torch.quantile(w, 0.99) - torch.quantile(w, 0.01))


def scale_between(cloud: torch.Tensor, visible: torch.Tensor, body: torch.Tensor, camera) -> torch.Tensor:
    """Model-space scale (3,) that maps the cloud (N, 3) onto the fitted mean body: (s_h, s_h, s_z),
    clamped to :data:`SCALE_RANGE`.

    Vertical: the cloud's top above the floor (z = 0, 99.5th percentile) against the body's
    height (top of its visible vertices (V, 3) above its lowest vertex of all (P, 3)), so a
    fit that floats the smaller body up to the cloud's head does not hide the difference.
    Horizontal: widths along the camera's horizontal axis, visible vertices against the cloud.
    """
    axis = _width_axis(camera)
    top_c = float(torch.quantile(cloud[:, 2], 0.995))
    top_b = float(torch.quantile(visible[:, 2], 0.995)) - float(body[:, 2].min())
    s_z = top_b / max(top_c, 1e-6)
    s_h = _width(visible, axis) / max(_width(cloud, axis), 1e-6)
    out = torch.tensor([s_h, s_h, s_z], dtype=cloud.dtype)
    return out.clamp(*SCALE_RANGE)


class BaselineBatchTracker(BatchTracker):
    """Baak-style tracker of B streams: mean body, cloud scaled to it (see the module docstring).

    Same constructor and interface as :class:`BatchTracker`; ``databases`` are built for
    ``Actor.mean(model)``.
    """

    def _model_actor(self, actor: Actor) -> Actor:
        return Actor.mean(self.model)

    def _new_stream(self, actor, database, camera):
        s = super()._new_stream(actor, database, camera)
        s.set_space(s.space, calibrated=False)
        return s

    def _camera_changed(self, s) -> None:
        """A new world frame: the cloud-to-body scaling is measured again."""
        s.set_space(lo.SpaceMap.identity(s.space.scale.dtype), calibrated=False)

    def scales(self) -> list[torch.Tensor]:
        """Current model-space scale (3,) of every stream."""
        return [s.space.scale.clone() for s in self.streams]

    def _step(self, depths, only=None):
        results = super()._step(depths, only)
        need = [b for b, r in enumerate(results) if r is not None and not self.streams[b].calibrated and not r.lost]
        for b in need:
            self._calibrate(b, results[b])
        if need:
            redo = super()._step(depths, need)
            for b in need:
                results[b] = redo[b]
        return results

    def _calibrate(self, b: int, result: TrackResult) -> None:
        s = self.streams[b]
        ob = s.observation
        with torch.no_grad():
            out = self.model.pose_rest(s.rest_vertices[None], s.pose[None])
        vis = lo.visible_mask(out.vertices[0], out.normals[0], ob, self.config.local.occlusion_tol)
        cloud = ob.space.to_world(ob.points)
        scale = scale_between(cloud, out.vertices[0][vis], out.vertices[0], s.camera)
        origin = torch.tensor([float(ob.centroid[0]), float(ob.centroid[1]), 0.0], dtype=cloud.dtype)
        s.set_space(lo.SpaceMap(origin, scale), calibrated=True)
        s.retrack_frame()
        log.info("baseline stream %d: cloud scale horizontal %.3f, vertical %.3f", b, float(scale[0]), float(scale[2]))


class BaselineTracker(Tracker):
    """Single-stream Baak-style baseline: ``BaselineTracker(model, actor, database_of_mean_body, camera)``."""

    batch_class = BaselineBatchTracker

    @property
    def scale(self) -> torch.Tensor:
        """The model-space scale (3,) in use (ones before calibration)."""
        return self.batch.scales()[0]

"""Reference trackers that calibrate the benchmark's metrics (floor and ceiling).

* :class:`OracleTracker` returns the ground truth of every frame (pose and joints;
  the benchmark poses the ground-truth body for the mesh). Its joint error is 0 and
  its surface error is the sensor-noise level: the distance of noisy depth points to
  the true surface. A real tracker cannot beat it on the surface error.
* :class:`TrivialTracker` does not track: it holds the model's rest pose (A-pose,
  facing the camera) of the clip's ground-truth body and only moves it so that the
  centroid of its own rendered depth points sits at the centroid of the foreground
  cloud (found by background subtraction against the clip's empty-room depth). Any
  tracker worth the name must beat it.

Both are built by the factories ``oracle_factory(clip)`` and ``trivial_factory(clip)``;
the registry builders ``oracle_builder`` / ``trivial_builder`` (keywords quick, device)
return those factories.
"""

from __future__ import annotations

import torch

from ..body import Actor, BodyModel
from ..body import poses as named_poses
from ..sensor.camera import PinholeCamera
from ..sensor.noise import KinectV1Noise
from ..sensor.render import render_depth
from .benchmark import ClipInfo, FrameResult, ClipTruth


class OracleTracker:
    """Replays the ground truth: frame t returns pose (31,) and joints (51, 3) of frame t, vertices None."""

    def __init__(self, ground_truth: ClipTruth, camera: PinholeCamera | None = None):
        self.ground_truth, self.true_camera = ground_truth, camera
        self.frame = 0
        self.actor: Actor | None = None

    def reset(self, actor: Actor, camera: PinholeCamera) -> None:
        self.frame, self.actor = 0, actor

    def step(self, depth: torch.Tensor) -> FrameResult:
        t = min(self.frame, self.ground_truth.pose.shape[0] - 1)
        self.frame += 1
        T = None if self.true_camera is None else self.true_camera.T_cam_from_world
        return FrameResult(self.ground_truth.pose[t], self.ground_truth.joints[t], None, T)


class TrivialTracker:
    """A fixed standing pose placed at the foreground centroid (see the module docstring).

    Foreground: pixels with a return nearer than the empty-room depth ``background``
    (H, W) metres by more than ``max(margin, k_sigma * sigma_z(background))`` (Kinect v1
    axial noise at the background's depth).
    """

    def __init__(self, model: BodyModel, background: torch.Tensor, margin: float = 0.1, k_sigma: float = 4.0,
                 noise: KinectV1Noise | None = None):
        self.model = model
        noise = noise or KinectV1Noise()
        bg = background.float()
        thr = torch.clamp(k_sigma * noise.axial_sigma(bg.clamp(min=0.4)), min=margin)
        # Pixels without a background return (0) accept any return.
        self.limit = torch.where(bg > 0, bg - thr, torch.full_like(bg, float("inf")))
        self.actor: Actor | None = None

    def reset(self, actor: Actor, camera: PinholeCamera) -> None:
        self.actor, self.camera = actor, camera
        pose = named_poses.rest_pose(1).to(self.model.template)
        with torch.no_grad():
            body = self.model.pose_rest(actor.rest_vertices.to(self.model.template)[None], pose, normals=False)
            depth = render_depth(body.vertices, self.model.faces, camera, visibility=False).depth[0]
        v = body.vertices[0]
        self.rays = camera.pixel_rays()
        # The centroid of the body's own depth points (pixel-weighted, like the cloud's); the
        # vertex centroid would be pulled towards densely meshed parts (face, hands).
        seen = depth > 0
        self.anchor = self._centroid(depth, seen) if bool(seen.any()) else v.mean(0)  # (3,)
        self.vertices0, self.joints0, self.pose0 = v, body.joints[0], pose[0]
        self.delta = torch.zeros(3)

    def _centroid(self, depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """World centroid (3,) of the depth (H, W) points under mask (H, W)."""
        return self.camera.camera_to_world(self.rays[mask] * depth[mask][:, None]).mean(0)

    def step(self, depth: torch.Tensor) -> FrameResult:
        depth = depth.float().cpu()
        fg = (depth > 0) & (depth < self.limit)
        if int(fg.sum()) > 0:
            self.delta = (self._centroid(depth, fg) - self.anchor).to(self.vertices0)
        pose = self.pose0.clone()
        pose[:3] += self.delta
        return FrameResult(pose, self.joints0 + self.delta, self.vertices0 + self.delta, self.camera.T_cam_from_world)


def oracle_factory(clip: ClipInfo) -> OracleTracker:
    """The oracle for ``clip`` (reads its ground truth)."""
    return OracleTracker(clip.ground_truth, clip.camera)


def trivial_factory(clip: ClipInfo) -> TrivialTracker:
    """The trivial tracker for ``clip`` (uses the clip's empty-room depth and noise settings)."""
    return TrivialTracker(clip.model, clip.background, noise=clip.config.noise if clip.config.noise.enabled else None)


def oracle_builder(quick: bool = False, device: str = "cpu"):
    """Registry builder: returns :func:`oracle_factory`."""
    return oracle_factory


def trivial_builder(quick: bool = False, device: str = "cpu"):
    """Registry builder: returns :func:`trivial_factory`."""
    return trivial_factory

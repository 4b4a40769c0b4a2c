"""Shape estimation from K >= 1 depth frames (paper Sect. III-B): one shape, one pose per frame.

Pipeline of :func:`fit_shape`:

1. **Clouds**: depth frames (H, W) metres are segmented
   (:func:`torchtrack.sensor.segment.segment_foreground`) and back-projected into the
   world frame; (N, 3) inputs are taken as already segmented world-frame clouds. A
   camera without extrinsics (identity) gets a world frame from the floor plane the
   segmentation found (+Z up along its normal, floor at z = 0), or, without a visible
   floor, is taken to be *level* at the origin looking along +Y (image down = world -Z),
   so that the body model's "+Z up, facing -Y" applies; camera-frame clouds are
   re-expressed in that frame. A depth frame also records the depth range its
   segmentation kept (the sensor's range limits).
2. **Initialisation**: zero shape; the calibration pose (front or back, or any yaw),
   with the yaw turned to face the camera, translated so that the centroid of the
   rendered mesh (same camera, image borders and depth range, so a body cut off by
   the image border is handled alike) sits at the cloud centroid. Unknown
   views are guessed by a short coarse fit from front and back; the lower energy wins.
3. **ICP, multiscale**: per round the visible vertices are re-evaluated (z-buffer of
   the posed mesh + normal-facing test), both-way closest-point pairs are drawn
   (few at the first levels, all at the last; the mesh -> cloud ones only from vertices
   where data could be: inside the image by ``border_margin_px`` and inside the depth
   range by ``range_margin``, as borders and range limits are unobserved, not empty, and
   must not pull the body into the frame), and a few Levenberg-Marquardt
   iterations (:func:`~.solver.lm_solve`) update [phi, chi_1..chi_K] jointly.
4. **Result**: :class:`FitResult` with shape, poses, per-iteration energies and times,
   residual statistics over all cloud points, and a plausibility verdict; with
   ``check=True`` an implausible result (not a person) raises TorchtrackError.

Modules: :mod:`.config` (:class:`Level`, :class:`FitConfig`), :mod:`.clouds` (step 1),
:mod:`.icp` (step 3); this one holds the initialisation, the result and :func:`fit_shape`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Sequence

import torch

from ..body import Actor, BodyModel, poses as named_poses, skeleton as sk
from ..errors import TorchtrackError
from ..runtime import torch_threads
from ..sensor.camera import PinholeCamera
from .clouds import FrameCloud, cameras_with_floor, frame_cloud, level_camera
from .config import DEFAULT_LEVELS, FitConfig, Level
from .correspondences import (CloudIndex, DepthRange, cloud_to_mesh, find_pairs, observed_vertices, pixel_faces,
                              vertex_face_table, visible_surface)
from .icp import IcpProblem, Progress, foot_vertices, run_icp
from .solver import BodyState, SolverSettings, pose_gauss_newton, posed

# Level, FitConfig, DEFAULT_LEVELS (.config), FrameCloud, frame_cloud, level_camera (.clouds) and
# foot_vertices (.icp) are re-exported: they were defined here before the module was split.
__all__ = ["Level", "FitConfig", "FrameCloud", "FitResult", "fit_shape", "frame_cloud", "level_camera",
           "front_yaw", "initial_pose", "foot_vertices", "fit_pose", "DEFAULT_LEVELS"]

log = logging.getLogger(__name__)


@dataclass
class FitResult:
    """Outcome of :func:`fit_shape`.

    shape (S,) in PCA standard deviations; poses (K, 31); views: the yaw (radians) each
    frame was initialised with and its name; energy (iterations,) robust energy after each
    LM iteration; time_s (iterations,) wall time since the start at each iteration (one
    sync per ICP round: iterations of a round share its time linearly); residuals: per
    frame (N_k,) distance of every cloud point to the visible fitted surface, metres;
    residual_mean_mm / _median_mm / _p97_mm over all of them; explained: fraction of cloud
    points within ``explained_distance``; converged: a round of the last level moved the
    shape by at most ``shape_tol`` and every pose DoF by at most ``pose_tol``; plausible /
    problem: the plausibility verdict.
    """

    shape: torch.Tensor
    poses: torch.Tensor
    views: list[tuple[str, float]]
    energy: list[float]
    time_s: list[float]
    residuals: list[torch.Tensor]
    residual_mean_mm: float
    residual_median_mm: float
    residual_p97_mm: float
    explained: float
    converged: bool
    fit_time_s: float
    iterations: int
    rounds: int
    clouds: list[FrameCloud]
    plausible: bool = True
    problem: str = ""

    def actor(self, model: BodyModel, name: str) -> Actor:
        """The fitted person as an :class:`~torchtrack.body.Actor`."""
        return Actor.from_shape(model, self.shape, name)

    def figures(self) -> dict:
        """JSON-ready summary (numbers only)."""
        return {"residual_mean_mm": self.residual_mean_mm, "residual_median_mm": self.residual_median_mm,
                "residual_p97_mm": self.residual_p97_mm, "explained_fraction": self.explained,
                "converged": self.converged, "fit_time_s": self.fit_time_s, "iterations": self.iterations,
                "icp_rounds": self.rounds, "final_energy": self.energy[-1] if self.energy else None,
                "views": [{"name": n, "yaw_rad": y} for n, y in self.views],
                "num_points": [int(c.points.shape[0]) for c in self.clouds],
                "shape_std": self.shape.tolist(), "plausible": self.plausible, "problem": self.problem}


# ------------------------------------------------------------------------ initialisation
def front_yaw(camera: PinholeCamera) -> float:
    """Root yaw (radians) that turns the body (facing -Y at yaw 0) towards the camera."""
    d = camera.T_cam_from_world[2, :3]  # viewing direction in the world frame
    return math.atan2(-float(d[0]), float(d[1]))


def _view_yaw(view, camera: PinholeCamera) -> tuple[str, float]:
    base = front_yaw(camera)
    if view in ("front", None):
        return "front", base
    if view == "back":
        return "back", base + math.pi
    if isinstance(view, (int, float)):
        return f"yaw{math.degrees(float(view)):.0f}", base + float(view)
    raise TorchtrackError(f"view must be 'front', 'back' or a yaw in radians, got {view!r}")


def initial_pose(model: BodyModel, cloud: FrameCloud, yaw: float, shape: torch.Tensor | None = None,
                 config: FitConfig = FitConfig(), iterations: int = 4) -> torch.Tensor:
    """Calibration pose (1, 31) with root yaw ``yaw``, translated onto the cloud.

    The translation matches the centroid of the cloud with the centroid of the *rendered*
    depth of the posed mesh (same camera, same image borders, same depth range, same
    sampling density; a vertex centroid would sit ~10 cm too high because head and hands
    carry many small triangles), iterated because the rendered part changes with the
    translation.
    """
    from ..sensor.render import render_depth

    pose = named_poses.calibration_pose("front", dtype=cloud.points.dtype, device=cloud.points.device)
    pose[0, sk.dof_index("root_yaw")] = yaw
    shape = pose.new_zeros(1, config.num_components) if shape is None else shape
    target = cloud.points.mean(0)
    cam = cloud.camera
    if config.visibility_max_width is not None and cam.width > config.visibility_max_width:
        w = config.visibility_max_width
        cam = cam.resized(w, max(1, round(cam.height * w / cam.width)))
    out = model(shape, pose, normals=False)
    pose[0, :3] += target - out.vertices[0].mean(0)
    for _ in range(iterations):
        out = model(shape, pose, normals=False)
        depth = render_depth(out.vertices, model.faces, cam, visibility=False).depth[0]
        mask = depth > 0
        if cloud.depth_range is not None:  # the segmentation's range gate cut the data alike
            mask &= (depth >= cloud.depth_range.near) & (depth <= cloud.depth_range.far)
        if int(mask.sum()) < 10:
            break
        pose[0, :3] += target - cam.backproject_world(depth)[mask].mean(0)
    return pose


# ------------------------------------------------------------------------------ fit
def _guess_view(model, cloud: FrameCloud, config: FitConfig, problem: IcpProblem) -> tuple[str, float]:
    """Try front and back with a short coarse fit of ``cloud`` alone; return the (name, yaw) of lower energy."""
    best = None
    one = replace(problem, clouds=[cloud])
    for view in ("front", "back"):
        name, yaw = _view_yaw(view, cloud.camera)
        pose = initial_pose(model, cloud, yaw, config=config)
        state = BodyState(pose.new_zeros(1, config.num_components), pose)
        energy = run_icp(model, state, one, [config.guess_level], config).energy[-1]
        if best is None or energy < best[0]:
            best = (energy, name, yaw)
    log.info("guessed view %s (energy %.3g)", best[1], best[0])
    return best[1], best[2]


def _residuals(model, state: BodyState, clouds: list[FrameCloud], table, config: FitConfig) -> list[torch.Tensor]:
    """Distance (N_k,) of every cloud point to the visible fitted surface."""
    out = posed(model, state)
    res = []
    for k, c in enumerate(clouds):
        surf = visible_surface(out.vertices[k], out.normals[k], model.faces, c.camera, facing=False,
                               tol=config.visibility_tol, max_width=config.visibility_max_width)
        hint = pixel_faces(c.points, surf.face_index, surf.camera)
        res.append(cloud_to_mesh(c.points, out.vertices[k], surf.visible, model.faces, table, hint)[2])
    return res


def _verdict(result: FitResult, config: FitConfig) -> tuple[bool, str]:
    worst = float(result.shape.abs().max())
    if result.residual_p97_mm > config.max_residual_p97_mm:
        return False, (f"the fitted body does not explain the depth data (97% of the points within "
                       f"{result.residual_p97_mm:.0f} mm, limit {config.max_residual_p97_mm:.0f} mm)")
    if result.explained < config.min_explained:
        return False, (f"only {100 * result.explained:.0f}% of the points lie within "
                       f"{1000 * config.explained_distance:.0f} mm of the fitted body")
    if worst > config.max_shape_std:
        return False, f"the fitted shape is implausible (a component at {worst:.1f} standard deviations)"
    return True, ""


def fit_shape(frames: Sequence, camera: PinholeCamera | Sequence[PinholeCamera | None] | None,
              views: Sequence | None = None, *, model: BodyModel | None = None,
              config: FitConfig = FitConfig(), initial_shape: torch.Tensor | None = None,
              progress: bool = False) -> FitResult:
    """Jointly fit one shape and K poses to K >= 1 frames.

    frames: K depth images (H, W) metres (0 = no return) or segmented clouds (N, 3) in the
    world frame of their camera; camera: one :class:`PinholeCamera` for all frames or one
    per frame; views: per frame "front", "back", a yaw in radians relative to facing the
    camera, or None (guessed); model: the body model (loaded with ``num_components`` if
    None); initial_shape (S,) starts from a known shape instead of the mean; progress
    shows a tqdm bar over the ICP rounds. Returns :class:`FitResult`; raises
    TorchtrackError on unusable input and, with ``config.check``, on an implausible fit.
    """
    with torch_threads(config.threads):
        return _fit_shape(frames, camera, views, model, config, initial_shape, progress)


def _fit_shape(frames, camera, views, model, config, initial_shape, progress) -> FitResult:
    t0 = time.perf_counter()
    frames = list(frames)
    if not frames:
        raise TorchtrackError("fit_shape needs at least one frame")
    cams = list(camera) if isinstance(camera, (list, tuple)) else [camera] * len(frames)
    if len(cams) != len(frames):
        raise TorchtrackError(f"{len(frames)} frames but {len(cams)} cameras")
    views = [None] * len(frames) if views is None else list(views)
    if len(views) != len(frames):
        raise TorchtrackError(f"{len(frames)} frames but {len(views)} views")
    for v in views:
        if v is not None and not isinstance(v, (int, float)) and v not in ("front", "back"):
            raise TorchtrackError(f"view must be 'front', 'back', a yaw in radians or None, got {v!r}")
    model = BodyModel.load(num_components=config.num_components) if model is None else model
    if model.num_components < config.num_components:
        raise TorchtrackError(f"the body model has {model.num_components} components, "
                              f"{config.num_components} requested")
    cams = cameras_with_floor(frames, cams)
    clouds = [frame_cloud(f, c, k, config.segment, config.min_points)
              for k, (f, c) in enumerate(zip(frames, cams))]
    clouds = [replace(c, points=c.points.to(model.template)) for c in clouds]  # model's device and dtype
    table = vertex_face_table(model.faces, model.num_vertices)
    problem = IcpProblem(clouds, table, torch.Generator().manual_seed(config.seed), foot_vertices(model))
    named = [(_guess_view(model, c, config, problem) if v is None else _view_yaw(v, c.camera))
             for v, c in zip(views, clouds)]
    shape0 = model.template.new_zeros(1, config.num_components)
    if initial_shape is not None:
        shape0 = initial_shape.reshape(1, -1)[:, :config.num_components].to(shape0).clone()
    pose0 = torch.cat([initial_pose(model, c, yaw, shape0, config) for c, (_, yaw) in zip(clouds, named)])
    bar = Progress(sum(lv.rounds for lv in config.levels), progress)
    try:
        run = run_icp(model, BodyState(shape0, pose0), problem, config.levels, config, t0, bar)
    finally:
        bar.close()
    state = run.state
    res = _residuals(model, state, clouds, table, config)
    allr = torch.cat(res).double() * 1000
    result = FitResult(state.shape[0].detach(), state.poses.detach(), named, run.energy, run.time_s, res,
                       float(allr.mean()), float(allr.median()), float(allr.quantile(0.97)),
                       float((allr <= 1000 * config.explained_distance).double().mean()), run.converged,
                       time.perf_counter() - t0, run.iterations, run.rounds, clouds)
    result.plausible, result.problem = _verdict(result, config)
    log.info("shape fit: %d rounds, %d iterations, %.2f s, residual mean %.1f mm, p97 %.1f mm%s",
             run.rounds, run.iterations, result.fit_time_s, result.residual_mean_mm, result.residual_p97_mm,
             "" if run.converged else " (not converged)")
    if config.check and not result.plausible:
        raise TorchtrackError(f"shape fit failed: {result.problem}; is a person in the calibration pose in view?")
    return result


def fit_pose(model: BodyModel, rest_vertices: torch.Tensor, pose: torch.Tensor, cloud: CloudIndex | torch.Tensor,
             camera: PinholeCamera, *, rounds: int = 2, iterations: int = 3, num_mesh: int | None = 500,
             num_cloud: int | None = 1000, max_distance: float = 0.1, settings: SolverSettings | None = None,
             ref_pose: torch.Tensor | None = None, face_table: torch.Tensor | None = None,
             generator: torch.Generator | None = None, border_margin_px: float = 3.0,
             depth_range: DepthRange | None = None) -> tuple[torch.Tensor, float]:
    """Pose-only ICP with the shape fixed (the tracker's local optimisation, same d_tau energy).

    rest_vertices (1, P, 3) the actor's rest mesh; pose (1, 31) the start (e.g. the previous
    frame); cloud: a :class:`CloudIndex` (build it once per frame) or points (N, 3) in the
    world frame of ``camera``. Each of ``rounds`` rounds re-evaluates visibility and draws
    ``num_mesh`` / ``num_cloud`` pairs, then runs ``iterations`` LM iterations
    (:func:`~.solver.pose_gauss_newton`); mesh -> cloud pairs only from vertices at least
    ``border_margin_px`` inside the image and inside ``depth_range`` (the data's range gate,
    None: unknown), as in :func:`fit_shape`. Returns (pose (1, 31), final energy).
    """
    index = cloud if isinstance(cloud, CloudIndex) else CloudIndex(cloud)
    table = vertex_face_table(model.faces, model.num_vertices) if face_table is None else face_table
    settings = SolverSettings() if settings is None else settings
    energy = float("nan")
    for _ in range(rounds):
        out = model.pose_rest(rest_vertices, pose)
        surf = visible_surface(out.vertices[0], out.normals[0], model.faces, camera)
        if int(surf.visible.sum()) < 10:
            raise TorchtrackError("the body is not in the camera's view")
        observed = observed_vertices(out.vertices[0], camera, border_px=border_margin_px, depth_range=depth_range)
        pairs = find_pairs(out.vertices[0], surf, model.faces, table, index, num_mesh=num_mesh, num_cloud=num_cloud,
                           max_distance=max_distance, tau=settings.tau, observed=observed, generator=generator)
        pose, trace = pose_gauss_newton(model, rest_vertices, pose, [pairs], settings, iterations, ref_pose)
        energy = float(trace.energy[-1])
    return pose, energy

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
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import torch

from ..body import Actor, BodyModel, poses as named_poses, skeleton as sk
from ..errors import TorchtrackError
from ..runtime import torch_threads
from ..sensor.camera import PinholeCamera, look_at
from ..sensor.segment import SegmentConfig
from .correspondences import (CloudIndex, DepthRange, Pairs, cloud_to_mesh, concat_pairs, find_pairs,
                              observed_vertices, pixel_faces, plane_pairs, vertex_face_table, visible_surface)
from .solver import BodyState, SolverSettings, lm_solve, pose_gauss_newton, posed

__all__ = ["Level", "FitConfig", "FrameCloud", "FitResult", "fit_shape", "frame_cloud", "level_camera",
           "front_yaw", "initial_pose", "foot_vertices", "fit_pose", "DEFAULT_LEVELS"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Level:
    """One multiscale level: pairs drawn per frame and direction (None = all), ICP rounds,
    LM iterations per round, the largest pair distance kept (metres) and, optionally, the
    robust cost's delta for this level, the number of leading shape components
    optimised at this level (None: the solver's delta, all components), and the
    adaptive pair rejection factor (pairs beyond trim x the median distance; None: off),
    the mesh -> cloud weight at this level (None: ``FitConfig.mesh_weight``) and the
    point-to-plane / point-to-point switch distance tau of Eq. 4 (None: the solver's)."""

    num_mesh: int | None
    num_cloud: int | None
    rounds: int
    iterations: int
    max_distance: float
    delta: float | None = None
    components: int | None = None
    trim: float | None = None
    mesh_weight: float | None = None
    tau: float | None = None


# Coarse to fine: few pairs, wide robust cost and shape-plus-pose moves first; then more
# pairs with adaptive outlier rejection; the last level uses every cloud point and the
# cloud -> mesh term only: with a discretely sampled cloud, the mesh -> cloud pairs are
# biased at silhouettes and sharp features (0.4 mm mean at the true body), enough to
# move weakly observed shape components by 0.1-0.3 standard deviations (tests).
# The first level keeps pairs up to 5 cm apart point-to-plane (the paper's 15 mm from the
# second on): closest-point ICP converges linearly, slowest where point-to-point pairs pin
# the mesh to the current closest points, and with Kinect v1 noise at 2.6 m (sigma about
# 1 cm) many pairs are beyond 15 mm. From the mean body the slowest direction is the body
# height against the root height (the mesh must slide along the vertical surfaces of legs
# and torso); with the feet cut off by the image border nothing below anchors the slide,
# and a 1.91 m person stopped 3 cm high and 6 cm short within the budget at 15 mm
# (bench_shape feet_cut without the floor prior: 12.8 mm, now 4.0 mm; noise-free data
# converged either way). The full views gain too (two views 4.70 -> 4.45 mm).
DEFAULT_LEVELS = (Level(300, 600, 8, 3, 0.30, 0.1, tau=0.05), Level(1000, 2500, 4, 3, 0.10, trim=4.0),
                  Level(None, None, 2, 3, 0.05, trim=4.0, mesh_weight=0.0))


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_shape` (metres unless named otherwise)."""

    num_components: int = 13
    threads: int | None = 1  # torch CPU threads for the fit (None: leave torch's setting); see runtime
    levels: tuple[Level, ...] = DEFAULT_LEVELS
    solver: SolverSettings = field(default_factory=SolverSettings)
    visibility_tol: float = 0.01
    facing: bool = True
    min_facing_cos: float = 0.0
    visibility_max_width: int | None = None
    min_points: int = 300
    #: the segmentation of depth frames (None: the defaults, without a floor when the camera
    #: has no extrinsics, i.e. no floor was found for it)
    segment: SegmentConfig | None = None
    guess_level: Level = Level(300, 600, 3, 4, 0.30)
    shape_tol: float = 0.03
    pose_tol: float = 3e-3
    seed: int = 0
    check: bool = True
    max_residual_p97_mm: float = 40.0
    max_shape_std: float = 5.0
    min_explained: float = 0.85
    explained_distance: float = 0.03
    pose_prior_dofs: tuple[str, ...] = ("ankle_l_flex", "ankle_r_flex")
    pose_prior: float = 1e-4
    mesh_weight: float = 0.3
    cloud_weight: float = 1.0
    floor_margin: float = 0.01
    floor_weight: float = 0.5
    floor_contact_vertices: int = 20
    # Model points projecting outside the image or within this many pixels (of the input
    # frame's resolution) of its border get no mesh -> cloud pair: the data there is cut off.
    border_margin_px: float = 3.0
    # ... nor those within this distance (metres, camera z) of the segmentation's depth
    # range limits or beyond them (the depth noise straddles the range gate).
    range_margin: float = 0.05


@dataclass(frozen=True)
class FrameCloud:
    """One frame's target: points (N, 3) world frame, its camera (with extrinsics), the
    pixel (row, col) of every point (N, 2) long, or None for cloud input; the floor the
    segmentation removed (world frame: floor_normal (3,) . X = floor_offset) or None, and
    the band above it (metres) in which points were removed with it; depth_range: the
    camera-z range the segmentation kept (None for cloud input: unknown)."""

    points: torch.Tensor
    camera: PinholeCamera
    pixels: torch.Tensor | None
    floor_normal: torch.Tensor | None = None
    floor_offset: float = 0.0
    floor_band: float = 0.0
    depth_range: DepthRange | None = None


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


# ----------------------------------------------------------------------------- input
def level_camera(camera: PinholeCamera) -> PinholeCamera:
    """``camera`` itself if it has extrinsics, else a level camera at the origin looking along +Y."""
    if camera.has_extrinsics:
        return camera
    return camera.with_extrinsics(look_at((0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))


def frame_cloud(frame, camera: PinholeCamera | None, index: int = 0, segment: SegmentConfig | None = None,
                min_points: int = 300) -> FrameCloud:
    """A depth frame (H, W) metres or a cloud (N, 3) -> :class:`FrameCloud` (world frame).

    Raises TorchtrackError for frames without a camera, a size mismatch, or too few points.
    """
    if camera is None:
        raise TorchtrackError(f"frame {index}: no camera intrinsics given (fx, fy, cx, cy, width, height); "
                              "shape fitting needs them to back-project depth and test visibility")
    t = torch.as_tensor(np.asarray(frame) if not isinstance(frame, torch.Tensor) else frame)
    world_cam = level_camera(camera)
    if t.ndim == 2 and t.shape[-1] == 3 and tuple(t.shape) != camera.shape:
        pts = t.to(torch.float32)
        if not camera.has_extrinsics:  # identity extrinsics: the cloud is in the camera frame
            pts = world_cam.camera_to_world(pts)
        cloud = FrameCloud(pts, world_cam, None)
    elif t.ndim == 2:
        if tuple(t.shape) != camera.shape:
            raise TorchtrackError(f"frame {index}: depth image is {t.shape[1]}x{t.shape[0]} (WxH) but the "
                                  f"camera is {camera.width}x{camera.height}")
        from ..sensor.segment import segment_foreground

        seg_cfg = segment
        if seg_cfg is None:  # without extrinsics no floor was found for this camera (fit_shape looked)
            seg_cfg = SegmentConfig() if camera.has_extrinsics else SegmentConfig(floor=None)
        seg = segment_foreground(t.to(torch.float32), camera, seg_cfg)
        if not seg.person_found:
            raise TorchtrackError(f"frame {index}: {seg.reason}; is anybody in view?")
        floor = [p for p in seg.planes if p.name == "floor"]
        pts = world_cam.camera_to_world(seg.points.to(torch.float32))
        cloud = FrameCloud(pts, world_cam, seg.mask.nonzero(), depth_range=DepthRange.of_segmentation(seg_cfg))
        if floor:
            # the segmentation removed points within max(plane_tol, plane_tol_rel z^2) of the floor
            z = float(seg.points[:, 2].max()) if seg.points.numel() else 0.0
            band = max(seg_cfg.plane_tol, seg_cfg.plane_tol_rel * z * z)
            n, d = _plane_to_world(floor[0], world_cam)
            cloud = replace(cloud, floor_normal=n, floor_offset=d, floor_band=band)
    else:
        raise TorchtrackError(f"frame {index}: expected a depth image (H, W) or a point cloud (N, 3), "
                              f"got shape {tuple(t.shape)}")
    _check_cloud(cloud.points, index, min_points)
    return cloud


def _plane_to_world(plane, camera: PinholeCamera) -> tuple[torch.Tensor, float]:
    """A camera-frame plane n_c . X_c = d_c as (n_w (3,), d_w) in the world frame, normal up."""
    R, t = camera.T_cam_from_world[:3, :3], camera.T_cam_from_world[:3, 3]
    n_c = torch.tensor(plane.normal, dtype=torch.float64)
    n_w, d_w = R.T @ n_c, plane.offset - float(n_c @ t)
    if float(n_w[2]) < 0:
        n_w, d_w = -n_w, -d_w
    return n_w.float(), d_w


def _check_cloud(points: torch.Tensor, index: int, min_points: int) -> None:
    n = points.shape[0]
    if n < min_points:
        raise TorchtrackError(f"frame {index}: only {n} foreground points (need at least {min_points}); "
                              "is anybody in view?")
    if not bool(torch.isfinite(points).all()):
        raise TorchtrackError(f"frame {index}: the point cloud contains NaN or inf values")
    ext = (points.quantile(0.99, 0) - points.quantile(0.01, 0)) if n < 2 ** 24 else None
    size = float(ext.max()) if ext is not None else 1.0
    if size < 0.3 or size > 3.0:
        raise TorchtrackError(f"frame {index}: the foreground is {size:.2f} m across; a person is "
                              "0.3-3 m (is this a person in the calibration pose?)")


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
class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="fitting shape", unit="round", leave=False)

    def step(self, energy: float) -> None:
        if self.bar is not None:
            self.bar.set_postfix(energy=f"{energy:.3g}")
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def foot_vertices(model: BodyModel) -> list[torch.Tensor]:
    """Vertex ids of the left and right foot (dominant skinning joint foot_* or ball_*)."""
    dom = model.skin_joints.gather(1, model.skin_weights.argmax(1, keepdim=True))[:, 0]
    names = sk.JOINT_NAMES
    return [((dom == names.index(f"foot_{s}")) | (dom == names.index(f"ball_{s}"))).nonzero().squeeze(1)
            for s in ("l", "r")]


def _frame_pairs(model, vertices, normals, cloud: FrameCloud, index: CloudIndex, level: Level,
                 config: FitConfig, table, gen, feet) -> Pairs:
    """Pairs of one frame for one ICP round: visibility, both-way closest points, floor contact.

    Vertices outside the observed volume (image border and depth range, with the
    configured margins) have no data by construction and are left out of the mesh -> cloud
    term; so, with a known floor, are vertices inside the band the segmentation removed with
    it, and instead the lowest
    ``floor_contact_vertices`` vertices of each foot are pulled onto the floor plane (the
    person stands on it during calibration).
    """
    surf = visible_surface(vertices, normals, model.faces, cloud.camera, facing=config.facing,
                           min_cos=config.min_facing_cos, tol=config.visibility_tol,
                           max_width=config.visibility_max_width)
    if cloud.floor_normal is not None:
        height = vertices @ cloud.floor_normal.to(vertices) - cloud.floor_offset
        surf = surf._replace(visible=surf.visible & (height > cloud.floor_band + config.floor_margin))
    if int(surf.visible.sum()) < 10:
        raise TorchtrackError("the body left the camera's view during fitting")
    observed = observed_vertices(vertices, cloud.camera, border_px=config.border_margin_px,
                                 depth_range=cloud.depth_range, range_margin=config.range_margin)
    pairs = find_pairs(vertices, surf, model.faces, table, index, num_mesh=level.num_mesh,
                       num_cloud=level.num_cloud, max_distance=level.max_distance,
                       tau=config.solver.tau if level.tau is None else level.tau,
                       mesh_weight=config.mesh_weight if level.mesh_weight is None else level.mesh_weight,
                       cloud_weight=config.cloud_weight, trim=level.trim, observed=observed,
                       generator=gen)
    if cloud.floor_normal is None or config.floor_weight <= 0 or feet is None:
        return pairs
    n = cloud.floor_normal.to(vertices)
    low = [ids[(vertices[ids] @ n).topk(min(config.floor_contact_vertices, ids.numel()), largest=False).indices]
           for ids in feet]
    contact = plane_pairs(vertices, torch.cat(low), n, cloud.floor_offset, config.floor_weight, config.solver.tau)
    return concat_pairs(pairs, contact)


def _pose_prior(config: FitConfig) -> tuple[float, ...] | float:
    """Per-DoF pose prior weights: ``config.pose_prior`` on ``config.pose_prior_dofs``."""
    if config.pose_prior <= 0 or not config.pose_prior_dofs:
        return config.solver.pose_prior
    w = [0.0] * sk.NUM_DOF
    for name in config.pose_prior_dofs:
        w[sk.dof_index(name)] = config.pose_prior
    return tuple(w)


@dataclass(frozen=True)
class IcpProblem:
    """What every ICP round of one fit reads: the target clouds (K,), the vertex -> face table of
    the mesh, the generator that draws the pairs (shared by all stages of a fit, so a fit is
    reproducible for a seed) and the foot vertex ids (left, right) of the floor-contact term,
    or None without it."""

    clouds: list[FrameCloud]
    table: torch.Tensor
    generator: torch.Generator
    feet: list[torch.Tensor] | None = None


@dataclass
class IcpRun:
    """Outcome of :func:`_icp`: the final state; converged (a round of the last level settled);
    LM iterations and ICP rounds run; energy (iterations,) after each LM iteration and time_s
    (iterations,) seconds since ``t0`` at each (iterations of a round share its time linearly)."""

    state: BodyState
    converged: bool
    iterations: int
    rounds: int
    energy: list[float]
    time_s: list[float]


def _icp(model, state: BodyState, problem: IcpProblem, levels: Sequence[Level], config: FitConfig,
         t0: float | None = None, progress: _Progress | None = None) -> IcpRun:
    """The multiscale ICP loop over ``levels`` from ``state``; times relative to ``t0`` (default: now)."""
    t0 = time.perf_counter() if t0 is None else t0
    run = IcpRun(state, False, 0, 0, [], [])
    mu = None
    ref_poses = state.poses.clone()
    indexes = [CloudIndex(c.points) for c in problem.clouds]
    for li, level in enumerate(levels):
        settings = replace(config.solver, delta=config.solver.delta if level.delta is None else level.delta,
                           active_shape=level.components, pose_prior=_pose_prior(config))
        for _ in range(level.rounds):
            out = posed(model, run.state)
            pairs = [_frame_pairs(model, out.vertices[k], out.normals[k], c, indexes[k], level, config,
                                  problem.table, problem.generator, problem.feet)
                     for k, c in enumerate(problem.clouds)]
            before = run.state
            run.state, trace, mu = lm_solve(model, run.state, pairs, settings, level.iterations, damping=mu,
                                            ref_poses=ref_poses)
            mu = mu.clamp_min(config.solver.damping)  # new pairs: do not trust a tiny damping blindly
            _log_round(run, trace.energy.tolist(), time.perf_counter() - t0)
            run.iterations += trace.iterations
            run.rounds += 1
            if progress is not None:
                progress.step(run.energy[-1])
            # a round that hardly moved the parameters ends the level (the last level: converged)
            if _settled(before, run.state, config):
                run.converged = li == len(levels) - 1
                break
    return run


def _log_round(run: IcpRun, energies: list[float], now: float) -> None:
    """Append one round's LM energies, spreading the round's wall time linearly over them."""
    start = run.time_s[-1] if run.time_s else 0.0
    run.energy.extend(energies)
    run.time_s.extend(start + (now - start) * (i + 1) / len(energies) for i in range(len(energies)))


def _settled(a: BodyState, b: BodyState, config: FitConfig) -> bool:
    d_shape = float((a.shape - b.shape).abs().max()) if a.shape is not None else 0.0
    d_pose = float((a.poses - b.poses).abs().max())
    return d_shape <= config.shape_tol and d_pose <= config.pose_tol


def _guess_view(model, cloud: FrameCloud, config: FitConfig, problem: IcpProblem) -> tuple[str, float]:
    """Try front and back with a short coarse fit of ``cloud`` alone; return the (name, yaw) of lower energy."""
    best = None
    one = replace(problem, clouds=[cloud])
    for view in ("front", "back"):
        name, yaw = _view_yaw(view, cloud.camera)
        pose = initial_pose(model, cloud, yaw, config=config)
        state = BodyState(pose.new_zeros(1, config.num_components), pose)
        energy = _icp(model, state, one, [config.guess_level], config).energy[-1]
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


def _cameras_with_floor(frames: list, cams: list) -> list:
    """Depth frames whose camera lacks extrinsics get the camera pose from their floor
    (:func:`torchtrack.sensor.camera_pose.cameras_with_pose`, as ``calibrate`` and ``track``);
    without a floor in view they keep a level camera and no floor."""
    from ..sensor.camera_pose import cameras_with_pose

    todo = [i for i, (f, c) in enumerate(zip(frames, cams)) if c is not None and not c.has_extrinsics
            and tuple(np.shape(f)) == c.shape]
    if not todo or any(cams[i] != cams[todo[0]] for i in todo):
        return cams
    fixed, _ = cameras_with_pose([torch.as_tensor(np.asarray(frames[i]) if not isinstance(frames[i], torch.Tensor)
                                                  else frames[i]) for i in todo], [cams[i] for i in todo])
    out = list(cams)
    for i, c in zip(todo, fixed):
        out[i] = c
    return out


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
    cams = _cameras_with_floor(frames, cams)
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
    bar = _Progress(sum(lv.rounds for lv in config.levels), progress)
    try:
        run = _icp(model, BodyState(shape0, pose0), problem, config.levels, config, t0, bar)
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

"""The end-to-end demo on built-in data (``torchtrack demo``).

Make an actor beyond the 13-component shape span, render its calibration pair with
Kinect v1 noise, estimate the shape, rebuild the personalised pose database (and the
mean-body one for the Baak-style baseline), render and track a D3 clip with live fps,
evaluate both trackers against ground truth, and write a report folder: ``summary.md``
and ``summary.json`` with the measured numbers, the fitted mesh (PLY) with its
shape-error picture, error curves, distance-map images and an overlay strip.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .body import Actor, BodyModel, skeleton
from .evaluate import joint_tracking_error, shape_v2v_error, surface_error_frame
from .evaluate.plots import plot_error_curves, render_vertex_errors, save_distance_map_png
from .fit import fit_shape
from .io_utils import atomic_write_text, colorize_depth, write_ply, write_png
from .sensor.noise import KinectV1Noise
from .synth.actors import random_actor
from .synth.dataset import benchmark_camera, calibration_poses, ground_truth, render_clip
from .synth.motions import generate_motion, ground_poses
from .track.database import PoseDatabase
from .track.tracker import create_tracker

log = logging.getLogger(__name__)


@dataclass
class DemoReport:
    """What the demo wrote (file names in ``out``) and the numbers it measured."""

    out: Path
    files: list[str] = field(default_factory=list)
    numbers: dict[str, float] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo's stages (``quick`` shrinks all of them for tests)."""

    actor_seed: int = 7
    db_size: int = 50_000
    clip_seconds: float = 10.0
    difficulty: str = "D3"
    preset: str = "kinect_v1"
    strip_frames: int = 6

    @classmethod
    def quick(cls) -> "DemoConfig":
        return cls(db_size=3_000, clip_seconds=2.0, preset="kinect_v1_320", strip_frames=4)


@dataclass
class _Clip:
    poses: torch.Tensor  # (T, 31) ground-truth poses
    depth: torch.Tensor  # (T, H, W) noisy depth, metres
    mask: torch.Tensor  # (T, H, W) bool, true body pixels
    joints: torch.Tensor  # (T, J, 3)
    rotations: torch.Tensor  # (T, J, 3, 3)
    fps: float


def run_demo(out: str | Path, quick: bool = False, seed: int = 0, device: str = "cpu",
             rerun: str | Path | None = None, rerun_spawn: bool = False) -> DemoReport:
    """Run the demo into folder ``out``; ``quick`` shortens every stage (used by the tests);
    ``rerun`` (an .rrd path) and/or ``rerun_spawn`` also log the personalised track to Rerun."""
    cfg = DemoConfig.quick() if quick else DemoConfig()
    report = DemoReport(Path(out))
    report.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model = BodyModel.load(num_components=13).to(device)
    full = BodyModel.load().to(device)  # all components: the actor lies beyond the 13 used for fitting
    actor = random_actor(full, cfg.actor_seed)
    camera = benchmark_camera(cfg.preset)
    fitted = _shape_stage(report, model, actor, camera, seed)
    databases = _database_stage(report, model, fitted, cfg, seed, device)
    clip = _clip_stage(model, actor, camera, cfg, seed)
    tracks = _track_stage(report, model, fitted, databases, camera, clip)
    if rerun is not None or rerun_spawn:
        _rerun_stage(report, model, camera, clip, tracks["ours"], rerun, rerun_spawn)
    _evaluate_stage(report, model, actor, camera, clip, tracks, cfg)
    report.numbers["demo_time_s"] = time.perf_counter() - t0
    report.lines.append(f"- Whole demo: {report.numbers['demo_time_s']:.1f} s with {torch.get_num_threads()} "
                        f"CPU thread(s){' (quick mode)' if quick else ''}.")
    _write_summary(report)
    return report


def _shape_stage(report: DemoReport, model: BodyModel, actor: Actor, camera, seed: int) -> Actor:
    calib = calibration_poses(model, actor)
    frames = [render_clip(model, actor, calib[v], camera, noise=KinectV1Noise(), seed=seed + k).depth[0]
              for k, v in enumerate(("front", "back"))]
    for view, depth in zip(("front", "back"), frames):
        _add(report, f"calibration_{view}.png",
             write_png(report.out / f"calibration_{view}.png", colorize_depth(depth.cpu().numpy())))
    fit = fit_shape(frames, camera, views=["front", "back"], model=model, progress=True)
    fitted = Actor.from_shape(model, fit.shape, "demo-fitted")
    _add(report, "actor.actor.npz", fitted.save(report.out / "actor.actor.npz"))
    _add(report, "fitted_mesh.ply", write_ply(report.out / "fitted_mesh.ply", fitted.rest_vertices, model.faces))
    err = shape_v2v_error(model, fitted.rest_vertices, actor.rest_vertices)
    _add(report, "shape_error.png", render_vertex_errors(
        report.out / "shape_error.png", fitted.rest_vertices.cpu().numpy(), model.faces.cpu().numpy(),
        err.per_vertex.cpu().numpy(), err.mask.cpu().numpy(), title="shape error [mm] (head excluded)"))
    best = model.project_shape(actor.rest_vertices[None])
    floor_err = shape_v2v_error(model, model.rest_vertices(best)[0], actor.rest_vertices)
    report.numbers.update(fit_time_s=fit.fit_time_s, shape_error_mm=float(err.mean) * 1e3,
                          shape_error_max_mm=float(err.max) * 1e3, shape_floor_13_mm=float(floor_err.mean) * 1e3,
                          fit_residual_p97_mm=fit.residual_p97_mm)
    n = report.numbers
    report.lines.append(
        f"- Shape from two noisy depth images (front and back, {camera.width}x{camera.height}) of an actor "
        f"outside the 13-component span: fitted in {n['fit_time_s']:.1f} s; vertex-to-vertex error "
        f"{n['shape_error_mm']:.1f} mm mean, {n['shape_error_max_mm']:.1f} mm max (pose-compensated, head "
        f"excluded); the best 13-component body is {n['shape_floor_13_mm']:.1f} mm away.")
    return fitted


def _database_stage(report: DemoReport, model, fitted: Actor, cfg: DemoConfig, seed: int, device: str) -> dict:
    out = {}
    for name, body in (("personalised", fitted), ("mean", Actor.mean(model))):
        t = time.perf_counter()
        out[name] = PoseDatabase.build(model, body, size=cfg.db_size, seed=seed, device=device, progress=True)
        report.numbers[f"db_{name}_build_s"] = time.perf_counter() - t
    _add(report, "personalised.db.npz", out["personalised"].save(report.out / "personalised.db.npz"))
    report.lines.append(f"- Pose databases of {cfg.db_size:,} poses: personalised built in "
                        f"{report.numbers['db_personalised_build_s']:.1f} s, mean body (baseline) in "
                        f"{report.numbers['db_mean_build_s']:.1f} s.")
    return out


def _clip_stage(model, actor: Actor, camera, cfg: DemoConfig, seed: int) -> _Clip:
    motion = generate_motion(cfg.difficulty, cfg.clip_seconds, seed + 2, model=model, rest_vertices=actor.rest_vertices)
    poses = ground_poses(model, actor.rest_vertices, motion.poses, motion.lift)
    render = render_clip(model, actor, poses, camera, noise=KinectV1Noise(), seed=seed + 11, progress=True)
    gt = ground_truth(model, actor, poses)
    return _Clip(poses, render.depth, render.body_mask, torch.as_tensor(gt.joints),
                 torch.as_tensor(gt.rotations), float(motion.fps))


def _track_stage(report: DemoReport, model, fitted: Actor, databases: dict, camera, clip: _Clip) -> dict:
    trackers = {"ours": create_tracker("personalised", model, fitted, databases["personalised"], camera),
                "baseline": create_tracker("baseline", model, Actor.mean(model), databases["mean"], camera)}
    tracks = {}
    for name, tracker in trackers.items():
        results, t = [], time.perf_counter()
        bar = tqdm(clip.depth, desc=f"tracking ({name})", unit="frame")
        for k, depth in enumerate(bar):
            results.append(tracker.step(depth))
            bar.set_postfix(fps=f"{(k + 1) / (time.perf_counter() - t):.1f}")
        report.numbers[f"{name}_fps"] = len(results) / (time.perf_counter() - t)
        tracks[name] = results
    return tracks


def _rerun_stage(report: DemoReport, model, camera, clip: _Clip, results, path, spawn: bool) -> None:
    """The personalised track (depth, cloud, skeleton, mesh, confidence) as a Rerun recording."""
    from .body import skeleton as sk
    from .viz import RerunLogger

    bones = [(j, p) for j, p in enumerate(sk.JOINT_PARENTS) if p >= 0]
    with RerunLogger(camera, model.faces, bones, path=path, spawn=spawn) as viz:
        for k, (depth, result) in enumerate(zip(clip.depth, results)):
            viz.log_frame(k, k / clip.fps, depth, result)
    if path is not None:
        report.lines.append(f"- Rerun recording of the personalised track: `{path}` (open it with `rerun {path}`).")


def _evaluate_stage(report: DemoReport, model, actor: Actor, camera, clip: _Clip, tracks: dict,
                    cfg: DemoConfig) -> None:
    valid = clip.mask & (clip.depth > 0)
    points = [camera.backproject_world(d)[m].to(model.template) for d, m in zip(clip.depth, valid)]
    surface, joint = {}, {}
    for name, results in tracks.items():
        joints = torch.stack([r.joints for r in results]).to(clip.joints)
        je = joint_tracking_error(joints, clip.joints, clip.rotations)
        frames = [surface_error_frame(p, _vertices(model, r), model.faces) for p, r in zip(points, results)]
        surface[name] = np.array([float(f.quantile) for f in frames])
        joint[name] = je.per_frame.cpu().numpy()
        report.numbers[f"{name}_joint_error_mm"] = float(je.mean) * 1e3
        report.numbers[f"{name}_surface_error_mm"] = float(np.nanmean(surface[name])) * 1e3
        if name == "ours":
            _distance_maps(report, valid, frames)
            _overlay_strip(report, camera, clip, results, cfg)
    _add(report, "surface_error_curves.png", plot_error_curves(
        report.out / "surface_error_curves.png", surface, fps=clip.fps,
        title=f"{cfg.difficulty}: 97% surface error per frame"))
    _add(report, "joint_error_curves.png", plot_error_curves(
        report.out / "joint_error_curves.png", joint, fps=clip.fps, ylabel="joint tracking error [mm]",
        title=f"{cfg.difficulty}: joint error per frame"))
    n = report.numbers
    report.lines.append(
        f"- Tracked a {cfg.clip_seconds:g} s {cfg.difficulty} clip ({len(clip.depth)} frames, Kinect v1 noise): "
        f"ours {n['ours_fps']:.1f} fps, joint error {n['ours_joint_error_mm']:.1f} mm, surface error (97%) "
        f"{n['ours_surface_error_mm']:.1f} mm; Baak-style baseline {n['baseline_fps']:.1f} fps, "
        f"{n['baseline_joint_error_mm']:.1f} mm, {n['baseline_surface_error_mm']:.1f} mm.")


def _vertices(model, result) -> torch.Tensor:
    if result.vertices is None:
        raise RuntimeError("the tracker returned no mesh; the demo needs vertices for the surface error")
    return result.vertices.to(model.template)


def _distance_maps(report: DemoReport, valid: torch.Tensor, frames) -> None:
    for k in np.linspace(0, len(frames) - 1, 3).round().astype(int):
        mask = valid[k].cpu().numpy()
        dist = np.zeros(mask.shape)
        dist[mask] = frames[k].distances.cpu().numpy()
        name = f"distance_map_{k:04d}.png"
        _add(report, name, save_distance_map_png(report.out / name, mask, dist))


def _overlay_strip(report: DemoReport, camera, clip: _Clip, results, cfg: DemoConfig) -> None:
    """Depth frames with the ground-truth skeleton (white) and the tracked one (magenta)."""
    import cv2

    tiles = []
    for k in np.linspace(0, len(results) - 1, cfg.strip_frames).round().astype(int):
        img = np.ascontiguousarray(colorize_depth(clip.depth[k].cpu().numpy()))
        for joints, color in ((clip.joints[k], (255, 255, 255)), (results[k].joints, (255, 0, 255))):
            uv = camera.project(joints[None].to(torch.float64)).pixels[0].cpu().numpy()
            for j, p in enumerate(skeleton.JOINT_PARENTS):
                if p >= 0:
                    cv2.line(img, tuple(int(x) for x in uv[j]), tuple(int(x) for x in uv[p]), color, 1)
        tiles.append(img)
    _add(report, "overlay_strip.png", write_png(report.out / "overlay_strip.png", np.concatenate(tiles, 1)))


def _add(report: DemoReport, name: str, path: Path) -> None:
    report.files.append(name)
    log.info("wrote %s", path)


def _write_summary(report: DemoReport) -> None:
    text = "# torchtrack demo\n\n" + "\n".join(report.lines) + "\n\n## Files\n\n" + \
        "\n".join(f"- `{f}`" for f in report.files) + "\n"
    atomic_write_text(report.out / "summary.md", text)
    numbers = {k: float(v) for k, v in report.numbers.items()}
    atomic_write_text(report.out / "summary.json", json.dumps({"files": report.files, "numbers": numbers}, indent=2))

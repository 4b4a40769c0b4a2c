"""Benchmark shape estimation (paper Sect. III-C) on the five held-out benchmark actors.

Synthetic Kinect v1 frames (640x480, f = 580 px) of each actor in the calibration pose,
seen from the front and the back by the benchmark camera 2.6 m away, in a room (floor
and back wall), with Kinect v1 noise; :func:`torchtrack.fit.fit_shape` on them; the
mean vertex-to-vertex error after pose compensation, heads excluded.

Sections (each a row group in the table and a key in bench/shape.json):
  two_view      front + back (the paper's setting; target <= 8 mm mean, paper 10.1 mm)
  floor         the best 13-component body (model.project_shape of the ground truth)
  perturbed     calibration poses perturbed by up to 20 deg at shoulders, elbows, hips, knees
  single_view   the front view only
  four_views    yaw 0, 90, 180, 270 degrees
  feet_cut      front + back with the camera pitched up so that the bottom image border passes
                through 15% of the actor's height where it stands (mid-shin): feet and ankles
                out of frame; error and its difference from two_view (target <= +1 mm)
  head_cut      pitched down so that the top border passes through 86% of the height (below
                the chin): the head out of frame (heads are excluded from the error anyway)
  adam          the plain-PyTorch baseline: autograd + Adam on a symmetric point-to-point
                chamfer loss (torch.cdist, subsampled points), error at our wall time and at
                convergence

With --no-floor-prior every fit runs without the floor-contact prior (the floor unknown,
as with a camera of unknown pose and no floor in view).

Run: python scripts/bench_shape.py [--threads 1] [--actors M1 F1] [--sections two_view floor] [--quick]
(about 10 minutes on the shared 2-core machine, most of it the 90 s Adam baseline per actor)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack.bench_report import print_table, write_json  # noqa: E402
from torchtrack.body import BodyModel, poses, skeleton as sk  # noqa: E402
from torchtrack.fit import FitConfig, fit_shape  # noqa: E402
from torchtrack.fit.correspondences import Pairs, visible_vertices  # noqa: E402
from torchtrack.fit.solver import BodyState, SolverSettings, lm_solve  # noqa: E402
from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at  # noqa: E402
from torchtrack.sensor.noise import KinectV1Noise  # noqa: E402
from torchtrack.sensor.scene import default_room, render_scene  # noqa: E402

ACTORS = ("M1", "M2", "M3", "F1", "F2")
PERTURBED_DOFS = ("shoulder_l_flex", "shoulder_l_abduct", "shoulder_r_flex", "shoulder_r_abduct",
                  "elbow_l_flex", "elbow_r_flex", "hip_l_flex", "hip_l_abduct", "hip_r_flex", "hip_r_abduct",
                  "knee_l_flex", "knee_r_flex")


# ---------------------------------------------------------------------------- data
def benchmark_camera():
    return camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


def cut_camera(height: float, fraction: float, edge: str):
    """The benchmark camera pitched so that its ``edge`` ("bottom" or "top") image border passes
    through z = fraction * height at the actor's position (y = 0): the rest of the body beyond
    that border is out of frame. The ray through image row v has elevation
    pitch - atan((v - cy) / fy); the border rows are -0.5 and H - 0.5."""
    cam = benchmark_camera()
    row = cam.height - 0.5 if edge == "bottom" else -0.5
    eye = BENCHMARK_EYE
    distance = BENCHMARK_TARGET[1] - eye[1]
    pitch = math.atan2(fraction * height - eye[2], distance) + math.atan((row - cam.cy) / cam.fy)
    target = (eye[0], BENCHMARK_TARGET[1], eye[2] + distance * math.tan(pitch))
    return camera_preset("kinect_v1", look_at(eye, target))


CUTS = {"feet_cut": (0.15, "bottom"), "head_cut": (0.86, "top")}


def calibration_frame(model, rest: torch.Tensor, yaw: float, camera, seed: int, perturb_deg: float = 0.0,
                      noise: bool = True) -> torch.Tensor:
    """Depth (H, W) of rest vertices (P, 3) in the calibration pose turned by ``yaw``, standing
    on the floor of a room (floor z = 0 and a back wall), with Kinect v1 noise."""
    pose = poses.calibration_pose("front")
    pose[0, sk.dof_index("root_yaw")] = yaw
    if perturb_deg > 0:
        g = torch.Generator().manual_seed(1000 + seed)
        for name in PERTURBED_DOFS:
            pose[0, sk.dof_index(name)] += math.radians(perturb_deg) * float(2 * torch.rand(1, generator=g) - 1)
        lo, hi = sk.dof_limits()
        pose = torch.maximum(torch.minimum(pose, hi), lo)
    verts = model.pose_rest(rest[None], pose).vertices
    verts = verts - torch.tensor([0.0, 0.0, 1.0]) * verts[..., 2].min()  # soles on the floor z = 0
    depth = render_scene(verts, model.faces, camera, default_room()).depth[0]
    return KinectV1Noise().apply(depth, camera, seed=seed) if noise else depth


# ----------------------------------------------------------------- shape error
def head_mask(model) -> torch.Tensor:
    """Vertices (P,) bool whose dominant skinning joint is the head."""
    dom = model.skin_joints.gather(1, model.skin_weights.argmax(1, keepdim=True))[:, 0]
    return dom == sk.JOINT_NAMES.index("head")


def shape_error_local(model, est_rest: torch.Tensor, gt_rest: torch.Tensor, iterations: int = 15) -> float:
    """Mean vertex distance (m), heads excluded, after pose-compensating est_rest (P, 3) onto
    gt_rest (P, 3) in the rest pose (paper Sect. III-C; vertex correspondences are known,
    so the compensation is a pose-only least-squares fit of the estimated body to the
    ground-truth vertices, the heads excluded from it as well)."""
    keep = ~head_mask(model)
    ids = keep.nonzero().squeeze(1)
    n, dt = ids.numel(), est_rest.dtype
    bary = torch.zeros(n, 3, dtype=dt)
    bary[:, 0] = 1
    pairs = Pairs(ids, torch.arange(n)[:, None].expand(n, 3), bary, gt_rest[ids],
                  torch.full((n,), 1.0 / n, dtype=dt), torch.full((n,), -1), torch.ones(n, dtype=torch.bool))
    st = BodyState(None, torch.zeros(1, 31, dtype=dt))
    st, _, _ = lm_solve(model, st, [pairs], SolverSettings(robust="none", shape_prior=0.0, check_every=100),
                        iterations, rest_vertices=est_rest[None])
    v = model.pose_rest(est_rest[None], st.poses).vertices[0]
    return float((v - gt_rest).norm(dim=-1)[keep].mean())


def shape_error(model, est_rest: torch.Tensor, gt_rest: torch.Tensor) -> tuple[float, str]:
    """(error metres, which implementation): torchtrack.evaluate's shape_v2v_error when it
    exists, else the local pose compensation above."""
    try:
        from torchtrack.evaluate import shape_v2v_error
    except ImportError:
        return shape_error_local(model, est_rest, gt_rest), "local pose compensation (scripts/bench_shape.py)"
    return float(shape_v2v_error(model, est_rest, gt_rest).mean), "torchtrack.evaluate.shape_v2v_error"


# ------------------------------------------------------------------------ our fit
def run_fit(model, frames, camera, views, config: FitConfig, gt_rest: torch.Tensor) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    r = fit_shape(frames, camera, views, model=model, config=config)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    err, _ = shape_error(model, model.rest_vertices(r.shape[None])[0], gt_rest)
    return {"v2v_error_mm": 1000 * err, "fit_time_s": wall, "cpu_time_s": cpu, "residual_mean_mm": r.residual_mean_mm,
            "residual_p97_mm": r.residual_p97_mm, "icp_rounds": r.rounds, "iterations": r.iterations,
            "converged": r.converged, "_result": r}


# ------------------------------------------------------------- plain-PyTorch baseline
def adam_baseline(model, frames, camera, views, gt_rest: torch.Tensor, our_time_s: float, *,
                  iterations: int = 2000, max_seconds: float = 90.0, points: int = 2000, lr: float = 0.003,
                  every: int = 25, shape_prior: float = 1e-6) -> dict:
    """What a user would write: autograd + Adam on a symmetric point-to-point chamfer loss.

    Same model, same initial poses, the same segmented clouds, visible vertices from the same
    z-buffer test (re-evaluated every ``every`` iterations), ``points`` random cloud points
    and visible vertices per frame per iteration, torch.cdist, squared distances, the same
    Tikhonov prior. Error checkpoints every ``every`` iterations (evaluation time excluded).
    """
    from torchtrack.fit.shape_fit import _view_yaw, frame_cloud, initial_pose

    clouds = [frame_cloud(f, camera, k) for k, f in enumerate(frames)]
    pose0 = torch.cat([initial_pose(model, c, _view_yaw(v, c.camera)[1]) for c, v in zip(clouds, views)])
    shape = torch.zeros(1, model.num_components, requires_grad=True)
    pose = pose0.clone().requires_grad_(True)
    opt = torch.optim.Adam([shape, pose], lr=lr)
    g = torch.Generator().manual_seed(0)
    K = len(frames)
    elapsed, curve, vis = 0.0, [], None
    for it in range(iterations + 1):
        if it % every == 0:
            err, _ = shape_error(model, model.rest_vertices(shape.detach())[0], gt_rest)
            curve.append((elapsed, it, 1000 * err))
            if it == iterations or elapsed > max_seconds:
                break
        t0 = time.perf_counter()
        out = model(shape.expand(K, -1), pose)
        if vis is None or it % every == 0:
            vis = [visible_vertices(out.vertices[k:k + 1], out.normals[k:k + 1], model.faces, c.camera)[0]
                   for k, c in enumerate(clouds)]
        loss = 0.5 * shape_prior * (shape ** 2).sum()
        for k, c in enumerate(clouds):
            v = out.vertices[k][vis[k]]
            v = v[torch.randperm(v.shape[0], generator=g)[:points]]
            q = c.points[torch.randperm(c.points.shape[0], generator=g)[:points]]
            d = torch.cdist(v, q) ** 2
            loss = loss + 0.5 * (d.min(1).values.mean() + d.min(0).values.mean())
        opt.zero_grad()
        loss.backward()
        opt.step()
        elapsed += time.perf_counter() - t0
    at_ours = [e for t, _, e in curve if t <= our_time_s]
    return {"error_at_our_time_mm": at_ours[-1] if at_ours else curve[0][2], "our_time_s": our_time_s,
            "final_error_mm": curve[-1][2], "best_error_mm": min(e for _, _, e in curve),
            "final_time_s": curve[-1][0], "iterations": curve[-1][1],
            "curve": [{"time_s": t, "iteration": i, "v2v_error_mm": e} for t, i, e in curve]}


# ---------------------------------------------------------------------------- main
SECTIONS = ("two_view", "floor", "perturbed", "single_view", "four_views", "feet_cut", "head_cut", "adam")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the machine is shared)")
    ap.add_argument("--actors", nargs="+", default=list(ACTORS))
    ap.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    ap.add_argument("--seed", type=int, default=0, help="noise seed offset")
    ap.add_argument("--adam-iterations", type=int, default=2000)
    ap.add_argument("--adam-seconds", type=float, default=90.0)
    ap.add_argument("--quick", action="store_true", help="two actors, a 20 s baseline (a smoke run)")
    ap.add_argument("--no-floor-prior", action="store_true",
                    help="fit without the floor-contact prior (floor_weight 0), as with the floor unknown")
    ap.add_argument("--out", default=None, help="JSON path (default bench/shape.json)")
    args = ap.parse_args(argv)
    if args.quick:
        args.actors, args.adam_seconds = args.actors[:1] + args.actors[3:4], 20.0
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    model = BodyModel.load(num_components=13)
    cam = benchmark_camera()
    config = FitConfig(check=False, threads=args.threads)
    if args.no_floor_prior:
        config = replace(config, floor_weight=0.0)
    impl = shape_error(model, model.template, model.template)[1]
    rows, results = [], {s: {} for s in args.sections}
    for ai, actor in enumerate(args.actors):
        gt = model.actor_vertices(actor)
        seed = 10 * ai + args.seed
        front_back = [calibration_frame(model, gt, 0.0, cam, seed),
                      calibration_frame(model, gt, math.pi, cam, seed + 1)]
        base = None
        if {"two_view", "adam", *CUTS} & set(args.sections):
            base = run_fit(model, front_back, cam, ["front", "back"], config, gt)
            if "two_view" in args.sections:
                results["two_view"][actor] = base
        if "floor" in args.sections:
            err, _ = shape_error(model, model.rest_vertices(model.project_shape(gt[None], 13))[0], gt)
            results["floor"][actor] = {"v2v_error_mm": 1000 * err}
        if "perturbed" in args.sections:
            frames = [calibration_frame(model, gt, 0.0, cam, seed, perturb_deg=20.0),
                      calibration_frame(model, gt, math.pi, cam, seed + 1, perturb_deg=20.0)]
            results["perturbed"][actor] = run_fit(model, frames, cam, ["front", "back"], config, gt)
        if "single_view" in args.sections:
            results["single_view"][actor] = run_fit(model, front_back[:1], cam, ["front"], config, gt)
        if "four_views" in args.sections:
            yaws = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2]
            frames = [calibration_frame(model, gt, y, cam, seed + i) for i, y in enumerate(yaws)]
            results["four_views"][actor] = run_fit(model, frames, cam, yaws, config, gt)
        height = float(gt[:, 2].max() - gt[:, 2].min())
        for sec, (fraction, edge) in CUTS.items():
            if sec in args.sections:
                cam_cut = cut_camera(height, fraction, edge)
                frames = [calibration_frame(model, gt, 0.0, cam_cut, seed),
                          calibration_frame(model, gt, math.pi, cam_cut, seed + 1)]
                rec = run_fit(model, frames, cam_cut, ["front", "back"], config, gt)
                rec["delta_vs_two_view_mm"] = rec["v2v_error_mm"] - base["v2v_error_mm"]
                results[sec][actor] = rec
        if "adam" in args.sections:
            results["adam"][actor] = adam_baseline(model, front_back, cam, ["front", "back"], gt,
                                                   base["fit_time_s"], iterations=args.adam_iterations,
                                                   max_seconds=args.adam_seconds)
        for sec in args.sections:
            rec = results[sec].get(actor)
            if rec is None:
                continue
            rec.pop("_result", None)
            rows.append({"section": sec, "actor": actor, **{k: v for k, v in rec.items() if k != "curve"}})
            print(f"{sec:12s} {actor}: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                                       for k, v in rec.items() if k != "curve"), flush=True)
    summary = {}
    for sec in args.sections:
        recs = list(results[sec].values())
        keys = [k for k in recs[0] if isinstance(recs[0][k], (int, float)) and not isinstance(recs[0][k], bool)]
        summary[sec] = {f"mean_{k}": sum(r[k] for r in recs) / len(recs) for k in keys}
        if sec in CUTS:
            summary[sec]["max_delta_vs_two_view_mm"] = max(r["delta_vs_two_view_mm"] for r in recs)
        rows.append({"section": sec, "actor": "mean", **summary[sec]})
    if "two_view" in summary:
        for sec in ("perturbed", "single_view", "four_views"):
            if sec in summary:
                summary[sec]["delta_vs_two_view_mm"] = (summary[sec]["mean_v2v_error_mm"]
                                                        - summary["two_view"]["mean_v2v_error_mm"])
    cols = ["section", "actor", "v2v_error_mm", "mean_v2v_error_mm", "delta_vs_two_view_mm",
            "mean_delta_vs_two_view_mm", "fit_time_s", "mean_fit_time_s",
            "mean_cpu_time_s", "residual_p97_mm", "error_at_our_time_mm", "mean_error_at_our_time_mm",
            "final_error_mm", "mean_final_error_mm", "mean_final_time_s"]
    cols = [c for c in cols if any(c in r for r in rows)]
    print()
    print_table(rows, cols)
    doc = {"actors": list(args.actors), "camera": "kinect_v1 640x480 at (0, -2.6, 1.0) looking +Y, room, "
                                                   "KinectV1Noise()", "shape_error": impl,
           "threads": args.threads, "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
           "floor_prior": not args.no_floor_prior,
           "cuts": {sec: {"height_fraction": f, "border": e} for sec, (f, e) in CUTS.items()},
           "targets": {"two_view_mean_v2v_error_mm": 8.0, "paper_two_view_mm": 10.1, "fit_time_s": 5.0,
                       "robustness_delta_mm": 3.0, "cut_delta_mm": 1.0},
           "summary": summary, "per_actor": results}
    path = write_json("shape", doc, args.out)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

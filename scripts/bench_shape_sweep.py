"""Seed sweep of the shape fit over random in-span bodies (issue 20: shape/pose identifiability).

Each body is phi ~ N(0, 1) over the 13 fitted components (seed s: ``torch.randn(1, 13,
generator=torch.Generator().manual_seed(s))``), posed in the front and back calibration
poses and rendered at 640x480 (Kinect v1 intrinsics). Two data settings:

  clean   noise-free, camera 2.2 m away (the tests' ``near_camera``), no floor in view
  noisy   Kinect v1 noise (``KinectV1Noise``, seed 2 s / 2 s + 1 per view), the benchmark camera
          2.6 m away, no floor in view

and two fit configurations:

  default     ``FitConfig()`` (what ``fit_shape`` and ``torchtrack calibrate`` use), check off
  prior-free  no pose prior, shape prior 1e-9 (the tests' ``span_case`` configuration)

Per fit: the pose-compensated vertex-to-vertex error (``evaluate.shape_v2v_error``, heads
excluded, paper Sect. III-C), the *raw* rest-pose error (rest meshes compared as they are,
no pose fitted, heads excluded), the largest shape component error (std), the residual
97 % quantile over all cloud points, the fit time, and the residual p97 at the true body
and poses for the same clouds (the floor the data allows). The table gives, per setting,
the median, 90 % quantile and maximum of each; bench/shape_sweep.json every fit.

Run: python scripts/bench_shape_sweep.py [--clean 50] [--noisy 20] [--configs default prior-free]
(about 6 s per fit on one thread of the shared 2-core machine; the default run is
50 clean x 2 configs + 20 noisy x 1 config = 120 fits)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack.sensor.segment import SegmentConfig  # noqa: E402
from torchtrack.bench_report import print_table, write_json  # noqa: E402
from torchtrack.body import BodyModel, poses  # noqa: E402
from torchtrack.evaluate.shape_error import model_head_mask, shape_v2v_error  # noqa: E402
from torchtrack.fit import FitConfig, fit_shape  # noqa: E402
from torchtrack.fit.shape_fit import _residuals  # noqa: E402
from torchtrack.fit.correspondences import vertex_face_table  # noqa: E402
from torchtrack.fit.solver import BodyState  # noqa: E402
from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at  # noqa: E402
from torchtrack.sensor.noise import KinectV1Noise  # noqa: E402
from torchtrack.sensor.render import render_depth  # noqa: E402

NEAR_EYE, NEAR_TARGET = (0.0, -2.2, 0.8), (0.0, 0.0, 0.85)  # as tests/fit/fit_helpers.py


def configs() -> dict[str, FitConfig]:
    base = FitConfig(check=False, segment=SegmentConfig(floor=None))
    free = dataclasses.replace(base, pose_prior=0.0, solver=dataclasses.replace(base.solver, shape_prior=1e-9))
    return {"default": base, "prior-free": free}


def calibration_poses() -> torch.Tensor:
    return torch.cat([poses.calibration_pose("front"), poses.calibration_pose("back")])


def frames_of(model, phi: torch.Tensor, camera, noise: bool, seed: int) -> list[torch.Tensor]:
    verts = model(phi.expand(2, -1), calibration_poses()).vertices
    depth = [render_depth(v, model.faces, camera).depth for v in verts]
    if noise:
        depth = [KinectV1Noise().apply(d, camera, seed=2 * seed + k) for k, d in enumerate(depth)]
    return depth


def one_fit(model, model64, table, head, phi, camera, noise: bool, seed: int, config: FitConfig) -> dict:
    frames = frames_of(model, phi, camera, noise, seed)
    t0 = time.perf_counter()
    r = fit_shape(frames, camera, ["front", "back"], model=model, config=config)
    dt = time.perf_counter() - t0
    est = model64.rest_vertices(r.shape[None].double())[0]
    gt = model64.rest_vertices(phi.double())[0]
    v2v = shape_v2v_error(model64, est, gt)
    raw = (est - gt).norm(dim=-1)[~head]
    at_truth = torch.cat(_residuals(model, BodyState(phi, calibration_poses()), r.clouds, table, config)) * 1000
    d = (r.shape - phi[0]).abs()
    return {"seed": seed, "v2v_mean_mm": 1000 * float(v2v.mean), "v2v_max_mm": 1000 * float(v2v.max),
            "rest_mean_mm": 1000 * float(raw.mean()), "rest_max_mm": 1000 * float(raw.max()),
            "shape_err_max_std": float(d.max()), "worst_component": int(d.argmax()),
            "residual_p97_mm": r.residual_p97_mm, "truth_residual_p97_mm": float(at_truth.double().quantile(0.97)),
            "fit_time_s": dt, "plausible": r.plausible}


def summary(name: str, rows: list[dict]) -> dict:
    out = {"setting": name, "fits": len(rows)}
    for key in ("v2v_mean_mm", "v2v_max_mm", "rest_mean_mm", "rest_max_mm", "shape_err_max_std",
                "residual_p97_mm", "fit_time_s"):
        x = torch.tensor([r[key] for r in rows], dtype=torch.float64)
        out[key] = f"{float(x.median()):.2f} / {float(x.quantile(0.9)):.2f} / {float(x.max()):.2f}"
    worst = max(rows, key=lambda r: r["rest_max_mm"])
    out["worst_seed"] = worst["seed"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clean", type=int, default=50, help="noise-free bodies (seeds 0..N-1)")
    ap.add_argument("--noisy", type=int, default=20, help="noisy bodies (seeds 0..N-1)")
    ap.add_argument("--configs", nargs="+", default=["default", "prior-free"], choices=list(configs()))
    ap.add_argument("--noisy-configs", nargs="+", default=["default"], choices=list(configs()))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="JSON path (default bench/shape_sweep.json)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = BodyModel.load(num_components=13)
    model64 = BodyModel.load(num_components=13).double()
    table = vertex_face_table(model.faces, model.num_vertices)
    head = model_head_mask(model64)
    near = camera_preset("kinect_v1", look_at(NEAR_EYE, NEAR_TARGET))
    far = camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))
    cfgs = configs()
    plan = [(f"clean/{c}", near, False, args.clean, c) for c in args.configs]
    plan += [(f"noisy/{c}", far, True, args.noisy, c) for c in args.noisy_configs]
    results, table_rows = {}, []
    for name, cam, noise, n, c in plan:
        rows = []
        for seed in range(n):
            phi = torch.randn(1, 13, generator=torch.Generator().manual_seed(seed))
            row = one_fit(model, model64, table, head, phi, cam, noise, seed, cfgs[c])
            rows.append(row)
            print(f"{name} seed {seed:2d}: v2v {row['v2v_mean_mm']:.2f} mm (max {row['v2v_max_mm']:.1f}), "
                  f"rest {row['rest_mean_mm']:.2f} mm (max {row['rest_max_mm']:.1f}), "
                  f"shape {row['shape_err_max_std']:.2f} std (c{row['worst_component']}), "
                  f"p97 {row['residual_p97_mm']:.2f} mm (truth {row['truth_residual_p97_mm']:.2f}), "
                  f"{row['fit_time_s']:.1f} s", flush=True)
        if rows:
            results[name] = rows
            table_rows.append(summary(name, rows))
    print("\nmedian / 90 % quantile / max over the fits (mm; shape error in standard deviations)\n")
    print_table(table_rows, ["setting", "fits", "v2v_mean_mm", "v2v_max_mm", "rest_mean_mm", "rest_max_mm",
                             "shape_err_max_std", "residual_p97_mm", "fit_time_s", "worst_seed"])
    path = write_json("shape_sweep", {"summary": table_rows, "fits": results}, args.out)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark the tracker with the camera known and unknown, over camera placements.

    python scripts/bench_camera.py [--actors M1 F1] [--difficulties D1 D2 D3 D4] [--seconds 3]
                                   [--views level pitch-15 pitch-30 roll5 h0.6 h1.8] [--db-size 10000]
                                   [--threads 1] [--preset kinect_v1_320]

For every camera view of :data:`torchtrack.evaluate.benchmark.CAMERA_VIEWS` the benchmark
clips (take 2, Kinect v1 noise, floor and wall) are tracked twice by the personalised
tracker: with the true extrinsics, and with intrinsics only (the tracker estimates the
camera pose from the depth; its outputs are mapped into the true world through the
``T_cam_from_world`` it reports). Joint error (offset-normalised and plain), surface
error (97 % quantile) and frames reported lost, mean over the clips. The unknown-camera
figures must stay within 10 % of the known ones with no more lost frames.

Writes bench/camera.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack import bench_report  # noqa: E402
from torchtrack.evaluate.benchmark import CAMERA_VIEWS, BenchmarkConfig, run_benchmark  # noqa: E402
from torchtrack.track.builders import tracker_builder  # noqa: E402
from torchtrack.track.tracker import TrackerConfig  # noqa: E402
from torchtrack.track.tracker_records import with_overrides  # noqa: E402


def run_condition(cfg: BenchmarkConfig, db_size: int, cache: str, free_space_weight: float | None = None,
                  local_free_space_weight: float | None = None, tracker_fields: dict | None = None,
                  overrides: tuple[str, ...] = ()) -> dict:
    t0 = time.perf_counter()
    tc = with_overrides(dataclasses.replace(TrackerConfig(), **(tracker_fields or {})), overrides)
    if free_space_weight is not None:
        tc = dataclasses.replace(tc, fusion=dataclasses.replace(tc.fusion, free_space_weight=free_space_weight))
    if local_free_space_weight is not None:
        tc = dataclasses.replace(tc, local=dataclasses.replace(
            tc.local, free_space=dataclasses.replace(tc.local.free_space, weight=local_free_space_weight)))
    bench = run_benchmark({"ours": tracker_builder("personalised", db_size=db_size, config=tc)}, config=cfg,
                          cache_dir=cache, progress=False)
    res = bench.results
    return {"view": cfg.view, "camera": "known" if cfg.camera_known else "unknown",
            "joint_mm": 1e3 * float(np.mean([float(r.joint.mean) for r in res])),
            "joint_plain_mm": 1e3 * float(np.mean([float(r.joint.mean_plain) for r in res])),
            "surface_mm": 1e3 * float(np.nanmean([r.surface_mean for r in res])),
            "lost_frames": int(sum(r.lost_frames for r in res)),
            "frames": int(sum(r.num_frames for r in res)),
            "per_clip": [{"actor": r.actor, "difficulty": r.difficulty, "joint_mm": 1e3 * float(r.joint.mean),
                          "surface_mm": 1e3 * r.surface_mean, "lost_frames": r.lost_frames} for r in res],
            "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actors", nargs="+", default=["M1", "F1"])
    ap.add_argument("--difficulties", nargs="+", default=["D1", "D2", "D3", "D4"])
    ap.add_argument("--views", nargs="+", default=list(CAMERA_VIEWS))
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--db-size", type=int, default=10_000)
    ap.add_argument("--preset", default="kinect_v1_320")
    ap.add_argument("--surface-every", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", default=".cache/benchmark")
    ap.add_argument("--free-space-weight", type=float, default=None, help="tracker free-space weight (A/B)")
    ap.add_argument("--local-free-space-weight", type=float, default=None,
                    help="weight of the local optimisation's free-space term (A/B)")
    ap.add_argument("--reflect", nargs="*", default=None, choices=["init", "local"],
                    help="TrackerConfig.reflect_init / reflect_local on (A/B; no value: both off)")
    ap.add_argument("--flip-margin", type=float, default=None, help="TrackerConfig.flip_margin, metres (A/B)")
    ap.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                    help="TrackerConfig fields, e.g. rival_frames=0 flip_margin=0.01 (A/B)")
    ap.add_argument("--conditions", nargs="+", default=["known", "unknown"], choices=["known", "unknown"])
    ap.add_argument("--out", default=None, help="JSON path (default bench/camera.json)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    fields = {} if args.reflect is None else {"reflect_init": "init" in args.reflect,
                                              "reflect_local": "local" in args.reflect}
    if args.flip_margin is not None:
        fields["flip_margin"] = args.flip_margin
    rows = []
    for view in args.views:
        base = BenchmarkConfig(actors=tuple(args.actors), difficulties=tuple(args.difficulties), seconds=args.seconds,
                               preset=args.preset, surface_every=args.surface_every, view=view, image_clips=0)
        for known in [c == "known" for c in args.conditions]:
            row = run_condition(dataclasses.replace(base, camera_known=known), args.db_size, args.cache,
                                args.free_space_weight,
                                args.local_free_space_weight, fields, tuple(args.set))
            rows.append(row)
            print(f"{view:9s} camera {row['camera']:7s}: joints {row['joint_mm']:.1f} mm "
                  f"(plain {row['joint_plain_mm']:.1f}), surface {row['surface_mm']:.1f} mm, "
                  f"lost {row['lost_frames']}/{row['frames']}, {row['wall_s']:.0f} s", flush=True)
    table = [{k: (round(v, 1) if isinstance(v, float) else v) for k, v in r.items() if k != "per_clip"} for r in rows]
    bench_report.print_table(table, ["view", "camera", "joint_mm", "joint_plain_mm", "surface_mm", "lost_frames",
                                     "frames", "wall_s"])
    path = bench_report.write_json("camera", {"args": vars(args), "rows": rows}, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

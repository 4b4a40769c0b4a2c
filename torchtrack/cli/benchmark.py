"""``torchtrack benchmark``: the paper-style synthetic tracking benchmark into a report folder."""

from __future__ import annotations

import argparse

EXAMPLE = """examples:
  torchtrack benchmark --quick --out out/bench-quick
  torchtrack benchmark --trackers oracle,trivial --actors M1,F1 --difficulties D1,D3 --seconds 20 \\
      --out out/bench --cache .cache/benchmark

  torchtrack benchmark --trackers ours,baak --executor ray --ray-address auto --out out/bench \
      --cache /shared/bench-cache

Trackers come from a registry (name -> "module:builder"); the reference trackers
"oracle" (ground truth: the noise floor) and "trivial" (a fixed pose at the cloud's
centroid: the ceiling) are always there. Clips are rendered once and cached.
Each clip (actor x difficulty) is one task: --executor ray runs them in parallel (one
torch thread each), the report is the same as with the local executor; a clip that
fails is reported and the report is written from the others; --resume keeps the clips
an earlier run with the same settings finished (OUT/tasks/)."""


def _names(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def add_parser(sub) -> None:
    from ..scale.executor import add_executor_options

    p = sub.add_parser("benchmark", help="run the synthetic tracking benchmark (Table I, Figs. 6-7)",
                       description="Render (or load cached) synthetic Kinect v1 clips of actors M1-M3, F1-F2 "
                                   "performing motions of difficulty D1-D4, run each tracker on take 2 and "
                                   "write tables, curves, distance maps and JSON into a report folder.",
                       epilog=EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="CI size: actor M1, 2 s clips, 320x240 (other options still override)")
    p.add_argument("--trackers", type=_names, default=("oracle", "trivial"),
                   help="comma-separated registered trackers (default: oracle,trivial)")
    p.add_argument("--actors", type=_names, default=None, help="comma-separated, from M1,M2,M3,F1,F2 (default: all)")
    p.add_argument("--difficulties", type=_names, default=None, help="comma-separated, from D1,D2,D3,D4 (default: all)")
    p.add_argument("--seconds", type=float, default=None, help="clip length in seconds (default 20; quick 2)")
    p.add_argument("--camera", "--preset", dest="preset", default=None,
                   help="camera preset (default kinect_v1 640x480; quick kinect_v1_320)")
    p.add_argument("--view", default=None,
                   help="camera placement: level (default), pitch-15, pitch-30, roll5, h0.6, h1.8 "
                        "(height, pitch and roll in torchtrack.evaluate.benchmark.CAMERA_VIEWS)")
    p.add_argument("--camera-unknown", action="store_true",
                   help="withhold the extrinsics from the trackers (they estimate the camera pose from the "
                        "depth); results are compared through each frame's reported T_cam_from_world")
    p.add_argument("--real-motion", action="store_true",
                   help="the real-motion track instead: CMU subjects 131 and 7 (held out of every database) on the "
                        "actors, ours vs the Baak-style baseline (needs ../shared/data or --data)")
    p.add_argument("--data", default=None, help="data root with cmu-mocap/ and cmu-cc/ (real-motion track)")
    p.add_argument("--surface-every", type=int, default=None,
                   help="evaluate the surface error on every n-th frame (default 10)")
    p.add_argument("--seed", type=int, default=None, help="motion and noise seed (default 0)")
    p.add_argument("--out", default="out/benchmark", help="report folder (default: out/benchmark)")
    p.add_argument("--cache", default=".cache/benchmark", help="clip cache folder (default: .cache/benchmark)")
    p.add_argument("--no-cache", action="store_true", help="render every clip afresh, write no cache")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads per clip task (default 1; parallelism comes from --executor ray)")
    p.add_argument("--device", default="cpu", help="device passed to tracker builders (cpu or cuda)")
    p.add_argument("--resume", action="store_true",
                   help="keep the clip results of an earlier run into --out with the same settings and trackers "
                        "(default: evaluate every clip again, e.g. after a tracker's code changed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_executor_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses

    import torch

    from ..errors import TorchtrackError
    from ..evaluate.benchmark import BenchmarkConfig
    from ..scale.benchmark_tasks import run_benchmark_tasks
    from ..scale.executor import OptionsError, executor_from_args
    from . import UsageError

    if getattr(args, "real_motion", False):
        if args.executor != "local" or args.resume:
            raise UsageError("--real-motion runs in this process: no --executor ray or --resume")
        if args.threads:
            torch.set_num_threads(args.threads)
        return _real_motion(args)
    cfg = BenchmarkConfig.quick() if args.quick else BenchmarkConfig()
    extra = {k: v for k, v in (("preset", args.preset), ("surface_every", args.surface_every),
                               ("seed", args.seed), ("view", getattr(args, "view", None))) if v is not None}
    if getattr(args, "camera_unknown", False):
        extra["camera_known"] = False
    extra.update({k: tuple(v) if k != "seconds" else float(v) for k, v in
                  (("actors", args.actors), ("difficulties", args.difficulties), ("seconds", args.seconds))
                  if v is not None})
    cfg = dataclasses.replace(cfg, **extra)
    try:
        executor = executor_from_args(args, progress=not args.no_progress)
    except OptionsError as exc:
        raise UsageError(str(exc)) from None
    try:
        bench, report = run_benchmark_tasks(executor, args.trackers, cfg, args.out,
                                            None if args.no_cache else args.cache, quick=args.quick,
                                            device=args.device, resume=args.resume, threads=args.threads or 1,
                                            progress=not args.no_progress)
    finally:
        executor.close()
    if bench.out is not None:
        print((bench.out / "report.md").read_text())
    for line in report.failure_lines():
        print(line)
    print(report.summary())
    if report.failed:
        raise TorchtrackError(f"{len(report.failed)} of {len(report.outcomes)} clips failed (listed above); "
                              + (f"the report in {bench.out} has the others" if bench.out else "no report written"))
    return 0


def _real_motion(args) -> int:
    import json
    from pathlib import Path

    from .. import bench_report
    from ..evaluate.real_motion import RealMotionConfig, run_real_motion, summary_tables
    from ..io_utils import atomic_write_text

    base = RealMotionConfig()
    cfg = RealMotionConfig(actors=tuple(args.actors or base.actors), seconds=args.seconds or base.seconds,
                           view=args.view or base.view, camera_known=not args.camera_unknown,
                           data_root=Path(args.data) if args.data else None,
                           max_trials=2 if args.quick else None, db_size=2000 if args.quick else base.db_size,
                           preset=args.preset or base.preset, seed=base.seed if args.seed is None else args.seed,
                           surface_every=args.surface_every or base.surface_every)
    res = run_real_motion(cfg)
    clips, joints = summary_tables(res)
    bench_report.print_table(clips, list(clips[0]))
    bench_report.print_table(joints, list(joints[0]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"config": {k: str(v) for k, v in vars(cfg).items()}, "clips": clips, "per_joint": joints,
           "rows": res.rows, "db_build_s": res.db_build_s, "total_s": res.total_s}
    atomic_write_text(out / "real_motion.json", json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out / 'real_motion.json'} ({res.total_s:.0f} s)")
    return 0

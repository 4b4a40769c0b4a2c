"""Profile one tracker stream: where a frame's time goes (torch profiler and cProfile).

    python scripts/profile_track.py [--preset kinect_v1_320] [--frames 60] [--db-size 10000]
                                    [--top 25] [--cprofile] [--out bench/profile_track.json]

Tracks a D2 clip of actor M1 (Kinect v1 noise, floor and wall; the same clip as
``bench_track.py``) on one thread and prints

1. the per-stage medians (the tracker's own timings),
2. the torch operators by self CPU time and call count per frame (``torch.profiler``),
3. with ``--cprofile``, the Python functions by cumulative time (``cProfile``).

The database is built once and cached under ``bench/`` (``--db-size`` poses). Writes a
JSON summary (``--out``).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack.body import Actor, BodyModel
from torchtrack.io_utils import atomic_write_text
from torchtrack.track.database import PoseDatabase
from torchtrack.track.tracker import Tracker, TrackerConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_track import STAGES, camera, clip  # noqa: E402


def cached_database(model, actor, size: int, cache: Path) -> PoseDatabase:
    """The benchmark database of ``size`` poses for ``actor``, built once and cached at ``cache``."""
    if cache.exists():
        return PoseDatabase.load(cache, model, actor)
    db = PoseDatabase.build(model, actor, size=size, library_seconds=60.0, progress=False)
    cache.parent.mkdir(parents=True, exist_ok=True)
    db.save(cache)
    return db


def stage_medians(results) -> dict[str, float]:
    return {k: float(np.median([getattr(r.timings, f"{k}_ms") for r in results])) for k in STAGES}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="kinect_v1_320")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--db-size", type=int, default=10_000)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--cprofile", action="store_true")
    ap.add_argument("--out", default="bench/profile_track.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    root = Path(__file__).resolve().parents[1]
    model = BodyModel.load()
    actor = Actor.benchmark(model, "M1")
    db = cached_database(model, actor, args.db_size, root / "bench" / f"profile_db_M1_{args.db_size}.npz")
    cam = camera(args.preset)
    depth, _ = clip(model, actor, cam, "D2", args.frames / 30.0 + 0.2)
    depth = depth[: args.frames]
    tracker = Tracker(model, actor, db, cam, TrackerConfig(threads=1))
    for t in range(5):
        tracker.step(depth[t])

    w0 = time.perf_counter()
    results = [tracker.step(depth[t]) for t in range(depth.shape[0])]
    wall_ms = (time.perf_counter() - w0) * 1e3 / depth.shape[0]
    medians = stage_medians(results)
    print(f"plain: {wall_ms:.1f} ms/frame wall; stage medians (ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in medians.items()))

    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for t in range(depth.shape[0]):
            tracker.step(depth[t])
    events = prof.key_averages()
    rows = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)
    n = depth.shape[0]
    total_calls = sum(e.count for e in events)
    print(f"\ntorch operators: {total_calls / n:.0f} calls per frame")
    print(f"{'operator':44s} {'self ms/frame':>13s} {'calls/frame':>11s}")
    ops = []
    for e in rows[: args.top]:
        ops.append({"op": e.key, "self_ms_per_frame": e.self_cpu_time_total / 1e3 / n, "calls_per_frame": e.count / n})
        print(f"{e.key[:44]:44s} {e.self_cpu_time_total / 1e3 / n:13.3f} {e.count / n:11.1f}")

    functions = []
    if args.cprofile:
        pr = cProfile.Profile()
        pr.enable()
        for t in range(depth.shape[0]):
            tracker.step(depth[t])
        pr.disable()
        buf = io.StringIO()
        stats = pstats.Stats(pr, stream=buf).sort_stats("cumulative")
        stats.print_stats(args.top)
        print(buf.getvalue())
        for (file, line, name), (cc, nc, tt, ct, _) in sorted(stats.stats.items(), key=lambda kv: -kv[1][3])[: args.top]:
            functions.append({"function": f"{Path(file).name}:{line}:{name}", "calls_per_frame": nc / n,
                              "cumulative_ms_per_frame": ct * 1e3 / n, "self_ms_per_frame": tt * 1e3 / n})

    out = root / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps({"preset": args.preset, "frames": n, "wall_ms_per_frame": wall_ms,
                                       "stage_medians_ms": medians, "torch_calls_per_frame": total_calls / n,
                                       "top_ops": ops, "top_functions": functions}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

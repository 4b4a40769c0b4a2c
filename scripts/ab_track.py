"""Compare the tracker's speed in two or more source trees on a shared, loaded machine.

    python scripts/ab_track.py TREE [TREE ...] [--rounds 8] [--preset kinect_v1_320] [--seconds 4]
                               [--db-size 10000] [--out bench/ab_track.json]

Each TREE is a checkout of this repository (``git worktree add ../base HEAD`` gives one);
the first is the reference. One worker process per tree imports that tree's ``torchtrack``,
builds the bench clip of ``bench_track.py`` (actor M1, D2, Kinect v1 noise, floor and wall)
and a database once, and then, on each request, tracks the whole clip with a fresh one-thread
:class:`~torchtrack.track.tracker.Tracker`. The workers run in turn, never two at once, in a
rotating order, ``--rounds`` times: runs a few seconds apart see the same background load,
where whole benchmark runs a minute apart do not (on a 2-core machine shared with another job,
two runs of the same code 75 s apart differed by 30 %). Per tree: the medians over the rounds
of the per-frame median total, wall and process CPU ms per frame, and of each round's ratio to
the reference (paired); whether every tree's poses equal the reference's bit for bit.

Give the same tree twice for an A/A check of the spread before trusting a ratio: on the 2-core
machine with the lead's one-thread benchmarks running, identical code came out x0.87 after 3
rounds and x0.98 after 8 (each worker process keeps its own memory layout, so a few percent
per process stay whatever the number of rounds).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack import bench_report  # noqa: E402

_WORKER = r"""
import hashlib, json, sys, time
import numpy as np, torch
sys.path.insert(0, sys.argv[1] + "/scripts")
import bench_track as bt
from torchtrack.body import Actor, BodyModel
from torchtrack.track.database import PoseDatabase
from torchtrack.track.tracker import Tracker, TrackerConfig
torch.set_num_threads(1)
model = BodyModel.load(); actor = Actor.benchmark(model, "M1")
db = PoseDatabase.build(model, actor, size=int(sys.argv[4]), progress=False)
cam = bt.camera(sys.argv[2])
depth, _ = bt.clip(model, actor, cam, "D2", float(sys.argv[3]))
print("ready", flush=True)
for _ in sys.stdin:
    tr = Tracker(model, actor, db, cam, TrackerConfig(threads=1))
    for t in range(3):
        tr.step(depth[t])
    totals, digest = [], hashlib.sha256()
    c0, w0 = time.process_time(), time.perf_counter()
    for t in range(depth.shape[0]):
        r = tr.step(depth[t])
        totals.append(r.timings.total_ms)
        digest.update(r.pose.numpy().tobytes())
    n = depth.shape[0]
    print(json.dumps({"total_ms_median": float(np.median(totals)), "wall_ms_per_frame": (time.perf_counter() - w0) * 1e3 / n,
                      "cpu_ms_per_frame": (time.process_time() - c0) * 1e3 / n, "poses": digest.hexdigest()}), flush=True)
"""

METRICS = ("total_ms_median", "wall_ms_per_frame", "cpu_ms_per_frame")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trees", nargs="+", help="source trees (checkouts of this repository); the first is the reference")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--preset", default="kinect_v1_320")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--db-size", type=int, default=10_000)
    ap.add_argument("--out", default=None, help="JSON file (default bench/ab_track.json)")
    args = ap.parse_args()
    trees = [str(Path(t).resolve()) for t in args.trees]
    workers = [subprocess.Popen([sys.executable, "-c", _WORKER, t, args.preset, str(args.seconds), str(args.db_size)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONPATH": t}) for t in trees]
    for t, w in zip(trees, workers):
        if w.stdout.readline().strip() != "ready":
            raise SystemExit(f"the worker of {t} did not start")
    runs: list[list[dict]] = [[] for _ in trees]
    loads = []
    for i in range(args.rounds):
        for k in [(i + j) % len(trees) for j in range(len(trees))]:  # a rotating order
            workers[k].stdin.write("run\n")
            workers[k].stdin.flush()
            runs[k].append(json.loads(workers[k].stdout.readline()))
        loads.append(round(os.getloadavg()[0], 2))
    for w in workers:
        w.stdin.close()
        w.wait()
    rows = []
    for t, r in zip(trees, runs):
        row = {"tree": t, "same_poses": all(a["poses"] == b["poses"] for a, b in zip(r, runs[0]))}
        for m in METRICS:
            x = np.array([a[m] for a in r])
            row[m] = float(np.median(x))
            row[f"{m}_ratio"] = float(np.median(x / np.array([a[m] for a in runs[0]])))
        rows.append(row)
    bench_report.print_table(rows, ["tree", *[c for m in METRICS for c in (m, f"{m}_ratio")], "same_poses"])
    print(f"load (1 min) after each round: {loads}")
    path = bench_report.write_json("ab_track", {"rounds": args.rounds, "preset": args.preset, "loads": loads,
                                                "trees": rows}, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

"""Benchmark the tracker: speed per stage, batched throughput, recovery, memory, accuracy.

    python scripts/bench_track.py [--quick] [--threads 1] [--db-size 10000] [--memory-frames 10000] [--cmu]
                                  [--skip speed batched recovery memory accuracy] [--merge]

1. Speed: a clip of actor M1 (take 2 of D2, Kinect v1 noise, floor and wall) at 320x240
   and 640x480 input; per stage (wall ms, median and mean) and end to end (wall and
   process CPU time per frame), for the default tracker (database lookup at least every
   6th frame and whenever the local fit degrades), with a lookup on every frame, without
   the output mesh, and (640x480) processed at full resolution instead of 320x240.
   The machine is shared: ``os.getloadavg()`` is recorded before and after each part.
2. Batched: aggregate frames per second of a BatchTracker with 8 streams (one clip at 8
   time offsets) against 8 single trackers run one after the other.
3. Recovery: after 10 frames with nobody in view, and after a cut to an unrelated
   pose (another motion), the number of frames until the joint error is back at its
   normal level (the first frame from which 3 frames in a row are below
   max(1.5 x the median error before the event, that median + 10 mm)).
4. Memory: ``--memory-frames`` frames over a repeated 30-frame clip; RSS sampled every
   1,000 frames and the peak RSS (ru_maxrss).
5. Accuracy: mean error over the 20 evaluation joints (plain, millimetres) on short
   noisy clips D1-D4 of M1 and F1: personalised, baseline (mean body, scaled cloud),
   local optimisation alone, database lookup alone. (The benchmark runner's tables,
   with offset-normalised errors and surface errors, come from ``torchtrack.evaluate``.)
6. ``--cmu``: CMU mocap (subject 131) BVH from ../shared/data/cmu-mocap imported through
   the synth BVH importer, rendered with actor M1 and tracked (skipped when absent).

Writes bench/track.json.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack import bench_report
from torchtrack.body import Actor, BodyModel
from torchtrack.body import skeleton as sk
from torchtrack.sensor.camera import (
    BENCHMARK_EYE,
    BENCHMARK_TARGET,
    camera_preset,
    look_at,
)
from torchtrack.sensor.noise import KinectV1Noise
from torchtrack.sensor.scene import default_room, render_planes
from torchtrack.synth.dataset import render_clip
from torchtrack.synth.motions import generate_motion, ground_poses, take_seed
from torchtrack.track.database import PoseDatabase, PoseSet
from torchtrack.track.tracker import (
    BatchTracker,
    Tracker,
    TrackerConfig,
    create_tracker,
)

EV = list(sk.EVAL_JOINT_INDICES)
STAGES = ("segment", "features", "lookup", "local", "fusion", "refine", "output", "total")
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def camera(preset: str):
    return camera_preset(preset, look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


def clip(model, actor, cam, difficulty: str, seconds: float, start: float = 0.0, noise: bool = True, seed: int = 0):
    """Depth (T, H, W) and ground-truth joints (T, 51, 3) of take 2 of ``difficulty`` for ``actor``."""
    mo = generate_motion(difficulty, seconds + start, take_seed(seed, 2, difficulty), model=model)
    with torch.no_grad():
        q = ground_poses(model, actor.rest_vertices, mo.poses, mo.lift)[round(start * mo.fps):]
        joints = model.pose_rest(actor.rest_vertices[None].expand(q.shape[0], -1, -1), q, normals=False).joints
    depth = render_clip(model, actor, q, cam, noise=KinectV1Noise() if noise else None, planes=default_room(),
                        seed=seed).depth
    return depth, joints


def error_mm(result, joints) -> float:
    return float((result.joints[EV] - joints[EV]).norm(dim=-1).mean()) * 1000


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ------------------------------------------------------------------------------ speed
def run_timed(tracker, depth, warmup: int = 3):
    """Per-frame stage times (ms), process CPU ms per frame, results."""
    for t in range(min(warmup, depth.shape[0])):
        tracker.step(depth[t])
    stages = {k: [] for k in STAGES}
    results = []
    c0, w0 = time.process_time(), time.perf_counter()
    for t in range(depth.shape[0]):
        r = tracker.step(depth[t])
        results.append(r)
        for k in STAGES:
            stages[k].append(getattr(r.timings, f"{k}_ms"))
    n = depth.shape[0]
    return stages, (time.process_time() - c0) * 1e3 / n, (time.perf_counter() - w0) * 1e3 / n, results


def speed(model, actor, db, seconds: float, threads: int) -> dict:
    out = {}
    for preset in ("kinect_v1_320", "kinect_v1"):
        cam = camera(preset)
        depth, joints = clip(model, actor, cam, "D2", seconds)
        configs = [("default", TrackerConfig(threads=threads)),
                   ("lookup_every_frame", TrackerConfig(threads=threads, lookup_every=1)),
                   ("no_mesh", TrackerConfig(threads=threads, return_vertices=False))]
        if cam.width > 320:
            configs.append(("full_resolution", TrackerConfig(threads=threads, process_width=None)))
        for name, cfg in configs:
            before = load()
            tr = Tracker(model, actor, db, cam, cfg)
            stages, cpu_ms, wall_ms, res = run_timed(tr, depth)
            row = {f"{k}_ms_median": float(np.median(v)) for k, v in stages.items()}
            row.update({f"{k}_ms_mean": float(np.mean(v)) for k, v in stages.items()})
            row.update(input=f"{cam.width}x{cam.height}", config=name, frames=depth.shape[0],
                       wall_ms_per_frame=wall_ms, cpu_ms_per_frame=cpu_ms, fps_wall=1000 / wall_ms,
                       fps_cpu=1000 / cpu_ms, total_ms_p90=float(np.percentile(stages["total"], 90)),
                       joint_error_mm=float(np.mean([error_mm(r, joints[t]) for t, r in enumerate(res)])),
                       lookup_fraction=float(np.mean([s > 0.05 for s in stages["lookup"]])),
                       load_before=before, load_after=load())
            out[f"{preset}_{name}"] = row
    return out


def batched(model, actor, db, seconds: float, threads: int, streams: int = 8) -> dict:
    cam = camera("kinect_v1_320")
    depth, _ = clip(model, actor, cam, "D2", seconds + 1.0)
    T = depth.shape[0] - 30
    offs = np.linspace(0, 29, streams).round().astype(int)
    cfg = TrackerConfig(threads=threads)
    before = load()
    bt = BatchTracker(model, [actor] * streams, [db] * streams, [cam] * streams, cfg)
    bt.step([depth[o] for o in offs])
    w0, c0 = time.perf_counter(), time.process_time()
    for t in range(1, T):
        bt.step([depth[t + o] for o in offs])
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    singles = [Tracker(model, actor, db, cam, cfg) for _ in range(streams)]
    for s, o in zip(singles, offs):
        s.step(depth[o])
    w1 = time.perf_counter()
    for t in range(1, T):
        for s, o in zip(singles, offs):
            s.step(depth[t + o])
    wall_single = time.perf_counter() - w1
    n = (T - 1) * streams
    return {"streams": streams, "frames_per_stream": T - 1, "aggregate_fps_batched": n / wall,
            "aggregate_fps_cpu_batched": n / cpu, "aggregate_fps_sequential_singles": n / wall_single,
            "load_before": before, "load_after": load()}


# ------------------------------------------------------------------------------ recovery
def frames_to_recover(errors: list[float], normal: float) -> int | None:
    """Frames after the event until 3 frames in a row are within ``normal`` (None: never)."""
    for i in range(len(errors) - 2):
        if all(e <= normal for e in errors[i:i + 3]):
            return i
    return None


def recovery(model, actor, db, threads: int) -> dict:
    cam = camera("kinect_v1_320")
    dA, jA = clip(model, actor, cam, "D2", 3.0)
    dB, jB = clip(model, actor, cam, "D4", 2.0, start=6.0, seed=5)
    empty = torch.as_tensor(KinectV1Noise().apply(render_planes(cam, default_room())[0], cam, seed=3))
    cfg = TrackerConfig(threads=threads)
    out = {}
    cases = {"empty_10_frames": ([dA[t] for t in range(30)] + [empty] * 10 + [dA[t] for t in range(40, 90)],
                                 [jA[t] for t in range(30)] + [None] * 10 + [jA[t] for t in range(40, 90)], 40),
             "cut_to_unrelated_pose": ([dA[t] for t in range(30)] + [dB[t] for t in range(dB.shape[0])],
                                       [jA[t] for t in range(30)] + [jB[t] for t in range(dB.shape[0])], 30)}
    for name, (frames, truth, event) in cases.items():
        for kind in ("personalised", "local_only"):
            tr = create_tracker(kind, model, actor, None if kind == "local_only" else db, cam, cfg)
            errs, lost, conf = [], [], []
            for f, j in zip(frames, truth):
                r = tr.step(f)
                lost.append(bool(r.lost))
                conf.append(round(r.confidence, 3))
                errs.append(float("nan") if j is None else error_mm(r, j))
            before = float(np.median(errs[10:30]))
            normal = max(1.5 * before, before + 10.0)
            after = errs[event:]
            out[f"{name}_{kind}"] = {
                "case": name, "tracker": kind, "normal_error_mm": before, "threshold_mm": normal,
                "frames_to_recover": frames_to_recover(after, normal), "errors_after_mm": [round(e, 1) for e in after[:10]],
                "lost_flags_during_event": lost[30:event], "confidence_during_event": conf[30:event],
                "error_late_mm": float(np.median(after[10:]))}
    return out


# ------------------------------------------------------------------------------ memory
def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def memory(model, actor, db, frames: int, threads: int) -> dict:
    cam = camera("kinect_v1_320")
    depth, _ = clip(model, actor, cam, "D2", 1.0)
    tr = Tracker(model, actor, db, cam, TrackerConfig(threads=threads))
    samples = []
    t0 = time.perf_counter()
    for i in range(frames):
        tr.step(depth[i % depth.shape[0]])
        if i % 1000 == 0 or i == frames - 1:
            samples.append((i, round(_rss_mb(), 1)))
    after_warm = samples[1][1] if len(samples) > 1 else samples[0][1]
    return {"frames": frames, "rss_mb_samples": samples, "rss_growth_mb_after_1000_frames": samples[-1][1] - after_warm,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "wall_s": time.perf_counter() - t0,
            "load_after": load()}


# ------------------------------------------------------------------------------ accuracy
def accuracy(model, actors, dbs, mean_db, seconds: float, threads: int, difficulties=("D1", "D2", "D3", "D4")) -> list:
    cam = camera("kinect_v1_320")
    rows = []
    for actor in actors:
        for d in difficulties:
            depth, joints = clip(model, actor, cam, d, seconds)
            row = {"actor": actor.name, "difficulty": d, "frames": depth.shape[0]}
            for kind in ("personalised", "baseline", "local_only", "db_only"):
                db = mean_db if kind == "baseline" else (None if kind == "local_only" else dbs[actor.name])
                tr = create_tracker(kind, model, actor, db, cam, TrackerConfig(threads=threads))
                errs = [error_mm(tr.step(depth[t]), joints[t]) for t in range(depth.shape[0])]
                row[f"{kind}_mm"] = float(np.mean(errs))
            rows.append(row)
    return rows


def cmu(model, actor, db, mean_db, threads: int, seconds: float, surface_every: int = 10) -> dict:
    """Track the CMU files: joint error (plain, 20 joints, every frame) and surface error (97 %
    quantile of the foreground points' distances to the tracked mesh, every ``surface_every``-th
    frame). The window's mean horizontal root position is moved to the benchmark spot so that
    the subject stays in the camera's view (the raw trajectories walk up to 0.8 m sideways and
    0.5 m towards the camera and leave the 320x240 image)."""
    folder = SHARED / "cmu-mocap"
    if not folder.is_dir():
        return {"skipped": f"{folder} not found"}
    from torchtrack.evaluate.surface_error import surface_error_frame
    from torchtrack.synth.retarget import import_bvh

    cam = camera("kinect_v1_320")
    out = {}
    for path in sorted(folder.glob("*.bvh")):
        imp = import_bvh(path, model, actor.rest_vertices)
        q = imp.motion.poses[: int(seconds * 30)].clone()
        q[:, :2] -= q[:, :2].mean(0)
        with torch.no_grad():
            joints = model.pose_rest(actor.rest_vertices[None].expand(q.shape[0], -1, -1), q, normals=False).joints
        clip_render = render_clip(model, actor, q, cam, noise=KinectV1Noise(), planes=default_room())
        depth = clip_render.depth
        row = {"frames": int(q.shape[0]), "import_joint_error_mm": float(imp.joint_error_m.mean()) * 1000}
        for kind, d in (("personalised", db), ("baseline", mean_db)):
            tr = create_tracker(kind, model, actor, d, cam, TrackerConfig(threads=threads))
            res = [tr.step(depth[t]) for t in range(depth.shape[0])]
            row[f"{kind}_mm"] = float(np.mean([error_mm(r, joints[t]) for t, r in enumerate(res)]))
            row[f"{kind}_lost_frames"] = int(sum(r.lost for r in res))
            p97 = []
            for t in range(0, depth.shape[0], surface_every):
                pts = cam.backproject_world(depth[t])[clip_render.body_mask[t] & (depth[t] > 0)]
                verts = res[t].vertices
                if verts is None:
                    verts = model.pose_rest(tr.actor.rest_vertices[None], res[t].pose[None], normals=False).vertices[0]
                p97.append(float(surface_error_frame(pts, verts, model.faces).quantile) * 1000)
            row[f"{kind}_surface_p97_mm"] = float(np.nanmean(p97))
        out[path.stem] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short clips, small database, 1,000 memory frames")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the tracker (default 1)")
    ap.add_argument("--db-size", type=int, default=10_000)
    ap.add_argument("--seconds", type=float, default=4.0, help="speed clip length")
    ap.add_argument("--memory-frames", type=int, default=10_000)
    ap.add_argument("--cmu", action="store_true", help="also track the CMU mocap BVH files from ../shared/data")
    ap.add_argument("--skip", nargs="*", default=(), choices=("speed", "batched", "recovery", "memory", "accuracy"))
    ap.add_argument("--merge", action="store_true", help="update the parts run in an existing bench/track.json")
    args = ap.parse_args()
    if args.quick:
        args.db_size, args.seconds, args.memory_frames = 2000, 2.0, min(args.memory_frames, 1000)
    torch.set_num_threads(args.threads)
    model = BodyModel.load()
    m1, f1 = Actor.benchmark(model, "M1"), Actor.benchmark(model, "F1")
    t0 = time.perf_counter()
    db = PoseDatabase.build(model, m1, size=args.db_size, library_seconds=20.0 if args.quick else 60.0,
                            progress=False)
    pose_set = PoseSet(db.poses, db.lift, db.source)
    dbs = {"M1": db, "F1": PoseDatabase.from_poses(model, f1, pose_set, progress=False)}
    mean_db = PoseDatabase.from_poses(model, Actor.mean(model), pose_set, progress=False)
    results = {"db_size": db.size, "db_build_s": time.perf_counter() - t0, "threads": args.threads,
               "load_start": load()}
    if "speed" not in args.skip:
        results["speed"] = speed(model, m1, db, args.seconds, args.threads)
        bench_report.print_table(list(results["speed"].values()),
                                 ["input", "config", "total_ms_median", "segment_ms_median", "features_ms_median",
                                  "local_ms_median", "fusion_ms_median", "refine_ms_median", "cpu_ms_per_frame",
                                  "fps_wall", "fps_cpu", "lookup_fraction", "joint_error_mm"])
    if "batched" not in args.skip:
        results["batched"] = batched(model, m1, db, args.seconds, args.threads)
        bench_report.print_table([results["batched"]], ["streams", "aggregate_fps_batched", "aggregate_fps_cpu_batched",
                                                        "aggregate_fps_sequential_singles"])
    if "recovery" not in args.skip:
        results["recovery"] = recovery(model, m1, db, args.threads)
        bench_report.print_table(list(results["recovery"].values()),
                                 ["case", "tracker", "normal_error_mm", "threshold_mm", "frames_to_recover",
                                  "error_late_mm"])
    if "memory" not in args.skip:
        results["memory"] = memory(model, m1, db, args.memory_frames, args.threads)
        bench_report.print_table([results["memory"]], ["frames", "rss_growth_mb_after_1000_frames", "peak_rss_mb",
                                                       "wall_s"])
    if "accuracy" not in args.skip:
        results["accuracy"] = accuracy(model, [m1, f1], dbs, mean_db, 2.0 if args.quick else 3.0, args.threads)
        bench_report.print_table(results["accuracy"], ["actor", "difficulty", "frames", "personalised_mm",
                                                        "baseline_mm", "local_only_mm", "db_only_mm"])
    if args.cmu:
        results["cmu"] = cmu(model, m1, db, mean_db, args.threads, 4.0)
        print(results["cmu"])
    results["load_end"] = load()
    if args.merge and (bench_report.BENCH_DIR / "track.json").exists():
        import json

        old = json.loads((bench_report.BENCH_DIR / "track.json").read_text()).get("results", {})
        results = {**old, **results}
    path = bench_report.write_json("track", results)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

"""Overhead of ``torchtrack track --rerun`` on tracking speed.

    python scripts/bench_rerun.py [--frames 90] [--repeats 2] [--db-size 5000]

Renders a D2 clip of actor M1 (Kinect v1 noise, 320x240, camera pose estimated from the depth),
writes it as a RealSense .db3 recording when pyrealsense2 is installed (else a sequence folder),
builds a database for M1, then runs ``torchtrack track`` alternately without and with
``--rerun out.rrd`` (mesh every 10 frames) ``--repeats`` times each and reports the tracking
fps of each run (summary.json: wall time of the per-frame loop, which includes the logging),
the median of each setting and the overhead. Alternating runs spreads a loaded machine's
noise over both settings. Writes bench/rerun.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack.bench_report import print_table, write_json  # noqa: E402


def make_inputs(root: Path, frames: int, db_size: int):
    from torchtrack.body import Actor, BodyModel
    from torchtrack.sensor import KinectV1Noise
    from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at
    from torchtrack.sensor.depth_io import write_sequence
    from torchtrack.sensor.scene import default_room
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed
    from torchtrack.track import PoseDatabase

    model = BodyModel.load()
    m1 = Actor.benchmark(model, "M1")
    mo = generate_motion("D2", frames / 30.0, take_seed(0, 2, "D2"), model=model)
    with torch.no_grad():
        q = ground_poses(model, m1.rest_vertices, mo.poses, mo.lift)[:frames]
    pose_cam = camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))
    depth = render_clip(model, m1, q, pose_cam, planes=default_room(), noise=KinectV1Noise()).depth
    camera = camera_preset("kinect_v1_320")
    stamps = np.arange(len(depth)) / 30.0
    try:
        from torchtrack.sensor.sources.realsense import write_realsense_recording

        units = np.round(depth.double().numpy() / 0.001).astype(np.uint16)
        source = write_realsense_recording(root / "clip.db3", units, camera, stamps)
    except Exception as exc:  # noqa: BLE001 - no pyrealsense2: a folder measures the same logging
        print(f"no RealSense recording ({exc}); using a sequence folder")
        source = write_sequence(root / "clip", depth, camera, timestamps=stamps)
    db = PoseDatabase.build(model, m1, size=db_size, seed=0, index="flat", progress=False)
    return source, m1.save(root / "m1.actor.npz"), db.save(root / "m1.posedb.npz")


def track(source, actor, db, out: Path, rerun: Path | None) -> tuple[float, float]:
    """(tracking fps of the run, the rerun logging's own ms per frame (0 without))."""
    from torchtrack.cli import main
    from torchtrack.viz.cli_args import LAST_RUN

    LAST_RUN.clear()

    argv = ["track", str(source), "--actor", str(actor), "--db", str(db), "--out", str(out), "--no-progress",
            "--overlay-frames", "0"]
    if rerun is not None:
        argv += ["--rerun", str(rerun)]
    assert main(argv) == 0
    fps = float(json.loads((out / "summary.json").read_text())["fps"])
    return fps, 1000.0 * LAST_RUN["seconds"] / LAST_RUN["frames"] if LAST_RUN else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--db-size", type=int, default=5000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        source, actor, db = make_inputs(root, args.frames, args.db_size)
        runs = []
        for k in range(args.repeats):
            for on in (False, True):
                rrd = root / f"run{k}.rrd" if on else None
                fps, log_ms = track(source, actor, db, root / f"out_{k}_{int(on)}", rrd)
                runs.append({"run": k, "rerun": on, "track_fps": fps, "frame_ms": 1000.0 / fps,
                             "rerun_log_ms_per_frame": log_ms,
                             "rrd_MiB": rrd.stat().st_size / 2**20 if rrd else 0.0})
    off = float(np.median([r["track_fps"] for r in runs if not r["rerun"]]))
    on = float(np.median([r["track_fps"] for r in runs if r["rerun"]]))
    print_table(runs, ["run", "rerun", "track_fps", "frame_ms", "rerun_log_ms_per_frame", "rrd_MiB"])
    overhead = 100.0 * (off / on - 1.0)
    log_ms = float(np.median([r["rerun_log_ms_per_frame"] for r in runs if r["rerun"]]))
    own = 100.0 * log_ms / (1000.0 / on - log_ms)
    print(f"median {off:.2f} fps without --rerun, {on:.2f} fps with: per-frame time {overhead:+.1f} %; "
          f"the logging itself {log_ms:.1f} ms per frame = {own:.1f} % of the tracking time")
    write_json("rerun", {"source": Path(str(source)).suffix or "folder", "frames": args.frames,
                         "db_size": args.db_size, "runs": runs, "track_fps_off": off, "track_fps_on": on,
                         "rerun_overhead_percent": overhead,
                         "rerun_log_ms_per_frame": log_ms, "rerun_log_percent_of_tracking": own})


if __name__ == "__main__":
    main()

"""The real-motion benchmark track: held-out CMU subjects on the five actors, ours vs the baseline.

    python scripts/bench_real_motion.py [--actors M1 M2 M3 F1 F2] [--seconds 4] [--view level]
                                        [--camera-unknown] [--db-size 20000] [--max-trials N]
                                        [--pictures DIR] [--tracker-seeds 0 1 2]

Clips: CMU subject 131 (../shared/data/cmu-mocap) and subject 7 (../shared/data/cmu-cc),
never in a database (the databases are the default mix of procedural motion, the shipped
mocap pose set without those subjects, and the sampler). See
:mod:`torchtrack.evaluate.real_motion`. Prints per-clip and per-joint tables and writes
bench/real_motion.json (or --out); a table of the error per failure mode (crouching, side-on,
arms against the torso, fast spins, joints out of the frame; :mod:`torchtrack.evaluate.failure_modes`);
with --pictures one picture per clip of its worst frame. The tracker's random pair samples move a
clip's error by several millimetres (see the README's session-7 figures): compare settings over
several ``--tracker-seeds``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack import bench_report  # noqa: E402
from torchtrack.evaluate.real_motion import RealMotionConfig, failure_table, run_real_motion, summary_tables  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actors", nargs="+", default=list(RealMotionConfig.actors))
    ap.add_argument("--seconds", type=float, default=RealMotionConfig.seconds)
    ap.add_argument("--view", default="level")
    ap.add_argument("--camera-unknown", action="store_true")
    ap.add_argument("--db-size", type=int, default=RealMotionConfig.db_size)
    ap.add_argument("--max-trials", type=int, default=None)
    ap.add_argument("--trials", nargs="+", default=None, help="only these trials (e.g. 006_10 006_13)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-mocap", action="store_true", help="databases without the shipped mocap poses (A/B)")
    ap.add_argument("--free-space-weight", type=float, default=None, help="tracker free-space weight (A/B)")
    ap.add_argument("--local-free-space-weight", type=float, default=None,
                    help="weight of the local optimisation's free-space term (A/B)")
    ap.add_argument("--limb-candidates", type=int, default=None, help="tracker per-limb hypotheses (A/B)")
    ap.add_argument("--reflect", nargs="*", default=None, choices=["init", "local"],
                    help="depth-reflected twins on (re-)initialisation / of the local result (A/B; no value: "
                         "both off)")
    ap.add_argument("--reflect-min-turn", type=float, default=None, help="TrackerConfig.reflect_min_turn (A/B)")
    ap.add_argument("--flip-margin", type=float, default=None, help="TrackerConfig.flip_margin, metres (A/B)")
    ap.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                    help="TrackerConfig fields for both trackers, e.g. rival_frames=0 flip_margin=0.01 (A/B)")
    ap.add_argument("--tracker-seeds", type=int, nargs="+", default=None,
                    help="track every clip once per tracker seed (random pair samples); the tables average "
                         "over them and give the spread of the seeds' means (seed_sd_mm)")
    ap.add_argument("--subjects", type=int, nargs="+", default=[131, 7],
                    help="CMU subjects of the clips (default the test subjects 131 and 7; a training subject, "
                         "e.g. 6, makes a validation run and is left out of the databases)")
    ap.add_argument("--trackers", nargs="+", default=list(RealMotionConfig.trackers),
                    choices=["personalised", "baseline"])
    ap.add_argument("--pictures", default=None, help="folder for one picture per clip of its worst frame")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = RealMotionConfig(actors=tuple(args.actors), seconds=args.seconds, view=args.view,
                           camera_known=not args.camera_unknown, db_size=args.db_size, max_trials=args.max_trials,
                           mocap=not args.no_mocap, free_space_weight=args.free_space_weight,
                           limb_candidates=args.limb_candidates,
                           reflect=None if args.reflect is None else tuple(args.reflect),
                           reflect_min_turn=args.reflect_min_turn, flip_margin=args.flip_margin,
                           local_free_space_weight=args.local_free_space_weight, tracker_overrides=tuple(args.set),
                           subjects=tuple(args.subjects), tracker_seeds=None if args.tracker_seeds is None else tuple(args.tracker_seeds),
                           trackers=tuple(args.trackers), trials=None if args.trials is None else tuple(args.trials))
    res = run_real_motion(cfg, pictures=args.pictures)
    clips, joints = summary_tables(res)
    modes = failure_table(res)
    bench_report.print_table(clips, list(clips[0]))
    bench_report.print_table(joints, list(joints[0]))
    bench_report.print_table(modes, list(modes[0]))
    path = bench_report.write_json("real_motion" if not args.out else "real_motion", {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(cfg).items()},
        "db_build_s": res.db_build_s, "total_s": res.total_s, "clips": clips, "per_joint": joints,
        "failure_modes": modes, "conditions": res.conditions, "pictures": res.pictures, "rows": res.rows}, args.out)
    print(f"wrote {path} ({res.total_s:.0f} s)")


if __name__ == "__main__":
    main()

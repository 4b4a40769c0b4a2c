"""``torchtrack build-db``: the pose database of one actor (rebuilt once per actor), or of several
actors at once (``--executor ray`` builds them in parallel, one task per actor)."""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    from ..scale.executor import add_executor_options

    p = sub.add_parser(
        "build-db", help="build the pose database of an actor",
        description="Pose the motion-library poses (take 1), the shipped real-motion (CMU mocap) poses, their "
                    "mirror images, a pose sampler and optional BVH motions with the actor's own mesh, compute lookup features and save them with a faiss "
                    "index. Use the actor file 'mean' for the un-personalised (mean-body) baseline database.",
        epilog="example: torchtrack build-db out/m1.actor.npz --out out/m1.posedb.npz --size 50000\n"
               "         torchtrack build-db M1 --out out/M1.posedb.npz   (a benchmark actor by name)\n"
               "         torchtrack build-db M1 M2 M3 F1 F2 --out out/dbs --executor ray   (DIR/<actor>.posedb.npz)\n"
               "A database built earlier from the same actor file, settings and body model is kept (--force "
               "rebuilds it).",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("actor", metavar="ACTOR_FILE", nargs="+",
                   help="actor file (.actor.npz), a benchmark actor name (M1..F2) or 'mean'; several for a batch")
    p.add_argument("--out", required=True, metavar="DB_FILE|DIR",
                   help="database file to write (.posedb.npz); with several actors a folder, which gets "
                        "<actor>.posedb.npz per actor")
    p.add_argument("--force", action="store_true",
                   help="rebuild databases that an earlier run built from the same inputs and settings")
    p.add_argument("--size", type=int, default=50_000, help="number of poses (default: 50000)")
    p.add_argument("--bvh", nargs="*", default=[], metavar="FILE", help="BVH motion files to add")
    p.add_argument("--no-mocap", action="store_true",
                   help="leave out the shipped real-motion pose set (CMU mocap, torchtrack/assets/)")
    p.add_argument("--exclude-subjects", type=int, nargs="*", default=[], metavar="N",
                   help="CMU subjects of the shipped pose set to leave out (e.g. to test on them)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (features are computed there)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frame", choices=("view", "root"), default="view",
                   help="feature frame: 'view' (camera heading, Baak) or 'root' (yaw-invariant)")
    p.add_argument("--index", choices=("flat", "hnsw"), default="hnsw",
                   help="faiss index: 'hnsw' (approximate, fast lookups; default) or 'flat' (exact)")
    p.add_argument("--min-distance", type=float, default=0.01,
                   help="thinning distance, RMS over nine joints, metres (default: 0.01)")
    p.add_argument("--library-seconds", type=float, default=180.0,
                   help="seconds of motion-library take 1 per difficulty class (default: 180)")
    p.add_argument("--model", default=None, help="body model file (default: the packaged model)")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads for torch and faiss per database build (default 1: fastest on a busy "
                        "machine; parallelism comes from building several at once)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_executor_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ..errors import TorchtrackError
    from ..scale.database_tasks import DatabaseSettings, database_tasks
    from ..scale.executor import OptionsError, executor_from_args, run_tasks
    from . import UsageError

    if args.size < 1:
        raise TorchtrackError(f"--size must be positive, got {args.size}")
    if args.device.startswith("cuda") and args.executor == "local" and not torch.cuda.is_available():
        raise TorchtrackError(f"--device {args.device}: CUDA is not available here")
    settings = DatabaseSettings(size=args.size, seed=args.seed, device=args.device, frame=args.frame,
                                index=args.index, bvh=tuple(str(b) for b in args.bvh),
                                min_distance=args.min_distance, library_seconds=args.library_seconds,
                                mocap=not args.no_mocap, exclude_subjects=tuple(args.exclude_subjects),
                                model=args.model)
    tasks = database_tasks(args.actor, args.out, settings, force=args.force, threads=args.threads or 1)
    try:
        executor = executor_from_args(args, progress=not args.no_progress)
    except OptionsError as exc:
        raise UsageError(str(exc)) from None
    try:
        report = run_tasks(executor, tasks, progress=not args.no_progress and len(tasks) > 1, desc="databases")
    finally:
        executor.close()
    for o in report.outcomes:
        if o.ok:
            _print_database(o.result, skipped=o.status == "skipped")
    for line in report.failure_lines():
        print(line)
    if len(tasks) > 1 or report.failed:
        print(report.summary())
    if report.failed:
        raise TorchtrackError(f"{len(report.failed)} of {len(tasks)} databases failed (listed above)")
    return 0


def _print_database(r: dict, skipped: bool) -> None:
    counts = ", ".join(f"{n} {k}" for k, n in r["sources"].items())
    print(f"pose database for actor {r['actor']!r}: {r['size']} poses ({counts}), "
          f"feature dim {r['feature_dim']}, {r['index']} index -> {r['path']}")
    if skipped:
        print("kept: built earlier from the same actor file, settings and body model (--force rebuilds)")
    else:
        print(f"built in {r['build_s']:.1f} s (pose set {r['pose_set_s']:.1f} s, features {r['features_s']:.1f} s)")

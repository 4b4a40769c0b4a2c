"""``torchtrack build-db``: the pose database of one actor (rebuilt once per actor)."""

from __future__ import annotations

import argparse
import logging
import time

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "build-db", help="build the pose database of an actor",
        description="Pose the motion-library poses (take 1), the shipped real-motion (CMU mocap) poses, their "
                    "mirror images, a pose sampler and optional BVH motions with the actor's own mesh, compute lookup features and save them with a faiss "
                    "index. Use the actor file 'mean' for the un-personalised (mean-body) baseline database.",
        epilog="example: torchtrack build-db out/m1.actor.npz --out out/m1.posedb.npz --size 50000\n"
               "         torchtrack build-db M1 --out out/M1.posedb.npz   (a benchmark actor by name)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("actor", metavar="ACTOR_FILE",
                   help="actor file (.actor.npz), a benchmark actor name (M1..F2) or 'mean'")
    p.add_argument("--out", required=True, metavar="DB_FILE", help="database file to write (.posedb.npz)")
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
                   help="CPU threads for torch and faiss (default: torch's; 1 is fastest on a busy machine)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _actor(spec: str, model):
    from ..body import Actor

    return Actor.from_spec(model, spec)


def run(args) -> int:
    import torch

    from ..body import BodyModel
    from ..errors import TorchtrackError
    from ..track.database import PoseDatabase

    if args.size < 1:
        raise TorchtrackError(f"--size must be positive, got {args.size}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise TorchtrackError(f"--device {args.device}: CUDA is not available here")
    if args.threads:
        from ..track.index import set_threads

        torch.set_num_threads(args.threads)
        set_threads(args.threads)
    model = BodyModel.load(args.model)
    actor = _actor(args.actor, model)
    t0 = time.perf_counter()
    db = PoseDatabase.build(model, actor, size=args.size, seed=args.seed, device=args.device, frame=args.frame,
                            index=args.index, bvh=args.bvh, min_distance=args.min_distance,
                            library_seconds=args.library_seconds, mocap=not args.no_mocap,
                            exclude_subjects=args.exclude_subjects, progress=not args.no_progress)
    path = db.save(args.out)
    dt = time.perf_counter() - t0
    counts = ", ".join(f"{n} {k}" for k, n in db.config["sources"].items())
    print(f"pose database for actor {actor.name!r}: {db.size} poses ({counts}), "
          f"feature dim {db.features.shape[1]}, {db.index_kind} index -> {path}")
    print(f"built in {dt:.1f} s (pose set {db.config['pose_set_s']:.1f} s, features {db.config['features_s']:.1f} s)")
    return 0

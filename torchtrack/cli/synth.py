"""``torchtrack synth``: render a synthetic benchmark recording (calibration pair + motion) with ground truth."""

from __future__ import annotations

import argparse

EXAMPLE = """examples:
  torchtrack synth --actor M1 --difficulty D3 --seconds 10 --take 2 --out runs/M1_D3
  torchtrack synth --actor R7 --difficulty D4 --seconds 5 --camera kinect_v1_320 --no-noise --floor --wall \\
      --out runs/R7_D4
  torchtrack synth --actor F1 --bvh 131_03.bvh --out runs/F1_hop

Writes <out>/calibration/front, <out>/calibration/back and <out>/sequence (depth PNG
sequences with camera.json and ground_truth.npz) and <out>/synth.json. Actors: M1-M3,
F1-F2 (benchmark bodies), R<seed> (random body), mean, or an .actor.npz file. The
motion of (difficulty, take, seed) is the same as take <take> of the motion library."""


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="render a synthetic depth recording with ground truth",
                       description="Render an actor's calibration pair (front, back) and a procedural motion "
                                   "of difficulty D1-D4 (or a BVH file) as Kinect-like depth sequences with "
                                   "ground-truth poses, joints, joint rotations and rest mesh.",
                       epilog=EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--actor", default="M1", help="M1..M3, F1, F2, R<seed>, mean or an .actor.npz (default M1)")
    p.add_argument("--difficulty", default="D1", choices=("D1", "D2", "D3", "D4"),
                   help="motion class: D1 easy, D2 arm/leg motions, D3 fast, D4 very hard (default D1)")
    p.add_argument("--bvh", default=None, help="retarget this BVH file instead of a procedural motion")
    p.add_argument("--seconds", type=float, default=10.0, help="motion length in seconds (default 10)")
    p.add_argument("--take", type=int, default=1, help="take number; takes differ (default 1)")
    p.add_argument("--seed", type=int, default=0, help="motion and noise seed (default 0)")
    p.add_argument("--camera", default="kinect_v1",
                   help="camera preset: kinect_v1 (640x480, default), kinect_v1_320 (320x240), kinect_v2, ...")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                   help="Kinect v1 depth noise (default on; --no-noise renders clean depth)")
    p.add_argument("--floor", action="store_true", help="render the floor plane z = 0")
    p.add_argument("--wall", action="store_true", help="render a back wall 3.6 m from the camera")
    p.add_argument("--box", action="store_true",
                   help="render a seat box under the body while it sits (D4 sit_down segments)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    p.add_argument("--calibration-frames", type=int, default=1, help="frames per calibration view (default 1)")
    p.add_argument("--chunk", type=int, default=8, help="frames rendered at once (default 8)")
    p.add_argument("--device", default="cpu", help="torch device for posing and rendering (default cpu)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder's sequences")
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ..body import BodyModel
    from ..errors import TorchtrackError
    from ..synth.actors import actor_by_name
    from ..synth.dataset import SynthOptions, make_dataset
    from ..synth.motions import Motion, generate_motion, take_seed

    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.seconds > 0 or args.calibration_frames < 1 or args.chunk < 1:
        raise TorchtrackError("--seconds, --calibration-frames and --chunk must be positive")
    try:
        device = torch.device(args.device)
        model = BodyModel.load().to(device)
    except (RuntimeError, AssertionError) as exc:
        raise TorchtrackError(f"device {args.device!r} is not usable ({exc})") from None
    actor = actor_by_name(model, args.actor)
    if args.bvh:
        from ..synth.bvh import BvhData, read_bvh
        from ..synth.retarget import import_bvh

        data = read_bvh(args.bvh)
        keep = min(data.num_frames, int(args.seconds * data.fps) + 2)  # retarget only what is rendered
        data = BvhData(data.joints, data.motion[:keep], data.frame_time, data.path)
        res = import_bvh(data, model, actor.rest_vertices, fps=args.fps)
        m = res.motion
        T = min(m.num_frames, max(1, round(args.seconds * args.fps)))
        motion = Motion(m.poses[:T], m.fps, m.labels[:T], m.lift[:T], "bvh", None, m.name)
        info = {"bvh": str(args.bvh), "retarget_joint_error_mm": round(1000 * float(res.joint_error_m.mean()), 2),
                "retarget_direction_error_deg": round(float(res.direction_error_deg.mean()), 2)}
    else:
        seed = take_seed(args.seed, args.take, args.difficulty)
        m = generate_motion(args.difficulty, args.seconds, seed, args.fps, model)
        motion = Motion(m.poses, m.fps, m.labels, m.lift, args.difficulty, seed, f"{args.difficulty}_take{args.take}")
        info = {"take": args.take, "seed": args.seed}
    options = SynthOptions(camera=args.camera, noise=args.noise, floor=args.floor, wall=args.wall, seed=args.seed,
                           fps=args.fps, chunk=args.chunk, calibration_frames=args.calibration_frames,
                           seat_box=args.box)
    paths = make_dataset(args.out, model, actor, motion, options, info=info, progress=True, overwrite=args.overwrite)
    print(f"actor {actor.name}, motion {motion.name}: {motion.num_frames} frames ({motion.duration:.1f} s)")
    for label, path in zip(("front", "back", "sequence", "manifest"), paths):
        print(f"  {label:9s} {path}")
    return 0

"""``torchtrack track``: track a recorded depth sequence with a personalised actor and its database.

Writes into ``--out``:

* ``tracking.npz`` (pickle-free, checksummed): pose (T, 31), joints (T, 51, 3) world
  metres, joints_camera (T, 51, 3) metres in the depth camera's frame (OpenCV axes),
  T_cam_from_world (4, 4) in use at the end and T_cam_from_world_per_frame (T, 4, 4)
  (given, or estimated from the depth when camera.json has none), confidence (T,),
  lost (T,), score (T,) metres, timestamps (T,) seconds, source (T,) strings;
* ``joints.csv`` (frame, time, confidence, lost, then x/y/z of the 51 joints in metres,
  world, then the same in the camera frame with a ``cam_`` prefix)
  and ``poses.csv`` (frame, time, the 31 DoF by name);
* ``motion.bvh``: the tracked poses on the tracked body (synth BVH writer);
* ``meshes/frame_NNNNNN.ply`` every ``--mesh-every`` frames (0 = none);
* ``overlay.png``: a strip of frames, depth with the projected skeleton (``--video``
  adds ``overlay.mp4`` of every frame);
* ``summary.json``: frame count, speed, confidence, lost frames, stage times, the camera
  pose used and where it came from (``given``, ``floor`` or ``level-fallback``).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from ..errors import TorchtrackError

log = logging.getLogger(__name__)

KINDS = ("personalised", "baseline", "local_only", "db_only")
# Finger joints are left out of the drawn skeleton (too small to see in a depth image).
_SKIP = ("index", "middle_02", "middle_03", "pinky", "ring", "thumb")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "track", help="track a depth sequence (poses, joints, BVH, meshes, overlay)",
        description="Track a person through a depth sequence folder (torchtrack sequence format) with a "
                    "personalised actor and its pose database; write poses, joints (npz and CSV), BVH, "
                    "optional meshes and an overlay picture strip or video.",
        epilog="example: torchtrack track recordings/walk --actor me.actor.npz --db me.posedb.npz "
               "--out out/walk --mesh-every 30",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", help="sequence folder (camera.json + depth/*.png), or an .npy/.npz stack with "
                                    "a camera.json beside it")
    p.add_argument("--actor", help="actor file (.actor.npz) from `torchtrack calibrate`, a benchmark actor name "
                                   "(M1..F2) or 'mean' (not needed for --tracker baseline)")
    p.add_argument("--camera", help="camera.json with the intrinsics of a raw-frame folder, .npy/.npz stack or PNG "
                                    "(default: camera.json beside the input); without extrinsics the camera pose "
                                    "is estimated from the depth")
    p.add_argument("--db", required=True, help="pose database (.npz) built for the actor (for the baseline: for "
                                               "the mean body)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--tracker", choices=KINDS, default="personalised", help="tracker kind (default personalised)")
    p.add_argument("--mesh-every", type=int, default=0, metavar="N", help="write the mesh every N frames (0: never)")
    p.add_argument("--overlay-frames", type=int, default=6, metavar="K", help="frames in the overlay strip")
    p.add_argument("--video", action="store_true", help="also write overlay.mp4 of every frame")
    p.add_argument("--start", type=int, default=0, help="first frame")
    p.add_argument("--stop", type=int, default=None, help="frame to stop before")
    p.add_argument("--threads", type=int, default=1, help="torch threads while tracking (default 1: the "
                                                          "tracker's tensors are small)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _load_inputs(args):
    from ..body import Actor, BodyModel
    from ..sensor.depth_io import open_sequence
    from ..track.database import PoseDatabase

    from ..sensor.camera import PinholeCamera

    camera = PinholeCamera.load_json(args.camera) if getattr(args, "camera", None) else None
    seq = open_sequence(args.sequence, camera)
    if len(seq) == 0:
        raise TorchtrackError(f"{args.sequence}: the sequence has no frames")
    if not seq.camera.has_extrinsics:
        log.info("%s: camera.json has no extrinsics; the camera pose is estimated from the depth", args.sequence)
    model = BodyModel.load()
    if args.tracker == "baseline":
        actor = Actor.mean(model)
        if args.actor:
            log.info("the baseline tracks with the mean body; --actor is ignored")
    else:
        if not args.actor:
            raise TorchtrackError("--actor is required (an .actor.npz from `torchtrack calibrate`, a benchmark "
                                  "actor name or 'mean')")
        actor = Actor.from_spec(model, args.actor)
    db = PoseDatabase.load(args.db, model, actor) if args.tracker != "local_only" else None
    return seq, model, actor, db


def _bones():
    from ..body import skeleton as sk

    return [(j, p) for j, p in enumerate(sk.JOINT_PARENTS)
            if p >= 0 and not any(sk.JOINT_NAMES[j].startswith(s) for s in _SKIP)]


def overlay_image(depth: torch.Tensor, joints: torch.Tensor, camera, lost: bool = False) -> np.ndarray:
    """RGB uint8 (H, W, 3): colourised depth with the skeleton joints (J, 3) world projected on it."""
    import cv2

    from ..io_utils import colorize_depth

    img = np.ascontiguousarray(colorize_depth(depth.cpu().numpy()))
    proj = camera.project(joints.double()[None])
    uv = proj.pixels[0].numpy()
    ok = (proj.depth[0] > 0).numpy()
    colour = (128, 128, 128) if lost else (255, 255, 255)
    for j, p in _bones():
        if ok[j] and ok[p] and np.isfinite(uv[[j, p]]).all():
            cv2.line(img, _px(uv[j]), _px(uv[p]), colour, 2, cv2.LINE_AA)
    for j, _ in _bones():
        if ok[j] and np.isfinite(uv[j]).all():
            cv2.circle(img, _px(uv[j]), 3, (255, 255, 0), -1, cv2.LINE_AA)
    return img


def _px(uv: np.ndarray) -> tuple[int, int]:
    return int(np.rint(uv[0])), int(np.rint(uv[1]))


def _write_tables(out: Path, frames, times, poses, joints, joints_camera, conf, lost) -> None:
    """joints.csv: world x/y/z of the 51 joints, then the same in the camera frame (``cam_`` prefix)."""
    from ..body import skeleton as sk
    from ..io_utils import atomic_write_text

    jcols = [f"{n}_{c}" for n in sk.JOINT_NAMES for c in "xyz"]
    jcols += [f"cam_{c}" for c in jcols]
    head = "frame,time_s,confidence,lost,"
    rows = [f"{f},{t:.6f},{c:.4f},{int(lo)}," + ",".join(f"{v:.5f}" for v in np.concatenate([j.reshape(-1), jc.reshape(-1)]))
            for f, t, c, lo, j, jc in zip(frames, times, conf, lost, joints, joints_camera)]
    atomic_write_text(out / "joints.csv", head + ",".join(jcols) + "\n" + "\n".join(rows) + "\n")
    rows = [f"{f},{t:.6f}," + ",".join(f"{v:.6f}" for v in q) for f, t, q in zip(frames, times, poses)]
    atomic_write_text(out / "poses.csv", "frame,time_s," + ",".join(sk.DOF_NAMES) + "\n" + "\n".join(rows) + "\n")


def run(args) -> int:
    from ..io_utils import atomic_write_text, save_npz_checked, write_ply, write_png
    from ..synth.bvh import write_bvh
    from ..track.tracker import TrackerConfig, create_tracker

    if args.mesh_every < 0:
        raise TorchtrackError("--mesh-every must be >= 0")
    seq, model, actor, db = _load_inputs(args)
    stop = len(seq) if args.stop is None else min(args.stop, len(seq))
    index = list(range(max(0, args.start), stop))
    if not index:
        raise TorchtrackError(f"no frames in [{args.start}, {stop}) of a sequence of {len(seq)} frames")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tracker = create_tracker(args.tracker, model, actor, db, seq.camera, TrackerConfig(threads=args.threads))
    body = tracker.actor
    strip_at = set(np.linspace(0, len(index) - 1, min(args.overlay_frames, len(index))).round().astype(int).tolist())
    strip, video = [], None
    rec = {k: [] for k in ("pose", "joints", "joints_camera", "T", "confidence", "lost", "score", "source", "time")}
    stage_sum: dict[str, float] = {}
    from tqdm.auto import tqdm

    bar = tqdm(index, desc="tracking", unit="frame", disable=args.no_progress)
    t0 = time.perf_counter()
    try:
        for n, i in enumerate(bar):
            frame = seq[i]
            r = tracker.step(frame.depth)
            for k, v in (("pose", r.pose), ("joints", r.joints), ("joints_camera", r.joints_camera),
                         ("T", r.T_cam_from_world), ("confidence", r.confidence), ("lost", r.lost),
                         ("score", r.score), ("source", r.source), ("time", frame.timestamp)):
                rec[k].append(v)
            for k, v in r.timings.__dict__.items():
                stage_sum[k] = stage_sum.get(k, 0.0) + v
            if args.mesh_every and n % args.mesh_every == 0 and r.vertices is not None:
                write_ply(out / "meshes" / f"frame_{i:06d}.ply", r.vertices, model.faces)
            if n in strip_at or args.video:
                img = overlay_image(frame.depth, r.joints, seq.camera.with_extrinsics(r.T_cam_from_world), r.lost)
                if n in strip_at:
                    strip.append(img)
                if args.video:
                    video = _video_frame(video, out / "overlay.mp4", img, 1.0 / max(np.diff(seq.timestamps).mean(), 1e-3)
                                         if len(seq) > 1 else 30.0)
            bar.set_postfix(fps=f"{(n + 1) / (time.perf_counter() - t0):.1f}", conf=f"{r.confidence:.2f}")
    finally:
        bar.close()
        if video is not None:
            video.release()
    wall = time.perf_counter() - t0
    poses = torch.stack(rec["pose"]).float()
    joints = torch.stack(rec["joints"]).float()
    joints_camera = torch.stack(rec["joints_camera"]).float()
    T_frames = torch.stack(rec["T"]).double()
    camera_pose = tracker.camera_pose
    conf = np.asarray(rec["confidence"], np.float32)
    lost = np.asarray(rec["lost"], bool)
    times = np.asarray(rec["time"], np.float64)
    save_npz_checked(out / "tracking.npz", {
        "pose": poses.numpy(), "joints": joints.numpy(), "joints_camera": joints_camera.numpy(),
        "T_cam_from_world": T_frames[-1].numpy(), "T_cam_from_world_per_frame": T_frames.numpy(),
        "confidence": conf, "lost": lost,
        "score": np.asarray(rec["score"], np.float32), "timestamps": times, "frames": np.asarray(index),
        "source": np.asarray(rec["source"], dtype=str)})
    _write_tables(out, index, times, poses.numpy(), joints.numpy(), joints_camera.numpy(), conf, lost)
    fps = 1.0 / max(float(np.median(np.diff(times))), 1e-3) if len(times) > 1 else 30.0
    write_bvh(out / "motion.bvh", model, poses, fps=fps, rest_vertices=body.rest_vertices)
    write_png(out / "overlay.png", np.concatenate(strip, axis=1))
    summary = {"sequence": str(args.sequence), "tracker": args.tracker, "actor": body.name, "frames": len(index),
               "wall_s": wall, "fps": len(index) / wall, "mean_confidence": float(conf.mean()),
               "lost_frames": int(lost.sum()), "camera_pose": camera_pose.to_dict(),
               "camera_pose_changes": int((T_frames[1:] != T_frames[:-1]).any(-1).any(-1).sum()),
               "mean_stage_ms": {k: v / len(index) for k, v in stage_sum.items()}}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    print(f"tracked {len(index)} frames at {summary['fps']:.1f} fps (mean confidence {summary['mean_confidence']:.2f}, "
          f"{summary['lost_frames']} lost) -> {out}")
    return 0


def _video_frame(writer, path: Path, img: np.ndarray, fps: float):
    import cv2

    if writer is None:
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (img.shape[1], img.shape[0]))
        if not writer.isOpened():
            raise TorchtrackError(f"{path}: could not open a video writer (OpenCV without mp4v support?)")
    writer.write(np.ascontiguousarray(img[..., ::-1]))
    return writer

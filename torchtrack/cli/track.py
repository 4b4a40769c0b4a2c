"""``torchtrack track``: track a recorded depth sequence with a personalised actor and its database.

Writes into ``--out``:

* ``tracking.npz`` (pickle-free, checksummed): pose (T, 31), joints (T, 51, 3) world
  metres, joints_camera (T, 51, 3) metres in the depth camera's frame (OpenCV axes),
  T_cam_from_world (4, 4) in use at the end and T_cam_from_world_per_frame (T, 4, 4)
  (given, or estimated from the depth when camera.json has none), confidence (T,),
  lost (T,), score (T,) metres, timestamps (T,) seconds, frames (T,), source (T,) strings,
  lost_reason (T,) ("" when tracked, else a key of ``track_store.LOST_REASONS``) and
  lost_problem (T,) (the problem in words, naming the file), joint_confidence (T, 51) (per joint:
  the calibrated probability that it is within 50 mm, :mod:`torchtrack.export.joint_confidence`)
  and with ``--joints SET`` the set's joints_SET, joints_SET_camera (T, K, 3),
  joint_confidence_SET (T, K), joint_names_SET and joint_kinds_SET (K,)
  (:mod:`torchtrack.export.joint_sets`);
* ``joints.csv`` (frame, time, confidence, lost, then x/y/z of the 51 joints in metres,
  world, then the same in the camera frame with a ``cam_`` prefix, then ``conf_<joint>``),
  ``joints_SET.csv`` per ``--joints`` set
  and ``poses.csv`` (frame, time, the 31 DoF by name);
* ``motion.bvh``: the tracked poses on the tracked body (synth BVH writer);
* ``meshes/frame_NNNNNN.ply`` every ``--mesh-every`` frames (0 = none; with ``--smooth`` written
  at the end, from the smoothed poses);
* ``--gltf OUT.glb``: the person's own skinned mesh animated by the track (:mod:`torchtrack.export.gltf`);
* ``--smooth default|strong``: the outputs above are one-euro filtered (:mod:`torchtrack.export.smoothing`);
  the chunks keep the tracker's unsmoothed results;
* ``overlay.png``: a strip of frames, depth with the projected skeleton (``--video``
  adds ``overlay.mp4`` of every frame); both drawn at the end from the stored results;
* ``summary.json``: frame count, speed, confidence, lost frames by reason and the bad
  input frames, stage times, the camera pose used and where it came from (``given``,
  ``floor`` or ``level-fallback``);
* ``run.json`` and ``chunks/``: the results as the run goes (see :mod:`.track_store`).

Bad frames: a frame that cannot be read or used (truncated or corrupt file, wrong bit
depth or size, NaN/inf, negative, all zero, nothing within 20 m) is recorded as lost with
its reason and is not shown to the tracker, which carries on with the next frame as if the
bad one had not been recorded (the results equal a run on the sequence without it); a
frame with nobody in view is lost too ("no_person"). ``--strict`` stops at the first bad
input frame instead (exit 1, after writing what was tracked). Exit codes: 0 when frames
were tracked, 1 when none could be (or a file problem stopped the run), 2 for bad usage,
130 on Ctrl-C (the results so far are written; ``--resume`` continues).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import TorchtrackError
from ..sensor.input_checks import FrameError
from . import UsageError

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
    p.add_argument("sequence", help="sequence folder (camera.json + depth/*.png), an .npy/.npz stack with a "
                                    "camera.json beside it, a RealSense .db3/.bag or Azure Kinect .mkv recording, "
                                    "or a live camera: realsense:[SERIAL] or k4a:[INDEX] (--stop N frames, "
                                    "default 300)")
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
    p.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="tracker settings (TrackerConfig fields, dotted for nested ones), e.g. rival_frames=0 "
                        "flip_margin=0.01 fusion.free_space_weight=0.5")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--strict", action="store_true", help="stop at the first bad input frame (default: record it "
                                                          "as lost with its reason and carry on)")
    p.add_argument("--chunk", type=int, default=50, metavar="N", help="write the results every N frames, each chunk "
                                                                       "atomically (default 50)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last complete chunk "
                                                          "(same options); the results equal an uninterrupted run's")
    p.add_argument("--gltf", metavar="OUT.glb", help="also write the tracked person's own skinned mesh, animated, as "
                                                     "glTF (.glb binary or .gltf; see `torchtrack export`)")
    p.add_argument("--joints", nargs="+", choices=("k4a", "coco17", "smpl24"), default=(), metavar="SET",
                   help="also write standard joint sets (k4a, coco17, smpl24): joints_<SET>.csv and arrays in "
                        "tracking.npz")
    p.add_argument("--smooth", choices=("off", "default", "strong"), default="off",
                   help="one-euro smoothing of the output pose (default off; the tracker itself is never "
                        "smoothed; measured lag about 22 / 42 ms, see README)")
    from ..viz.cli_args import add_rerun_arguments

    add_rerun_arguments(p)
    p.set_defaults(func=run)


def _load_inputs(args):
    from ..body import Actor, BodyModel
    from ..sensor.depth_io import open_sequence, read_camera_json
    from ..track.database import PoseDatabase

    camera = read_camera_json(args.camera) if getattr(args, "camera", None) else None
    seq = open_sequence(args.sequence, camera, max_frames=args.stop)  # max_frames: a live camera's length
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
            raise UsageError("--actor is required (an .actor.npz from `torchtrack calibrate`, a benchmark "
                             "actor name or 'mean')")
        actor = Actor.from_spec(model, args.actor)
    db = PoseDatabase.load(args.db, model, actor) if args.tracker != "local_only" else None
    return seq, model, actor, db


def _check_usage(args) -> None:
    for flag, value, low in (("--mesh-every", args.mesh_every, 0), ("--chunk", args.chunk, 1),
                             ("--start", args.start, 0), ("--overlay-frames", args.overlay_frames, 0),
                             ("--threads", args.threads, 1)):
        if value < low:
            raise UsageError(f"{flag} must be >= {low}, got {value}")
    if getattr(args, "gltf", None) and Path(args.gltf).suffix.lower() not in (".glb", ".gltf"):
        raise UsageError(f"--gltf {args.gltf}: the file must end in .glb or .gltf")
    from ..sensor.sources import is_live

    if args.resume and is_live(args.sequence):
        raise UsageError("--resume needs a recording; a live camera cannot be resumed")
    if args.stop is not None and args.stop <= args.start:
        raise UsageError(f"--stop {args.stop} must be after --start {args.start}")


def _settings(args, seq, body, db, start: int, stop: int) -> dict:
    """What determines a run's results: a resumed run must match them."""
    from ..track.database import rest_checksum
    from .track_store import fingerprint

    cam = seq.camera
    return {"sequence": str(Path(args.sequence).resolve()), "sequence_frames": len(seq),
            "sequence_fingerprint": fingerprint(seq.timestamps, cam.intrinsics_tuple(), cam.T_cam_from_world),
            "camera": None if not args.camera else str(Path(args.camera).resolve()),
            "tracker": args.tracker, "actor": body.name, "actor_checksum": rest_checksum(body.rest_vertices),
            "db": None if db is None else str(Path(args.db).resolve()),
            "db_fingerprint": None if db is None else fingerprint(db.poses, db.features, db.actor_checksum),
            "start": start, "stop": stop, "chunk": args.chunk, "threads": args.threads,
            "mesh_every": args.mesh_every, "smooth": getattr(args, "smooth", "off"),
            "tracker_set": list(getattr(args, "set", ()))}


def _tracker_config(args, config_class):
    """The tracker config of the run: ``--threads`` and the ``--set`` assignments."""
    from ..errors import TorchtrackError
    from ..track.tracker_records import with_overrides

    try:
        return with_overrides(config_class(threads=args.threads), getattr(args, "set", ()))
    except TorchtrackError as e:
        raise UsageError(f"--set: {e}") from None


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


@dataclass
class _Progress:
    """The run so far: chunk k being filled with rows (stage sums ms, wall s), the position of
    the next frame in the run, the last row (what a bad frame holds) and warnings shown."""

    k: int = 0
    position: int = 0
    rows: list = field(default_factory=list)
    stage_ms: dict = field(default_factory=dict)
    wall_s: float = 0.0
    last: object = None
    warned: int = 0
    resumed_at: int | None = None


_MAX_WARNINGS = 20


def run(args) -> int:
    from ..track.tracker import TrackerConfig, create_tracker
    from .track_store import RunStore

    _check_usage(args)
    seq, model, actor, db = _load_inputs(args)
    stop = len(seq) if args.stop is None else min(args.stop, len(seq))
    index = list(range(args.start, stop))
    if not index:
        raise UsageError(f"no frames in [{args.start}, {stop}) of a sequence of {len(seq)} frames")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, expected a folder")
    tracker = create_tracker(args.tracker, model, actor, db, seq.camera, _tracker_config(args, TrackerConfig))
    store = RunStore(out, args.chunk)
    prog = _begin(store, _settings(args, seq, tracker.actor, db, args.start, stop), tracker, args.resume)
    from ..viz.cli_args import open_rerun

    viz = open_rerun(args, seq, model, _bones())
    status, stopped = "complete", None
    try:
        _track_frames(seq, index, tracker, store, prog, args, model, viz)
    except KeyboardInterrupt:
        status = "interrupted"
    except FrameError as exc:  # only raised with --strict
        status, stopped = "stopped", exc
    finally:
        _flush(store, prog, tracker, complete=False)
        if viz is not None:
            viz.close()
    summary = _write_outputs(out, store, prog, model, tracker, seq, index, args, status)
    return _report(summary, out, stopped)


def _begin(store, settings: dict, tracker, resume: bool) -> _Progress:
    """Start a fresh run, or restore the tracker and progress of the run being resumed."""
    from ..track.checkpoint import restore_tracker_state
    from .track_store import arrays_to_rows, chunk_state

    if not resume:
        store.start(settings)
        return _Progress()
    kept, last = store.resume(settings)
    prog = _Progress(k=kept, position=kept * store.chunk, resumed_at=kept * store.chunk)
    if last is not None:
        restore_tracker_state(tracker, *chunk_state(last))
        prog.position = (kept - 1) * store.chunk + len(last["frames"])  # only the run's last chunk is short
        prog.resumed_at, prog.last = prog.position, arrays_to_rows(last)[-1]
    log.info("resuming %s at frame %d of the run (%d complete chunks kept)", store.out, prog.position, kept)
    return prog


def _track_frames(seq, index: list[int], tracker, store, prog: _Progress, args, model, viz=None) -> None:
    from tqdm.auto import tqdm

    from ..io_utils import write_ply

    out = Path(args.out)
    with tqdm(total=len(index), initial=prog.position, desc="tracking", unit="frame",
              disable=args.no_progress) as bar:
        t_run, done = time.perf_counter(), 0
        for n in range(prog.position, len(index)):
            t0 = time.perf_counter()
            row, r = _frame(seq, index[n], tracker, prog, args.strict, model)
            prog.rows.append(row)
            prog.last, prog.position = row, n + 1
            if r is not None:
                for k, v in r.timings.__dict__.items():
                    prog.stage_ms[k] = prog.stage_ms.get(k, 0.0) + v
                smoothed = getattr(args, "smooth", "off") != "off"  # then the meshes are written at the end
                if args.mesh_every and n % args.mesh_every == 0 and r.vertices is not None and not smoothed:
                    write_ply(out / "meshes" / f"frame_{index[n]:06d}.ply", r.vertices, model.faces)
            if viz is not None:
                viz.log_row(seq, row, r)
            prog.wall_s += time.perf_counter() - t0
            if len(prog.rows) == store.chunk or n + 1 == len(index):
                _flush(store, prog, tracker, complete=True)
            done += 1
            bar.update(1)
            bar.set_postfix(fps=f"{done / (time.perf_counter() - t_run):.1f}", conf=f"{row.confidence:.2f}")


def _frame(seq, i: int, tracker, prog: _Progress, strict: bool, model=None):
    """(FrameRow, TrackResult or None) of frame i; a bad input frame is a lost row (raised
    with ``strict``) and is not shown to the tracker."""
    from ..sensor.depth_io import check_depth_frame

    try:
        frame = seq[i]
        check_depth_frame(frame.depth, _frame_source(seq, i), i)
    except FrameError as exc:
        if strict:
            raise
        if prog.warned < _MAX_WARNINGS:
            log.warning("frame %d lost (%s): %s%s", i, exc.reason, exc,
                        "; further bad frames are listed in summary.json" if prog.warned + 1 == _MAX_WARNINGS
                        else "")
        prog.warned += 1
        return _bad_row(i, float(seq.timestamps[i]), prog.last, exc, seq.camera), None
    r = tracker.step(frame.depth)
    row = _result_row(i, frame.timestamp, r)
    if model is not None:
        from ..export.results import frame_joint_confidence

        row.joint_confidence = frame_joint_confidence(model, frame.depth, seq.camera, r)
    return row, r


def _frame_source(seq, i: int):
    files = getattr(seq, "files", None)
    return files[i] if files is not None else getattr(seq, "source", "depth frame")


def _result_row(i: int, t: float, r):
    from .track_store import LOST_REASONS, FrameRow

    reason = "" if not r.lost else ("no_person" if r.source == "lost" else "poor_fit")
    return FrameRow(i, t, r.pose.detach().float().cpu().numpy(), r.joints.detach().float().cpu().numpy(),
                    r.joints_camera.detach().float().cpu().numpy(), r.T_cam_from_world.double().cpu().numpy(),
                    float(r.confidence), bool(r.lost), float(r.score), r.source, reason,
                    LOST_REASONS[reason] if reason else "")


def _bad_row(i: int, t: float, last, exc, camera):
    """A lost row for an unusable input frame: the last row's pose held (NaN before any)."""
    from .track_store import FrameRow

    if last is None:
        nan = np.full((51, 3), np.nan, np.float32)
        T = camera.T_cam_from_world.numpy() if camera.has_extrinsics else np.full((4, 4), np.nan)
        return FrameRow(i, t, np.full(31, np.nan, np.float32), nan, nan, T, 0.0, True, float("nan"), "lost",
                        exc.reason, str(exc))
    return FrameRow(i, t, last.pose, last.joints, last.joints_camera, last.T, 0.0, True, float("nan"), "lost",
                    exc.reason, str(exc))


def _flush(store, prog: _Progress, tracker, complete: bool) -> None:
    """Write the chunk being filled: complete (with the tracker's state; starts the next
    chunk) or, on a stop inside it, incomplete (no state: a resume tracks it again)."""
    from ..track.checkpoint import tracker_state

    if not prog.rows:
        return
    store.write(prog.k, prog.rows, prog.stage_ms, prog.wall_s, tracker_state(tracker) if complete else None)
    if complete:
        prog.k, prog.rows, prog.stage_ms, prog.wall_s = prog.k + 1, [], {}, 0.0


# ------------------------------------------------------------------------------ outputs
def _write_outputs(out: Path, store, prog: _Progress, model, tracker, seq, index: list[int], args,
                   status: str) -> dict:
    """tracking.npz, the CSV tables, BVH, overlay and summary.json from the chunks on disk."""
    from ..io_utils import atomic_write_text, save_npz_checked
    from .track_store import PER_FRAME

    parts: dict[str, list] = {k: [] for k in PER_FRAME}
    stage_ms: dict[str, float] = {}
    wall = 0.0
    if not store.files():  # stopped before the first frame: nothing but the summary
        summary = {"sequence": str(args.sequence), "status": status, "frames": 0, "tracked_frames": 0,
                   "lost_frames": 0, "lost_by_reason": {}, "fps": None, "mean_confidence": 0.0,
                   "run_frames": len(index)}
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
        return summary
    from ..export.results import ChunkSmoother

    smoother = ChunkSmoother(model, tracker.actor, getattr(args, "smooth", "off"))
    with _Tables(out) as tables:
        for k in range(len(store.files())):
            a = smoother(store.load(k))
            for key in PER_FRAME:
                parts[key].append(a[key])
            for name, v in zip(a["stage_names"].tolist(), a["stage_ms_sum"].tolist()):
                stage_ms[name] = stage_ms.get(name, 0.0) + v
            wall += float(a["wall_s"])
            tables.write(a)
    res = {k: np.concatenate(v) for k, v in parts.items()}
    T_all = res["T_cam_from_world_per_frame"]
    finite = np.isfinite(T_all).all(axis=(1, 2))
    T_end = T_all[finite][-1] if finite.any() else np.full((4, 4), np.nan)
    save_npz_checked(out / "tracking.npz", {**res, "T_cam_from_world": T_end,
                                            **_exports(out, res, model, tracker.actor, args)})
    times = res["timestamps"]
    fps = 1.0 / max(float(np.median(np.diff(times))), 1e-3) if len(times) > 1 else 30.0
    _write_bvh(out / "motion.bvh", model, tracker.actor, res["pose"], fps)
    _write_pictures(out, seq, res, args, fps)
    summary = _summary(res, args, tracker, stage_ms, wall, status, prog, finite)
    summary["run_frames"] = len(index)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def _exports(out: Path, res: dict, model, body, args) -> dict:
    """--joints (CSV files; their arrays go into tracking.npz), --gltf, and with --smooth the
    meshes (posed from the smoothed poses)."""
    from ..export import results as ex

    arrays: dict = {}
    for name in getattr(args, "joints", ()) or ():
        a = ex.joint_set_arrays(name, res, model, body)
        ex.write_joint_set_csv(out / f"joints_{name}.csv", name, a, res)
        arrays.update(a)
    if getattr(args, "gltf", None):
        ex.write_track_gltf(args.gltf, res, model, body)
    if getattr(args, "smooth", "off") != "off" and args.mesh_every:
        ex.write_smoothed_meshes(out, res, model, body, args.mesh_every)
    return arrays


class _Tables:
    """joints.csv and poses.csv, streamed chunk by chunk into temp files renamed at the end."""

    def __init__(self, out: Path):
        from ..body import skeleton as sk

        self.out, self.sk, self._stack = out, sk, contextlib.ExitStack()

    def __enter__(self) -> "_Tables":
        from ..io_utils import atomic_open

        sk = self.sk
        self.joints = self._stack.enter_context(atomic_open(self.out / "joints.csv"))
        self.poses = self._stack.enter_context(atomic_open(self.out / "poses.csv"))
        jcols = [f"{n}_{c}" for n in sk.JOINT_NAMES for c in "xyz"]
        ccols = [f"conf_{n}" for n in sk.JOINT_NAMES]
        self.joints.write("frame,time_s,confidence,lost," + ",".join(jcols + [f"cam_{c}" for c in jcols] + ccols)
                          + "\n")
        self.poses.write("frame,time_s," + ",".join(sk.DOF_NAMES) + "\n")
        return self

    def write(self, a: dict) -> None:
        n = len(a["frames"])
        jv = np.concatenate([a["joints"].reshape(n, -1), a["joints_camera"].reshape(n, -1),
                             a["joint_confidence"].reshape(n, -1)], axis=1)
        for f, t, c, lo, j, q in zip(a["frames"], a["timestamps"], a["confidence"], a["lost"], jv, a["pose"]):
            self.joints.write(f"{f},{t:.6f},{c:.4f},{int(lo)}," + ",".join(f"{v:.5f}" for v in j) + "\n")
            self.poses.write(f"{f},{t:.6f}," + ",".join(f"{v:.6f}" for v in q) + "\n")

    def __exit__(self, *exc) -> None:
        self._stack.__exit__(*exc)


def _write_bvh(path: Path, model, body, poses: np.ndarray, fps: float, chunk: int = 1000) -> None:
    """BVH of the tracked poses, written ``chunk`` frames at a time (memory does not grow with
    the recording; the text equals :func:`torchtrack.synth.bvh.write_bvh`'s). Rows without a
    pose (bad frames before the first tracked one) take the first pose there is."""
    from ..io_utils import atomic_open
    from ..synth.bvh import bvh_text
    from ..synth.motions import posed_joints

    ok = np.isfinite(poses).all(axis=1)
    if not ok.any():
        log.warning("no pose to write to %s", path)
        return
    q = poses.copy()
    q[~ok & (np.cumsum(ok) == 0)] = q[ok][0]
    rest_v = body.rest_vertices.to(model.template)
    with torch.no_grad():
        rest = model.rest_joints(rest_v[None])[0].double().cpu().numpy()
    with atomic_open(path) as f:
        for s in range(0, len(q), chunk):
            with torch.no_grad():
                pos, rot = posed_joints(model, rest_v, torch.from_numpy(q[s:s + chunk]).to(model.template))
            head, _, motion = bvh_text(rest, pos.double().cpu().numpy(), rot.double().cpu().numpy(),
                                       fps).partition("\nMOTION\n")
            frames_line, frame_time, rows = motion.split("\n", 2)
            if s == 0:
                f.write(f"{head}\nMOTION\nFrames: {len(q)}\n{frame_time}\n")
            f.write(rows)


def _depth_or_blank(seq, i: int) -> torch.Tensor:
    try:
        return seq[i].depth
    except FrameError:
        return torch.zeros(seq.camera.shape)


def _write_pictures(out: Path, seq, res: dict, args, fps: float) -> None:
    """overlay.png (a strip of --overlay-frames frames) and, with --video, overlay.mp4."""
    from ..io_utils import write_png

    T, frames = res["T_cam_from_world_per_frame"], res["frames"]

    def draw(n: int) -> np.ndarray:
        cam = seq.camera.with_extrinsics(T[n]) if np.isfinite(T[n]).all() else seq.camera
        return overlay_image(_depth_or_blank(seq, int(frames[n])), torch.from_numpy(res["joints"][n]), cam,
                             bool(res["lost"][n]))

    k = min(args.overlay_frames, len(frames))
    if k:
        at = np.linspace(0, len(frames) - 1, k).round().astype(int)
        write_png(out / "overlay.png", np.concatenate([draw(int(n)) for n in at], axis=1))
    if args.video:
        writer = None
        try:
            for n in range(len(frames)):
                writer = _video_frame(writer, out / "overlay.mp4", draw(n), fps)
        finally:
            if writer is not None:
                writer.release()


def _summary(res: dict, args, tracker, stage_ms: dict, wall: float, status: str, prog: _Progress,
             finite: np.ndarray) -> dict:
    from .track_store import LOST_REASONS

    n = len(res["frames"])
    reasons, counts = np.unique(res["lost_reason"][res["lost"]], return_counts=True)
    by_reason = {str(r): {"frames": int(c), "meaning": LOST_REASONS.get(str(r), "")} for r, c in zip(reasons, counts)}
    bad = [i for i in range(n) if res["lost_reason"][i] not in ("", "no_person", "poor_fit")]
    T = res["T_cam_from_world_per_frame"][finite]
    pose = tracker.camera_pose
    return {"sequence": str(args.sequence), "tracker": args.tracker, "actor": tracker.actor.name, "status": status,
            "frames": n, "tracked_frames": int((~res["lost"]).sum()), "lost_frames": int(res["lost"].sum()),
            "lost_by_reason": by_reason,
            "bad_input_frames": [{"frame": int(res["frames"][i]), "reason": str(res["lost_reason"][i]),
                                  "problem": str(res["lost_problem"][i])} for i in bad[:1000]],
            "bad_input_frames_total": len(bad),
            "resumed_at_position": prog.resumed_at,
            "wall_s": wall, "fps": n / wall if wall > 0 else None,
            "mean_confidence": float(res["confidence"].mean()),
            "camera_pose": None if pose is None else pose.to_dict(),
            "camera_pose_changes": int((T[1:] != T[:-1]).any(-1).any(-1).sum()),
            "mean_stage_ms": {k: v / n for k, v in stage_ms.items()}}


def _report(summary: dict, out: Path, stopped) -> int:
    """Print the outcome; the exit code (0 tracked, 1 nothing tracked or --strict stop, 130 Ctrl-C)."""
    lost = summary["lost_by_reason"]
    why = ", ".join(f"{v['frames']} {k}" for k, v in lost.items())
    fps = f" at {summary['fps']:.1f} fps" if summary["fps"] else ""
    print(f"tracked {summary['tracked_frames']} of {summary['frames']} frames{fps} (mean confidence "
          f"{summary['mean_confidence']:.2f}; {summary['lost_frames']} lost{': ' + why if why else ''}) -> {out}")
    if stopped is not None:
        raise TorchtrackError(f"--strict: stopped at bad frame {stopped.frame}: {stopped} (the {summary['frames']} "
                              f"frames before it are written to {out})")
    if summary["status"] == "interrupted":
        print(f"interrupted: the results so far are in {out}; continue with the same command and --resume")
        return 130
    if summary["tracked_frames"] == 0:
        detail = "; ".join(f"{v['frames']} {k}: {v['meaning']}" for k, v in lost.items())
        raise TorchtrackError(f"no frame could be tracked ({detail}); the per-frame reasons are in "
                              f"{out / 'tracking.npz'} (lost_reason, lost_problem)")
    return 0


def _video_frame(writer, path: Path, img: np.ndarray, fps: float):
    import cv2

    if writer is None:
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (img.shape[1], img.shape[0]))
        if not writer.isOpened():
            raise TorchtrackError(f"{path}: could not open a video writer (OpenCV without mp4v support?)")
    writer.write(np.ascontiguousarray(img[..., ::-1]))
    return writer

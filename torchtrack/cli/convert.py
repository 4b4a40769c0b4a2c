"""``torchtrack convert SOURCE OUT``: any depth source into the torchtrack sequence format.

SOURCE is anything ``track`` reads: a sequence folder, an .npy/.npz stack or raw frames (with
``--camera``), a RealSense .db3/.bag or Azure Kinect / Orbbec Femto .mkv recording, or a live
camera (``realsense:``, ``k4a:``; ``--frames N``). OUT becomes a sequence folder
(camera.json with the source's intrinsics, depth/NNNNNN.png in millimetres by default,
timestamps.txt with the source's timestamps), written atomically. A frame that cannot be
read is skipped with a warning (``--strict``: stop, exit 1), so every other tool can use OUT.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)

EXAMPLE = """examples:
  torchtrack convert walk.db3 recordings/walk                 # RealSense recording
  torchtrack convert session.mkv recordings/session           # Azure Kinect / Femto recording
  torchtrack convert realsense: recordings/live --frames 300  # 10 s from a plugged-in camera
"""


def add_parser(sub) -> None:
    p = sub.add_parser("convert", help="convert a recording or live camera into a sequence folder",
                       description="Convert any depth source (RealSense .db3/.bag, Azure Kinect .mkv, live camera, "
                                   "stack, raw frames) into the torchtrack sequence format.",
                       epilog=EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="recording, sequence folder, stack, raw-frame folder, or realsense:/k4a:")
    p.add_argument("out", type=Path, help="output sequence folder")
    p.add_argument("--camera", type=Path, default=None, help="camera.json (stacks and raw frames; overrides a "
                                                             "recording's intrinsics)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="convert at most N frames (a live camera: capture N, default 300)")
    p.add_argument("--start", type=int, default=0, help="first frame (default 0)")
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per PNG unit (default 0.001: mm)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--strict", action="store_true", help="stop at the first unreadable frame")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from tqdm.auto import tqdm

    from ..sensor.depth_io import FrameError, SequenceWriter, open_sequence, read_camera_json
    from ..sensor.sources import is_live
    from . import UsageError

    if args.frames is not None and args.frames < 1:
        raise UsageError(f"--frames must be >= 1, got {args.frames}")
    if args.start < 0:
        raise UsageError(f"--start must be >= 0, got {args.start}")
    if args.out.exists() and not args.overwrite:
        raise UsageError(f"{args.out} exists; pass --overwrite to replace it")
    camera = read_camera_json(args.camera) if args.camera else None
    live = is_live(args.source)
    seq = open_sequence(args.source, camera, max_frames=(args.start + args.frames) if args.frames and live else None)
    stop = len(seq) if args.frames is None else min(len(seq), args.start + args.frames)
    if args.start >= stop:
        raise UsageError(f"--start {args.start} is past the end ({len(seq)} frames)")
    skipped = 0
    with SequenceWriter(args.out, seq.camera, depth_scale=args.depth_scale, overwrite=args.overwrite) as w:
        for i in tqdm(range(args.start, stop), desc="converting", unit="frame", disable=args.no_progress):
            try:
                frame = seq[i]
            except FrameError as exc:
                if args.strict:
                    raise
                log.warning("frame %d skipped: %s", i, exc)
                skipped += 1
                continue
            w.append(frame.depth, timestamp=frame.timestamp)
    if live:
        seq.close()
    print(f"converted {stop - args.start - skipped} frames of {args.source} -> {args.out}"
          f"{f' ({skipped} unreadable frames skipped)' if skipped else ''}; intrinsics "
          f"fx={seq.camera.fx:.3f} fy={seq.camera.fy:.3f} cx={seq.camera.cx:.3f} cy={seq.camera.cy:.3f}")
    return 0

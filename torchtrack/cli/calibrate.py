"""``torchtrack calibrate FRONT BACK --out DIR``: estimate a person's body shape.

Each input is the first frame (or ``--frame``) of a sequence folder (camera.json inside),
an .npy/.npz depth stack, a raw uint16 frame or a folder of raw frames. Stacks and raw
frames need intrinsics: ``--camera camera.json`` or ``--width/--height/--fx/--fy``
(``--cx/--cy`` default to the image centre). Without extrinsics the camera is assumed
level (optical axis horizontal). Writes the actor file, the fitted mesh (PLY), a
residual image (PNG) and a JSON report into ``--out``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from ..errors import TorchtrackError

log = logging.getLogger(__name__)

EXAMPLE = """example:
  torchtrack calibrate recordings/front recordings/back --out actors/alice --name alice
  torchtrack calibrate front.raw back.raw --width 640 --height 480 --fx 580 --fy 580 --out actors/bob
"""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="estimate a person's body shape from front and back depth frames",
        description="Fit one body shape (and a pose per frame) to depth frames of a person in the "
                    "calibration pose, seen from the front and from the back.",
        epilog=EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="FRAME",
                   help="FRONT [BACK ...]: sequence folders, .npy/.npz stacks, 16-bit depth PNGs, raw frames, "
                        "raw-frame folders, RealSense .db3/.bag or Azure Kinect .mkv recordings, or a live camera "
                        "(realsense:, k4a:)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--name", default="actor", help="actor name (file names too); default: actor")
    p.add_argument("--views", nargs="+", default=None,
                   help="view of each input: front, back or guess (default: front back, further ones guessed)")
    p.add_argument("--frame", type=int, default=0, help="frame index within each input (default 0)")
    p.add_argument("--camera", type=Path, default=None, help="camera.json with intrinsics (and extrinsics)")
    for key in ("width", "height"):
        p.add_argument(f"--{key}", type=int, default=None, help=f"image {key} in pixels (raw frames)")
    for key in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{key}", type=float, default=None, help=f"intrinsic {key} in pixels")
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per raw unit (default 0.001)")
    p.add_argument("--components", type=int, default=13, help="shape components to fit (default 13)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: the fit is many small operations; on a shared "
                        "2-core machine two threads made it 20x slower)")
    p.add_argument("--model", type=Path, default=None, help="body model file (default: the packaged one)")
    p.set_defaults(func=run)


def _flag_camera(args):
    from ..sensor.camera import PinholeCamera

    given = {k: getattr(args, k) for k in ("width", "height", "fx", "fy", "cx", "cy")}
    if all(v is None for v in given.values()):
        return None
    missing = [k for k in ("width", "height", "fx", "fy") if given[k] is None]
    if missing:
        raise TorchtrackError(f"incomplete intrinsics: also give --{', --'.join(missing)}")
    w, h = given["width"], given["height"]
    return PinholeCamera(fx=given["fx"], fy=given["fy"], width=w, height=h,
                         cx=(w - 1) / 2 if given["cx"] is None else given["cx"],
                         cy=(h - 1) / 2 if given["cy"] is None else given["cy"], name="command line")


def _camera(args):
    from ..sensor.depth_io import read_camera_json

    if args.camera is not None:
        return read_camera_json(args.camera)
    return _flag_camera(args)


def load_frame(path: Path, camera, index: int = 0, depth_scale: float = 0.001):
    """(depth (H, W) metres, camera) of frame ``index`` of one input (see the module doc).

    A frame that cannot be read or used (truncated, wrong bit depth or size, NaN, all zero,
    nothing within range) is an error naming the input, the frame and the problem:
    calibration needs every frame it is given."""
    from ..sensor.depth_io import FrameError, check_depth_frame

    path = Path(path)
    try:
        depth, cam = _read_frame(path, camera, index, depth_scale)
        check_depth_frame(depth, path, index)
    except FrameError as exc:
        where = "" if Path(exc.path) == path else f"{exc.path}: "
        raise TorchtrackError(f"calibration input {path}, frame {index}: {where}{exc.problem} (calibration needs "
                              "every frame it is given)") from None
    return depth, cam


def _read_frame(path: Path, camera, index: int, depth_scale: float):
    import torch

    from ..errors import DataFileError
    from ..sensor.depth_io import open_sequence, read_camera_json, read_depth_png, read_raw_depth

    from ..sensor.sources import is_source

    if is_source(str(path)):  # a RealSense / Azure Kinect recording or a live camera
        seq = open_sequence(str(path), camera, max_frames=index + 1)
        return _frame_of(seq, index, path), seq.camera if camera is None else camera
    if not path.exists():
        raise DataFileError(path, "input not found")
    if path.is_dir() and (path / "camera.json").exists():
        seq = open_sequence(path)
        return _frame_of(seq, index, path), seq.camera if camera is None else camera
    sidecar = (path.parent if path.is_file() else path) / "camera.json"
    if camera is None and sidecar.exists():
        camera = read_camera_json(sidecar)
    if camera is None:
        raise TorchtrackError(f"{path}: the frame carries no camera intrinsics; give --camera camera.json or "
                              "--width --height --fx --fy [--cx --cy]")
    if path.suffix in (".npy", ".npz"):
        return _frame_of(open_sequence(path, camera), index, path), camera
    if path.is_dir():
        return _frame_of(open_sequence(path, camera, depth_scale=depth_scale), index, path), camera
    if index != 0:
        raise TorchtrackError(f"{path}: a single frame file holds one frame, --frame {index} is out of range")
    if path.suffix.lower() == ".png":
        return torch.from_numpy(read_depth_png(path, depth_scale, shape=camera.shape)), camera
    return read_raw_depth(path, camera.width, camera.height, depth_scale), camera


def _frame_of(seq, index: int, path: Path):
    if not -len(seq) <= index < len(seq):
        raise TorchtrackError(f"{path}: frame {index} out of range ({len(seq)} frames)")
    return seq[index].depth


def _views(args, n: int) -> list:
    views = args.views or (["front", "back"] + ["guess"] * max(0, n - 2))[:n]
    if len(views) != n:
        raise TorchtrackError(f"{n} inputs but {len(views)} --views")
    bad = [v for v in views if v not in ("front", "back", "guess")]
    if bad:
        raise TorchtrackError(f"unknown view {bad[0]!r}; use front, back or guess")
    return [None if v == "guess" else v for v in views]


def run(args) -> int:
    from ..body import BodyModel
    from ..fit import FitConfig, fit_shape
    from ..fit.report import write_report

    t0 = time.perf_counter()
    camera = _camera(args)
    frames, cams = [], []
    for path in args.inputs:
        depth, cam = load_frame(Path(path), camera, args.frame, args.depth_scale)
        frames.append(depth)
        cams.append(cam)
        log.info("loaded %s: %dx%d, %d pixels with depth", path, depth.shape[1], depth.shape[0],
                 int((depth > 0).sum()))
    from ..sensor.camera_pose import cameras_with_pose

    cams, camera_pose = cameras_with_pose(frames, cams)
    if camera_pose is not None:
        log.info("camera pose from the depth: %s (%s)", camera_pose.source, camera_pose.note)
    model = BodyModel.load(args.model, num_components=args.components)
    config = FitConfig(num_components=model.num_components, threads=args.threads)
    result = fit_shape(frames, cams, _views(args, len(frames)), model=model, config=config, progress=True)
    files = write_report(args.out, result, model, args.name,
                         extra={"inputs": [str(p) for p in args.inputs], "frame": args.frame,
                                "total_time_s": time.perf_counter() - t0,
                                "camera_pose": None if camera_pose is None else camera_pose.to_dict()})
    print(f"{args.name}: residual mean {result.residual_mean_mm:.1f} mm, median {result.residual_median_mm:.1f} mm, "
          f"97% {result.residual_p97_mm:.1f} mm; {result.rounds} ICP rounds, {result.fit_time_s:.1f} s"
          f"{'' if result.converged else ' (not converged)'}")
    for f in files:
        if f is not None:
            print(f"  wrote {f}")
    return 0

"""``torchtrack export``: a tracked run's results in formats other tools open.

``torchtrack export TRACK_DIR --gltf out.glb --joints k4a coco17 smpl24`` reads
``TRACK_DIR/tracking.npz`` and ``run.json`` (written by ``torchtrack track``) and writes:

* ``--gltf OUT.glb`` (or ``.gltf``): the tracked person's own mesh, skinned to the 51-joint
  skeleton and animated by the tracked poses at the recording's timestamps
  (:mod:`torchtrack.export.gltf`); opens in Blender, three.js, Unity;
* ``--joints SET ...``: ``joints_SET.csv`` and ``joints_SET.npz`` in ``--out`` (default
  TRACK_DIR) for Azure Kinect (k4a, 32), COCO-17 and SMPL-24 (:mod:`torchtrack.export.joint_sets`).

The body is the run's actor: ``--actor`` (an .actor.npz, a benchmark actor name or "mean"), or
when not given the name recorded in run.json if it is a benchmark actor or "mean". It must be
the body the run tracked (checked against the run's actor checksum).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import DataFileError, TorchtrackError
from . import UsageError

JOINT_SET_NAMES = ("k4a", "coco17", "smpl24")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "export", help="export a tracked run: glTF of the animated mesh, standard joint sets",
        description="Export the results of `torchtrack track` (a folder with tracking.npz and run.json): the "
                    "person's own skinned mesh animated by the track as glTF/GLB, and the joints in the Azure "
                    "Kinect (k4a), COCO-17 and SMPL-24 conventions (CSV and npz).",
        epilog="example: torchtrack export out/walk --gltf walk.glb --joints k4a coco17 --actor me.actor.npz")
    p.add_argument("track_dir", help="output folder of `torchtrack track`")
    p.add_argument("--gltf", metavar="OUT.glb", help="write the animated mesh (.glb binary or .gltf)")
    p.add_argument("--joints", nargs="+", choices=JOINT_SET_NAMES, default=(), metavar="SET",
                   help="standard joint sets to write: k4a, coco17, smpl24")
    p.add_argument("--actor", help="the run's actor (.actor.npz, benchmark name or 'mean'; default: the name in "
                                   "run.json when it is a benchmark actor or 'mean')")
    p.add_argument("--out", help="folder for the joint-set files (default TRACK_DIR)")
    p.set_defaults(func=run)


def load_run(track_dir: Path) -> tuple[dict, dict]:
    """(tracking.npz arrays, run.json settings) of a track output folder, with clear errors."""
    from ..io_utils import load_npz_checked

    npz, manifest = track_dir / "tracking.npz", track_dir / "run.json"
    if not track_dir.is_dir():
        raise TorchtrackError(f"{track_dir}: not a folder (give the --out folder of `torchtrack track`)")
    if not npz.is_file():
        raise DataFileError(npz, "missing: not a `torchtrack track` output folder, or the run wrote nothing")
    res = load_npz_checked(npz, {"pose": 2, "joints": 3, "timestamps": 1, "frames": 1, "lost": 1,
                                 "T_cam_from_world_per_frame": 3}, what="tracking results")
    if res["pose"].shape[1:] != (31,) or res["joints"].shape[1:] != (51, 3):
        raise DataFileError(npz, f"pose {res['pose'].shape} / joints {res['joints'].shape}: expected (T, 31) and "
                                 "(T, 51, 3)")
    try:
        settings = json.loads(manifest.read_text())["settings"]
    except FileNotFoundError:
        raise DataFileError(manifest, "missing (needed for the run's actor)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataFileError(manifest, f"not a readable run manifest ({exc})") from None
    return dict(res), settings


def run_actor(model, settings: dict, spec: str | None, track_dir: Path):
    """The body the run tracked: ``spec`` or the benchmark/mean name in run.json, checksum-checked."""
    from ..body import Actor
    from ..track.database import rest_checksum

    name = settings.get("actor", "")
    if spec is None:
        if settings.get("tracker") == "baseline":
            spec = "mean"
        elif name == "mean" or name in model.actor_names:
            spec = name
        else:
            raise UsageError(f"{track_dir} was tracked with actor {name!r} from a file: give it with --actor")
    actor = Actor.mean(model) if settings.get("tracker") == "baseline" else Actor.from_spec(model, spec)
    want = settings.get("actor_checksum")
    if want and rest_checksum(actor.rest_vertices) != want:
        raise UsageError(f"--actor {spec}: not the body {track_dir} was tracked with (actor {name!r}); give that "
                         "actor file")
    return actor


def run(args) -> int:
    from ..body import BodyModel
    from ..export import results as ex
    from ..io_utils import save_npz_checked

    if not args.gltf and not args.joints:
        raise UsageError("nothing to export: give --gltf and/or --joints")
    if args.gltf and Path(args.gltf).suffix.lower() not in (".glb", ".gltf"):
        raise UsageError(f"--gltf {args.gltf}: the file must end in .glb or .gltf")
    track_dir = Path(args.track_dir)
    res, settings = load_run(track_dir)
    model = BodyModel.load()
    actor = run_actor(model, settings, args.actor, track_dir)
    if "joint_confidence" not in res:
        res["joint_confidence"] = np.zeros(res["joints"].shape[:2], np.float32)
    out = Path(args.out) if args.out else track_dir
    for name in args.joints:
        arrays = ex.joint_set_arrays(name, res, model, actor)
        ex.write_joint_set_csv(out / f"joints_{name}.csv", name, arrays, res)
        keep = {k: res[k] for k in ("frames", "timestamps", "lost")}
        save_npz_checked(out / f"joints_{name}.npz", {**keep, **arrays})
        print(f"joints {name} ({arrays[f'joint_names_{name}'].shape[0]} joints, {len(res['frames'])} frames) -> "
              f"{out / f'joints_{name}.csv'}")
    if args.gltf:
        path = ex.write_track_gltf(args.gltf, res, model, actor)
        n = int(np.isfinite(res["pose"]).all(1).sum())
        print(f"glTF: {actor.name}, {model.num_vertices} vertices, 51 joints, {n} frames -> {path}")
    return 0

"""Build the shipped real-motion pose set (torchtrack/assets/mocap_poses.npz) from ../shared/data.

    python scripts/build_mocap_poses.py [--subjects 1 3 6] [--fps 60] [--min-distance 0.01] [--threads 1]

1. Import every trial of the chosen CMU subjects: ``cmu-cc/NNN_*.bvh`` (the CC_Base rig of the
   IClone-CMU-Mocap conversion; its leading T-pose frames are dropped) and, for subject 131,
   ``cmu-mocap/131_*.bvh`` (the cgspeed CMU BVH), retargeted onto the mean body's 31 DoF by
   :func:`torchtrack.synth.retarget.import_bvh` at ``--fps``.
2. Keep only the pose: root_tx/ty set to 0, root_yaw wrapped to [-pi, pi); root_tz (grounded on
   the mean body) and the jump lift kept.
3. Thin in pose space: greedy in a seeded random order, a pose is kept only if no kept pose lies
   within ``--min-distance`` (RMS over the nine mean-body joints of the database's thinning
   descriptor, :func:`torchtrack.track.database.ground_and_describe`, in the root frame: heading
   removed). ``--max-poses`` caps the result.
4. Write the npz atomically (format: :mod:`torchtrack.synth.mocap_poses`) and print poses per subject,
   file size and time.

Default subjects 1, 3 and 6: subject 7 (cmu-cc) and 131 (cmu-mocap) are held out as test subjects of
the real-motion benchmark and must not be in the shipped set.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchtrack.body import BodyModel  # noqa: E402
from torchtrack.errors import TorchtrackError  # noqa: E402
from torchtrack.runtime import keep_freed_memory, torch_threads  # noqa: E402
from torchtrack.synth.mocap_poses import ASSET_NAME, MocapPoses, load_mocap_poses, save_mocap_poses  # noqa: E402
from torchtrack.synth.retarget import import_bvh  # noqa: E402
from torchtrack.track.database import ground_and_describe, thin_poses  # noqa: E402

log = logging.getLogger("build_mocap_poses")
DEFAULT_DATA = ROOT.parent / "shared" / "data"
DEFAULT_OUT = ROOT / "torchtrack" / "assets" / ASSET_NAME
HELD_OUT = (7, 131)


def trial_files(data: Path, subject: int) -> list[Path]:
    """The BVH files of one CMU subject: cmu-mocap for 131, cmu-cc otherwise."""
    files = sorted((data / "cmu-mocap").glob(f"{subject}_*.bvh")) if subject == 131 else \
        sorted((data / "cmu-cc").glob(f"{subject:03d}_*.bvh"))
    if not files:
        raise TorchtrackError(f"{data}: no BVH files of CMU subject {subject}")
    return files


def descriptions(data: Path) -> dict[str, str]:
    """Trial name ("006_01") -> CMU's motion description, from cmu-cc/trials.csv (131 by hand)."""
    out = {"131_01": "start, walk, stop", "131_02": "start, walk, stop", "131_03": "start, hop, stop"}
    path = data / "cmu-cc" / "trials.csv"
    if path.exists():
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                out[f"{int(row['Subject']):03d}_{int(row['Trial #']):02d}"] = row["Motion Description"]
    return out


def import_trials(model, files: list[Path], subjects: list[int], fps: float):
    """Poses (T, 31), lift (T,), subject (T,), trial (T,), frame (T,) of every file, and frames per trial."""
    parts, frames = [], []
    for k, (path, subject) in enumerate(tqdm(list(zip(files, subjects)), desc="import", leave=False)):
        res = import_bvh(path, model, fps=fps)
        q = res.motion.poses.clone()
        T = q.shape[0]
        log.info("%s: %d frames (%d T-pose frames dropped), map %s, units %s, direction error %.1f deg",
                 path.name, T, res.dropped_frames, res.map_name, res.units, float(res.direction_error_deg.mean()))
        parts.append((q, res.motion.lift.float(), torch.full((T,), subject), torch.full((T,), k), torch.arange(T)))
        frames.append(T)
    return [torch.cat(t) for t in zip(*parts)], np.array(frames)


def pose_only(q: torch.Tensor) -> torch.Tensor:
    """Poses (N, 31) without horizontal translation, yaw wrapped to [-pi, pi)."""
    q = q.clone()
    q[:, :2] = 0.0
    q[:, 3] = torch.remainder(q[:, 3] + math.pi, 2 * math.pi) - math.pi
    return q


def thin(model, poses: torch.Tensor, lift: torch.Tensor, min_distance: float, max_poses: int | None,
         seed: int) -> torch.Tensor:
    """Indices (M,) of the poses kept by greedy min-distance thinning in a seeded random order, ascending."""
    _, desc = ground_and_describe(model, poses, lift, "root")
    order = torch.randperm(poses.shape[0], generator=torch.Generator().manual_seed(seed))
    keep = thin_poses(desc[order], min_distance, limit=max_poses)
    return torch.sort(order[keep]).values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder (cmu-cc, cmu-mocap)")
    ap.add_argument("--subjects", type=int, nargs="+", default=[1, 3, 6])
    ap.add_argument("--fps", type=float, default=60.0, help="import rate, frames per second (cmu-cc: 60)")
    ap.add_argument("--min-distance", type=float, default=0.01,
                    help="thinning radius (RMS joint distance), metres (the database's default radius)")
    ap.add_argument("--max-poses", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--allow-held-out", action="store_true",
                    help=f"allow the held-out test subjects {HELD_OUT} (never for the shipped asset)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("torchtrack").setLevel(logging.WARNING)  # one line per trial comes from here
    held = sorted(set(args.subjects) & set(HELD_OUT))
    if held and not args.allow_held_out:
        ap.error(f"subjects {held} are held out for the real-motion benchmark; pass --allow-held-out to include them")
    keep_freed_memory()
    t0 = time.perf_counter()
    with torch_threads(args.threads), torch.no_grad():
        model = BodyModel.load()
        files = [(p, s) for s in args.subjects for p in trial_files(args.data, s)]
        (q, lift, subj, trial, frame), trial_frames = import_trials(model, [p for p, _ in files],
                                                                     [s for _, s in files], args.fps)
        t_import = time.perf_counter() - t0
        q = pose_only(q)
        keep = thin(model, q, lift, args.min_distance, args.max_poses, args.seed)
    names = tuple(p.stem for p, _ in files)
    notes = descriptions(args.data)
    out = MocapPoses(q[keep].float(), lift[keep].float(), subj[keep], trial[keep], frame[keep], names,
                     tuple(notes.get(n, "") for n in names), float(args.fps), float(args.min_distance))
    path = save_mocap_poses(args.out, out, trial_frames)
    check = load_mocap_poses(path=path)
    total = time.perf_counter() - t0
    print(f"{'subject':>8} {'trials':>6} {'frames':>7} {'kept':>6}")
    for s in args.subjects:
        n_tr = sum(1 for _, t in files if t == s)
        n_fr = int((subj == s).sum())
        print(f"{s:>8} {n_tr:>6} {n_fr:>7} {int((check.subject == s).sum()):>6}")
    print(f"{'all':>8} {len(files):>6} {q.shape[0]:>7} {check.num_poses:>6}")
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB): {check.num_poses} poses at min distance "
          f"{args.min_distance} m; import {t_import:.1f} s, total {total:.1f} s on {args.threads} thread(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

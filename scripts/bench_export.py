"""Benchmark the exports: glTF 4-weight error, per-joint confidence calibration, output smoothing.

    python scripts/bench_export.py [--fit-actors M1 F1] [--test-actors M2 F2] [--seconds 3]
                                   [--smoothing off default strong] [--fit]

On the synthetic benchmark clips (take 2 of D1-D4, Kinect v1 noise, 320x240, the quick
personalised tracker: ground-truth body, 2,000-pose database from take 1):

1. glTF: the largest vertex distance between the model's skinning and the 4-influence
   skinning written to glTF, over every ground-truth frame of the clips (mm).
2. Confidence: every clip is tracked (smoothing off); per frame and joint the confidence
   features of :mod:`torchtrack.export.joint_confidence` and the joint's 3D error against
   the ground truth (plain distance, world frame). ``--fit`` fits the logistic model on the
   fit actors and prints the coefficients to paste into ``COEFFICIENTS``; the calibration
   table is on the test actors (held out of the fit): per confidence band the joints'
   count, mean confidence and fraction within 50 mm.
3. Smoothing: the same tracked clips with each preset of :mod:`torchtrack.export.smoothing`:
   jitter (mean |p[t+1] - 2 p[t] + p[t-1]| over the 20 evaluation joints, mm per frame^2;
   the ground truth's own for reference), mean joint error (mm), and the lag behind the
   unsmoothed output (least-squares shift s(t) ~ u(t - L) of the joint trajectories, ms).
   Smoothing is applied to the tracker's output outside the tracker (its state is never
   smoothed), so it is applied here to the unsmoothed run, exactly as ``track --smooth`` does.

Writes bench/export.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack.bench_report import print_table, write_json  # noqa: E402
from torchtrack.body import Actor  # noqa: E402
from torchtrack.body import skeleton as sk  # noqa: E402
from torchtrack.evaluate import benchmark as bm  # noqa: E402
from torchtrack.export import gltf  # noqa: E402
from torchtrack.export import joint_confidence as jc  # noqa: E402
from torchtrack.export.smoothing import SMOOTHING_PRESETS, rest_lag_s, smooth_sequence  # noqa: E402
from torchtrack.track.builders import tracker_builder  # noqa: E402
from torchtrack.track.tracker import TrackerConfig  # noqa: E402

BANDS = ((0.0, 0.2), (0.2, 0.5), (0.5, 0.8), (0.8, 0.9), (0.9, 1.01))
EVAL = list(sk.EVAL_JOINT_INDICES)


def _clips(actors, seconds):
    cfg = bm.BenchmarkConfig.quick(actors=tuple(actors), seconds=seconds)
    model, cam = bm._model(), cfg.camera()
    from torchtrack.sensor.scene import default_room, render_planes

    background = render_planes(cam, default_room(cfg.wall_y))[0]
    for a in actors:
        actor = Actor.benchmark(model, a)
        for d in cfg.difficulties:
            clip = bm.get_clip(model, actor, d, cfg, Path(bm.DEFAULT_CACHE), progress=False)
            gt = bm.ground_truth(model, actor, clip.poses, clip.labels)
            info = bm.ClipInfo(a, d, bm.EVAL_TAKE, actor, cam, cfg.fps, clip.poses.shape[0], gt, background,
                               model, cfg)
            yield info, clip


def track_clip(info, clip, features: bool = True) -> dict:
    """Track one clip: poses (T, 31), joints (T, J, 3), errors (T, J) m, sources (T,), confidence
    features (T, J, D) or None."""
    tracker = tracker_builder("personalised", quick=True, config=TrackerConfig())(info)
    tracker.reset(info.actor, info.config.tracker_camera())
    model, cam = info.model, info.camera
    joints, feats, lost, sources, poses = [], [], [], [], []
    t0 = time.perf_counter()
    for t in range(info.num_frames):
        depth = torch.from_numpy(clip.depth_mm[t].astype(np.float32)) / 1000.0
        r = tracker.step(depth)
        joints.append(r.joints.double().numpy())
        poses.append(r.pose.double())
        lost.append(r.lost)
        sources.append(r.source)
        if features:
            cats = jc.vertex_categories(depth, cam, r.vertices, faces=model.faces)
            fr = jc.region_fractions(cats, jc.region_weights(model))
            feats.append(jc.feature_matrix(fr, torch.tensor([r.confidence]))[0].numpy())
    wall = time.perf_counter() - t0
    J = np.stack(joints)
    err = np.linalg.norm(J - info.ground_truth.joints.double().numpy(), axis=-1)
    return {"joints": J, "err": err, "feats": np.stack(feats) if features else None, "lost": np.array(lost),
            "fps": info.num_frames / wall, "poses": torch.stack(poses), "sources": sources}


def smoothed(info, r: dict, name: str) -> dict:
    """The tracked clip ``r`` with output smoothing ``name`` applied as ``track --smooth`` does."""
    if name == "off":
        return r
    times = np.arange(info.num_frames) / info.fps
    _, J = smooth_sequence(info.model, info.actor.rest_vertices, r["poses"], r["sources"], times,
                           SMOOTHING_PRESETS[name], torch.from_numpy(r["joints"]))
    J = J.double().numpy()
    err = np.linalg.norm(J - info.ground_truth.joints.double().numpy(), axis=-1)
    return {**r, "joints": J, "err": err}


def calibration_table(conf: np.ndarray, ok: np.ndarray) -> list[dict]:
    rows = []
    for lo, hi in BANDS:
        m = (conf >= lo) & (conf < hi)
        rows.append({"band": f"[{lo:.1f}, {min(hi, 1.0):.1f}]", "joints": int(m.sum()),
                     "mean_confidence": float(conf[m].mean()) if m.any() else float("nan"),
                     "within_50mm_frac": float(ok[m].mean()) if m.any() else float("nan")})
    m = conf >= 0.8
    rows.append({"band": ">= 0.8", "joints": int(m.sum()), "mean_confidence": float(conf[m].mean()) if m.any()
                 else float("nan"), "within_50mm_frac": float(ok[m].mean()) if m.any() else float("nan")})
    return rows


def jitter_mm(J: np.ndarray) -> float:
    """Mean |second difference| (mm per frame^2) of joint trajectories (T, K, 3)."""
    return float(1e3 * np.linalg.norm(J[2:] - 2 * J[1:-1] + J[:-2], axis=-1).mean())


def lag_frames(smoothed: np.ndarray, raw: np.ndarray) -> float:
    """Least-squares L with smoothed(t) ~ raw(t - L) ~ raw(t) - L raw'(t) (frames)."""
    d = (raw[2:] - raw[:-2]) / 2.0
    r = (smoothed - raw)[1:-1]
    return float(-(r * d).sum() / max((d * d).sum(), 1e-12))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fit-actors", nargs="+", default=["M1", "F1"])
    p.add_argument("--test-actors", nargs="+", default=["M2", "F2"])
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--smoothing", nargs="+", default=list(SMOOTHING_PRESETS))
    p.add_argument("--fit", action="store_true", help="fit the confidence model on the fit actors")
    p.add_argument("--gltf-only", action="store_true", help="only part 1 (the 4-weight error), no tracking")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    results: dict = {"fit_actors": args.fit_actors, "test_actors": args.test_actors, "seconds": args.seconds}
    data: dict = {}
    weight_err = []
    for info, clip in _clips(args.fit_actors + args.test_actors, args.seconds):
        weight_err.append(gltf.four_weight_error(info.model, info.actor.rest_vertices, clip.poses).max())
        if args.gltf_only:
            continue
        raw = track_clip(info, clip)
        for name in args.smoothing:
            r = smoothed(info, raw, name)
            data[(info.actor_name, info.difficulty, name)] = (r, info.ground_truth.joints.double().numpy())
            print(f"{info.actor_name} {info.difficulty} {name}: {r['fps']:.1f} fps, eval-joint error "
                  f"{1e3 * r['err'][:, EVAL].mean():.1f} mm", flush=True)
    results["gltf_four_weight_error_max_mm"] = float(1e3 * max(weight_err))
    print(f"glTF 4-weight skinning error: max {1e3 * max(weight_err):.3f} mm over all ground-truth frames; "
          f"per clip {', '.join(f'{1e3 * e:.2f}' for e in weight_err)}")
    if args.gltf_only:
        print(f"wrote {write_json('export_gltf', results, args.out)}")
        return 0

    def stack(actors):
        keys = [k for k in data if k[0] in actors and k[2] == "off"]
        X = np.concatenate([data[k][0]["feats"].reshape(-1, data[k][0]["feats"].shape[-1]) for k in keys])
        err = np.concatenate([data[k][0]["err"].reshape(-1) for k in keys])
        lost = np.concatenate([np.repeat(data[k][0]["lost"], sk.NUM_JOINTS) for k in keys])
        return X, err, lost

    if "off" in args.smoothing:
        coef = jc.COEFFICIENTS
        if args.fit:
            X, err, lost = stack(args.fit_actors)
            coef = jc.fit_logistic(X[~lost], (err[~lost] < jc.ACCURACY_RADIUS_M).astype(float))
            print("COEFFICIENTS = np.array([" + ", ".join(f"{c:.4f}" for c in coef) + "])")
            results["coefficients"] = coef.tolist()
        X, err, lost = stack(args.test_actors)
        conf = np.where(lost, 0.0, 1.0 / (1.0 + np.exp(-(X @ coef))))
        table = calibration_table(conf, err < jc.ACCURACY_RADIUS_M)
        results["calibration_test_actors"] = table
        print(f"\nconfidence calibration on {', '.join(args.test_actors)} (all 51 joints, every frame):")
        print_table(table, ["band", "joints", "mean_confidence", "within_50mm_frac"])
    rows = []
    for name in args.smoothing:
        keys = [k for k in data if k[2] == name]
        jit = np.mean([jitter_mm(data[k][0]["joints"][:, EVAL]) for k in keys])
        gt_jit = np.mean([jitter_mm(data[k][1][:, EVAL]) for k in keys])
        errm = np.mean([data[k][0]["err"][:, EVAL].mean() for k in keys]) * 1e3
        row = {"smoothing": name, "jitter_mm_per_frame2": float(jit), "gt_jitter_mm_per_frame2": float(gt_jit),
               "joint_error_mm": float(errm), "rest_lag_ms": 1e3 * rest_lag_s(SMOOTHING_PRESETS[name])}
        if "off" in args.smoothing:
            lags = [lag_frames(data[k][0]["joints"][:, EVAL], data[(k[0], k[1], "off")][0]["joints"][:, EVAL])
                    for k in keys]
            row["measured_lag_ms"] = float(1e3 * np.mean(lags) / 30.0)
        rows.append(row)
    results["smoothing"] = rows
    results["smoothing_presets"] = {k: dataclasses.asdict(v) for k, v in SMOOTHING_PRESETS.items()}
    print(f"\nsmoothing on {', '.join(args.fit_actors + args.test_actors)} D1-D4 (20 evaluation joints):")
    print_table(rows, ["smoothing", "jitter_mm_per_frame2", "gt_jitter_mm_per_frame2", "joint_error_mm",
                       "rest_lag_ms", "measured_lag_ms"])
    print(f"wrote {write_json('export', results, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

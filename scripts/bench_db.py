"""Benchmark the per-actor pose database: build time, lookup latency, retrieval quality.

    python scripts/bench_db.py [--size 50000] [--actors M1 F1] [--threads 1] [--frames 600]

1. Build: a full rebuild of ``--size`` poses for one actor (motion library take 1,
   mirror images, sampler, thinning, features, index), wall time; then the features
   of the same pose set for the other actors and for the mean body.
2. Lookup latency: one query (one label variant, and four side-swap variants) for
   k in 8..32, flat and HNSW indices (HNSW recall against flat).
3. Retrieval: held-out take-2 frames of the motion library, posed with each actor's
   own mesh, rendered with the Kinect v1 camera (640x480) and Kinect noise; geodesic
   extrema -> labels -> lookup; mean error over the 20 evaluation joints of the best
   of the k retrieved poses, as a curve over k, for the personalised database and the
   mean-body database (poses shown on the mean body, as the Baak-style baseline
   outputs them, and re-grounded onto the actor's skeleton to isolate the lookup).
   Labels: geodesic heuristic + side swaps (what the tracker can do without a
   previous frame) and an oracle assignment to the true feature points; "+rerank" is
   the same heuristic labels looked up with ``query_cloud`` (effector and descriptor
   candidates re-ranked against the frame's point cloud).

Writes bench/db.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack import bench_report  # noqa: E402
from torchtrack.body import Actor, BodyModel, skeleton as sk  # noqa: E402
from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at  # noqa: E402
from torchtrack.sensor.noise import KinectV1Noise  # noqa: E402
from torchtrack.sensor.render import render_depth  # noqa: E402
from torchtrack.synth.motions import motion_library  # noqa: E402
from torchtrack.track import depth_descriptor as dd  # noqa: E402
from torchtrack.track import features as ft  # noqa: E402
from torchtrack.track import index as tindex  # noqa: E402
from torchtrack.track.database import PoseDatabase, PoseSet, ground_height  # noqa: E402
from torchtrack.track.geodesic import geodesic_extrema, label_by_reference, label_extrema  # noqa: E402

KS = (1, 2, 4, 8, 16, 32)


def build_timing(model, actors, size, seed, library_seconds):
    """Full rebuild for the first actor, then features of the same pose set for the rest and the mean."""
    t0, c0 = time.perf_counter(), time.process_time()
    db0 = PoseDatabase.build(model, actors[0], size=size, seed=seed, library_seconds=library_seconds,
                             progress=False)
    full_s, full_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    dbs = {actors[0].name: db0}
    ps = PoseSet(db0.poses, db0.lift, db0.source)
    per_actor = {}
    for a in actors[1:] + [Actor.mean(model)]:
        t0 = time.perf_counter()
        dbs[a.name] = PoseDatabase.from_poses(model, a, ps, index=db0.index_kind, progress=False)
        per_actor[a.name] = time.perf_counter() - t0
    return dbs, {"full_rebuild_s": full_s, "full_rebuild_cpu_s": full_cpu_s, "pose_set_s": db0.config["pose_set_s"],
                 "features_s": db0.config["features_s"], "features_only_s": per_actor,
                 "posing_s": db0.config.get("posing_s"), "descriptors_s": db0.config.get("descriptors_s"),
                 "feature_index_s": db0.config.get("feature_index_s"),
                 "descriptor_index_s": db0.config.get("descriptor_index_s"),
                 "sources": db0.config["sources"]}


def lookup_latency(db, repeats=200):
    """Single-query latency for k in 8..32: flat vs HNSW index, raw search and query_points with
    the four side-swap variants (what the tracker calls per frame); HNSW recall against flat."""
    rows = []
    q1 = db.features[123:124].clone() + 0.01
    pts = torch.randn(1, 5, 3, generator=torch.Generator().manual_seed(2)) * 0.3 + torch.tensor([0.0, 0.0, 1.0])
    perms = ft.side_swap_permutations()
    # a body-sized cloud for the rerank path: a 0.5 x 1.7 m sheet of 9,000 points 2.6 m ahead
    g = torch.Generator().manual_seed(3)
    cloud = torch.rand(9000, 3, generator=g) * torch.tensor([0.5, 0.05, 1.7]) + torch.tensor([-0.25, 0.0, 0.1])
    desc = dd.cloud_descriptors([cloud], ft.features_from_points(pts).origin, 0.0)
    cloud_ms = bench_report.time_ms(lambda: dd.cloud_descriptor(cloud, pts[0].mean(0), 0.0), repeats=repeats)
    flat = tindex.FeatureIndex.build(db.features, "flat")
    t0 = time.perf_counter()
    hnsw = tindex.FeatureIndex.build(db.features, "hnsw")
    hnsw_build_s = time.perf_counter() - t0
    db_flat, db_hnsw = replace(db, index_kind="flat", index=flat), replace(db, index_kind="hnsw", index=hnsw)
    test_q = db.features[torch.randperm(db.size, generator=torch.Generator().manual_seed(1))[:500]] + 0.02
    for k in (8, 16, 32):
        row = {"k": k,
               "flat_query_ms": bench_report.time_ms(lambda k=k: flat.search(q1, k), repeats=repeats),
               "hnsw_query_ms": bench_report.time_ms(lambda k=k: hnsw.search(q1, k), repeats=repeats),
               "flat_4variants_ms": bench_report.time_ms(lambda k=k: db_flat.query_points(pts, 0.0, k, perms),
                                                         repeats=repeats // 2),
               "hnsw_4variants_ms": bench_report.time_ms(lambda k=k: db_hnsw.query_points(pts, 0.0, k, perms),
                                                         repeats=repeats // 2),
               "hnsw_rerank_ms": bench_report.time_ms(lambda k=k: db.query_cloud(pts, [cloud], 0.0, k, perms,
                                                                                 cloud_desc=desc),
                                                      repeats=repeats // 2)}
        exact, approx = flat.search(test_q, k).indices, hnsw.search(test_q, k).indices
        row["hnsw_recall"] = float(np.mean([len(set(a.tolist()) & set(b.tolist())) / k
                                            for a, b in zip(exact, approx)]))
        row["cloud_descriptor_ms"] = cloud_ms
        rows.append(row)
    return rows, hnsw_build_s


def render_frames(model, actor, poses, camera, noise, seed, chunk=16):
    """Noisy depth (T, H, W) of the actor's mesh under poses (T, 31), and the true feature points (T, 5, 3)."""
    ids = ft.feature_vertex_ids(model)
    rest = actor.rest_vertices[None]
    depth, truth = [], []
    g = torch.Generator().manual_seed(seed)
    for i in range(0, poses.shape[0], chunk):
        q = poses[i:i + chunk]
        out = model.pose_rest(rest, q, normals=False)
        d = render_depth(out.vertices, model.faces, camera, visibility=False).depth
        depth.append(noise.apply(d, camera, generator=g))
        truth.append(out.vertices[:, ids])
    return torch.cat(depth), torch.cat(truth)


def frame_clouds(depth, camera):
    """World point clouds (list of (N_t, 3)) of the valid pixels of depth frames (T, H, W)."""
    pts = camera.backproject_world(depth)
    return [pts[t][depth[t] > 0] for t in range(depth.shape[0])]


def extrema_points(depth, camera, truth, yaw):
    """Per frame: heuristic-labelled points (T, 5, 3), oracle-labelled points (T, 5, 3), ok (T,) bool, ms."""
    T = depth.shape[0]
    heur, oracle, ok, times = torch.zeros(T, 5, 3), torch.zeros(T, 5, 3), torch.zeros(T, dtype=torch.bool), []
    pts_all = camera.backproject_world(depth)
    for t in range(T):
        t0 = time.perf_counter()
        try:
            e = geodesic_extrema(depth[t] > 0, pts_all[t])
        except Exception:  # noqa: BLE001 - a frame without a body counts as a miss
            continue
        lab = label_extrema(e, yaw)
        times.append((time.perf_counter() - t0) * 1e3)
        heur[t], ok[t] = lab.points, True
        oracle[t] = label_by_reference(e.points, truth[t]).points
    return heur, oracle, ok, float(np.median(times)) if times else float("nan")


def eval_joints(model, rest_vertices, poses):
    """Evaluation joints (..., 20, 3) of poses (..., 31) on a body."""
    lead = poses.shape[:-1]
    j = ft.actor_kinematics(model, model.rest_joints(rest_vertices[None]), poses.reshape(-1, 31)).positions
    return j[:, list(sk.EVAL_JOINT_INDICES)].reshape(*lead, 20, 3)


def regrounded_on(model, db, actor, lookup_idx, placed):
    """Placed mean-database poses (T, k, 31) moved onto the actor's skeleton: same pelvis
    xy in the world, root_tz re-grounded for the actor (plus the pose's lift)."""
    actor_root = model.rest_joints(actor.rest_vertices[None])[0, 0]
    q = placed.clone()
    q[..., :2] += (db.rest_root - actor_root)[:2]
    flat = q.reshape(-1, 31)
    flat[:, 2] = ground_height(model, actor.rest_vertices, flat) + db.lift[lookup_idx.reshape(-1).clamp(min=0)]
    return flat.reshape(q.shape)


def best_of_k(err):
    """err (T, K) -> {k: mean over frames of the best of the first k}."""
    return {k: float(err[:, :k].min(1).values.mean()) * 1e3 for k in KS if k <= err.shape[1]}


def geodesic_timing(model, actor, repeats=20):
    """Median time of geodesic_extrema (five extrema) on a rendered 640x480 calibration-pose frame."""
    from torchtrack.body import poses as named

    cam = camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))
    out = model.pose_rest(actor.rest_vertices[None], named.calibration_pose(), normals=False)
    depth = render_depth(out.vertices, model.faces, cam, visibility=False).depth[0]
    pts = cam.backproject_world(depth)
    rows = []
    for budget in (1200, 3000, 6000, 12000):
        e = geodesic_extrema(depth > 0, pts, max_pixels=budget)
        ms = bench_report.time_ms(lambda b=budget: geodesic_extrema(depth > 0, pts, max_pixels=b), repeats=repeats)
        rows.append({"max_pixels": budget, "nodes": e.num_nodes, "stride": e.stride, "geodesic_ms": ms})
    return rows


class Queries(NamedTuple):
    """Held-out frames of one actor: labelled extrema (T, 5, 3) heuristic and oracle, true feature
    points (T, 5, 3), frames with extrema ok (T,), true evaluation joints (T, 20, 3), diagnostics."""

    heur: torch.Tensor
    oracle: torch.Tensor
    truth: torch.Tensor
    ok: torch.Tensor
    gt: torch.Tensor
    yaw: float
    diag: dict
    clouds: list


def prepare_queries(model, actor, frames, seed) -> Queries:
    """Take-2 frames of the motion library, rendered for the actor with Kinect noise, and their extrema."""
    cam = camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))
    yaw = ft.camera_yaw(cam)
    lib = motion_library(2, seconds_per_class=20.0, seed=seed, model=model)
    q = torch.cat([m.poses for m in lib.values()])
    lift = torch.cat([m.lift for m in lib.values()])
    step = max(1, q.shape[0] // frames)
    q, lift = q[::step][:frames].clone(), lift[::step][:frames]
    q[:, 2] = ground_height(model, actor.rest_vertices, q) + lift
    t0 = time.perf_counter()
    depth, truth = render_frames(model, actor, q, cam, KinectV1Noise(), seed)
    render_s = time.perf_counter() - t0
    heur, oracle, ok, geo_ms = extrema_points(depth, cam, truth, yaw)
    gt = eval_joints(model, actor.rest_vertices, q)
    err_h = (heur[ok] - truth[ok]).norm(dim=-1)
    err_o = (oracle[ok] - truth[ok]).norm(dim=-1)
    diag = {"frames": int(q.shape[0]), "frames_with_extrema": int(ok.sum()), "render_s": render_s,
            "geodesic_median_ms": geo_ms,
            "extrema_to_feature_points_median_mm": (err_o.median(0).values * 1e3).tolist(),
            "heuristic_labels_agree_with_oracle": float((err_h - err_o).abs().max(1).values.lt(1e-6).float().mean())}
    return Queries(heur, oracle, truth, ok, gt, yaw, diag, frame_clouds(depth, cam))


LABEL_MODES = ("heuristic+swaps+rerank", "heuristic+swaps", "heuristic", "oracle", "true_points")


def _lookup(db, pts, qs, perm, rerank, k):
    if not rerank:
        return db.query_points(pts, qs.yaw, k, perm)
    clouds = [c for c, ok in zip(qs.clouds, qs.ok.tolist()) if ok]
    return db.query_cloud(pts, clouds, qs.yaw, k, perm)


def evaluate(model, actor, db_own, db_mean, qs: Queries, modes=LABEL_MODES) -> dict:
    """Best-of-k joint error curves (mm) per label mode, for the actor's database and the mean one."""
    mean_actor = Actor.mean(model)
    perms = ft.side_swap_permutations()
    sources = {"heuristic+swaps+rerank": (qs.heur, perms), "heuristic+swaps": (qs.heur, perms),
               "heuristic": (qs.heur, None), "oracle": (qs.oracle, None), "true_points": (qs.truth, None)}
    gt = qs.gt[qs.ok][:, None]
    res = {}
    for mode in modes:
        pts, perm = sources[mode]
        pts = pts[qs.ok].contiguous()
        rerank = mode.endswith("+rerank")
        look = _lookup(db_own, pts, qs, perm, rerank, max(KS))
        err = (eval_joints(model, actor.rest_vertices, look.poses) - gt).norm(dim=-1).mean(-1)
        res[f"{mode}/personalised"] = best_of_k(err)
        if db_mean is None:
            continue
        look = _lookup(db_mean, pts, qs, perm, rerank, max(KS))
        err = (eval_joints(model, mean_actor.rest_vertices, look.poses) - gt).norm(dim=-1).mean(-1)
        res[f"{mode}/mean_db_mean_body"] = best_of_k(err)
        q_act = regrounded_on(model, db_mean, actor, look.indices, look.poses)
        err = (eval_joints(model, actor.rest_vertices, q_act) - gt).norm(dim=-1).mean(-1)
        res[f"{mode}/mean_db_actor_skeleton"] = best_of_k(err)
    return res


def retrieval(model, actors, dbs, frames, seed):
    results, diag = {}, {}
    for a in actors:
        qs = prepare_queries(model, a, frames, seed)
        results[a.name] = evaluate(model, a, dbs[a.name], dbs["mean"], qs)
        diag[a.name] = qs.diag
    return results, diag


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=50_000)
    ap.add_argument("--actors", nargs="+", default=["M1", "F1"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frames", type=int, default=600, help="take-2 frames evaluated per actor")
    ap.add_argument("--library-seconds", type=float, default=180.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    tindex.set_threads(args.threads)
    load0 = os.getloadavg()
    model = BodyModel.load()
    actors = [Actor.benchmark(model, n) for n in args.actors]
    dbs, build = build_timing(model, actors, args.size, args.seed, args.library_seconds)
    print(f"full rebuild of {args.size} poses for {actors[0].name}: {build['full_rebuild_s']:.1f} s "
          f"({build['full_rebuild_cpu_s']:.1f} s CPU; pose set {build['pose_set_s']:.1f} s, features, descriptors "
          f"and indices {build['features_s']:.1f} s); sources {build['sources']}; load average {load0}")
    print(f"  of which posing (FK + LBS + features) {build['posing_s']} s, descriptors {build['descriptors_s']} s, "
          f"feature index {build['feature_index_s']} s, descriptor PCA + index {build['descriptor_index_s']} s")
    print("features only:", {k: round(v, 2) for k, v in build["features_only_s"].items()})
    lat, hnsw_build_s = lookup_latency(dbs[actors[0].name])
    bench_report.print_table(lat, ["k", "flat_query_ms", "hnsw_query_ms", "hnsw_recall", "flat_4variants_ms",
                                   "hnsw_4variants_ms", "hnsw_rerank_ms", "cloud_descriptor_ms"])
    print(f"hnsw build: {hnsw_build_s:.2f} s")
    geo = geodesic_timing(model, actors[0])
    bench_report.print_table(geo, ["max_pixels", "nodes", "stride", "geodesic_ms"])
    ret, diag = retrieval(model, actors, dbs, args.frames, args.seed)
    rows = []
    for a, res in ret.items():
        for key, curve in res.items():
            rows.append({"actor": a, "labels/database": key, **{f"k={k}": v for k, v in curve.items()}})
    print("mean joint error (mm) of the best of k retrieved poses, take-2 frames with Kinect noise:")
    bench_report.print_table(rows, ["actor", "labels/database"] + [f"k={k}" for k in KS])
    for a, d in diag.items():
        print(a, d)
    results = {"size": args.size, "threads": args.threads, "load_avg_start": load0, "load_avg_end": os.getloadavg(),
               "build": build, "hnsw_build_s": hnsw_build_s, "lookup": lat, "geodesic": geo, "retrieval_joint_error_mm": ret,
               "retrieval_diagnostics": diag, "library_seconds": args.library_seconds}
    path = bench_report.write_json("db", results, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

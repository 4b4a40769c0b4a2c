"""Pose database: determinism, retrieval, faiss vs brute force, files and their refusals, thinning."""

import argparse
import types

import numpy as np
import pytest
import torch

from torchtrack.body import Actor, skeleton as sk
from torchtrack.errors import DataFileError
from torchtrack.io_utils import load_npz_checked, save_npz_checked
from torchtrack.sensor.render import render_depth
from torchtrack.track import PoseDatabase, PoseSet, features as ft
from torchtrack.track.database import _merge_variants, candidate_poses, ground_and_describe, ground_height, thin_poses
from torchtrack.track.geodesic import geodesic_extrema, label_extrema
from torchtrack.track.index import brute_force_knn

pytestmark = pytest.mark.usefixtures("one_thread")


def _eval_joints(model, actor, poses):
    k = ft.actor_kinematics(model, model.rest_joints(actor.rest_vertices[None]), poses)
    return k.positions[:, list(sk.EVAL_JOINT_INDICES)]


def test_build_is_deterministic_for_a_seed(body_model, m1):
    kw = dict(size=300, library_seconds=5.0, progress=False)
    a = PoseDatabase.build(body_model, m1, seed=3, **kw)
    b = PoseDatabase.build(body_model, m1, seed=3, **kw)
    assert a.size == 300
    assert torch.equal(a.poses, b.poses) and torch.equal(a.features, b.features)
    c3 = candidate_poses(body_model, 300, seed=3, progress=False)
    c4 = candidate_poses(body_model, 300, seed=4, progress=False)
    assert not torch.equal(c3.poses, c4.poses)


def test_database_poses_are_grounded_for_the_actor(body_model, small_db, m1):
    from torchtrack.synth.motions import ground_height as synth_ground_height

    rows = torch.arange(0, small_db.size, 97)
    q = small_db.poses[rows]
    # independent implementation (full skinning) from the synth package
    expect = synth_ground_height(body_model, m1.rest_vertices, q) + small_db.lift[rows]
    torch.testing.assert_close(q[:, 2], expect, atol=1e-5, rtol=0)
    torch.testing.assert_close(ground_height(body_model, m1.rest_vertices, q), expect - small_db.lift[rows],
                               atol=1e-5, rtol=0)


def test_true_feature_points_retrieve_their_pose(body_model, small_db, m1, gen):
    rows = torch.randperm(small_db.size, generator=gen)[:32]
    pts = ft.effector_points(body_model, m1.rest_vertices[None], small_db.poses[rows], small_db.vertex_ids)
    look = small_db.query_points(pts, 0.0, 4)
    assert float(look.distances[:, 0].max()) < 1e-3
    hit = look.indices[:, 0] == rows
    # a miss may only be an exact twin (a pose with the same features)
    twin = (small_db.features[look.indices[:, 0]] - small_db.features[rows]).norm(dim=1) < 1e-3
    assert bool((hit | twin).all())
    torch.testing.assert_close(look.poses[:, 0][hit], small_db.poses[rows][hit], atol=1e-4, rtol=0)


def test_faiss_lookup_equals_brute_force(small_db, gen):
    q = small_db.features[torch.randperm(small_db.size, generator=gen)[:50]] + 0.03 * torch.randn(50, 15, generator=gen)
    got = small_db.query(q, 16)
    ref = brute_force_knn(small_db.features, q, 16)
    assert torch.equal(got.indices, ref.indices)
    torch.testing.assert_close(got.distances.double(), ref.sq_distances.sqrt(), atol=1e-4, rtol=0)
    torch.testing.assert_close(got.poses, small_db.poses[ref.indices])


def _render_queries(model, db, actor, camera, rows):
    out = model.pose_rest(actor.rest_vertices[None], db.poses[rows], normals=False)
    depth = render_depth(out.vertices, model.faces, camera, visibility=False).depth
    pts = camera.backproject_world(depth)
    yaw = ft.camera_yaw(camera)
    labelled = torch.stack([label_extrema(geodesic_extrema(depth[i] > 0, pts[i]), yaw).points
                            for i in range(len(rows))])
    return labelled, [pts[i][depth[i] > 0] for i in range(len(rows))], yaw


def test_rendered_noise_free_frames_retrieve_their_pose(body_model, small_db, m1, camera, gen):
    rows = torch.randperm(small_db.size, generator=gen)[:96]
    labelled, clouds, yaw = _render_queries(body_model, small_db, m1, camera, rows)
    perms = ft.side_swap_permutations()
    before = small_db.query_points(labelled, yaw, 16, perms)
    look = small_db.query_cloud(labelled, clouds, yaw, 16, perms)
    hit = look.indices[:, 0] == rows
    first = float(hit.float().mean())
    # measured on 96 frames: effector features alone 38.5 % first; with the depth-descriptor
    # re-ranking 91.7 % first, 100 % in the top 16 (on the first 48 of them 89.6 %; the misses are
    # near-twin (mirrored) poses, 4-19 mm pelvis-aligned joint error). The first-hit rate is a
    # binomial proportion: at p = 0.90 over n = 96 frames its standard error is
    # sqrt(p (1 - p) / n) = 0.031, so the bound 0.81 is 3 standard errors below (before, 0.85 over 48
    # frames was 1 standard error below: the worst of 31 seeds scored 0.854)
    assert first >= 0.81
    assert float((look.indices == rows[:, None]).any(1).float().mean()) >= 0.95
    assert first > float((before.indices[:, 0] == rows).float().mean()) + 0.3
    assert bool((look.distances[:, 1:] >= look.distances[:, :-1]).all())
    j_hit, j_true = _eval_joints(body_model, m1, look.poses[:, 0]), _eval_joints(body_model, m1, small_db.poses[rows])
    aligned = ((j_hit - j_hit[:, :1]) - (j_true - j_true[:, :1])).norm(dim=-1).mean(1)
    assert float(aligned.median()) < 0.001
    assert float(aligned.max()) < 0.03
    placed = (j_hit - j_true).norm(dim=-1).mean(1)   # placement by the extrema centroid adds a few cm
    assert float(placed.median()) < 0.08


def test_database_and_cloud_descriptors_agree(body_model, small_db, m1, camera, gen):
    from torchtrack.track import depth_descriptor as dd

    rows = torch.randperm(small_db.size, generator=gen)[:8]
    _, clouds, yaw = _render_queries(body_model, small_db, m1, camera, rows)
    # the database's descriptors were computed in each pose's own frame (origin, yaw 0); the
    # benchmark camera looks along +Y, so its heading is that frame's
    assert abs(yaw) < 1e-6
    cloud = dd.cloud_descriptors(clouds, small_db.origins[rows], yaw)
    db_side = dd.dequantise(small_db.descriptors[rows])
    both = (cloud != dd.DEFAULT_GRID.empty) & (db_side != dd.DEFAULT_GRID.empty)
    only_one = (cloud != dd.DEFAULT_GRID.empty) ^ (db_side != dd.DEFAULT_GRID.empty)
    # measured (48 random poses): 9.8 mm mean difference over about 87 filled cells, about 5 cells
    # filled on one side only
    assert float((cloud - db_side).abs()[both].mean()) < 0.015
    assert float(only_one.float().sum(1).mean()) < 0.1 * float(both.float().sum(1).mean())


def test_built_features_and_descriptors_equal_their_slow_twins(body_model, small_db, m1, gen):
    """The build poses feature and descriptor vertices in one LBS pass of 256 poses, grounding by
    adding root_tz afterwards; the slow twins pose each set alone with the grounded poses."""
    from torchtrack.track import depth_descriptor as dd

    rows = torch.randperm(small_db.size, generator=gen)[:300]
    q = small_db.poses[rows]
    pts = ft.effector_points(body_model, m1.rest_vertices[None], q, small_db.vertex_ids)
    fs = ft.features_from_points(pts, torch.zeros(rows.numel()), small_db.weights)
    torch.testing.assert_close(small_db.features[rows], fs.features, atol=2e-6, rtol=0)
    torch.testing.assert_close(small_db.origins[rows], fs.origin, atol=2e-6, rtol=0)
    slow = dd.quantise(dd.pose_descriptors(body_model, m1.rest_vertices[None], q, fs.origin, fs.yaw,
                                           small_db.desc_vertex_ids, chunk=2048))
    diff = (small_db.descriptors[rows].int() - slow.int()).abs()
    # rounding (1e-7 m) may move a vertex across a cell border or a code across a 5 mm step:
    # measured 40 of 4.4 million codes over 10,000 poses
    assert int((diff > 0).sum()) <= 0.001 * diff.numel()


def test_save_load_roundtrip_and_refusals(body_model, small_db, m1, tmp_path):
    path = small_db.save(tmp_path / "m1.posedb.npz")
    db = PoseDatabase.load(path, body_model, m1)
    assert torch.equal(db.features, small_db.features) and torch.equal(db.poses, small_db.poses)
    q = small_db.features[:5] + 0.01
    assert torch.equal(db.query(q, 8).indices, small_db.query(q, 8).indices)
    with pytest.raises(DataFileError, match="built for actor 'M1'.*not for actor 'F1'"):
        PoseDatabase.load(path, body_model, Actor.benchmark(body_model, "F1"))
    impostor = Actor("M1", m1.rest_vertices * 1.01, None, "fit", body_model.model_checksum)
    with pytest.raises(DataFileError, match="rest-mesh checksum"):
        PoseDatabase.load(path, body_model, impostor)
    other_model = types.SimpleNamespace(model_checksum="0" * 64)
    with pytest.raises(DataFileError, match="another body model"):
        PoseDatabase.load(path, other_model, m1)
    arrays = load_npz_checked(path)
    arrays.pop("checksum_sha256")
    arrays["feature_version"] = np.array(int(arrays["feature_version"]) + 1)
    save_npz_checked(tmp_path / "old.posedb.npz", arrays)
    with pytest.raises(DataFileError, match="feature version"):
        PoseDatabase.load(tmp_path / "old.posedb.npz", body_model, m1)
    assert torch.equal(db.descriptors, small_db.descriptors) and torch.equal(db.desc_basis, small_db.desc_basis)
    arrays = load_npz_checked(path)
    arrays.pop("checksum_sha256")
    for key in ("descriptor_version", "descriptors"):   # a file from before the depth descriptors
        arrays.pop(key)
    save_npz_checked(tmp_path / "nodesc.posedb.npz", arrays)
    with pytest.raises(DataFileError, match="depth-descriptor version 0"):
        PoseDatabase.load(tmp_path / "nodesc.posedb.npz", body_model, m1)


def test_hnsw_database_round_trips(body_model, small_db, m1, tmp_path):
    from dataclasses import replace

    from torchtrack.track.index import FeatureIndex

    db = replace(small_db, index_kind="hnsw", index=FeatureIndex.build(small_db.features, "hnsw"))
    assert PoseDatabase.from_poses(body_model, m1, PoseSet(small_db.poses[:50], small_db.lift[:50],
                                                           small_db.source[:50]), progress=False).index.kind == "hnsw"
    q = small_db.features[:20] + 0.01
    loaded = PoseDatabase.load(db.save(tmp_path / "h.posedb.npz"), body_model, m1)
    assert loaded.index.kind == "hnsw"
    assert torch.equal(loaded.query(q, 8).indices, db.query(q, 8).indices)


def test_mean_body_database_holds_the_same_poses(body_model, small_db):
    mean = PoseDatabase.from_poses(body_model, Actor.mean(body_model),
                                   PoseSet(small_db.poses, small_db.lift, small_db.source), index="flat",
                                   progress=False)
    assert mean.actor_name == "mean"
    torch.testing.assert_close(mean.poses[:, 3:], small_db.poses[:, 3:])
    assert float((mean.features - small_db.features).abs().max()) > 0.02   # another body, other features


def test_thinning_keeps_poses_apart(body_model, gen):
    x = torch.randn(3000, 6, generator=gen) * 0.05
    x[1000:1500] = x[:500] + 1e-4                      # near-duplicates must go
    keep = thin_poses(x, 0.04, chunk=256)
    d = torch.cdist(x[keep], x[keep])
    assert float(d[~torch.eye(len(keep), dtype=torch.bool)].min()) >= 0.04
    dropped = torch.ones(3000, dtype=torch.bool)
    dropped[keep] = False
    for i in torch.nonzero(dropped).squeeze(1)[::37]:
        assert float(torch.cdist(x[i:i + 1], x[:i]).min()) < 0.04   # each dropped row had an earlier neighbour
    ps = candidate_poses(body_model, 800, seed=0, min_distance=0.03, progress=False)
    _, desc = ground_and_describe(body_model, ps.poses, ps.lift, "view")
    dd = torch.cdist(desc, desc) + torch.eye(800) * 9
    assert ps.poses.shape == (800, 31) and float(dd.min()) >= 0.03


def test_merge_variants_keeps_distinct_best():
    idx = torch.tensor([[5, 7, 5, 9, 7, 2]])
    dist = torch.tensor([[0.3, 0.1, 0.2, 0.5, 0.4, 0.6]])
    var = torch.tensor([[0, 0, 1, 1, 2, 2]])
    i, d, v = _merge_variants(idx, dist, var, 3)
    assert i.tolist() == [[7, 5, 9]] and v.tolist() == [[0, 1, 1]]
    torch.testing.assert_close(d, torch.tensor([[0.1, 0.2, 0.5]]))


def test_cli_builds_a_loadable_database(body_model, m1, tmp_path, capsys):
    from torchtrack.cli import build_db

    parser = argparse.ArgumentParser()
    build_db.add_parser(parser.add_subparsers())
    out = tmp_path / "cli.posedb.npz"
    args = parser.parse_args(["build-db", "M1", "--out", str(out), "--size", "300", "--library-seconds", "5",
                              "--no-progress"])
    assert args.func(args) == 0
    assert "built in" in capsys.readouterr().out
    assert PoseDatabase.load(out, body_model, m1).size == 300


def test_default_database_mixes_mocap_procedural_and_sampled(body_model, m1, one_thread):
    from torchtrack.synth.mocap_poses import load_mocap_poses
    from torchtrack.track.database import PoseDatabase, mocap_pose_set

    db = PoseDatabase.build(body_model, m1, size=1500, library_seconds=10.0, index="flat", progress=False)
    src = db.config["sources"]
    assert sum(src.values()) == db.size == 1500
    assert src["mocap"] + src["mocap-mirrored"] > 0 and src["procedural"] > 0
    # Subject filtering: what the real-motion benchmark relies on to keep test subjects out.
    every = load_mocap_poses()
    first = every.subjects[0]
    kept = mocap_pose_set(exclude_subjects=(first,))
    assert kept.poses.shape[0] == every.num_poses - int((every.subject == first).sum())
    assert mocap_pose_set(exclude_subjects=every.subjects).poses.shape[0] == 0
    off = PoseDatabase.build(body_model, m1, size=500, library_seconds=10.0, index="flat", progress=False,
                             mocap=False)
    assert off.config["sources"]["mocap"] == off.config["sources"]["mocap-mirrored"] == 0

"""The tracker end to end on short rendered clips: accuracy against the ground truth, lost-track
handling and recovery, batch == single, the baseline and the ablations, the CLI."""

import argparse
from dataclasses import replace
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from torchtrack.body import Actor
from torchtrack.body import poses as named_poses
from torchtrack.body import skeleton as sk
from torchtrack.errors import TorchtrackError
from torchtrack.sensor.scene import default_room, render_planes
from torchtrack.track.tracker import (
    BatchTracker,
    Tracker,
    TrackerConfig,
    create_tracker,
)

EV = list(sk.EVAL_JOINT_INDICES)


def _clip(model, actor, camera, difficulty, seconds, start=0.0, turn=0.0):
    """A rendered clip of take 2; ``turn`` (radians) is added to every frame's heading."""
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed

    mo = generate_motion(difficulty, seconds + start, take_seed(0, 2, difficulty), model=model)
    first = round(start * mo.fps)
    with torch.no_grad():
        q = ground_poses(model, actor.rest_vertices, mo.poses, mo.lift)[first:].clone()
        q[:, 3] += turn
        joints = model.pose_rest(actor.rest_vertices[None].expand(q.shape[0], -1, -1), q, normals=False).joints
    depth = render_clip(model, actor, q, camera, planes=default_room()).depth
    return SimpleNamespace(poses=q, joints=joints, depth=depth)


@pytest.fixture(scope="module")
def clip(body_model, m1, camera):
    """1 s of take 2 of D2 (arm and leg motions) for M1, noise-free, in the room."""
    return _clip(body_model, m1, camera, "D2", 1.0)


@pytest.fixture(scope="module")
def moving_clip(body_model, m1, camera):
    """1 s of take 2 of D2 from t = 1 s (arms and legs in motion: the first frame's pose held for the
    whole second is 54 mm off, against 6 mm on ``clip``), M1, noise-free, in the room."""
    return _clip(body_model, m1, camera, "D2", 1.0, start=1.0)


def _reference_errors(model, actor, clip) -> dict[str, float]:
    """Mean joint error (mm) of trackers that do nothing: "standing", the calibration pose at the true
    pelvis position (a generous trivial tracker), and "frozen", the true pose of the first frame held
    (a tracker that stops updating after a perfect start)."""
    stand = named_poses.calibration_pose().expand(clip.poses.shape[0], -1).clone()
    stand[:, :3] = clip.poses[:, :3]
    standing = model.pose_rest(actor.rest_vertices[None].expand(stand.shape[0], -1, -1), stand, normals=False).joints
    err = {"standing": [_error_mm(SimpleNamespace(joints=standing[t]), clip.joints[t]) for t in range(len(stand))],
           "frozen": [_error_mm(SimpleNamespace(joints=clip.joints[0]), clip.joints[t]) for t in range(len(stand))]}
    return {k: float(np.mean(v)) for k, v in err.items()}


@pytest.fixture(scope="module")
def empty_room(camera):
    return render_planes(camera, default_room())[0]


@pytest.fixture(scope="module")
def mean_db(body_model, small_db):
    from torchtrack.track.database import PoseDatabase, PoseSet

    return PoseDatabase.from_poses(body_model, Actor.mean(body_model),
                                   PoseSet(small_db.poses, small_db.lift, small_db.source), progress=False)


def _error_mm(result, joints):
    return float((result.joints[EV] - joints[EV]).norm(dim=-1).mean()) * 1000


def test_tracks_a_clip_better_than_standing(body_model, m1, small_db, camera, clip):
    tracker = Tracker(body_model, m1, small_db, camera)
    errors, trivial = [], []
    stand = named_poses.calibration_pose()
    for t in range(clip.depth.shape[0]):
        r = tracker.step(clip.depth[t])
        assert r.pose.shape == (31,) and r.joints.shape == (51, 3) and r.vertices.shape == (body_model.num_vertices, 3)
        assert not r.lost and 0.0 <= r.confidence <= 1.0
        errors.append(_error_mm(r, clip.joints[t]))
        q = stand.clone()
        q[0, :3] = clip.poses[t, :3]  # the standing pose at the true pelvis: a generous trivial tracker
        trivial.append(_error_mm(SimpleNamespace(joints=body_model.pose_rest(m1.rest_vertices[None], q).joints[0]),
                                 clip.joints[t]))
    # measured 8.2 mm mean (10.7 max); the bound is about 2x. Standing at the true pelvis: 118 mm.
    assert np.mean(errors) < 17.0, errors
    assert np.mean(errors) < 0.5 * np.mean(trivial)
    assert _reference_errors(body_model, m1, clip)["standing"] > 17.0
    assert r.timings.total_ms > 0 and r.timings.segment_ms > 0


def test_moving_clip_where_doing_nothing_fails(body_model, m1, small_db, camera, moving_clip):
    """A clip in motion: the tracker's bound (about 2x its measured 11.2 mm mean, 19.4 mm worst
    frame) is failed by a tracker that stands at the true pelvis (138 mm) and by one that holds the
    first frame's true pose (54 mm). (The true pose of the previous frame, one frame late, scores
    4.3 mm here: no bound a tracker meets can fail it.)"""
    tracker = Tracker(body_model, m1, small_db, camera)
    errors = [_error_mm(tracker.step(moving_clip.depth[t]), moving_clip.joints[t])
              for t in range(moving_clip.depth.shape[0])]
    bound = 23.0
    assert np.mean(errors) < bound, errors
    ref = _reference_errors(body_model, m1, moving_clip)
    assert ref["standing"] > 2 * bound and ref["frozen"] > 2 * bound, ref


def test_local_optimisation_alone_follows_the_motion(body_model, m1, camera, moving_clip):
    """Local optimisation only (no database, no refinement iterations): each frame's Gauss-Newton
    iterations must carry the pose along; without them the pose would stay near the first frame's
    (54 mm on this clip). The full tracker does not show it: lookups and refinement make up for a
    local optimisation that does nothing (a mutation with zero local iterations passed every other
    tracker test)."""
    cfg = TrackerConfig(refine_iterations=0)
    tracker = create_tracker("local_only", body_model, m1, None, camera, cfg)
    errors = [_error_mm(tracker.step(moving_clip.depth[t]), moving_clip.joints[t])
              for t in range(moving_clip.depth.shape[0])]
    assert np.mean(errors) < 24.0, errors  # measured 12.2 mm mean (22.9 worst frame)


def test_empty_frames_are_lost_and_the_track_recovers(body_model, m1, small_db, camera, clip, empty_room):
    tracker = Tracker(body_model, m1, small_db, camera)
    for t in range(8):
        tracker.step(clip.depth[t])
    held = tracker.step(clip.depth[8]).pose
    for _ in range(4):
        r = tracker.step(empty_room)
        assert r.lost and r.confidence == 0.0 and r.source == "lost"
        assert torch.equal(r.pose, held) and r.vertices is None
    zeros = tracker.step(torch.zeros_like(empty_room))  # no depth at all: also lost, no exception
    assert zeros.lost
    errors = []
    for t in range(18, 26):
        r = tracker.step(clip.depth[t])
        assert not r.lost
        errors.append(_error_mm(r, clip.joints[t]))
    assert max(errors[3:]) < 19.0, errors  # back to tracking within a few frames (measured 7.1-9.4 mm)


def test_batch_of_two_equals_two_single_trackers(body_model, m1, small_db, camera, clip):
    cfg = TrackerConfig()
    batch = BatchTracker(body_model, [m1, m1], [small_db, small_db], [camera, camera], cfg)
    singles = [Tracker(body_model, m1, small_db, camera, cfg) for _ in range(2)]
    for t in range(6):
        frames = [clip.depth[t], clip.depth[t + 10]]
        together = batch.step(frames)
        for s, (tracker, frame) in enumerate(zip(singles, frames)):
            alone = tracker.step(frame)
            assert torch.allclose(together[s].pose, alone.pose, atol=2e-4)
            assert torch.allclose(together[s].joints, alone.joints, atol=2e-4)
            assert together[s].source == alone.source


def test_baseline_runs_through_the_same_interface(body_model, m1, mean_db, camera, clip):
    tracker = create_tracker("baseline", body_model, m1, mean_db, camera)
    tracker.reset(m1, camera)
    errors = []
    for t in range(10):
        r = tracker.step(clip.depth[t])
        assert r.joints.shape == (51, 3) and r.vertices.shape == (body_model.num_vertices, 3)
        errors.append(_error_mm(r, clip.joints[t]))
    scale = tracker.scale
    height_ratio = float(body_model.template[:, 2].max() / m1.rest_vertices[:, 2].max())
    assert abs(float(scale[2]) - height_ratio) < 0.03  # the cloud is squeezed to the mean body's height
    assert tracker.actor.source == "mean"
    assert np.mean(errors) < 55.0  # measured 27.6 mm (the mean body's joints sit elsewhere)


def test_ablations_run(body_model, m1, small_db, camera, clip):
    local = create_tracker("local_only", body_model, m1, None, camera)
    db_only = create_tracker("db_only", body_model, m1, small_db, camera)
    for t in range(4):
        a, b = local.step(clip.depth[t]), db_only.step(clip.depth[t])
        assert not a.lost and not b.lost
    assert b.source == "database"
    assert _error_mm(a, clip.joints[3]) < 14.0  # measured 7.0 mm


def test_database_of_another_actor_is_refused(body_model, small_db, camera):
    with pytest.raises(TorchtrackError, match="built for actor"):
        Tracker(body_model, Actor.benchmark(body_model, "F1"), small_db, camera)
    with pytest.raises(TorchtrackError):
        TrackerConfig(mode="nonsense")


def test_benchmark_factory_builds_a_working_tracker(body_model, m1, camera, clip):
    from torchtrack.synth.motions import generate_motion
    from torchtrack.track.builders import tracker_builder

    motions = {"D1": generate_motion("D1", 1.0, 11, model=body_model)}
    info = SimpleNamespace(actor_name="M1", actor=m1, camera=camera, model=body_model,
                           config=SimpleNamespace(seed=0, seconds=1.0), database_motions=lambda: motions)
    tracker = tracker_builder("personalised", db_size=300)(info)
    tracker.reset(m1, camera)
    r = tracker.step(clip.depth[0])
    assert r.pose.shape == (31,) and not r.lost


def test_cli_track_writes_every_output(body_model, m1, small_db, camera, clip, tmp_path):
    from torchtrack.cli import track as cli
    from torchtrack.sensor.depth_io import write_sequence

    seq = write_sequence(tmp_path / "seq", clip.depth[:6], camera, fps=30.0)
    actor_path = m1.save(tmp_path / "m1.actor.npz")
    db_path = small_db.save(tmp_path / "m1.posedb.npz")
    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    out = tmp_path / "out"
    args = parser.parse_args(["track", str(seq), "--actor", str(actor_path), "--db", str(db_path), "--out", str(out),
                              "--mesh-every", "3", "--no-progress"])
    assert args.func(args) == 0
    for name in ("tracking.npz", "joints.csv", "poses.csv", "motion.bvh", "overlay.png", "summary.json"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "meshes").iterdir()) == ["frame_000000.ply", "frame_000003.ply"]
    data = np.load(out / "tracking.npz", allow_pickle=False)
    assert data["joints"].shape == (6, 51, 3) and data["joints_camera"].shape == (6, 51, 3)
    assert np.allclose(data["T_cam_from_world"], camera.T_cam_from_world.numpy())
    truth_cam = camera.world_to_camera(clip.joints[5]).numpy()
    assert np.abs(data["joints_camera"][5][EV] - truth_cam[EV]).max() < 0.05  # measured 0.024 m
    header = (out / "joints.csv").read_text().splitlines()[0].split(",")
    assert header[4:7] == [f"{sk.JOINT_NAMES[0]}_{c}" for c in "xyz"]
    assert header[4 + 51 * 3:7 + 51 * 3] == [f"cam_{sk.JOINT_NAMES[0]}_{c}" for c in "xyz"]
    assert len(header) == 4 + 2 * 51 * 3 + 51 and header[4 + 51 * 3].startswith("cam_")
    assert header[4 + 2 * 51 * 3:] == [f"conf_{n}" for n in sk.JOINT_NAMES]  # per-joint confidence last
    assert np.abs(data["joints"][5][EV] - clip.joints[5][EV].numpy()).max() < 0.05
    assert len((out / "joints.csv").read_text().splitlines()) == 7
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 6 and summary["camera_pose"]["source"] == "given"
    bad = parser.parse_args(["track", str(seq), "--actor", str(tmp_path / "missing.actor.npz"), "--db", str(db_path),
                             "--out", str(out)])
    with pytest.raises(TorchtrackError):
        bad.func(bad)


def test_a_body_with_its_back_to_the_camera_keeps_its_facing(body_model, m1, small_db, camera):
    """The moving D2 second turned round (the back to the camera), whose silhouette is that of a
    frontal body: every frame must face the true way (within 90 degrees) and track as well as the
    frontal clip does. (The start comes from the turned standing poses or the depth-reflected
    twins; with ``reflect_init`` off it measured the same, 8.4 mm, so this guards the facing, not
    the twins alone.)"""
    import math

    from torchtrack.track.continuity import facing_differs

    back = _clip(body_model, m1, camera, "D2", 1.0, start=1.0, turn=math.pi)
    tracker = Tracker(body_model, m1, small_db, camera)
    errors, flips = [], 0
    for t in range(back.depth.shape[0]):
        r = tracker.step(back.depth[t])
        errors.append(_error_mm(r, back.joints[t]))
        flips += int(facing_differs(r.pose[3:4], back.poses[t, 3:4])[0])
    # measured 8.2 mm mean, 14.3 max, no flip (the frontal clip: 8.2 mm); the bound is 2x
    assert flips == 0 and np.mean(errors) < 17.0, (flips, errors)


def test_a_batch_with_an_empty_stream_tracks_the_others(body_model, m1, small_db, camera, clip, empty_room):
    """One stream sees a person, the other an empty room, from the first frame on (database
    hypotheses for one stream only): the person's stream tracks exactly as a single tracker, the
    other is lost."""
    batch = BatchTracker(body_model, [m1, m1], [small_db, small_db], camera)
    single = Tracker(body_model, m1, small_db, camera)
    for t in range(8):
        a, b = batch.step([clip.depth[t], empty_room])
        s = single.step(clip.depth[t])
        assert b.lost and b.confidence == 0.0 and not a.lost
        assert torch.allclose(a.joints, s.joints, atol=1e-5)


def test_a_winning_rival_takes_over_and_resumes_exactly(body_model, m1, camera, clip):
    """The deferred front/back decision, forced (``rival_margin=-1``: the rival always wins after
    ``rival_frames``), in "local" mode (no database lookup to turn the track back): the track
    continues from the other-facing start on the decision frame and keeps facing away (its score
    then measured 37-41 mm against 14-15 mm before); a checkpoint taken while the rival runs
    resumes to identical results; with ``rival_frames=0`` the clip never turns round."""
    import json as js

    from torchtrack.track import checkpoint
    from torchtrack.track.continuity import facing_differs

    forced = TrackerConfig(mode="local", rival_frames=3, rival_margin=-1.0)
    tracker = Tracker(body_model, m1, None, camera, forced)
    first = tracker.step(clip.depth[0])
    assert tracker.batch.streams[0].rival is not None  # the other-facing start, tracked alongside
    tracker.step(clip.depth[1])
    arrays, meta = checkpoint.tracker_state(tracker)
    assert meta["version"] == 2
    later = [tracker.step(clip.depth[t]) for t in range(2, 8)]
    assert tracker.batch.streams[0].rival is None  # decided on frame 3
    turned = [bool(facing_differs(r.pose[3:4], first.pose[3:4])[0]) for r in later]
    assert turned == [False, True, True, True, True, True], turned

    resumed = Tracker(body_model, m1, None, camera, forced)
    checkpoint.restore_tracker_state(resumed, arrays, js.loads(js.dumps(meta)))
    assert resumed.batch.streams[0].rival_age == 1
    for t, r in zip(range(2, 8), later):
        assert torch.equal(resumed.step(clip.depth[t]).pose, r.pose)

    plain = Tracker(body_model, m1, None, camera, replace(forced, rival_frames=0))
    rs = [plain.step(clip.depth[t]) for t in range(8)]
    assert plain.batch.streams[0].rival is None
    assert not any(bool(facing_differs(r.pose[3:4], rs[0].pose[3:4])[0]) for r in rs)


def test_turned_lookup_adds_k_poses_turned_round(body_model, m1, small_db, camera, clip, monkeypatch):
    """``init_lookup_yaws``: on the first frame (no track) the database is also queried as if seen
    from a heading further round, which adds k poses; tracked frames add none. Features and
    placement turn together, so the turned query of this camera-facing body answers with database
    poses that, placed back, face the camera as the body does (measured: all 8 within 10 degrees
    of it; a sign error in the turn would place them 90 or 180 degrees off)."""
    import math

    from torchtrack.track import fusion
    from torchtrack.track import tracker_core as core
    from torchtrack.track.continuity import wrap_angle
    from torchtrack.track.features import camera_yaw

    seen = []
    place = fusion.replace_at_cloud

    def spy(q, *args, **kwargs):
        seen.append(q)
        return place(q, *args, **kwargs)

    monkeypatch.setattr(core.fu, "replace_at_cloud", spy)
    counts = {}
    for turns in ((), (math.pi / 2,)):
        seen.clear()
        tracker = Tracker(body_model, m1, small_db, camera, TrackerConfig(init_lookup_yaws=turns, lookup_every=1,
                                                                          lookup_ratio=None))
        tracker.step(clip.depth[0])
        tracker.step(clip.depth[1])
        counts[turns] = [q.shape[0] for q in seen]
        if turns:  # hypotheses: k database poses, then the k turned ones, standing poses, twins
            k = TrackerConfig().k
            heading = wrap_angle(seen[0][k:2 * k, 3] - camera_yaw(camera))
            assert int((heading.abs() < math.radians(30)).sum()) >= 6, heading
    k = TrackerConfig().k
    assert k <= counts[(math.pi / 2,)][0] - counts[()][0] <= 2 * k  # k turned poses (and some twins)
    assert counts[(math.pi / 2,)][1] == counts[()][1]  # a tracked frame: no turned lookup


def test_cli_track_set_reaches_the_tracker(body_model, m1, small_db, camera, clip, tmp_path):
    """``torchtrack track --set FIELD=VALUE``: the run's tracker config carries the fields, the
    tracked joints change with them, and a bad assignment is a usage error naming ``--set``."""
    from torchtrack.cli import UsageError
    from torchtrack.cli import track as cli
    from torchtrack.sensor.depth_io import write_sequence

    seq = write_sequence(tmp_path / "seq", clip.depth[:5], camera, fps=30.0)
    actor_path = m1.save(tmp_path / "m1.actor.npz")
    db_path = small_db.save(tmp_path / "m1.posedb.npz")
    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    common = ["track", str(seq), "--actor", str(actor_path), "--db", str(db_path), "--no-progress"]
    joints = {}
    for name, extra in (("plain", []), ("set", ["--set", "mode=local", "local_iterations=3"])):
        args = parser.parse_args(common + ["--out", str(tmp_path / name)] + extra)
        assert args.func(args) == 0
        joints[name] = np.load(tmp_path / name / "tracking.npz", allow_pickle=False)["joints"]
    cfg = cli._tracker_config(args, TrackerConfig)
    assert (cfg.mode, cfg.local_iterations, cfg.threads) == ("local", 3, 1)
    assert np.abs(joints["set"] - joints["plain"]).max() > 1e-3  # a local-only track differs (measured 0.03 m)
    bad = parser.parse_args(common + ["--out", str(tmp_path / "bad"), "--set", "k=8.5"])
    with pytest.raises(UsageError, match="--set.*k=8.5"):
        bad.func(bad)


def _refined_candidates(body_model, m1, small_db, camera, clip, monkeypatch, config):
    """The candidates the refinement gets on frame 1 (tracked, with a lookup) of ``clip``."""
    from torchtrack.track import tracker_core as core

    seen = []
    refine = core.BatchTracker._refine

    def spy(self, obs, cands, local):
        seen.append(list(cands))
        return refine(self, obs, cands, local)

    monkeypatch.setattr(core.BatchTracker, "_refine", spy)
    tracker = Tracker(body_model, m1, small_db, camera, replace(config, lookup_every=1, lookup_ratio=None))
    tracker.step(clip.depth[0])
    tracker.step(clip.depth[1])
    return seen[1]


def test_the_refinement_gets_the_best_of_each_kind(body_model, m1, small_db, camera, clip, monkeypatch):
    """On a tracked frame with a lookup, the local result, the best whole-body database pose and the
    best per-limb hypothesis (the local result with one limb from a database pose) are all refined
    and the refined scores decide. A per-limb hypothesis must not take the whole-body challenger's
    place: with it in that place, a track that has gone wrong could not be recovered by a database
    pose (measured on a held-out dribbling clip: 44 -> 74 mm)."""
    from torchtrack.track.fusion import LIMB_DOFS

    cfg = TrackerConfig()
    cands = _refined_candidates(body_model, m1, small_db, camera, clip, monkeypatch,
                                replace(cfg, fusion=replace(cfg.fusion, limb_candidates=1)))
    local = [c for c in cands if c.kind == "local"]
    others = [c for c in cands if c.kind == "database"]
    assert len(local) == 1 and len(others) >= 2
    limb = {d for dofs in LIMB_DOFS.values() for d in dofs}
    rest = [d for d in range(sk.NUM_DOF) if d not in limb and d >= 3]  # not the placement, not a limb
    same_rest = [bool(torch.allclose(c.pose[rest], local[0].pose[rest])) for c in others]
    assert any(same_rest), "no per-limb hypothesis was refined"
    assert not all(same_rest), "no whole-body database pose was refined"


@pytest.mark.parametrize("keep_local", [True, False])
def test_the_local_result_is_refined_when_a_database_pose_wins(body_model, m1, small_db, camera, clip,
                                                                monkeypatch, keep_local):
    """``fusion.keep_local``: a database pose that wins the unrefined scoring (forced here by a switch
    margin of -1 m against the local result) does not drop the local result from the refinement."""
    cfg = TrackerConfig()
    cands = _refined_candidates(body_model, m1, small_db, camera, clip, monkeypatch,
                                replace(cfg, fusion=replace(cfg.fusion, switch_margin=-1.0, keep_local=keep_local)))
    kinds = [c.kind for c in cands]
    assert kinds[0] == "database"  # the winner of the unrefined scoring comes first
    assert ("local" in kinds) == keep_local

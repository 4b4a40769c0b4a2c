"""Tracking from a synthetic RealSense recording gives the same joints as from the equivalent
sequence folder; `torchtrack track` takes the recording and writes a verified .rrd."""

import numpy as np
import pytest
import torch

FRAMES = 6


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, body_model):
    """A rendered clip of M1 as a sequence folder and as a RealSense .db3 recording (same depth
    units, intrinsics exactly representable in float32, no extrinsics in either), an actor and
    a small database saved beside them."""
    pytest.importorskip("pyrealsense2", reason="the realsense extra (pyrealsense2) is not installed or cannot load (libusb-1.0)",
                        exc_type=ImportError)
    from torchtrack.body import Actor
    from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at
    from torchtrack.sensor.depth_io import write_sequence
    from torchtrack.sensor.scene import default_room
    from torchtrack.sensor.sources.realsense import write_realsense_recording
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed
    from torchtrack.track import PoseDatabase

    m1 = Actor.benchmark(body_model, "M1")
    pose_cam = camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))
    mo = generate_motion("D2", FRAMES / 30.0, take_seed(0, 2, "D2"), model=body_model)
    with torch.no_grad():
        q = ground_poses(body_model, m1.rest_vertices, mo.poses, mo.lift)[:FRAMES]
    depth = render_clip(body_model, m1, q, pose_cam, planes=default_room()).depth
    camera = camera_preset("kinect_v1_320")  # intrinsics only: the pose comes from the depth
    units = np.round(depth.double().numpy() / 0.001).astype(np.uint16)  # as the PNG writer rounds
    stamps = 3.0 + np.arange(FRAMES) / 30.0
    root = tmp_path_factory.mktemp("rs_track")
    db = PoseDatabase.build(body_model, m1, size=400, seed=0, library_seconds=3.0, index="flat", progress=False,
                            mocap=False)
    return {"seq": write_sequence(root / "seq", depth, camera, timestamps=stamps),
            "db3": write_realsense_recording(root / "take.db3", units, camera, stamps),
            "actor": m1.save(root / "m1.actor.npz"), "db": db.save(root / "m1.posedb.npz"), "m1": m1,
            "database": db, "root": root}


def _track(model, r, seq):
    from torchtrack.track import TrackerConfig, create_tracker

    tracker = create_tracker("personalised", model, r["m1"], r["database"], seq.camera, TrackerConfig(threads=1))
    return [tracker.step(seq[i].depth) for i in range(len(seq))]


def test_realsense_recording_tracks_like_the_sequence_folder(recorded, body_model):
    from torchtrack.sensor.depth_io import open_sequence

    folder, rec = open_sequence(recorded["seq"]), open_sequence(recorded["db3"])
    assert rec.camera.intrinsics_tuple() == folder.camera.intrinsics_tuple()
    np.testing.assert_allclose(rec.timestamps, folder.timestamps, atol=1e-9)
    assert all(torch.equal(rec[i].depth, folder[i].depth) for i in range(FRAMES))
    a, b = _track(body_model, recorded, folder), _track(body_model, recorded, rec)
    assert sum(not r.lost for r in a) >= FRAMES - 1
    for ra, rb in zip(a, b):
        assert ra.lost == rb.lost and torch.equal(ra.joints, rb.joints)


def test_track_cli_on_a_recording_writes_a_verified_rrd(recorded):
    pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is not installed")
    import os
    import shutil
    import subprocess

    from torchtrack.cli import main

    out, rrd = recorded["root"] / "out", recorded["root"] / "take.rrd"
    assert main(["track", str(recorded["db3"]), "--actor", str(recorded["actor"]), "--db", str(recorded["db"]),
                 "--out", str(out), "--no-progress", "--overlay-frames", "2", "--rerun", str(rrd),
                 "--rerun-mesh-every", "2"]) == 0
    with np.load(out / "tracking.npz", allow_pickle=False) as z:
        np.testing.assert_allclose(z["timestamps"], 3.0 + np.arange(FRAMES) / 30.0, atol=1e-6)
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun command line is not on PATH")
    env = dict(os.environ, RERUN_ANALYTICS="0")
    v = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120, env=env)
    assert v.returncode == 0 and "verified without error" in v.stdout + v.stderr, v.stderr
    stats = subprocess.run([exe, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120, env=env).stdout
    for e in ("/world/camera/depth", "/world/cloud", "/world/skeleton/joints", "/world/mesh", "/tracking/lost"):
        assert f"{e}:" in stats

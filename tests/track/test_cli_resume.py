"""`torchtrack track` on imperfect recordings: damaged frames are lost frames with a reason,
--strict, exit codes, results written in chunks as the run goes, and --resume (after Ctrl-C
or SIGKILL) giving exactly the results of an uninterrupted run."""

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.errors import TorchtrackError

FRAMES = 24
PER_FRAME = ("frames", "timestamps", "pose", "joints", "joints_camera", "T_cam_from_world_per_frame",
             "confidence", "lost", "score", "source", "lost_reason")


@pytest.fixture(scope="module")
def clip(body_model, m1, camera):
    """FRAMES frames of take 2 of D2 for M1 in the room (noise-free): depth, true joints (T, 51, 3)."""
    from torchtrack.sensor.scene import default_room
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed

    mo = generate_motion("D2", FRAMES / 30.0, take_seed(0, 2, "D2"), model=body_model)
    with torch.no_grad():
        q = ground_poses(body_model, m1.rest_vertices, mo.poses, mo.lift)[:FRAMES]
        joints = body_model.pose_rest(m1.rest_vertices[None].expand(q.shape[0], -1, -1), q, normals=False).joints
    return render_clip(body_model, m1, q, camera, planes=default_room()).depth, joints.numpy()


@pytest.fixture(scope="module")
def clip_depth(clip):
    return clip[0]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, m1, small_db, clip_depth, camera):
    from torchtrack.sensor.depth_io import write_sequence

    root = tmp_path_factory.mktemp("track_inputs")
    seq = write_sequence(root / "seq", clip_depth, camera, fps=30.0)
    return {"seq": seq, "actor": m1.save(root / "m1.actor.npz"), "db": small_db.save(root / "m1.posedb.npz"),
            "root": root}


@pytest.fixture(scope="module")
def clean_run(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "out"
    assert _track(inputs, inputs["seq"], out, "--chunk", "5") == 0
    return out


def _argv(inputs, seq, out, *extra):
    return ["track", str(seq), "--actor", str(inputs["actor"]), "--db", str(inputs["db"]), "--out", str(out),
            "--no-progress", "--overlay-frames", "2", *extra]


def _track(inputs, seq, out, *extra):
    from torchtrack.cli import track as cli

    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(_argv(inputs, seq, out, *extra))
    return args.func(args)


def _load(out):
    with np.load(Path(out) / "tracking.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _copy_sequence(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _damage(seq: Path, frame: int, kind: str) -> None:
    png = seq / "depth" / f"{frame:06d}.png"
    if kind == "truncated":
        png.write_bytes(png.read_bytes()[:300])
    elif kind == "bit_depth":
        cv2.imwrite(str(png), np.full((240, 320), 200, np.uint8))
    elif kind == "empty":
        cv2.imwrite(str(png), np.zeros((240, 320), np.uint16))
    elif kind == "out_of_range":
        cv2.imwrite(str(png), np.full((240, 320), 65535, np.uint16))


DAMAGE = {3: "truncated", 9: "bit_depth", 16: "empty"}


def test_damaged_frames_are_lost_with_their_reasons(inputs, clean_run, clip, camera, tmp_path):
    from torchtrack.sensor.depth_io import write_sequence

    seq = _copy_sequence(inputs["seq"], tmp_path / "damaged")
    for f, kind in DAMAGE.items():
        _damage(seq, f, kind)
    out = tmp_path / "out"
    assert _track(inputs, seq, out, "--chunk", "5") == 0
    got, clean = _load(out), _load(clean_run)
    assert got["joints"].shape == (FRAMES, 51, 3) and list(got["frames"]) == list(range(FRAMES))
    assert {int(f): str(r) for f, r in zip(got["frames"], got["lost_reason"]) if r} == DAMAGE
    for f in DAMAGE:
        assert got["lost"][f] and got["confidence"][f] == 0 and got["source"][f] == "lost"
        assert f"{f:06d}.png" in str(got["lost_problem"][f])
        assert np.array_equal(got["joints"][f], got["joints"][f - 1])  # the last pose held
    good = [f for f in range(FRAMES) if f not in DAMAGE]
    assert not got["lost"][good].any()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lost_frames"] == 3 and summary["tracked_frames"] == FRAMES - 3
    assert {k: v["frames"] for k, v in summary["lost_by_reason"].items()} == {k: 1 for k in DAMAGE.values()}
    assert [b["frame"] for b in summary["bad_input_frames"]] == sorted(DAMAGE)
    # A bad frame is as if it had not been recorded: the others equal a run without it, exactly.
    without = write_sequence(tmp_path / "without", clip[0][good], camera, fps=30.0)
    assert _track(inputs, without, tmp_path / "out_without", "--chunk", "5") == 0
    ref = _load(tmp_path / "out_without")
    assert np.array_equal(got["joints"][good], ref["joints"]) and np.array_equal(got["pose"][good], ref["pose"])
    # ... and not identical to the clean run's after the first bad frame (the tracker missed a
    # frame of motion and converges elsewhere within its accuracy), but as accurate.
    assert np.array_equal(got["joints"][:3], clean["joints"][:3])
    assert np.linalg.norm(got["joints"][good] - clean["joints"][good], axis=-1).max() < 0.06
    ev = list(sk.EVAL_JOINT_INDICES)
    err = lambda j: np.linalg.norm(j[good][:, ev] - clip[1][good][:, ev], axis=-1).mean()  # noqa: E731
    assert err(got["joints"]) < err(clean["joints"]) + 0.005, (err(got["joints"]), err(clean["joints"]))
    lines = (out / "joints.csv").read_text().splitlines()
    assert len(lines) == FRAMES + 1 and lines[1 + 3].split(",")[3] == "1"


def test_strict_stops_at_the_first_bad_frame_and_keeps_the_frames_before(inputs, tmp_path):
    seq = _copy_sequence(inputs["seq"], tmp_path / "damaged")
    _damage(seq, 7, "out_of_range")
    out = tmp_path / "out"
    with pytest.raises(TorchtrackError, match=r"strict.*frame 7.*000007.png.*within 20 m"):
        _track(inputs, seq, out, "--strict", "--chunk", "5")
    got = _load(out)
    assert list(got["frames"]) == list(range(7)) and not got["lost"].any()


def test_stopped_before_the_first_frame(inputs, tmp_path, monkeypatch):
    seq = _copy_sequence(inputs["seq"], tmp_path / "damaged")
    _damage(seq, 0, "truncated")
    with pytest.raises(TorchtrackError, match="strict.*frame 0.*000000.png"):
        _track(inputs, seq, tmp_path / "o1", "--strict")
    _interrupt_at(monkeypatch, 0)
    assert _track(inputs, inputs["seq"], tmp_path / "o2") == 130
    assert json.loads((tmp_path / "o2" / "summary.json").read_text())["frames"] == 0


def test_exit_codes(inputs, camera, tmp_path):
    from torchtrack.cli import main
    from torchtrack.sensor.depth_io import write_sequence

    empty = write_sequence(tmp_path / "empty", torch.zeros(3, 240, 320), camera, fps=30.0)
    assert main(_argv(inputs, empty, tmp_path / "o1")) == 1               # nothing could be tracked
    assert _load(tmp_path / "o1")["lost_reason"].tolist() == ["empty"] * 3
    assert main(_argv(inputs, inputs["seq"], tmp_path / "o2", "--resume")) == 2   # nothing to resume
    assert main(_argv(inputs, inputs["seq"], tmp_path / "o3", "--chunk", "0")) == 2
    assert main(_argv(inputs, inputs["seq"], tmp_path / "o4", "--start", "50")) == 2
    with pytest.raises(SystemExit) as exc:
        main(["track", str(inputs["seq"]), "--bogus"])
    assert exc.value.code == 2


def _interrupt_at(monkeypatch, frame: int):
    from torchtrack.cli import track as cli

    real = cli._frame

    def frame_or_stop(seq, i, *args):
        if i == frame:
            raise KeyboardInterrupt
        return real(seq, i, *args)

    monkeypatch.setattr(cli, "_frame", frame_or_stop)


def test_ctrl_c_keeps_the_frames_and_resume_equals_an_uninterrupted_run(inputs, clean_run, tmp_path,
                                                                          monkeypatch):
    out = tmp_path / "out"
    _interrupt_at(monkeypatch, 13)
    assert _track(inputs, inputs["seq"], out, "--chunk", "5") == 130
    assert list(_load(out)["frames"]) == list(range(13))                   # every tracked frame is written
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 3 and not np.load(chunks[-1])["complete"]        # frames 10-12: incomplete chunk
    monkeypatch.undo()
    with pytest.raises(TorchtrackError, match="other settings.*chunk"):
        _track(inputs, inputs["seq"], out, "--chunk", "4", "--resume")
    assert _track(inputs, inputs["seq"], out, "--chunk", "5", "--resume") == 0
    got, ref = _load(out), _load(clean_run)
    for key in PER_FRAME:
        assert np.array_equal(got[key], ref[key], equal_nan=key not in ("source", "lost_reason", "frames")), key
    assert json.loads((out / "summary.json").read_text())["resumed_at_position"] == 10


def test_sigkill_leaves_complete_chunks_and_resume_completes(inputs, clean_run, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "torchtrack", *_argv(inputs, inputs["seq"], out, "--chunk", "4")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (out / "chunks" / "chunk_00002.npz").exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) >= 3
    for c in chunks:                                                        # each one readable on its own
        with np.load(c, allow_pickle=False) as z:
            assert z["joints"].shape[1:] == (51, 3)
    assert _track(inputs, inputs["seq"], out, "--chunk", "4", "--resume") == 0
    got, ref = _load(out), _load(clean_run)
    for key in ("joints", "pose", "joints_camera", "confidence", "lost"):
        assert np.array_equal(got[key], ref[key]), key


def test_checkpoint_knows_every_field_of_the_tracker_state():
    """A tracker that grows new per-stream state must teach torchtrack.track.checkpoint about it."""
    from torchtrack.track import checkpoint
    from torchtrack.track.tracker import StreamState

    names = {f.name for f in dataclasses.fields(StreamState)}
    assert names == set(checkpoint.CONSTANT_FIELDS + checkpoint.TRANSIENT_FIELDS + checkpoint.SAVED_FIELDS)


def test_bvh_is_written_in_chunks_like_write_bvh(body_model, m1, clean_run, tmp_path):
    from torchtrack.cli.track import _write_bvh
    from torchtrack.synth.bvh import write_bvh

    poses = _load(clean_run)["pose"]
    _write_bvh(tmp_path / "chunked.bvh", body_model, m1, poses, 30.0, chunk=7)
    write_bvh(tmp_path / "whole.bvh", body_model, torch.from_numpy(poses), fps=30.0, rest_vertices=m1.rest_vertices)
    assert (tmp_path / "chunked.bvh").read_text() == (tmp_path / "whole.bvh").read_text()
    assert (clean_run / "motion.bvh").read_text() == (tmp_path / "whole.bvh").read_text()

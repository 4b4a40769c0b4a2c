"""``torchtrack track-many``: every recording of a list tracked as ``torchtrack track`` tracks it
alone (the reference), a bad recording reported with its path while the others complete,
re-running skips finished recordings, a cut-off recording continues from its last chunk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.cli import main
from torchtrack.cli.track_many import Recording, output_names, read_list
from torchtrack.errors import TorchtrackError

FRAMES = 12
PER_FRAME = ("frames", "timestamps", "pose", "joints", "joints_camera", "T_cam_from_world_per_frame",
             "confidence", "lost", "score", "source", "lost_reason")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, body_model):
    """Two short recordings of M1 (D1 and D2, 320x240, noise-free), M1's actor file and a small database."""
    from torchtrack.body import Actor
    from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at
    from torchtrack.sensor.depth_io import write_sequence
    from torchtrack.sensor.scene import default_room
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed
    from torchtrack.track import PoseDatabase

    root = tmp_path_factory.mktemp("track_many")
    m1 = Actor.benchmark(body_model, "M1")
    cam = camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))
    seqs = {}
    for d in ("D1", "D2"):
        mo = generate_motion(d, FRAMES / 30.0, take_seed(0, 2, d), model=body_model)
        with torch.no_grad():
            q = ground_poses(body_model, m1.rest_vertices, mo.poses, mo.lift)[:FRAMES]
        depth = render_clip(body_model, m1, q, cam, planes=default_room()).depth
        seqs[d] = write_sequence(root / f"rec_{d}" / "sequence", depth, cam, fps=30.0)
    db = PoseDatabase.build(body_model, m1, size=300, seed=0, library_seconds=5.0, index="flat", progress=False,
                            mocap=False)
    (root / "broken").mkdir()  # a folder without camera.json or frames
    return {"root": root, "seqs": seqs, "actor": m1.save(root / "m1.actor.npz"), "db": db.save(root / "m1.posedb.npz")}


def _load(out: Path) -> dict:
    with np.load(out / "tracking.npz", allow_pickle=False) as z:
        return {k: z[k] for k in PER_FRAME}


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory):
    """`torchtrack track` on each recording alone (one thread, as track-many runs it)."""
    out = tmp_path_factory.mktemp("track_ref")
    refs = {}
    for d, seq in inputs["seqs"].items():
        assert main(["track", str(seq), "--actor", str(inputs["actor"]), "--db", str(inputs["db"]), "--out",
                     str(out / d), "--no-progress", "--overlay-frames", "2", "--chunk", "5", "--threads", "1"]) == 0
        refs[d] = _load(out / d)
    return refs


def _list(inputs) -> Path:
    root = inputs["root"]
    text = ("# a batch: one recording per line\n"
            "rec_D1/sequence\n"
            f"rec_D2/sequence   m1.actor.npz {inputs['db'].name}   # actor and database on the line\n"
            "\n"
            "broken\n")
    path = root / "list.txt"
    path.write_text(text)
    return path


def _run(inputs, out, *extra) -> int:
    return main(["track-many", str(_list(inputs)), "--actor", str(inputs["actor"]), "--db", str(inputs["db"]),
                 "--out", str(out), "--no-progress", "--overlay-frames", "2", "--chunk", "5", *extra])


def assert_same_tracking(out: Path, ref: dict) -> None:
    got = _load(out)
    for k in PER_FRAME:
        assert np.array_equal(got[k], ref[k]), k


def test_list_reading_and_names(tmp_path):
    (tmp_path / "l.txt").write_text("a/seq  # c\n\n/abs/walk.npz M1 db.npz\n")
    recs = read_list(tmp_path / "l.txt")
    assert recs == [Recording(str(tmp_path / "a/seq"), None, None, 1), Recording("/abs/walk.npz", "M1",
                                                                                 str(tmp_path / "db.npz"), 3)]
    (tmp_path / "bad.txt").write_text("a b\n")
    with pytest.raises(TorchtrackError, match="bad.txt:1"):
        read_list(tmp_path / "bad.txt")
    names = output_names([Recording(p, None, None, 0) for p in ("/x/A/sequence", "/x/B/sequence", "/y/B/sequence",
                                                                 "/z/walk.npy")])
    assert names == ["A_sequence", "B_sequence", "B_sequence_2", "walk"]


def test_batch_matches_track_and_isolates_the_bad_recording(inputs, reference, tmp_path, capsys):
    out = tmp_path / "batch"
    assert _run(inputs, out) == 1
    text = capsys.readouterr()
    doc = json.loads((out / "track_many.json").read_text())
    status = {Path(r["sequence"]).parent.name if r["sequence"].endswith("sequence") else Path(r["sequence"]).name:
              r["status"] for r in doc["recordings"]}
    assert status == {"rec_D1": "done", "rec_D2": "done", "broken": "failed"}
    bad = doc["recordings"][2]
    assert bad["line"] == 5 and "camera.json" in bad["error"] and bad["sequence"].endswith("broken")
    assert "1 of 3 recordings failed" in text.err
    assert_same_tracking(out / "rec_D1_sequence", reference["D1"])
    assert_same_tracking(out / "rec_D2_sequence", reference["D2"])

    # re-run: the finished recordings are skipped (their files untouched), the bad one is tried again
    stamp = (out / "rec_D1_sequence" / "tracking.npz").stat().st_mtime_ns
    assert _run(inputs, out) == 1
    doc = json.loads((out / "track_many.json").read_text())
    assert [r["status"] for r in doc["recordings"]] == ["skipped", "skipped", "failed"]
    assert (out / "rec_D1_sequence" / "tracking.npz").stat().st_mtime_ns == stamp

    # a recording cut off mid-run (no summary, no record, its last chunk lost) continues where it stopped
    rec = out / "rec_D2_sequence"
    for f in ("summary.json", "track_many.task.json", "chunks/chunk_00002.npz"):
        (rec / f).unlink()
    assert _run(inputs, out) == 1
    doc = json.loads((out / "track_many.json").read_text())
    assert [r["status"] for r in doc["recordings"]] == ["skipped", "done", "failed"]
    assert json.loads((rec / "summary.json").read_text())["resumed_at_position"] == 10
    assert_same_tracking(rec, reference["D2"])


def test_force_and_usage(inputs, tmp_path, capsys):
    (inputs["root"] / "one.txt").write_text("rec_D1/sequence\n")
    base = ["track-many", str(inputs["root"] / "one.txt"), "--out", str(tmp_path / "o"), "--no-progress",
            "--overlay-frames", "0"]
    assert main(base) == 2  # no database for the line
    assert "names no database" in capsys.readouterr().err
    args = [*base, "--actor", str(inputs["actor"]), "--db", str(inputs["db"])]
    assert main(args) == 0
    assert main(args) == 0 and "skipped" in capsys.readouterr().out
    assert main([*args, "--force"]) == 0 and "1 run, 0 skipped" in capsys.readouterr().out


@pytest.mark.slow
def test_batch_on_ray_matches_local(local_ray, inputs, reference, tmp_path):
    out = tmp_path / "ray"
    assert _run(inputs, out, "--executor", "ray", "--workers", "2") == 1
    doc = json.loads((out / "track_many.json").read_text())
    assert [r["status"] for r in doc["recordings"]] == ["done", "done", "failed"] and doc["executor"] == "ray"
    assert_same_tracking(out / "rec_D1_sequence", reference["D1"])
    assert_same_tracking(out / "rec_D2_sequence", reference["D2"])

"""``torchtrack build-db`` with several actors: one database per actor, equal to a direct
``PoseDatabase.build`` (the reference); a missing actor file is reported while the others are
built; re-running keeps finished databases and rebuilds the one whose actor file changed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from torchtrack.cli import main
from torchtrack.errors import TorchtrackError
from torchtrack.scale.database_tasks import actor_stem, database_paths

SMALL = ["--size", "300", "--library-seconds", "5", "--no-mocap", "--index", "flat", "--no-progress"]


def test_paths():
    assert actor_stem("runs/me.actor.npz") == "me" and actor_stem("M1") == "M1" and actor_stem("x/p.npz") == "p"
    assert [p.name for p in database_paths(["M1", "a/F1.actor.npz"], "dbs")] == ["M1.posedb.npz", "F1.posedb.npz"]
    assert str(database_paths(["M1"], "x/m.posedb.npz")[0]) == "x/m.posedb.npz"
    with pytest.raises(TorchtrackError, match="same database file"):
        database_paths(["a/M1.actor.npz", "b/M1.actor.npz"], "dbs")
    with pytest.raises(TorchtrackError, match="output folder"):
        database_paths(["M1", "F1"], "x.npz")


def test_several_actors(body_model, tmp_path, capsys):
    from torchtrack.body import Actor
    from torchtrack.track import PoseDatabase

    f1 = Actor.benchmark(body_model, "F1").save(tmp_path / "f1.actor.npz")
    out = tmp_path / "dbs"
    args = ["build-db", "M1", str(f1), str(tmp_path / "nobody.actor.npz"), "--out", str(out), *SMALL]
    assert main(args) == 1
    text = capsys.readouterr()
    assert "FAILED database of actor" in text.out and "nobody.actor.npz not found" in text.out
    assert "1 of 3 databases failed" in text.err
    f1_actor = Actor.load(f1, body_model)
    ref = PoseDatabase.build(body_model, f1_actor, size=300, library_seconds=5.0, mocap=False, index="flat",
                             progress=False)
    got = PoseDatabase.load(out / "f1.posedb.npz", body_model, f1_actor)
    assert np.array_equal(got.poses.numpy(), ref.poses.numpy())
    assert np.array_equal(got.features.numpy(), ref.features.numpy())
    assert PoseDatabase.load(out / "M1.posedb.npz", body_model, Actor.benchmark(body_model, "M1")).size == 300

    stamp = (out / "M1.posedb.npz").stat().st_mtime_ns
    Actor.benchmark(body_model, "F2").save(f1)  # the actor file changes: its database is rebuilt
    assert main(args[:3] + args[4:]) == 0
    text = capsys.readouterr().out
    assert "0 failed" in text and "1 run, 1 skipped" in text
    assert (out / "M1.posedb.npz").stat().st_mtime_ns == stamp
    rec = json.loads((out / ".f1.posedb.npz.task.json").read_text())
    assert rec["result"]["actor"] == "F2"

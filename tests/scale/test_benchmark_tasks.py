"""The benchmark as per-clip tasks gives the report of the in-process benchmark loop
(``run_benchmark``, the independent reference), bit for bit in every deterministic number and
picture, on the local executor and on a local Ray with two CPUs; a failing clip is reported with
its actor and difficulty while the others complete; ``resume`` skips the finished clips."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchtrack.evaluate import benchmark as bm
from torchtrack.runtime import torch_threads
from torchtrack.scale import LocalExecutor, RayExecutor
from torchtrack.scale import benchmark_tasks as bt
from torchtrack.scale.executor import finished

TRACKERS = ("oracle", "trivial")
TIMING_KEYS = ("fps", "step_time_s", "setup_time_s", "eval_time_s")
DETERMINISTIC_TABLES = ("surface_mm", "joint_mm", "joint_plain_mm", "lost_frames")


def _reduced() -> bm.BenchmarkConfig:
    """The quick benchmark cut down for the default suite: M1, D1 and D4, 0.5 s clips (surface error on
    frames 0, 5, 10), both clips with distance images."""
    return bm.BenchmarkConfig.quick(difficulties=("D1", "D4"), seconds=0.5, surface_every=5)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("scale_clip_cache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache):
    """The report of run_benchmark itself (one torch thread, as every task runs)."""
    out = tmp_path_factory.mktemp("reference")
    with torch_threads(1):
        bm.run_benchmark(bm.tracker_factories(TRACKERS, quick=True), config=_reduced(), cache_dir=cache, out=out,
                         progress=False)
    return out


def _numbers(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def assert_same_report(out: Path, ref: Path) -> None:
    """Every deterministic number and the distance-image pictures equal the reference's, bit for bit."""
    a, b = _numbers(out), _numbers(ref)
    for key in DETERMINISTIC_TABLES:
        assert a["tables"][key] == b["tables"][key], key
    assert a["per_joint_mm"] == b["per_joint_mm"]
    assert len(a["results"]) == len(b["results"])
    for ra, rb in zip(a["results"], b["results"]):
        assert {k: v for k, v in ra.items() if k not in TIMING_KEYS} == \
               {k: v for k, v in rb.items() if k not in TIMING_KEYS}
    assert a["files"] == b["files"] and a["images"] == b["images"]
    assert [{k: c[k] for k in ("actor", "difficulty", "frames", "foreground_points_mean")} for c in a["clips"]] == \
           [{k: c[k] for k in ("actor", "difficulty", "frames", "foreground_points_mean")} for c in b["clips"]]
    for f in a["files"]:
        if f.startswith("images/"):
            assert (out / f).read_bytes() == (ref / f).read_bytes(), f
    md = (out / "report.md").read_text()
    sections = md[md.index("## Surface"):md.index("## Tracker frame rate")]
    ref_md = (ref / "report.md").read_text()
    assert sections == ref_md[ref_md.index("## Surface"):ref_md.index("## Tracker frame rate")]


def test_config_round_trip():
    cfg = dataclasses_replace_noise(_reduced())
    assert bt.config_from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def dataclasses_replace_noise(cfg):
    import dataclasses

    return dataclasses.replace(cfg, noise=dataclasses.replace(cfg.noise, quantise=False), view="pitch-15",
                               camera_known=False)


def test_clip_result_file_round_trip(tmp_path, reference, cache):
    """save/load keep every tensor of a ClipResult bit for bit."""
    with torch_threads(1):
        bench = bm.run_benchmark(bm.tracker_factories(TRACKERS, quick=True), config=_reduced(), difficulties=["D1"],
                                 cache_dir=cache, progress=False)
    img = bench.images[0]
    path = bt.save_clip_results(tmp_path / "r.npz", bench.results, {k: img[k] for k in img if k not in ("actor", "difficulty")})
    back, image = bt.load_clip_results(path)
    for r, s in zip(bench.results, back):
        assert (r.tracker, r.actor, r.difficulty, r.num_frames, r.surface_mean, r.fps) == \
               (s.tracker, s.actor, s.difficulty, s.num_frames, s.surface_mean, s.fps)
        assert torch.equal(r.tracked_poses, s.tracked_poses)
        assert torch.equal(r.surface_per_frame.nan_to_num(-1), s.surface_per_frame.nan_to_num(-1))
        assert torch.equal(r.joint.per_frame.nan_to_num(-1), s.joint.per_frame.nan_to_num(-1))
        assert torch.equal(r.joint.normalised, s.joint.normalised) and r.joint.joint_names == s.joint.joint_names
    assert image["frame"] == img["frame"] and set(image["maps"]) == set(TRACKERS)
    assert torch.equal(image["vertices"]["oracle"], img["vertices"]["oracle"])


def test_local_executor_matches_run_benchmark(reference, cache, tmp_path):
    bench, report = bt.run_benchmark_tasks(LocalExecutor(progress=False), TRACKERS, _reduced(), tmp_path, cache,
                                           quick=True, progress=False)
    assert [o.status for o in report.outcomes] == ["done", "done"]
    assert_same_report(tmp_path, reference)


def test_ray_executor_matches_run_benchmark(local_ray, reference, cache, tmp_path):
    ex = RayExecutor(workers=2, retries=0)
    try:
        bench, report = bt.run_benchmark_tasks(ex, TRACKERS, _reduced(), tmp_path, cache, quick=True, progress=False)
    finally:
        ex.close()
    assert [o.status for o in report.outcomes] == ["done", "done"]
    assert len({o.worker for o in report.outcomes}) == 2, "the two clips ran on two Ray workers"
    assert_same_report(tmp_path, reference)


def test_failing_clip_is_reported_and_resume_skips_finished(reference, cache, tmp_path, monkeypatch):
    real = bt.clip_task

    def flaky(**kw):
        if kw["difficulty"] == "D4":
            raise RuntimeError("simulated failure")
        return real(**kw)

    monkeypatch.setattr(bt, "clip_task", flaky)  # the local executor resolves the task function by name
    bench, report = bt.run_benchmark_tasks(LocalExecutor(progress=False), TRACKERS, _reduced(), tmp_path, cache,
                                           quick=True, progress=False)
    assert [o.status for o in report.outcomes] == ["done", "failed"]
    assert report.failed[0].label == "benchmark clip M1 D4 (trackers oracle, trivial)"
    assert "simulated failure" in report.failed[0].error
    tab = _numbers(tmp_path)["tables"]["surface_mm"]
    ref = _numbers(reference)["tables"]["surface_mm"]
    assert tab["oracle"]["M1"]["D1"] == ref["oracle"]["M1"]["D1"] and tab["oracle"]["M1"]["D4"] is None
    run = json.loads((tmp_path / "tasks" / "run.json").read_text())
    assert [t["status"] for t in run["tasks"]] == ["done", "failed"] and run["tasks"][1]["input"].endswith("trivial)")

    monkeypatch.setattr(bt, "clip_task", real)
    d1 = next(tmp_path.glob("tasks/clip_M1_D1_*.npz"))
    stamp = d1.stat().st_mtime_ns
    bench, report = bt.run_benchmark_tasks(LocalExecutor(progress=False), TRACKERS, _reduced(), tmp_path, cache,
                                           quick=True, resume=True, progress=False)
    assert [o.status for o in report.outcomes] == ["skipped", "done"]
    assert d1.stat().st_mtime_ns == stamp
    assert_same_report(tmp_path, reference)
    # without resume the earlier records are dropped: every clip is evaluated again
    tasks = bt.benchmark_tasks(TRACKERS, _reduced(), tmp_path, cache, quick=True)
    assert [finished(t) for t in tasks] == [None, None]


@pytest.mark.slow
def test_quick_benchmark_on_ray_matches_local(local_ray, tmp_path):
    """The full quick benchmark (M1, D1-D4, 2 s clips): Ray with two workers vs the local executor."""
    from torchtrack.cli import main

    common = ["benchmark", "--quick", "--cache", str(tmp_path / "cache"), "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--executor", "ray", "--workers", "2"]) == 0
    assert_same_report(tmp_path / "ray", tmp_path / "local")
    assert len(_numbers(tmp_path / "ray")["results"]) == 8

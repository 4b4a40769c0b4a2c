"""The demo's quick mode writes a complete report with plausible, finite numbers."""

import json
import math

import pytest

from torchtrack.cli import main

EXPECTED_FILES = ["summary.md", "summary.json", "calibration_front.png", "calibration_back.png",
                  "actor.actor.npz", "fitted_mesh.ply", "shape_error.png", "personalised.db.npz",
                  "overlay_strip.png", "surface_error_curves.png", "joint_error_curves.png"]


def _has_rerun() -> bool:
    import importlib.util

    return importlib.util.find_spec("rerun") is not None


@pytest.fixture(scope="module")
def demo_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    extra = ["--rerun", str(out / "track.rrd")] if _has_rerun() else []
    assert main(["demo", "--quick", "--out", str(out), *extra]) == 0
    return out


def test_demo_rerun_recording_verifies(demo_report):
    """`demo --rerun` writes the personalised track as an .rrd that `rerun rrd verify` accepts."""
    import os
    import shutil
    import subprocess

    exe = shutil.which("rerun")
    if not _has_rerun() or exe is None:
        pytest.skip("the viewer extra (rerun-sdk) is not installed")
    path = demo_report / "track.rrd"
    env = dict(os.environ, RERUN_ANALYTICS="0")
    v = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120, env=env)
    assert v.returncode == 0 and "verified without error" in v.stderr + v.stdout, v.stderr
    stats = subprocess.run([exe, "rrd", "stats", str(path)], capture_output=True, text=True, timeout=120, env=env)
    for entity in ("/world/camera/depth", "/world/cloud", "/world/skeleton/joints", "/tracking/confidence"):
        assert f"{entity}:" in stats.stdout, entity


def test_demo_writes_every_file(demo_report):
    summary = json.loads((demo_report / "summary.json").read_text())
    for name in EXPECTED_FILES + summary["files"]:
        path = demo_report / name
        assert path.is_file() and path.stat().st_size > 0, name
    assert len([f for f in summary["files"] if f.startswith("distance_map_")]) == 3


def test_demo_numbers_are_finite_and_plausible(demo_report):
    n = json.loads((demo_report / "summary.json").read_text())["numbers"]
    assert all(math.isfinite(v) for v in n.values()), n
    # ranges the benchmarks measured (README): shape 3.9-5.3 mm over the five actors (target 8);
    # ours 6-20 mm joint error and 19-22 mm surface error on D1-D4, with the sensor's noise floor
    # (the oracle) at about 17 mm; quick-mode measurement: 3.9, 12.8 and 20.8 mm
    assert 0 < n["shape_error_mm"] < 8
    assert n["shape_floor_13_mm"] < n["shape_error_mm"] + 1e-6
    assert 0 < n["ours_joint_error_mm"] < 30 and 0 < n["baseline_joint_error_mm"] < 80
    assert 10 < n["ours_surface_error_mm"] < 30
    assert n["ours_fps"] > 0 and n["db_personalised_build_s"] > 0
    text = (demo_report / "summary.md").read_text()
    assert f"{n['ours_joint_error_mm']:.1f} mm" in text

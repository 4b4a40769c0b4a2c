"""Rerun output: an .rrd written from a short clip of tracking results is accepted by
`rerun rrd verify` and holds every entity on the frame and time timelines; the foreground
cloud against a brute-force reference."""

import os
import shutil
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at

ENTITIES = ("/world/camera", "/world/camera/depth", "/world/cloud", "/world/skeleton/joints",
            "/world/skeleton/bones", "/world/mesh", "/tracking/confidence", "/tracking/lost", "/tracking/events")


def rerun_cli():
    pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is not installed")
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun command line is not on PATH")
    return exe


def check_rrd(path, entities=ENTITIES):
    """`rerun rrd verify` passes and `rerun rrd stats` lists the entities and both timelines."""
    exe = rerun_cli()
    env = dict(os.environ, RERUN_ANALYTICS="0")
    v = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120, env=env)
    assert v.returncode == 0 and "verified without error" in v.stderr + v.stdout, v.stderr
    stats = subprocess.run([exe, "rrd", "stats", str(path)], capture_output=True, text=True, timeout=120, env=env)
    assert stats.returncode == 0, stats.stderr
    for e in entities:
        assert f"{e}:" in stats.stdout, f"{e} missing from {path}"
    assert "\nframe:" in stats.stdout and "\ntime:" in stats.stdout
    return stats.stdout


@pytest.fixture()
def camera():
    return camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


def _result(camera, lost=False):
    jc = np.stack([np.linspace(-0.2, 0.2, 51), np.linspace(-0.8, 0.8, 51), np.full(51, 2.5)], 1)
    joints = camera.camera_to_world(torch.from_numpy(jc)).float()
    return SimpleNamespace(joints=joints, vertices=joints.repeat(3, 1), T_cam_from_world=camera.T_cam_from_world,
                           lost=lost, confidence=0.2 if lost else 0.9)


def test_rrd_from_a_short_clip_verifies(tmp_path, camera):
    rerun_cli()
    from torchtrack.viz import RerunConfig, RerunLogger

    depth = torch.full(camera.shape, 3.6)
    depth[40:200, 130:190] = 2.5
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    bones = [(j, j - 1) for j in range(1, 51)]
    out = tmp_path / "clip.rrd"
    with RerunLogger(camera, faces, bones, path=out, config=RerunConfig(mesh_every=3)) as lg:
        for i in range(8):
            lg.log_frame(i, 10.0 + i / 30, depth, _result(camera, lost=i == 5), "no_person" if i == 5 else "")
        assert not out.exists()  # written beside, moved into place on close
    assert out.exists() and not list(tmp_path.glob(".*.tmp"))
    check_rrd(out)


def test_foreground_points_against_brute_force(camera):
    from torchtrack.viz import foreground_points

    g = torch.Generator().manual_seed(0)
    depth = 2.0 + 2.0 * torch.rand(camera.shape, generator=g)
    depth[::7, ::5] = 0.0
    jc = np.stack([np.linspace(-0.3, 0.3, 51), np.linspace(-0.6, 0.6, 51), np.linspace(2.4, 2.8, 51)], 1)
    got = foreground_points(depth, camera, jc, stride=2, radius=0.3)
    pts = (depth[..., None] * camera.pixel_rays())[::2, ::2].reshape(-1, 3).numpy()
    pts = pts[depth[::2, ::2].reshape(-1).numpy() > 0]
    near = np.linalg.norm(pts[:, None] - jc[None].astype(np.float32), axis=2).min(1) < 0.3
    assert len(got) == near.sum() > 100
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(pts[near], axis=0), atol=1e-6)

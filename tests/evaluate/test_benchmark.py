"""The synthetic benchmark: metric calibration by the reference trackers, report, cache, registry.

The oracle's surface error is compared with an independent prediction from the Kinect v1
noise formula (Nguyen et al. 2012, written out here, not taken from the noise module): for
each body pixel of a clean render, a depth error eps with sigma_z(z, theta) (plus disparity
quantisation and millimetre rounding where the benchmark applies them) moves the point
along its ray r (z component 1) by eps * r, i.e. |eps| * |n . r| off the true surface's
tangent plane (n the face normal). The prediction ignores lateral jitter and dropout, so
with full noise it is compared within 2 mm, with axial noise only within 0.5 mm.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os

import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.evaluate import benchmark as bm
from torchtrack.evaluate.reference_trackers import OracleTracker, oracle_factory
from torchtrack.sensor.noise import KinectV1Noise
from torchtrack.sensor.render import render_depth

AXIAL_ONLY = KinectV1Noise(lateral_sigma_px=0.0, quantise=False, shadows=False, edge_dropout_prob=0.0,
                           grazing_start_deg=90.0)


pytestmark = pytest.mark.usefixtures("one_thread")  # the exact closest-point search: many small kernels


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("bench_cache")


def _config(noise=None, **kw) -> bm.BenchmarkConfig:
    """M1 D1, 1 s at 320x240, surface error on frames 0, 6, ..., 24."""
    base = dict(difficulties=("D1",), seconds=1.0, surface_every=6, image_clips=0)
    return bm.BenchmarkConfig.quick(**{**base, **kw}, **({} if noise is None else {"noise": noise}))


def _oracle(cfg, cache):
    return bm.run_benchmark({"oracle": oracle_factory}, config=cfg, cache_dir=cache, progress=False).results[0]


def _predicted_surface_error(cfg: bm.BenchmarkConfig, quantise: bool, draws: int = 4) -> float:
    """Mean over the evaluated frames of the predicted 97% quantile (metres); see the module docstring."""
    model = bm._model()
    actor = bm.Actor.benchmark(model, cfg.actors[0])
    motion = bm.actor_motion(model, actor, cfg.difficulties[0], bm.EVAL_TAKE, cfg.seconds, cfg.seed, cfg.fps)
    frames = list(range(0, motion.num_frames, cfg.surface_every))
    cam = cfg.camera()
    with torch.no_grad():
        verts = model.pose_rest(actor.rest_vertices[None], motion.poses[frames]).vertices
        ren = render_depth(verts, model.faces, cam)
    R = cam.T_cam_from_world[:3, :3].float()
    rays = cam.pixel_rays()
    gen = torch.Generator().manual_seed(123)
    per_frame = []
    for i in range(len(frames)):
        m = ren.face_index[i] >= 0
        z = ren.depth[i][m].double()
        tri = verts[i][model.faces[ren.face_index[i][m]]]
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n = (n / n.norm(dim=-1, keepdim=True)) @ R.T
        r = rays[m]
        n_dot_r = (n * r).sum(-1).abs().double()
        theta = torch.acos((n_dot_r / r.norm(dim=-1).double()).clamp(0, 1)).clamp(max=math.radians(89))
        sigma = (0.0012 + 0.0019 * (z - 0.4) ** 2
                 + 0.0001 / z.sqrt() * theta ** 2 / (math.pi / 2 - theta) ** 2)
        fb = 580.0 * 0.075
        qs = []
        for _ in range(draws):
            if quantise:  # sigma_z describes quantised depth: the Gaussian part is smaller (Sheppard)
                step = z ** 2 / (8 * fb)
                g = (sigma ** 2 - step ** 2 / 12).clamp(min=0).sqrt()
                noisy = z + g * torch.randn(z.shape, generator=gen, dtype=torch.float64)
                noisy = fb / (torch.round(fb / noisy * 8) / 8)
            else:
                noisy = z + sigma * torch.randn(z.shape, generator=gen, dtype=torch.float64)
            noisy = torch.round(noisy * 1000) / 1000
            qs.append(torch.quantile((noisy - z).abs() * n_dot_r, 0.97))
        per_frame.append(torch.stack(qs).mean())
    return float(torch.stack(per_frame).mean())


# ------------------------------------------------------------------------ oracle = noise floor
def test_oracle_noise_free_adds_no_error(cache):
    r = _oracle(_config(KinectV1Noise.noise_free()), cache)
    # Only the millimetre storage remains: |eps| <= 0.5 mm along z, |r| <= 1.21 at the image corners.
    assert 0.0 < r.surface_mean <= 0.5e-3 * 1.21
    assert float(r.joint.mean) < 1e-6 and float(r.joint.mean_plain) < 1e-6


def test_oracle_axial_noise_matches_formula(cache):
    cfg = _config(AXIAL_ONLY)
    r = _oracle(cfg, cache)
    predicted = _predicted_surface_error(cfg, quantise=False)
    assert abs(r.surface_mean - predicted) < 0.5e-3, (r.surface_mean, predicted)


def test_oracle_full_kinect_noise_matches_formula(cache):
    cfg = _config()
    r = _oracle(cfg, cache)
    predicted = _predicted_surface_error(cfg, quantise=True)
    assert abs(r.surface_mean - predicted) < 2e-3, (r.surface_mean, predicted)
    # Below the 97% quantile of |N(0, sigma_z(2.6 m))| = 2.17 sigma (the tilt of the body only lowers it).
    sigma = 0.0012 + 0.0019 * 2.2 ** 2
    assert r.surface_mean < 2.17 * sigma
    assert float(r.joint.mean) < 1e-6


def test_explicit_vertices_equal_pose_fallback(cache):
    cfg = _config(surface_every=15)

    class WithVertices(OracleTracker):
        def step(self, depth):
            res = super().step(depth)
            v = bm._model().pose_rest(self.actor.rest_vertices[None], res.pose[None], normals=False).vertices[0]
            return bm.FrameResult(res.pose, res.joints, v)

    a = _oracle(cfg, cache)
    b = bm.run_benchmark({"v": lambda clip: WithVertices(clip.ground_truth)}, config=cfg, cache_dir=cache,
                         progress=False).results[0]
    assert torch.allclose(a.surface_per_frame, b.surface_per_frame, equal_nan=True, atol=1e-7)


# ------------------------------------------------------------------------ end to end via the CLI
def _cli(args):
    from torchtrack.cli import benchmark as cli

    p = argparse.ArgumentParser()
    cli.add_parser(p.add_subparsers())
    a = p.parse_args(["benchmark", *args])
    return a.func(a)


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("report")
    args = ["--quick", "--difficulties", "D1,D4", "--seconds", "1", "--surface-every", "15", "--out", str(out),
            "--cache", str(cache)]
    assert _cli(args) == 0
    first = json.loads((out / "results.json").read_text())
    stamps = {c["file"]: (os.stat(c["file"]).st_mtime_ns, os.path.getsize(c["file"])) for c in first["clips"]}
    assert _cli(args) == 0
    second = json.loads((out / "results.json").read_text())
    return out, first, second, stamps


def test_quick_report_files_and_numbers(quick_runs):
    out, first, _, _ = quick_runs
    for f in first["files"]:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert any(f.startswith("images/") for f in first["files"])
    assert any(f.startswith("curves/") for f in first["files"])
    md = (out / "report.md").read_text()
    assert "Surface tracking error" in md and "| M1 | trivial |" in md
    for key in ("surface_mm", "joint_mm", "joint_plain_mm", "fps"):
        for t in ("oracle", "trivial"):
            row = first["tables"][key][t]["M1"]
            assert all(math.isfinite(row[d]) for d in ("D1", "D4", "mean")), (key, t, row)
    for r in first["results"]:
        assert len(r["joint_per_frame_mm"]) == r["frames"] == 30
        assert all(v is not None for v in r["surface_per_frame_mm"])


def test_trivial_is_the_ceiling(quick_runs):
    tab = quick_runs[1]["tables"]
    for d in ("D1", "D4"):
        oracle, trivial = tab["surface_mm"]["oracle"]["M1"][d], tab["surface_mm"]["trivial"]["M1"][d]
        assert trivial > 4 * oracle and trivial > 60.0
        assert tab["joint_plain_mm"]["trivial"]["M1"][d] > 50.0
        assert tab["joint_mm"]["oracle"]["M1"][d] < 1e-3


def test_cache_is_reused(quick_runs):
    _, first, second, stamps = quick_runs
    assert all(c["cache_hit"] for c in second["clips"])
    assert second["timings_s"]["render_s"] == 0.0
    for f, (mtime, size) in stamps.items():
        assert (os.stat(f).st_mtime_ns, os.path.getsize(f)) == (mtime, size)
    assert [r["surface_mm"] for r in first["results"]] == [r["surface_mm"] for r in second["results"]]


def test_cache_key_follows_settings(cache):
    model = bm._model()
    actor = bm.Actor.benchmark(model, "M1")
    cfg = _config()
    poses = torch.zeros(3, 31)
    keys = {bm._clip_digest(c, model, actor, "D1", poses) for c in
            (cfg, dataclasses.replace(cfg, noise=AXIAL_ONLY), dataclasses.replace(cfg, preset="kinect_v1"),
             dataclasses.replace(cfg, seed=1))}
    assert len(keys) == 4
    assert bm._clip_digest(cfg, model, actor, "D1", poses + 0.01) not in keys


# ------------------------------------------------------------------------ interface details
def test_clip_info_extras(cache):
    cfg = _config(surface_every=30)
    seen = {}

    def factory(clip):
        seen["db"] = clip.database_motions()
        seen["calib"] = clip.calibration_depth()
        seen["gt"] = clip.ground_truth
        return OracleTracker(clip.ground_truth)

    bm.run_benchmark({"x": factory}, config=cfg, cache_dir=cache, progress=False)
    assert set(seen["db"]) == set(bm.DIFFICULTIES)
    take1 = seen["db"]["D1"].poses
    assert take1.shape[1] == 31 and not torch.allclose(take1[:30], seen["gt"].pose)
    calib = seen["calib"]
    assert calib.shape == (2, 240, 320)
    centre = calib[:, 100:140, 150:170]
    assert bool(((centre > 2.3) & (centre < 2.9)).any(dim=(1, 2)).all())


def test_registry_errors(monkeypatch):
    with pytest.raises(TorchtrackError, match="unknown tracker 'nope'"):
        bm.load_tracker_builder("nope")
    monkeypatch.setitem(bm.TRACKERS, "ours", "torchtrack.track.no_such_module:benchmark_factory")
    with pytest.raises(TorchtrackError, match="tracker 'ours' is registered as"):
        bm.tracker_factories(["ours"])
    assert set(bm.tracker_factories(["oracle", "trivial"])) == {"oracle", "trivial"}


def test_bad_tracker_result_is_reported(cache):
    class Bad(OracleTracker):
        def step(self, depth):
            return bm.FrameResult(torch.zeros(30), torch.zeros(51, 3))

    with pytest.raises(TorchtrackError, match="pose \\(30,\\)"):
        bm.run_benchmark({"bad": lambda clip: Bad(clip.ground_truth)}, config=_config(surface_every=30),
                         cache_dir=cache,
                         progress=False)


def test_bad_settings_are_refused():
    with pytest.raises(TorchtrackError, match="unknown actor"):
        bm.BenchmarkConfig(actors=("X9",))
    with pytest.raises(TorchtrackError, match="unknown camera preset"):
        bm.BenchmarkConfig(preset="nope")

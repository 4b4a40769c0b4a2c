"""Output smoothing: presets, the filter's lag against the first-order theory, restarts, chunking,
and that ``track --smooth`` never smooths the tracker's own state."""

import math

import numpy as np
import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.export.smoothing import SMOOTHING_PRESETS, OutputSmoother, rest_lag_s, smoothing_preset

from .conftest import track


def test_presets_and_off_is_the_identity():
    assert set(SMOOTHING_PRESETS) == {"off", "default", "strong"}
    assert rest_lag_s(smoothing_preset("off")) == 0.0
    assert rest_lag_s(smoothing_preset("default")) == pytest.approx(1 / (2 * math.pi * 3.0))
    q = torch.randn(31)
    assert OutputSmoother(smoothing_preset("off"))(q, "local", 1 / 30) is q
    with pytest.raises(TorchtrackError, match="unknown smoothing"):
        smoothing_preset("heavy")


@pytest.mark.parametrize("preset", ["default", "strong"])
def test_lag_on_a_ramp_is_the_first_order_time_constant(preset):
    """A ramp of speed v: the filter settles at the lag tau = 1 / (2 pi fc) of its first-order
    low-pass at the speed-raised cut-off fc = min_cutoff + beta s. (The tracker's filter takes the
    speed s from the last *filtered* value, s = (v dt + v tau) / dt, not from the last input as in
    Casiez et al.; the fixed point of the two equations is the expected lag.)"""
    cfg, dt, v = smoothing_preset(preset), 1 / 30, 0.2
    sm = OutputSmoother(cfg)
    t = np.arange(300) * dt
    out = np.array([float(sm(torch.tensor([v * ti], dtype=torch.float64), "local", dt)[0]) for ti in t])
    lag = (v * t[-1] - out[-1]) / v
    tau = 1 / (2 * math.pi * cfg.min_cutoff)
    for _ in range(100):
        tau = 1 / (2 * math.pi * (cfg.min_cutoff + cfg.beta * v * (dt + tau) / dt))
    assert lag == pytest.approx(tau, rel=0.01)
    assert lag < rest_lag_s(cfg)  # faster motion, less lag


def test_jitter_is_reduced_and_a_restart_takes_the_new_pose():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(0, 0.01, (60, 31)))
    sm = OutputSmoother(smoothing_preset("default"))
    y = torch.stack([sm(x[t], "local", 1 / 30) for t in range(60)])
    acc = lambda a: (a[2:] - 2 * a[1:-1] + a[:-2]).abs().mean()  # noqa: E731
    assert acc(y) < 0.5 * acc(x)
    z = sm(x[0] + 1.0, "database", 1 / 30)  # not a continuation of the local track
    assert torch.equal(z, x[0] + 1.0)


def test_chunked_smoothing_equals_smoothing_the_whole_run(body_model, m1, export_clip):
    from torchtrack.export.results import ChunkSmoother

    _, q, joints = export_clip
    T = q.shape[0]
    a = {"pose": q.numpy(), "joints": joints.astype(np.float32), "timestamps": np.arange(T) / 30.0,
         "source": np.array(["local"] * T), "T_cam_from_world_per_frame": np.tile(np.eye(4), (T, 1, 1)),
         "frames": np.arange(T)}
    whole = ChunkSmoother(body_model, m1, "default")(a)
    cs = ChunkSmoother(body_model, m1, "default")
    parts = [cs({k: v[s] for k, v in a.items()}) for s in (slice(0, 5), slice(5, T))]
    for key in ("pose", "joints", "joints_camera"):
        assert np.allclose(np.concatenate([p[key] for p in parts]), whole[key], atol=1e-6)
    with torch.no_grad():
        ref = body_model.pose_rest(m1.rest_vertices[None], torch.from_numpy(whole["pose"]), normals=False).joints
    assert np.abs(whole["joints"] - ref.numpy()).max() < 1e-5  # joints follow the smoothed pose


def test_track_smooth_filters_the_outputs_but_not_the_tracker(export_inputs, tracked, tmp_path, body_model, m1):
    from torchtrack.export.smoothing import smooth_sequence

    _, raw = tracked
    out = tmp_path / "smooth"
    assert track(export_inputs, out, "--smooth", "default", "--chunk", "5") == 0
    with np.load(out / "tracking.npz", allow_pickle=False) as z:
        got = {k: z[k] for k in z.files}
    chunks = [np.load(p, allow_pickle=False) for p in sorted((out / "chunks").glob("chunk_*.npz"))]
    inner = np.concatenate([c["pose"] for c in chunks])
    assert np.array_equal(inner, raw["pose"])  # the tracker ran exactly as without smoothing
    assert not np.allclose(got["pose"], raw["pose"])
    q, J = smooth_sequence(body_model, m1.rest_vertices, torch.from_numpy(raw["pose"]), raw["source"],
                           raw["timestamps"], smoothing_preset("default"), torch.from_numpy(raw["joints"]))
    assert np.allclose(got["pose"], q.numpy(), atol=1e-6) and np.allclose(got["joints"], J.numpy(), atol=1e-5)

import math

import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.evaluate import calibrate, rigid_transform, shift_trajectory, temporal_calibration


def _trajectory(t: torch.Tensor) -> torch.Tensor:
    """A smooth, non-periodic 3-D path sampled at (fractional) frame times t (T,), metres."""
    s = t / 30.0
    return torch.stack([0.4 * torch.sin(1.3 * s) + 0.1 * torch.sin(5.1 * s),
                        0.3 * torch.cos(0.7 * s) * torch.sin(2.3 * s),
                        1.0 + 0.2 * torch.sin(3.7 * s + 0.5 * torch.sin(0.9 * s))], dim=-1)


def _random_rotation(gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    return q * torch.sign(torch.linalg.det(q))


@pytest.mark.parametrize("lag", [7.0, -12.0, 4.4, -2.7])
def test_temporal_lag_recovered_under_noise(lag):
    gen = torch.Generator().manual_seed(0)
    fps, T = 30.0, 600
    t = torch.arange(T, dtype=torch.float64)
    reference = _trajectory(t)
    # other shows each event `lag` frames later: other[t] = reference(t - lag); another
    # spatial frame and 2 mm position noise.
    R, shift = _random_rotation(gen), torch.tensor([0.5, -2.0, 0.3], dtype=torch.float64)
    other = _trajectory(t - lag) @ R.T + shift + 0.002 * torch.randn(T, 3, generator=gen, dtype=torch.float64)
    cal = temporal_calibration(reference, other, fps, max_lag=40, smooth=5)
    assert abs(cal.lag_frames - lag) < 1.0
    assert math.isclose(cal.lag_seconds, cal.lag_frames / fps)
    assert cal.peak_correlation > 0.9
    # Without noise the parabolic refinement gets the fractional part.
    clean = temporal_calibration(reference, _trajectory(t - lag) @ R.T, fps, max_lag=40)
    assert abs(clean.lag_frames - lag) < 0.1
    assert clean.integer_lag == round(lag)


def test_temporal_several_joints_and_validation():
    gen = torch.Generator().manual_seed(1)
    t = torch.arange(400, dtype=torch.float64)
    ref = torch.stack([_trajectory(t), _trajectory(1.7 * t + 40) * 0.5], dim=1)  # (T, 2, 3)
    lag = 9
    other = torch.stack([_trajectory(t - lag), _trajectory(1.7 * (t - lag) + 40) * 0.5], dim=1)
    other = other + 0.003 * torch.randn(other.shape, generator=gen, dtype=torch.float64)
    assert abs(temporal_calibration(ref, other, 30.0, smooth=5).lag_frames - lag) < 1.0
    with pytest.raises(TorchtrackError):
        temporal_calibration(ref, other[:, :1], 30.0)


def test_rigid_transform_recovered_under_noise():
    gen = torch.Generator().manual_seed(2)
    R = _random_rotation(gen)
    tr = torch.tensor([1.2, -0.4, 2.5], dtype=torch.float64)
    src = torch.rand(500, 3, generator=gen, dtype=torch.float64) * 2 - 1
    noise = 0.002 * torch.randn(500, 3, generator=gen, dtype=torch.float64)
    dst = src @ R.T + tr + noise
    fit = rigid_transform(src, dst)
    angle = torch.arccos(((torch.trace(fit.rotation.T @ R) - 1) / 2).clamp(-1, 1))
    assert math.degrees(float(angle)) < 0.1
    assert float((fit.translation - tr).norm()) < 1e-3
    assert abs(float(torch.linalg.det(fit.rotation)) - 1) < 1e-12
    # The RMS residual is the noise level (3-D RMS of 2 mm per axis ~ 3.46 mm).
    assert abs(float(fit.rms) - 0.002 * math.sqrt(3)) < 3e-4
    homogeneous = torch.cat([src, torch.ones(500, 1, dtype=torch.float64)], 1) @ fit.matrix().T
    assert torch.allclose(homogeneous[:, :3], src @ R.T + tr, atol=1e-2)
    assert torch.allclose(homogeneous[:, :3], fit.apply(src), atol=1e-12)
    # Exact data: exact answer.
    exact = rigid_transform(src, src @ R.T + tr)
    assert torch.allclose(exact.rotation, R, atol=1e-12) and float(exact.rms) < 1e-12


def test_rigid_transform_reflection_safe_and_weighted():
    gen = torch.Generator().manual_seed(3)
    src = torch.randn(200, 3, generator=gen, dtype=torch.float64)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    fit = rigid_transform(src, src @ mirror.T)  # a reflection is not a rotation
    assert abs(float(torch.linalg.det(fit.rotation)) - 1) < 1e-12
    # Outliers with weight 0 (or NaN) do not matter.
    R = _random_rotation(gen)
    dst = src @ R.T
    dst_bad = dst.clone()
    dst_bad[:20] += 5.0
    w = torch.ones(200, dtype=torch.float64)
    w[:20] = 0
    assert torch.allclose(rigid_transform(src, dst_bad, w).rotation, R, atol=1e-12)
    dst_bad[:20] = float("nan")
    assert torch.allclose(rigid_transform(src, dst_bad).rotation, R, atol=1e-12)


def test_calibrate_both_and_shift():
    gen = torch.Generator().manual_seed(4)
    t = torch.arange(500, dtype=torch.float64)
    lag = 6.0
    R, tr = _random_rotation(gen), torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64)
    reference = _trajectory(t)
    other = (_trajectory(t - lag) - tr) @ R  # other-frame coordinates: reference = R other + tr
    cal = calibrate(reference, other, 30.0, max_lag=30)
    assert abs(cal.temporal.lag_frames - lag) < 0.1
    aligned, valid = shift_trajectory(other, cal.temporal.lag_frames, reference.shape[0])
    assert valid.sum() >= 490
    err = (cal.spatial.apply(aligned) - reference)[valid].norm(dim=-1)
    assert float(err.max()) < 2e-3
    angle = torch.arccos(((torch.trace(cal.spatial.rotation.T @ R) - 1) / 2).clamp(-1, 1))
    assert math.degrees(float(angle)) < 0.1


def test_shift_trajectory_linear_interpolation():
    x = torch.arange(10, dtype=torch.float64)[:, None].repeat(1, 3)
    y, valid = shift_trajectory(x, 2.25)
    assert torch.allclose(y[:7, 0], torch.arange(7, dtype=torch.float64) + 2.25)
    assert valid.tolist() == [True] * 7 + [False] * 3

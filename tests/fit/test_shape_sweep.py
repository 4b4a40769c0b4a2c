"""The shape fit over many random in-span bodies (issue 20): recovery rates, not one lucky seed.

Bodies: phi ~ N(0, 1) over the 13 fitted components, seed s = ``torch.Generator().manual_seed(s)``,
front and back calibration poses, noise-free 640x480 frames from ``near_camera``, fitted with the
prior-free configuration of ``span_case`` (no pose prior, shape prior 1e-9), where the truth is
the unique zero-residual solution. ``scripts/bench_shape_sweep.py`` runs the same set-up (and the
default configuration and Kinect-noise data) and prints the distributions the README reports.

Measured on seeds 0-14 (commit 3a9912e): every fit within 0.06 std of the truth, raw rest-vertex
error at most 0.6 mm, residual 97 % quantile at most 0.05 mm; after the body model's forward
kinematics changed at rounding level (04e8b7d), seed 4 ends 0.15 std off (1.7 mm, p97 0.13 mm):
the last levels stop before the weakly observed component 8 has fully converged, so single
seeds move with rounding and the tests bound rates and use bounds with room. Before the first ICP level kept
point-to-plane pairs up to 5 cm (commit 66ef95a), seeds 4 and 6 ended 1.3 and 2.0 std off
(component 8, feet and lower back, against the ankle flexion), 10-16 mm max rest error, with a
residual p97 of 2.1 and 1.0 mm: a local minimum that the residuals reveal, not a shape the data
cannot tell apart.
"""

import dataclasses

import pytest
import torch

from torchtrack.sensor.segment import SegmentConfig
from torchtrack.fit import DEFAULT_LEVELS, FitConfig, fit_shape

from fit_helpers import render_frames


def _prior_free(levels=DEFAULT_LEVELS) -> FitConfig:
    base = FitConfig()
    return dataclasses.replace(base, check=False, pose_prior=0.0, segment=SegmentConfig(floor=None), levels=levels,
                               solver=dataclasses.replace(base.solver, shape_prior=1e-9))


def _fit(model, camera, seed: int, config: FitConfig) -> dict:
    phi = torch.randn(1, 13, generator=torch.Generator().manual_seed(seed))
    r = fit_shape(render_frames(model, phi, camera), camera, ["front", "back"], model=model, config=config)
    rest = (model.rest_vertices(r.shape[None]) - model.rest_vertices(phi)).norm(dim=-1)
    return {"seed": seed, "shape_std": float((r.shape - phi[0]).abs().max()), "rest_max_mm": 1000 * float(rest.max()),
            "p97_mm": r.residual_p97_mm}


# Bounds at about 2x the worst correct fit of 50 (0.15 std, 2.0 mm rest error, 0.13 mm p97); the
# local minima of 66ef95a were 1.3-2.4 std, 10-16 mm and 1.0-10 mm p97, far beyond each.
SHAPE_STD, REST_MM, P97_MM = 0.3, 3.4, 0.26


@pytest.mark.parametrize("seed", [4, 6])
def test_in_span_bodies_that_once_failed_are_recovered(model13, near_camera, seed):
    """Seeds 4 and 6 ended in a local minimum before the first level's 5 cm point-to-plane pairs."""
    f = _fit(model13, near_camera, seed, _prior_free())
    assert f["shape_std"] < SHAPE_STD and f["rest_max_mm"] < REST_MM and f["p97_mm"] < P97_MM, f


@pytest.mark.slow
def test_in_span_recovery_rate_over_50_seeds(model13, near_camera):
    """At most 2 of 50 seeds may miss the bounds. Measured (``bench_shape_sweep.py``): 1 of 50, seed 49,
    4.4 std off in component 8 with a residual p97 of 2.7 mm (the other 49: at most 0.15 std, 2.0 mm,
    0.13 mm). A true miss rate of 2 % passes with probability 92 %; one of 15 % passes with 1.4 %
    (binomial, n = 50, k <= 2), 10 % with 11 %. And no fit may
    be wrong without the residuals showing it: every fit beyond the rest-error bound has a residual
    p97 above 0.5 mm (four times the worst correct fit), so ``residual_p97_mm`` flags it."""
    fits = [_fit(model13, near_camera, s, _prior_free()) for s in range(50)]
    bad = [f for f in fits if not (f["shape_std"] < SHAPE_STD and f["rest_max_mm"] < REST_MM and f["p97_mm"] < P97_MM)]
    assert len(bad) <= 2, bad
    assert all(f["p97_mm"] > 0.5 for f in fits if f["rest_max_mm"] > 2 * REST_MM), fits


@pytest.mark.slow
def test_a_wrong_local_minimum_shows_in_the_residuals(model13, near_camera):
    """With the first level at the paper's tau = 15 mm (point-to-point beyond), seed 6 ends about 2.4 std
    off in component 8 (measured), and its residual p97 (10 mm measured) is far above a correct fit's."""
    levels = (dataclasses.replace(DEFAULT_LEVELS[0], tau=None),) + DEFAULT_LEVELS[1:]
    f = _fit(model13, near_camera, 6, _prior_free(levels))
    assert f["shape_std"] > 1.0 and f["rest_max_mm"] > 5.0, f
    assert f["p97_mm"] > 0.5, f


@pytest.mark.slow
def test_noisy_bodies_distribution(model13):
    """20 in-span bodies, Kinect v1 noise, the benchmark camera 2.6 m away, default configuration (as
    ``scripts/bench_shape_sweep.py``'s noisy rows). Measured: pose-compensated v2v median 2.86 mm
    (std over bodies 0.72 mm, so the standard error of a 20-body median is 1.25 x 0.72 / sqrt(20) =
    0.20 mm), worst 4.69 mm; raw rest-pose mean error median 10.1 mm (s.e. 1.1 mm). Bounds: medians
    3 standard errors above the measured ones, the worst fit at 2x."""
    from torchtrack.evaluate.shape_error import shape_v2v_error
    from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at
    from torchtrack.sensor.noise import KinectV1Noise

    from fit_helpers import calibration_poses

    cam = camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))
    cfg = FitConfig(check=False, segment=SegmentConfig(floor=None))
    v2v, rest = [], []
    for seed in range(20):
        phi = torch.randn(1, 13, generator=torch.Generator().manual_seed(seed))
        frames = [KinectV1Noise().apply(f, cam, seed=2 * seed + k)
                  for k, f in enumerate(render_frames(model13, phi, cam, calibration_poses()))]
        r = fit_shape(frames, cam, ["front", "back"], model=model13, config=cfg)
        est, gt = model13.rest_vertices(r.shape[None])[0], model13.rest_vertices(phi)[0]
        e = shape_v2v_error(model13, est, gt)
        v2v.append(1000 * float(e.mean))
        rest.append(1000 * float((est - gt).norm(dim=-1)[e.mask].mean()))
    v2v, rest = torch.tensor(v2v), torch.tensor(rest)
    assert float(v2v.median()) < 2.86 + 3 * 0.20 and float(v2v.max()) < 2 * 4.69, v2v
    assert float(rest.median()) < 10.1 + 3 * 1.1, rest

"""Kinect v1 noise model against its closed forms (Nguyen et al. 2012 sigma, disparity
levels, Gaussian jitter probabilities, projector-shadow width)."""

import math
from dataclasses import replace

import pytest
import torch

from torchtrack.sensor.camera import PinholeCamera
from torchtrack.sensor.noise import KinectV1Noise, depth_edges, projector_shadow, surface_angle

# A 640 x 160 strip of the Kinect v1 VGA camera (native focal, so sigma_L = 0.8 px): the
# statistics below need tens of thousands of pixels, not a full frame.
CAM = PinholeCamera(580.0, 580.0, 319.5, 79.5, 640, 160)
H, W = CAM.shape


def plane(z: float) -> torch.Tensor:
    return torch.full((1, H, W), z)


def formula(z: float) -> float:
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_axial_sigma_matches_formula(z):
    """Fronto-parallel plane: the measured spread matches Nguyen's sigma_z.

    The formula was fitted to real (already quantised) Kinect depth, so by default the
    Gaussian part is reduced by the quantisation variance q^2 / 12 (measured ratios
    0.97-1.05 at 1-3 m). Without that correction the spread exceeds the formula by the
    quantisation variance: that is checked against sqrt(sigma^2 + q^2 / 12) instead.
    """
    model = KinectV1Noise()
    noisy = model.apply(plane(z), CAM, seed=11)
    err = noisy[noisy > 0] - z
    assert (noisy > 0).float().mean() > 0.999
    assert abs(err.std().item() / formula(z) - 1) < 0.10          # brief: 15 %
    raw = KinectV1Noise(sigma_includes_quantisation=False, round_to_mm=False)
    err = raw.apply(plane(z), CAM, seed=12)[0] - z
    q = z * z / 8 / (580 * 0.075)
    expected = math.sqrt(formula(z) ** 2 + q * q / 12)
    assert abs(err.std().item() / expected - 1) < 0.06


def test_disparity_quantisation_levels():
    model = KinectV1Noise(round_to_mm=False)
    z = 1.0 + 2.5 * torch.rand(1, H, W, generator=torch.Generator().manual_seed(0))
    noisy = model.without_dropout().apply(z, CAM, seed=3)
    d8 = 8 * 580 * 0.075 / noisy[noisy > 0].double()           # disparity in 1/8 px
    assert (d8 - d8.round()).abs().max() < 1e-3
    # Noise-free quantisation alone is within half a step of the truth.
    q = model.quantise_depth(z)
    assert ((q - z).abs() <= 0.5 * model.quantisation_step(z) * 1.01).all()


def test_reproducible_and_noise_free():
    z = plane(2.0)
    a = KinectV1Noise().apply(z, CAM, seed=5)
    b = KinectV1Noise().apply(z, CAM, generator=torch.Generator().manual_seed(5))
    c = KinectV1Noise().apply(z, CAM, seed=6)
    assert torch.equal(a, b) and not torch.equal(a, c)
    clean = torch.rand(2, H, W) + 1.0
    assert torch.equal(KinectV1Noise.noise_free().apply(clean, CAM), clean)
    unbatched = KinectV1Noise().apply(z[0], CAM, seed=5)            # (H, W) in, (H, W) out
    assert torch.equal(unbatched, a[0])


def step_image(z_left: float, z_right: float, column: int = 320) -> torch.Tensor:
    d = torch.full((1, H, W), z_right)
    d[..., :column] = z_left
    return d


def stripes(period: int = 32, batch: int = 5) -> torch.Tensor:
    """Vertical stripes (batch, H, W): columns [k period, k period + period / 2) at 1.5 m, the others at 2.5 m."""
    d = torch.full((batch, H, W), 2.5)
    d[..., (torch.arange(W) % period) < period // 2] = 1.5
    return d


@pytest.mark.parametrize("sigma_px", [0.8, 0.68, 0.92])
def test_lateral_jitter_probability(sigma_px):
    """At a vertical depth step, the first pixel past the edge samples the other side with probability
    P(round(N(0, sigma^2)) <= -1) = Phi(-0.5 / sigma), measured over many edges.

    The sample: 38 edges (19 rising, 19 falling) x 150 rows x 5 frames = 28,500 Bernoulli draws
    (pixels jitter independently), so the standard error of the rate is sqrt(p (1 - p) / n) = 0.0026
    at p = 0.27; the tolerance is 4 standard errors (a false failure about once in 16,000 runs).
    A sigma 15 % off (0.68 or 0.92 px instead of 0.8) moves the rate by 0.035 or 0.027 (10-13
    standard errors): the model's sigma is checked by asserting that only the configured value
    fits (a noise model with 0.68 px would fail the 0.8 case and vice versa).
    A pixel "samples the other side" when its depth is nearer the other side's (the side two or
    more pixels away has a small axial noise from its viewing angle, so equality would undercount)."""
    other_sigma = {} if sigma_px == 0.8 else {"lateral_sigma_px": sigma_px}  # 0.8: the model's default
    model = replace(KinectV1Noise(quantise=False, round_to_mm=False).without_dropout(),
                    axial_a=0.0, axial_b=0.0, **other_sigma)
    out = model.apply(stripes(), CAM, seed=1)[:, 5:-5]
    rise = torch.arange(16, W - 16, 32)   # first 2.5 m pixel after a 1.5 m stripe
    fall = torch.arange(32, W - 16, 32)   # first 1.5 m pixel after a 2.5 m stripe
    other = torch.cat([(out[..., rise] < 2.0).flatten(), (out[..., fall] > 2.0).flatten()]).double()
    n = other.numel()
    assert n == 38 * 150 * 5
    p = 0.5 * (1 + math.erf(-0.5 / sigma_px / math.sqrt(2)))
    se = math.sqrt(p * (1 - p) / n)
    assert abs(float(other.mean()) - p) < 4 * se
    for wrong in (0.85 * sigma_px, 1.15 * sigma_px):  # a 15 % error in sigma is far outside the tolerance
        q = 0.5 * (1 + math.erf(-0.5 / wrong / math.sqrt(2)))
        assert abs(float(other.mean()) - q) > 4 * se
    two = torch.arange(17, W - 16, 32)    # two columns past the rising edge: Phi(-1.5 / sigma)
    p2 = 0.5 * (1 + math.erf(-1.5 / sigma_px / math.sqrt(2)))
    r2 = float((out[..., two] < 2.0).double().mean())
    assert abs(r2 - p2) < 4 * math.sqrt(p2 * (1 - p2) / (19 * 150 * 5))


def test_default_lateral_sigma_is_nguyen():
    assert KinectV1Noise().lateral_sigma_px == 0.8  # Nguyen et al. 2012: 0.8 px at the native focal


def test_projector_shadow_width():
    """A box at 1.5 m in front of a wall at 3 m: the shadow left of the box is
    f b (1/z_fg - 1/z_bg) = 14.5 pixels wide."""
    d = torch.full((1, H, W), 3.0)
    d[:, 40:120, 300:400] = 1.5
    shadow = projector_shadow(d, 580 * 0.075)
    width = 580 * 0.075 * (1 / 1.5 - 1 / 3.0)                  # 14.5 px
    row = shadow[0, 80]
    assert row[300 - math.floor(width):300].all() and not row[:300 - math.floor(width) - 1].any()
    assert not row[300:].any()
    assert not shadow[0, :40].any()


def test_dropout_at_edges_and_grazing_angles():
    model = KinectV1Noise()
    d = step_image(1.5, 2.5)
    edges = depth_edges(d, 0.05)
    assert edges[0, :, 319:321].all() and edges.sum() == 2 * H
    # A plane tilted 85 degrees from the view direction is mostly lost, a fronto-parallel one not.
    v = torch.arange(float(H))[:, None].expand(H, W)
    ray_y = (v - CAM.cy) / CAM.fy
    tilt = math.radians(85.0)                                 # plane z = 2 + tan(tilt) * y
    z = 2.0 / (1 - math.tan(tilt) * ray_y)
    z = torch.where((z > 0.5) & (z < 4.0), z, torch.zeros_like(z))[None]
    theta = surface_angle(z, CAM)
    valid = theta > 0
    centre = valid & (v[None] > 70) & (v[None] < 90)
    assert abs(theta[centre].mean().item() - tilt) < math.radians(1.0)
    kept = (model.apply(z, CAM, seed=0) > 0)[centre].float().mean()
    assert kept < 0.5
    flat = model.apply(plane(2.0), CAM, seed=0)
    assert (flat > 0).float().mean() > 0.999


def test_range_gate_and_labels():
    d = torch.full((1, H, W), 2.0)
    d[:, :, :100] = 6.0                                      # beyond the range
    labels = torch.ones_like(d, dtype=torch.long)
    labels[:, :, 300:] = 2
    noisy, lab = KinectV1Noise().apply_with_labels(d, labels, CAM, seed=0)
    assert (noisy[..., :90] == 0).all()
    assert ((lab == 0) == (noisy == 0)).all()
    # Labels follow the depth's lateral jitter: far from the label boundary they are unchanged.
    assert (lab[..., 110:290][noisy[..., 110:290] > 0] == 1).all()
    assert (lab[..., 310:][noisy[..., 310:] > 0] == 2).all()

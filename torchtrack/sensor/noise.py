"""Kinect v1 depth noise (Nguyen, Izadi and Lovell, 3DIMPVT 2012) on rendered depth.

Applied to clean depth (B, H, W) metres, in this order:

1. **Surface angle** theta between the surface normal (from depth gradients of
   the clean image) and the camera's viewing ray.
2. **Lateral noise**: each pixel samples the clean image at a position jittered
   by N(0, sigma_L^2) pixels in u and v (nearest neighbour), with
   ``sigma_L = 0.8 + 0.035 * theta / (pi/2 - theta)`` px at the sensor's native
   640 px width, scaled by ``camera.fx / focal_px`` for other resolutions.
   Depth edges become ragged, as on the device.
3. **Axial noise**: ``sigma_z = 0.0012 + 0.0019 (z - 0.4)^2
   + 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2`` metres (the angle term
   optional). Nguyen et al. measured sigma_z on real, already quantised depth,
   so by default (``sigma_includes_quantisation``) the Gaussian part gets
   variance ``sigma_z^2 - q^2 / 12``, q the local quantisation step in depth,
   and the total spread after step 4 matches the formula (Sheppard's
   correction); with the option off, the spread is larger by up to ~15 % at 3 m.
4. **Disparity quantisation**: ``d = f b / z`` with f = 580 px, b = 0.075 m,
   rounded to 1/8 px, ``z = f b / d``.
5. **Missing pixels**: projector shadows (a background pixel is lost when a
   nearer surface within its disparity difference hides it from the projector,
   on the left of foreground objects by default), random dropout along depth
   discontinuities (jumps over ``edge_jump_m`` or borders with no return), at
   grazing angles (probability rising linearly from ``grazing_start_deg`` to
   certainty at 90 degrees), optional uniform dropout, and the range gate.
6. Optional rounding to whole millimetres (the device's output unit).

Randomness comes from a ``torch.Generator`` (or a seed), so runs are reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as Fnn

from ..errors import TorchtrackError
from .camera import PinholeCamera

__all__ = ["KinectV1Noise", "surface_angle", "depth_edges", "projector_shadow"]


@dataclass(frozen=True)
class KinectV1Noise:
    """Kinect v1 noise settings (units: metres, pixels of the native 640x480 sensor, degrees)."""

    enabled: bool = True
    focal_px: float = 580.0
    baseline_m: float = 0.075
    disparity_step_px: float = 1.0 / 8.0
    axial_a: float = 0.0012
    axial_b: float = 0.0019
    axial_z0: float = 0.4
    lateral_sigma_px: float = 0.8
    angle_terms: bool = True
    sigma_includes_quantisation: bool = True
    quantise: bool = True
    shadows: bool = True
    shadow_side: str = "left"
    edge_jump_m: float = 0.05
    edge_dropout_prob: float = 0.5
    grazing_start_deg: float = 75.0
    random_dropout_prob: float = 0.0
    min_depth_m: float = 0.4
    max_depth_m: float = 4.5
    round_to_mm: bool = True

    @classmethod
    def noise_free(cls) -> "KinectV1Noise":
        """A model that returns the input unchanged."""
        return cls(enabled=False)

    def without_dropout(self) -> "KinectV1Noise":
        """Same noise, no missing pixels except the range gate."""
        return replace(self, shadows=False, edge_dropout_prob=0.0, grazing_start_deg=90.0,
                       random_dropout_prob=0.0)

    # ----------------------------------------------------------------- formulas
    def axial_sigma(self, z: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """sigma_z (...) metres at depth z (...) and surface angle theta (...) radians."""
        dz = z - self.axial_z0
        sigma = self.axial_a + self.axial_b * dz * dz
        if self.angle_terms and theta is not None:
            th = theta.clamp(max=math.radians(89.0))
            ratio = th / (math.pi / 2 - th)
            sigma = sigma + 0.0001 / z.clamp(min=1e-3).sqrt() * ratio * ratio
        return sigma

    def lateral_sigma(self, theta: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
        """sigma_L (...) in native sensor pixels."""
        if not self.angle_terms or theta is None:
            return torch.full_like(like, self.lateral_sigma_px)
        th = theta.clamp(max=math.radians(89.0))
        return self.lateral_sigma_px + 0.035 * th / (math.pi / 2 - th)

    def quantisation_step(self, z: torch.Tensor) -> torch.Tensor:
        """Depth step (...) metres between adjacent disparity levels at depth z: z^2 q / (f b)."""
        return z * z * (self.disparity_step_px / (self.focal_px * self.baseline_m))

    def quantise_depth(self, z: torch.Tensor) -> torch.Tensor:
        """Round disparity f b / z to the disparity step; 0 stays 0."""
        fb = self.focal_px * self.baseline_m
        d = fb / z.clamp(min=1e-6)
        dq = torch.round(d / self.disparity_step_px) * self.disparity_step_px
        return torch.where((z > 0) & (dq > 0), fb / dq.clamp(min=1e-9), torch.zeros_like(z))

    # -------------------------------------------------------------------- apply
    def apply(self, depth: torch.Tensor, camera: PinholeCamera, *,
              generator: torch.Generator | None = None, seed: int | None = None) -> torch.Tensor:
        """Noisy depth like ``depth`` (B, H, W) or (H, W) metres (0 = no return).

        Give a ``generator`` (on depth's device) or a ``seed``; with neither, seed 0.
        """
        return self.apply_with_labels(depth, None, camera, generator=generator, seed=seed)[0]

    def apply_with_labels(self, depth: torch.Tensor, labels: torch.Tensor | None,
                          camera: PinholeCamera, *, generator: torch.Generator | None = None,
                          seed: int | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Noisy depth and per-pixel labels (like depth, int) carried along with the lateral
        jitter: each output pixel keeps the label of the clean pixel it sampled, and 0 where
        the output has no return. ``labels`` may be None."""
        if tuple(depth.shape[-2:]) != camera.shape:
            raise TorchtrackError(f"depth is {tuple(depth.shape[-2:])}, camera is {camera.shape}")
        if labels is not None and labels.shape != depth.shape:
            raise TorchtrackError(f"labels are {tuple(labels.shape)}, depth is {tuple(depth.shape)}")
        if not self.enabled:
            return depth.clone(), None if labels is None else torch.where(depth > 0, labels, 0)
        squeeze = depth.ndim == 2
        d = depth[None] if squeeze else depth
        if generator is None:
            generator = torch.Generator(device=d.device).manual_seed(0 if seed is None else seed)
        z, src = self._apply(d, camera, generator)
        lab = None
        if labels is not None:
            lab = _gather(labels[None] if squeeze else labels, src)
            lab = torch.where(z > 0, lab, torch.zeros_like(lab))
        if squeeze:
            return z[0], None if lab is None else lab[0]
        return z, lab

    def _apply(self, depth, camera, gen):
        """(noisy depth (B, H, W), flat source pixel of each output pixel (B*H*W,))."""
        scale = camera.fx / self.focal_px                 # image pixels per native pixel
        theta = surface_angle(depth, camera)              # (B, H, W), 0 where unknown
        sig_l = self.lateral_sigma(theta, depth) * scale
        src = _jitter_indices(depth.shape, sig_l, gen)
        z, theta = _gather(depth, src), _gather(theta, src)
        valid = z > 0
        sigma = self.axial_sigma(z, theta)
        if self.quantise and self.sigma_includes_quantisation:
            q = self.quantisation_step(z)
            sigma = (sigma * sigma - q * q / 12.0).clamp(min=0.0).sqrt()
        noise = torch.randn(z.shape, generator=gen, device=z.device, dtype=z.dtype)
        z = z + sigma * noise * valid                     # no noise where there is no return
        if self.quantise:
            z = self.quantise_depth(z)
        drop = self._dropout(depth, theta, camera, gen)
        z = torch.where(drop | ~valid | (z < self.min_depth_m) | (z > self.max_depth_m),
                        torch.zeros_like(z), z)
        if self.round_to_mm:
            z = torch.round(z * 1000.0) / 1000.0
        return z, src

    def _dropout(self, clean, theta, camera, gen) -> torch.Tensor:
        u = torch.rand(clean.shape, generator=gen, device=clean.device, dtype=clean.dtype)
        drop = torch.zeros_like(clean, dtype=torch.bool)
        if self.shadows:
            drop |= projector_shadow(clean, camera.fx * self.baseline_m, side=self.shadow_side)
        if self.edge_dropout_prob > 0:
            drop |= depth_edges(clean, self.edge_jump_m) & (u < self.edge_dropout_prob)
        if self.grazing_start_deg < 90.0:
            start = math.radians(self.grazing_start_deg)
            p = ((theta - start) / (math.pi / 2 - start)).clamp(0.0, 1.0)
            u2 = torch.rand(clean.shape, generator=gen, device=clean.device, dtype=clean.dtype)
            drop |= u2 < p
        if self.random_dropout_prob > 0:
            u3 = torch.rand(clean.shape, generator=gen, device=clean.device, dtype=clean.dtype)
            drop |= u3 < self.random_dropout_prob
        return drop


def _jitter_indices(shape, sigma_px: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Flat source indices (B*H*W,) into (B, H, W) of pixels jittered by N(0, sigma_px^2) in
    u and v, rounded."""
    B, H, W = shape
    dev, dt = sigma_px.device, sigma_px.dtype
    du = torch.randn(shape, generator=gen, device=dev, dtype=dt)
    dv = torch.randn(shape, generator=gen, device=dev, dtype=dt)
    vv, uu = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    su = (uu + torch.round(du * sigma_px).long()).clamp(0, W - 1)
    sv = (vv + torch.round(dv * sigma_px).long()).clamp(0, H - 1)
    batch = torch.arange(B, device=dev).view(B, 1, 1) * (H * W)
    return (batch + sv * W + su).reshape(-1)


def _gather(image: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    return image.reshape(-1).index_select(0, src).view(image.shape)


def _shifts(a: torch.Tensor):
    """Right, left, down, up neighbours of a (B, H, W), edge-replicated (B, H, W) each."""
    p = Fnn.pad(a[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    return p[:, 1:-1, 2:], p[:, 1:-1, :-2], p[:, 2:, 1:-1], p[:, :-2, 1:-1]


def surface_angle(depth: torch.Tensor, camera: PinholeCamera) -> torch.Tensor:
    """Angle (B, H, W) radians between the surface normal and the viewing ray, from
    central differences of back-projected depth (B, H, W); 0 where a neighbour is
    missing or across a jump larger than 10 % of the depth."""
    rays = camera.pixel_rays(device=depth.device, dtype=depth.dtype)
    x, y, z = depth * rays[..., 0], depth * rays[..., 1], depth
    (xr, xl, xd, xu), (yr, yl, yd, yu), (zr, zl, zd, zu) = _shifts(x), _shifts(y), _shifts(z)
    ax, ay, az = xr - xl, yr - yl, zr - zl                           # d/du
    bx, by, bz = xd - xu, yd - yu, zd - zu                           # d/dv
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    dot = (nx * x + ny * y + nz * z).abs()
    norm = (nx * nx + ny * ny + nz * nz).sqrt() * (x * x + y * y + z * z).sqrt()
    theta = torch.acos((dot / norm.clamp(min=1e-20)).clamp(0.0, 1.0))
    tol = 0.1 * depth
    ok = depth > 0
    for nb in (zr, zl, zd, zu):
        ok &= (nb - depth).abs() < tol
    return theta * ok


def depth_edges(depth: torch.Tensor, jump_m: float) -> torch.Tensor:
    """Pixels (B, H, W) bool with a return whose 4-neighbour differs by more than jump_m
    or has no return (image borders are not edges)."""
    edge = torch.zeros_like(depth, dtype=torch.bool)
    for nb in _shifts(depth):
        edge |= ((nb - depth).abs() > jump_m) | (nb <= 0)
    return edge & (depth > 0)


def projector_shadow(depth: torch.Tensor, fb_px_m: float, side: str = "left",
                     max_width_px: int = 32) -> torch.Tensor:
    """Pixels (B, H, W) hidden from a projector displaced along the image x axis.

    ``fb_px_m`` = focal (image px) x baseline (m), so disparity is fb / z pixels. A pixel
    p is shadowed if some pixel k columns towards the projector has a disparity larger
    by at least k. ``side="left"``: shadows fall left of foreground objects (projector
    on the camera's +x side, as on the Kinect v1).
    """
    if side not in ("left", "right"):
        raise TorchtrackError(f"shadow_side must be 'left' or 'right', got {side!r}")
    disp = torch.where(depth > 0, fb_px_m / depth.clamp(min=1e-6), torch.zeros_like(depth))
    W = depth.shape[-1]
    shadow = torch.zeros_like(depth, dtype=torch.bool)
    if not bool((depth > 0).any()):
        return shadow
    # No shadow can be wider than the image's disparity range.
    spread = float(disp.max() - torch.where(depth > 0, disp, disp.max()).min())
    for k in range(1, min(max_width_px, W - 1, int(math.floor(spread))) + 1):
        if side == "left":                       # compare with the pixel k to the right
            nb, here = disp[..., k:], disp[..., :-k]
            shadow[..., :-k] |= (nb - here >= k) & (here > 0)
        else:
            nb, here = disp[..., :-k], disp[..., k:]
            shadow[..., k:] |= (nb - here >= k) & (here > 0)
    return shadow

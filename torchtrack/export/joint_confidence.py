"""Per-joint confidence: how well each joint's surface region is explained by the depth, calibrated.

For one tracked frame (the depth image, the camera, the tracked mesh), every vertex of the
tracked mesh is put in one of :data:`CATEGORIES` by looking at the depth pixel it projects to:

* ``outside``: behind the camera or off the image (the body left the frame);
* ``hidden``: facing away from the camera (no evidence either way);
* ``missing``: facing the camera, but the pixel has no depth (0: no return);
* ``explained``: the depth is within ``tolerance`` (4 cm) of the vertex's depth;
* ``occluded``: the depth is nearer (another body part or an object is in front);
* ``contradicted``: the depth is farther (the camera sees past where the surface should be).

A joint's evidence is the skin-weighted fraction of each category over two regions: the
vertices the joint skins and those its parent skins (the bone that places it)
(:func:`region_weights`, :func:`region_fractions`). The confidence is a logistic model of those fractions, the frame's
overall fit confidence and the joint's body part (:data:`PARTS`), fitted on the synthetic
benchmark (``scripts/bench_export.py``) to the event "the joint is within 50 mm of ground
truth", so it reads as that probability: the coefficients are :data:`COEFFICIENTS`; their
calibration table is in the README. A lost frame gets 0 for every joint.

Shapes: B frames, H x W depth, P vertices, J = 51 joints, C = 6 categories.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..body import kinematics as kin
from ..body import skeleton as sk

__all__ = ["CATEGORIES", "COEFFICIENTS", "PARTS", "ConfidenceConfig", "feature_matrix", "joint_confidence",
           "region_fractions", "vertex_categories"]

CATEGORIES = ("explained", "occluded", "contradicted", "missing", "outside", "hidden")
#: body part of each joint, for the part term of the model
PARTS = ("torso", "head", "arm", "hand", "leg", "foot")
ACCURACY_RADIUS_M = 0.05  # what the confidence is calibrated to: the joint within 50 mm


def _part(name: str) -> str:
    if name.startswith(("pelvis", "spine", "clavicle")):
        return "torso"
    if name == "head":
        return "head"
    if name.startswith(("upperarm", "lowerarm")):
        return "arm"
    if name.startswith(("hand",) + sk.FINGERS):
        return "hand"
    if name.startswith(("thigh", "calf")):
        return "leg"
    return "foot"


JOINT_PARTS: tuple[str, ...] = tuple(_part(n) for n in sk.JOINT_NAMES)

#: Logistic-model coefficients, in the order of :func:`feature_matrix`'s columns: the 6 category
#: fractions of the joint's own region, the same of its parent's, the frame confidence, then
#: one bias per part of :data:`PARTS`. Fitted by ``scripts/bench_export.py --fit`` on actors M1, F1, M3
#: (3 s clips of D1-D4, 320x240, Kinect v1 noise, the quick personalised tracker); the calibration
#: table on the held-out actors M2, F2 is in the README.
COEFFICIENTS = np.array([1.1225, -3.6824, -4.6963, 0.5266, -5.0422, -3.7002,  # own region
                         0.0929, -6.9112, -4.5113, -3.2023, -1.6244, 0.6843,  # parent's region
                         13.6107,  # frame confidence
                         -1.7429, -2.2494, -2.0927, -3.0349, -2.8893, -3.4628])  # torso head arm hand leg foot


@dataclass(frozen=True)
class ConfidenceConfig:
    """tolerance (m): depth within this of a vertex explains it; near (m): nearer is behind the
    camera; coefficients: the logistic model (None: :data:`COEFFICIENTS`)."""

    tolerance: float = 0.04
    near: float = 0.05
    coefficients: tuple[float, ...] | None = None


def vertex_categories(depth: torch.Tensor, camera, vertices: torch.Tensor, normals: torch.Tensor | None = None,
                      faces: torch.Tensor | None = None, config: ConfidenceConfig = ConfidenceConfig()) -> torch.Tensor:
    """Category index (B, P) into :data:`CATEGORIES` of vertices (B, P, 3) world against depth
    (B, H, W) metres seen by ``camera`` (intrinsics of the depth, extrinsics of the world frame);
    normals (B, P, 3) or ``faces`` (F, 3) to compute them."""
    if depth.ndim == 2:
        depth, vertices = depth[None], vertices[None]
        normals = None if normals is None else normals[None]
    vertices = vertices.float()
    if normals is None:
        normals = kin.vertex_normals(vertices, faces.to(vertices.device))
    cam_pos = camera.position.to(vertices)
    facing = ((vertices - cam_pos) * normals.to(vertices)).sum(-1) < 0
    proj = camera.project(vertices)
    z, uv = proj.depth, proj.pixels
    inside = (z > config.near) & camera.in_image(torch.nan_to_num(uv, nan=-1e9)) & torch.isfinite(uv).all(-1)
    H, W = camera.shape
    u = torch.round(torch.nan_to_num(uv[..., 0])).clamp(0, W - 1).long()
    v = torch.round(torch.nan_to_num(uv[..., 1])).clamp(0, H - 1).long()
    d = torch.gather(depth.reshape(depth.shape[0], -1).to(z), 1, v * W + u)
    tol = config.tolerance
    cat = torch.full(z.shape, CATEGORIES.index("contradicted"), dtype=torch.long)
    cat = torch.where(d < z - tol, CATEGORIES.index("occluded"), cat)
    cat = torch.where((d - z).abs() <= tol, CATEGORIES.index("explained"), cat)
    cat = torch.where(d <= 0, CATEGORIES.index("missing"), cat)
    cat = torch.where(facing, cat, CATEGORIES.index("hidden"))
    return torch.where(inside, cat, CATEGORIES.index("outside"))


_REGIONS: dict = {}


def region_weights(model) -> torch.Tensor:
    """(P, J, 2): each joint's skin weights (its own region) and its parent's (the bone that
    places it), cached per model."""
    key = (id(model), model.model_checksum, str(model.dense_weights.device))
    if key not in _REGIONS:
        if len(_REGIONS) > 4:
            _REGIONS.clear()
        W = model.dense_weights.float()
        parents = torch.tensor([max(p, 0) for p in sk.JOINT_PARENTS])
        _REGIONS[key] = torch.stack([W, W[:, parents]], -1).contiguous()
    return _REGIONS[key]


def region_fractions(categories: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted category fractions (B, J, 2, C) of categories (B, P) over regions (P, J, 2)
    (rows of each region sum to 1)."""
    B, P = categories.shape
    onehot = torch.nn.functional.one_hot(categories, len(CATEGORIES)).to(weights)  # (B, P, C)
    num = (onehot.transpose(1, 2) @ weights.reshape(P, -1)).reshape(B, len(CATEGORIES), *weights.shape[1:])
    num = num.permute(0, 2, 3, 1).double()  # (B, J, 2, C)
    return num / weights.sum(0).double().clamp_min(1e-12)[None, :, :, None]


def feature_matrix(fractions: torch.Tensor, frame_confidence: torch.Tensor) -> torch.Tensor:
    """Model inputs (B, J, 2C + 1 + parts) from fractions (B, J, 2, C) and frame confidence (B,)."""
    B, J = fractions.shape[:2]
    part = torch.tensor([PARTS.index(p) for p in JOINT_PARTS])
    onehot = torch.nn.functional.one_hot(part, len(PARTS)).to(fractions).expand(B, J, -1)
    fc = frame_confidence.to(fractions).reshape(B, 1, 1).expand(B, J, 1)
    return torch.cat([fractions.reshape(B, J, -1), fc, onehot], -1)


def joint_confidence(model, depth: torch.Tensor, camera, vertices: torch.Tensor, frame_confidence,
                     lost=None, config: ConfidenceConfig = ConfidenceConfig()) -> torch.Tensor:
    """Per-joint confidence (B, J) in [0, 1] (the calibrated probability that the joint is within
    50 mm) of tracked vertices (B, P, 3) world against depth (B, H, W), with the frames' fit
    confidence (B,) and lost flags (B,) (lost: 0 for every joint)."""
    if depth.ndim == 2:
        depth, vertices = depth[None], vertices[None]
    fc = torch.as_tensor(frame_confidence, dtype=torch.float64).reshape(-1)
    cats = vertex_categories(depth, camera, vertices, faces=model.faces, config=config)
    X = feature_matrix(region_fractions(cats, region_weights(model).to(vertices.device)), fc)
    coef = torch.as_tensor(np.asarray(config.coefficients if config.coefficients is not None else COEFFICIENTS),
                           dtype=X.dtype)
    conf = torch.sigmoid(X @ coef)
    if lost is not None:
        conf = torch.where(torch.as_tensor(lost).reshape(-1, 1).bool(), torch.zeros_like(conf), conf)
    return conf.float()


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3, iterations: int = 50) -> np.ndarray:
    """Coefficients (D,) of a logistic model P(y=1) = sigmoid(X @ c) by Newton's method (IRLS)
    with a small ridge ``l2``; X (N, D), y (N,) in {0, 1}."""
    X, y = np.asarray(X, np.float64), np.asarray(y, np.float64)
    c = np.zeros(X.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ c, -30, 30)))
        g = X.T @ (p - y) + l2 * c
        Hm = (X * (p * (1 - p))[:, None]).T @ X + l2 * np.eye(X.shape[1])
        step = np.linalg.solve(Hm, g)
        c -= step
        if np.abs(step).max() < 1e-8:
            break
    return c

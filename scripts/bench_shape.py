"""Benchmark shape estimation (paper Sect. III-C) on the five held-out benchmark actors.

Synthetic Kinect v1 frames (640x480, f = 580 px) of each actor in the calibration pose,
seen from the front and the back by the benchmark camera 2.6 m away, in a room (floor
and back wall), with Kinect v1 noise; :func:`torchtrack.fit.fit_shape` on them; the
mean vertex-to-vertex error after pose compensation, heads excluded.

Sections (each a row group in the table and a key in bench/shape.json):
  two_view      front + back (the paper's setting; target <= 8 mm mean, paper 10.1 mm)
  floor         the best 13-component body (model.project_shape of the ground truth)
  perturbed     calibration poses perturbed by up to 20 deg at shoulders, elbows, hips, knees
  single_view   the front view only
  four_views    yaw 0, 90, 180, 270 degrees
  adam          the plain-PyTorch baseline: autograd + Adam on a symmetric point-to-point
                chamfer loss (torch.cdist, subsampled points), error at our wall time and at
                convergence

Run: python scripts/bench_shape.py [--threads 2] [--actors M1 F1] [--sections two_view floor]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchtrack.bench_report import print_table, write_json  # noqa: E402
from torchtrack.body import BodyModel, poses, skeleton as sk  # noqa: E402
from torchtrack.fit import FitConfig, fit_shape  # noqa: E402
from torchtrack.fit.correspondences import Pairs, visible_vertices  # noqa: E402
from torchtrack.fit.solver import BodyState, SolverSettings, lm_solve  # noqa: E402
from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at  # noqa: E402
from torchtrack.sensor.noise import KinectV1Noise  # noqa: E402
from torchtrack.sensor.scene import default_room, render_scene  # noqa: E402

ACTORS = ("M1", "M2", "M3", "F1", "F2")
PERTURBED_DOFS = ("shoulder_l_flex", "shoulder_l_abduct", "shoulder_r_flex", "shoulder_r_abduct",
                  "elbow_l_flex", "elbow_r_flex", "hip_l_flex", "hip_l_abduct", "hip_r_flex", "hip_r_abduct",
                  "knee_l_flex", "knee_r_flex")


# ---------------------------------------------------------------------------- data
def benchmark_camera():
    return camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


def calibration_frame(model, rest: torch.Tensor, yaw: float, camera, seed: int, perturb_deg: float = 0.0,
                      noise: bool = True) -> torch.Tensor:
    """Depth (H, W) of rest vertices (P, 3) in the calibration pose turned by ``yaw``, standing
    on the floor of a room (floor z = 0 and a back wall), with Kinect v1 noise."""
    pose = poses.calibration_pose("front")
    pose[0, sk.dof_index("root_yaw")] = yaw
    if perturb_deg > 0:
        g = torch.Generator().manual_seed(1000 + seed)
        for name in PERTURBED_DOFS:
            pose[0, sk.dof_index(name)] += math.radians(perturb_deg) * (2 * torch.rand(1, generator=g) - 1)
        lo, hi = sk.dof_limits()
        pose = torch.maximum(torch.minimum(pose, hi), lo)
    verts = model.pose_rest(rest[None], pose).vertices
    verts = verts - torch.tensor([0.0, 0.0, 1.0]) * verts[..., 2].min()  # soles on the floor z = 0
    depth = render_scene(verts, model.faces, camera, default_room()).depth[0]
    return KinectV1Noise().apply(depth, camera, seed=seed) if noise else depth


# ----------------------------------------------------------------- shape error
def head_mask(model) -> torch.Tensor:
    """Vertices (P,) bool whose dominant skinning joint is the head."""
    dom = model.skin_joints.gather(1, model.skin_weights.argmax(1, keepdim=True))[:, 0]
    return dom == sk.JOINT_NAMES.index("head")


def shape_error_local(model, est_rest: torch.Tensor, gt_rest: torch.Tensor, iterations: int = 15) -> float:
    """Mean vertex distance (m), heads excluded, after pose-compensating est_rest (P, 3) onto
    gt_rest (P, 3) in the rest pose (paper Sect. III-C; vertex correspondences are known,
    so the compensation is a pose-only least-squares fit of the estimated body to the
    ground-truth vertices, the heads excluded from it as well)."""
    keep = ~head_mask(model)
    ids = keep.nonzero().squeeze(1)
    n, dt = ids.numel(), est_rest.dtype
    bary = torch.zeros(n, 3, dtype=dt)
    bary[:, 0] = 1
    pairs = Pairs(ids, torch.arange(n)[:, None].expand(n, 3), bary, gt_rest[ids],
                  torch.full((n,), 1.0 / n, dtype=dt), torch.full((n,), -1), torch.ones(n, dtype=torch.bool))
    st = BodyState(None, torch.zeros(1, 31, dtype=dt))
    st, _, _ = lm_solve(model, st, [pairs], SolverSettings(robust="none", shape_prior=0.0, check_every=100),
                        iterations, rest_vertices=est_rest[None])
    v = model.pose_rest(est_rest[None], st.poses).vertices[0]
    return float((v - gt_rest).norm(dim=-1)[keep].mean())


def shape_error(model, est_rest: torch.Tensor, gt_rest: torch.Tensor) -> tuple[float, str]:
    """(error metres, which implementation) -- torchtrack.evaluate's when it exists."""
    try:
        from torchtrack.evaluate import shape_error as ev  # type: ignore[attr-defined]
    except ImportError:
        return shape_error_local(model, est_rest, gt_rest), "local pose compensation (scripts/bench_shape.py)"
    r = ev(model, est_rest, gt_rest)
    return float(getattr(r, "mean", r)), "torchtrack.evaluate.shape_error"

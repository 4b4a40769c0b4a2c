"""The LM solver: recovers known poses/shapes at exact correspondences; limits; pose-only mode."""

import math

import torch

from torchtrack.body import skeleton as sk
from torchtrack.fit.correspondences import Pairs
from torchtrack.fit.solver import BodyState, SolverSettings, lm_solve, pose_gauss_newton

from fit_helpers import calibration_poses


def _vertex_pairs(target: torch.Tensor, ids: torch.Tensor) -> Pairs:
    """Known correspondences: vertex i <-> target i (point-to-point)."""
    n = ids.numel()
    bary = torch.zeros(n, 3, dtype=target.dtype)
    bary[:, 0] = 1
    return Pairs(ids, torch.arange(n)[:, None].expand(n, 3), bary, target[ids], torch.full((n,), 1.0 / n,
                 dtype=target.dtype), torch.full((n,), -1), torch.ones(n, dtype=torch.bool))


def test_lm_recovers_shape_and_two_poses(model13):
    g = torch.Generator().manual_seed(3)
    shape = torch.randn(1, 13, generator=g)
    poses = calibration_poses() + 0.1 * torch.randn(2, 31, generator=g) * (torch.arange(31) >= 3)
    out = model13(shape.expand(2, -1), poses)
    ids = torch.arange(0, model13.num_vertices, 3)
    pairs = [_vertex_pairs(out.vertices[k], ids) for k in range(2)]
    s = SolverSettings(robust="none", shape_prior=0.0, limits=False, check_every=100)
    st, trace, _ = lm_solve(model13, BodyState(torch.zeros(1, 13), calibration_poses()), pairs, s, 25)
    assert float(trace.energy[-1]) < 1e-10
    assert torch.allclose(st.shape, shape, atol=2e-3)
    est = model13(st.shape.expand(2, -1), st.poses).vertices
    assert float((est - out.vertices).norm(dim=-1).max()) < 1e-4
    assert bool((trace.energy[1:] <= trace.energy[:-1] + 1e-12).all()), "accepted steps never raise E"


def test_pose_only_gauss_newton_and_limits(model13):
    rest = model13.rest_vertices(torch.zeros(1, 13))
    truth = calibration_poses()[:1].clone()
    knee = sk.dof_index("knee_l_flex")
    truth[0, knee] = math.radians(40)
    truth[0, :3] += torch.tensor([0.05, -0.02, 0.01])
    target = model13.pose_rest(rest, truth).vertices[0]
    pairs = [_vertex_pairs(target, torch.arange(0, model13.num_vertices, 2))]
    start = calibration_poses()[:1]
    pose, trace = pose_gauss_newton(model13, rest, start, pairs, SolverSettings(robust="none"), iterations=15)
    assert torch.allclose(pose, truth, atol=1e-3)
    # a target beyond the knee's lower limit (0): the solution stays inside the box
    bad = truth.clone()
    bad[0, knee] = math.radians(-30)
    lo, hi = sk.dof_limits()
    target = model13.pose_rest(rest, bad).vertices[0]
    pairs = [_vertex_pairs(target, torch.arange(0, model13.num_vertices, 2))]
    pose, _ = pose_gauss_newton(model13, rest, start, pairs, SolverSettings(robust="none"), iterations=10)
    assert bool((pose >= lo - 1e-6).all() and (pose <= hi + 1e-6).all())
    assert abs(float(pose[0, knee])) < 1e-6


def test_shape_prior_and_frozen_components(model13):
    g = torch.Generator().manual_seed(4)
    shape = torch.randn(1, 13, generator=g)
    out = model13(shape, calibration_poses()[:1])
    pairs = [_vertex_pairs(out.vertices[0], torch.arange(0, model13.num_vertices, 3))]
    st0 = BodyState(torch.zeros(1, 13), calibration_poses()[:1])
    frozen, _, _ = lm_solve(model13, st0, pairs, SolverSettings(robust="none", shape_prior=0.0, active_shape=4), 10)
    assert torch.equal(frozen.shape[0, 4:], torch.zeros(9)), "components beyond active_shape stay put"
    weak, _, _ = lm_solve(model13, st0, pairs, SolverSettings(robust="none", shape_prior=0.0), 15)
    strong, _, _ = lm_solve(model13, st0, pairs, SolverSettings(robust="none", shape_prior=1e-3), 15)
    assert float(strong.shape.norm()) < float(weak.shape.norm())  # Tikhonov shrinks towards the mean


def test_fit_pose_tracks_a_moved_body(model13, near_camera):
    """The tracker's entry point: pose-only ICP from a nearby start recovers a known pose."""
    from torchtrack.fit import fit_pose
    from torchtrack.sensor.render import render_depth

    shape = torch.randn(1, 13, generator=torch.Generator().manual_seed(6))
    rest = model13.rest_vertices(shape)
    truth = calibration_poses()[:1].clone()
    truth[0, sk.dof_index("shoulder_l_abduct")] += math.radians(15)
    truth[0, :3] += torch.tensor([0.03, 0.02, 0.0])
    depth = render_depth(model13.pose_rest(rest, truth).vertices, model13.faces, near_camera).depth[0]
    points = near_camera.backproject_world(depth)[depth > 0]
    pose, energy = fit_pose(model13, rest, calibration_poses()[:1], points, near_camera, rounds=8,
                            num_mesh=1000, num_cloud=3000, generator=torch.Generator().manual_seed(0))
    err = (model13.pose_rest(rest, pose).vertices - model13.pose_rest(rest, truth).vertices).norm(dim=-1)
    assert float(err.mean()) < 1.5e-3 and float(err.max()) < 5e-3 and energy < 2e-6


def test_a_given_forward_pass_is_reused_only_when_the_limits_leave_the_state(model13):
    """lm_solve(out=...) skips one forward pass and gives exactly the same result; a start outside
    the joint limits is clamped first, so its forward pass is stale and is recomputed."""
    from torchtrack.fit.solver import posed

    g = torch.Generator().manual_seed(5)
    target = model13(torch.randn(1, 13, generator=g).expand(2, -1), calibration_poses()).vertices
    pairs = [_vertex_pairs(target[k], torch.arange(0, model13.num_vertices, 5)) for k in range(2)]
    s = SolverSettings(robust="huber", check_every=100)
    for start in (calibration_poses(), calibration_poses() + 4.0 * (torch.arange(31) == sk.dof_index("knee_l_flex"))):
        st0 = BodyState(torch.zeros(1, 13), start)
        ref, tr_ref, mu_ref = lm_solve(model13, st0, pairs, s, 4)
        got, tr, mu = lm_solve(model13, st0, pairs, s, 4, out=posed(model13, st0))
        assert torch.equal(got.poses, ref.poses) and torch.equal(got.shape, ref.shape)
        assert torch.equal(tr.energy, tr_ref.energy) and torch.equal(mu, mu_ref)

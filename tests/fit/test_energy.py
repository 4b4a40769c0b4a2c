"""The d_tau energy: analytic gradient and Gauss-Newton matrix against autograd (float64)."""

import pytest
import torch

from torchtrack.body import BodyModel
from torchtrack.fit.correspondences import CloudIndex, Pairs, find_pairs, vertex_face_table, visible_surface
from torchtrack.fit.energy import (TAU, d_tau, frame_energy, jacobian_rows, normal_equations, pair_normals,
                                   pair_points, residuals, robust_cost, robust_weights, row_layout)
from torchtrack.fit.solver import BodyState, SolverSettings, linearise, posed, total_energy

from fit_helpers import calibration_poses, render_frames


@pytest.fixture(scope="module")
def setup(near_camera):
    """A float64 model, a cloud of a slightly different body, and pairs at a perturbed state."""
    m = BodyModel.load(num_components=13).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    truth = torch.randn(1, 13, generator=g, dtype=torch.float64)
    depth = render_frames(m, truth, near_camera, calibration_poses(torch.float64))
    clouds = [near_camera.backproject_world(d)[d > 0] for d in depth]
    shape = truth + 0.3 * torch.randn(1, 13, generator=g, dtype=torch.float64)
    pose = calibration_poses(torch.float64) + 0.03 * torch.randn(2, 31, generator=g, dtype=torch.float64)
    out = m(shape.expand(2, -1), pose)
    table = vertex_face_table(m.faces, m.num_vertices)
    pairs = []
    for k in range(2):
        surf = visible_surface(out.vertices[k], out.normals[k], m.faces, near_camera)
        pairs.append(find_pairs(out.vertices[k], surf, m.faces, table, CloudIndex(clouds[k]), num_mesh=300,
                                num_cloud=500, generator=torch.Generator().manual_seed(k)))
    return m, BodyState(shape, pose), out, pairs


def test_pairs_cover_both_modes(setup):
    _, _, _, pairs = setup
    p = pairs[0]
    assert bool(p.point.any()) and bool((~p.point).any()), "the test needs point and plane pairs"
    assert bool((p.cloud_ids < 0).any()) and bool((p.cloud_ids >= 0).any()), "both directions"
    assert torch.allclose(p.bary.sum(-1), torch.ones_like(p.bary[:, 0]))


def test_gradient_matches_autograd(setup):
    """g = J^T W r equals d/dx of 0.5 sum w r^2 at fixed pairs, normals and modes."""
    m, state, out, pairs = setup
    S = state.shape.shape[1]
    for k, p in enumerate(pairs):
        lay = row_layout(p)
        x = torch.cat([state.shape[0], state.poses[k]]).requires_grad_(True)
        o = m(x[None, :S], x[None, S:])
        res = residuals(pair_points(o.vertices[0], p), pair_normals(out.normals[k], p), p, lay)
        w = p.weights[lay.pair] * 1.7  # any fixed row weights
        E = 0.5 * (w * res.values ** 2).sum()
        (g_auto,) = torch.autograd.grad(E, x)
        jac = m.jacobian(state.shape, state.poses[k:k + 1], p.vertex_ids)
        Jv = torch.cat([jac.vertices_shape[0], jac.vertices_pose[0]], -1)
        res0 = residuals(pair_points(out.vertices[k], p), pair_normals(out.normals[k], p), p, lay)
        rows = jacobian_rows(Jv, res0, p, lay)
        ne = normal_equations(rows, res0, w)
        assert torch.allclose(ne.g, g_auto, rtol=1e-9, atol=1e-14), (ne.g - g_auto).abs().max()


def _pair_subset(p: Pairs, per_kind: int = 6) -> Pairs:
    """``per_kind`` pairs of each of the four kinds (mesh -> cloud / cloud -> mesh, point / plane):
    every code path of the rows, few enough rows for a reverse-mode autograd Jacobian."""
    sel = []
    for mesh_side in (True, False):
        for point in (True, False):
            ok = ((p.cloud_ids < 0) == mesh_side) & (p.point == point)
            assert bool(ok.any()), "the test needs every kind of pair"
            sel.append(ok.nonzero()[:per_kind, 0])
    sel = torch.cat(sel)
    return Pairs(p.vertex_ids, p.corners[sel], p.bary[sel], p.targets[sel], p.weights[sel], p.cloud_ids[sel],
                 p.point[sel])


def test_gauss_newton_matrix_matches_autograd(setup):
    """Rows are the autograd Jacobian of the residual values, H = J^T W J (both frames, all four
    kinds of pair; a subset of pairs keeps the reverse-mode Jacobian to about a second per frame)."""
    m, state, out, pairs = setup
    S = state.shape.shape[1]
    for k, full in enumerate(pairs):
        p = _pair_subset(full)
        lay = row_layout(p)
        x = torch.cat([state.shape[0], state.poses[k]])
        w = p.weights[lay.pair] * 1.7
        jac = m.jacobian(state.shape, state.poses[k:k + 1], p.vertex_ids)
        Jv = torch.cat([jac.vertices_shape[0], jac.vertices_pose[0]], -1)
        res0 = residuals(pair_points(out.vertices[k], p), pair_normals(out.normals[k], p), p, lay)
        rows = jacobian_rows(Jv, res0, p, lay)
        ne = normal_equations(rows, res0, w)
        J_auto = torch.autograd.functional.jacobian(
            lambda y: residuals(pair_points(m(y[None, :S], y[None, S:], normals=False).vertices[0], p),
                                pair_normals(out.normals[k], p), p, lay).values, x)
        assert J_auto.shape == (int(3 * p.point.sum() + (~p.point).sum()), S + 31)
        assert torch.allclose(rows, J_auto, rtol=1e-8, atol=1e-12)
        assert torch.allclose(ne.H, (J_auto * w[:, None]).T @ J_auto, rtol=1e-8, atol=1e-14)
        assert torch.allclose(ne.g, (J_auto * w[:, None]).T @ res0.values, rtol=1e-8, atol=1e-14)


def test_residual_norms_are_d_tau(setup):
    """Per pair, the norm of its residual rows is |d_tau| of Eq. 4 (point: Euclidean; plane: normal)."""
    _, state, out, pairs = setup
    p = pairs[1]
    lay = row_layout(p)
    M, N = pair_points(out.vertices[1], p), pair_normals(out.normals[1], p)
    res = residuals(M, N, p, lay)
    sq = torch.zeros(p.num_pairs, dtype=M.dtype).index_add_(0, lay.pair, res.values ** 2)
    assert torch.allclose(sq.sqrt(), res.distance, atol=1e-12)
    # at pairing time the mode follows Eq. 4's distance test, so d_tau agrees
    assert torch.allclose(res.distance, d_tau(M, N, p.targets, TAU), atol=1e-12)


def test_linearise_two_frames_block_structure(setup):
    """The assembled [phi, chi_1, chi_2] system equals autograd of the summed quadratic energy."""
    m, state, out, pairs = setup
    s = SolverSettings(robust="none", shape_prior=1e-3)
    H, g = linearise(m, state, pairs, s, out)
    S = state.shape.shape[1]
    x = torch.cat([state.shape[0], state.poses.reshape(-1)]).requires_grad_(True)
    st = BodyState(x[None, :S], x[S:].reshape(2, 31))
    o = posed(m, st)
    E = sum(frame_energy(o.vertices[k], out.normals[k], p, row_layout(p), robust="none")
            for k, p in enumerate(pairs)) + 0.5 * 1e-3 * (x[:S] ** 2).sum()
    (g_auto,) = torch.autograd.grad(E, x)
    assert torch.allclose(g, g_auto, rtol=1e-9, atol=1e-14)
    assert torch.equal(H[S:S + 31, S + 31:], torch.zeros(31, 31, dtype=H.dtype)), "poses of frames decouple"
    assert torch.allclose(H, H.T)
    assert abs(float(total_energy(m, state, pairs, s, out=out)) - float(E.detach())) < 1e-12


def test_robust_weights_are_cost_derivative():
    d = torch.linspace(0.0, 0.08, 50, dtype=torch.float64)[1:].requires_grad_(True)
    for kind in ("huber", "none", "truncated"):
        (grad,) = torch.autograd.grad(robust_cost(d, kind, 0.02).sum(), d)
        w = robust_weights(d, kind, 0.02)
        assert torch.allclose(grad, w * d, atol=1e-12), kind

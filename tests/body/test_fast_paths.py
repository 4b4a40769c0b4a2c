"""The small-batch fast paths of BodyModel (issue #19) against their slow twin
(``reference_body``: the formulation before them, kept verbatim), on float64 random poses, B = 1
and B = 5, a vertex subset and the whole mesh; float32 to its rounding."""

import copy
import itertools

import pytest
import reference_body as ref
import torch
from test_model import random_pose

from torchtrack.body import kinematics as kin
from torchtrack.body import model as body_model_module


def rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


TOL = {torch.float64: 1e-12, torch.float32: 2e-6}


@pytest.fixture(params=[torch.float64, torch.float32], ids=["float64", "float32"])
def model_dtype(request, body_model):
    m = copy.deepcopy(body_model) if request.param == torch.float32 else copy.deepcopy(body_model).double()
    return m, request.param


def _subject(m, dtype, B, seed):
    gen = torch.Generator().manual_seed(seed)
    shape = torch.randn(B, 13, generator=gen, dtype=torch.float64).to(dtype)
    pose = random_pose(B, gen).to(dtype)
    ids = torch.randperm(m.num_vertices, generator=gen)[:300]
    return shape, pose, ids


@pytest.mark.parametrize("B", [1, 5])
def test_pose_vertices_matches_reference(model_dtype, B):
    m, dt = model_dtype
    shape, pose, ids = _subject(m, dt, B, 10 + B)
    rest = m.rest_vertices(shape[:1])  # one body, B poses (the tracker's case) ...
    normals = kin.vertex_normals(rest, m.faces)
    joints0 = m.rest_joints(rest)
    for rv, rn, rj in ((rest[:, ids], normals[:, ids], joints0),
                       (m.rest_vertices(shape)[:, ids], kin.vertex_normals(m.rest_vertices(shape), m.faces)[:, ids],
                        m.rest_joints(m.rest_vertices(shape)))):  # ... and B bodies
        for jac in (True, False):
            out = m.pose_vertices(rv, pose, ids, jacobian=jac, rest_joints=rj, rest_normals=rn)
            v, n, k, T, J = ref.pose_vertices(m, rv, pose, ids, rj, rn, jacobian=jac)
            assert out.vertices.shape == (B, 300, 3) and out.vertices.dtype == dt
            for a, b in ((out.vertices, v), (out.normals, n), (out.kinematics.positions, k.positions),
                         (out.kinematics.rotations, k.rotations), (out.transforms, T)):
                assert rel(a, b) < TOL[dt]
            if jac:
                assert out.jacobian.shape == (B, 300, 3, 31) and rel(out.jacobian, J) < TOL[dt]
            else:
                assert out.jacobian is None


@pytest.mark.parametrize("B", [1, 5])
@pytest.mark.parametrize("subset", [True, False], ids=["subset", "mesh"])
def test_forward_with_jacobian_matches_reference(model_dtype, B, subset):
    m, dt = model_dtype
    shape, pose, ids = _subject(m, dt, B, 20 + B)
    idx = ids if subset else None
    out, jac = m.forward_with_jacobian(shape, pose, idx)
    v, joints, jvs, jvp, jjs, jjp = ref.forward_with_jacobian(m, shape, pose, idx)
    V = 300 if subset else m.num_vertices
    assert jac.vertices_pose.shape == (B, V, 3, 31) and jac.vertices_shape.shape == (B, V, 3, 13)
    for a, b in ((out.vertices, v), (out.joints, joints), (jac.vertices_shape, jvs), (jac.vertices_pose, jvp),
                 (jac.joints_shape, jjs), (jac.joints_pose, jjp)):
        assert a.dtype == dt and rel(a, b) < TOL[dt]
    rest = m.rest_vertices(shape)
    jr = m.pose_jacobian_rest(rest, pose, idx)
    assert rel(jr.vertices_pose, jvp) < TOL[dt] and rel(jr.joints_pose, jjp) < TOL[dt]


def test_small_and_large_batch_kinematics_agree(body_model64):
    """Both forward kinematics (few-op small-batch path, broadcast large-batch path) on one batch
    that straddles the switch, item by item."""
    m = body_model64
    gen = torch.Generator().manual_seed(30)
    B = body_model_module._SMALL_BATCH + 6
    shape, pose = torch.randn(B, 13, generator=gen, dtype=torch.float64), random_pose(B, gen)
    big = m.joint_kinematics(shape, pose)  # large-batch path
    small = m.joint_kinematics(shape[:5], pose[:5])
    assert rel(small.positions, big.positions[:5]) < 1e-13 and rel(small.rotations, big.rotations[:5]) < 1e-13
    k_ref = ref.kinematics(m, m.shape_rest_joints(shape[:5]), pose[:5])[0]
    assert rel(small.positions, k_ref.positions) < 1e-13
    k, T = m.pose_transforms(m.shape_rest_joints(shape[:5]), pose[:5])
    assert rel(k.positions, k_ref.positions) < 1e-13
    assert rel(T, ref.transforms(m, k_ref, m.shape_rest_joints(shape[:5]))) < 1e-13
    # many vertices of many poses: the transform-blending path of pose_vertices
    rest = m.rest_vertices(shape[:1])
    ids = torch.arange(0, m.num_vertices, 20)
    out = m.pose_vertices(rest[:, ids], pose, ids, rest_joints=m.rest_joints(rest))
    v = ref.pose_vertices(m, rest[:, ids], pose, ids, m.rest_joints(rest), jacobian=False)[0]
    assert B * len(ids) > body_model_module._FEATURE_MAX and rel(out.vertices, v) < 1e-13


def test_mesh_runs_cover_every_influence(body_model):
    """The sparse whole-mesh Jacobian's runs tile the vertices in order and hold every rotating
    influence of their vertices."""
    w = body_model.rotating_weights
    segments = ref.skin_segments(w != 0)
    assert segments[0][0] == 0 and segments[-1][1] == w.shape[0]
    assert all(a[1] == b[0] for a, b in itertools.pairwise(segments))
    for start, end, joints in segments:
        outside = torch.ones(w.shape[1], dtype=torch.bool)
        outside[joints] = False
        assert (w[start:end][:, outside] == 0).all()


def test_tables_follow_device_and_dtype_changes(body_model):
    """Cached pose-independent tables are rebuilt after .double() (no stale float32 tables)."""
    m = copy.deepcopy(body_model)
    gen = torch.Generator().manual_seed(31)
    pose = random_pose(1, gen, torch.float32)
    m.joints(torch.zeros(1, 13), pose)
    m.double()
    j = m.joints(torch.zeros(1, 13, dtype=torch.float64), pose.double())
    assert j.dtype == torch.float64
    k_ref = ref.kinematics(m, m.shape_rest_joints(torch.zeros(1, 13, dtype=torch.float64)), pose.double())[0]
    assert rel(j, k_ref.positions) < 1e-13


def test_fast_paths_support_autograd(body_model64):
    """Reverse mode through pose_vertices (subset, normals) equals its analytic pose Jacobian."""
    m = body_model64
    gen = torch.Generator().manual_seed(32)
    pose = random_pose(1, gen)
    rest = m.rest_vertices(torch.randn(1, 13, generator=gen, dtype=torch.float64))
    ids = torch.arange(0, m.num_vertices, 61)
    rj = m.rest_joints(rest)
    jac = m.pose_vertices(rest[:, ids], pose, ids, jacobian=True, rest_joints=rj).jacobian[0]
    auto = torch.autograd.functional.jacobian(
        lambda q: m.pose_vertices(rest[:, ids], q[None], ids, rest_joints=rj).vertices[0], pose[0])
    assert rel(jac, auto) < 1e-10
    assert torch.autograd.gradcheck(lambda q: m.pose_vertices(rest[:, ids[:5]], q, ids[:5], rest_joints=rj).vertices,
                                    (pose.clone().requires_grad_(),))


def test_subset_grouping_cache_follows_ids_changed_in_place(body_model64):
    """The grouped subset Jacobian (B >= 4) caches its grouping per ids tensor: a slice of the same
    ids and ids overwritten in place get their own, correct grouping."""
    m = body_model64
    gen = torch.Generator().manual_seed(33)
    pose = random_pose(6, gen)
    rest = m.rest_vertices(torch.randn(1, 13, generator=gen, dtype=torch.float64))
    rj = m.rest_joints(rest)
    ids = torch.randperm(m.num_vertices, generator=gen)[:200]
    for step in range(3):
        sub = ids if step != 1 else ids[:150]
        out = m.pose_vertices(rest[:, sub], pose, sub, jacobian=True, rest_joints=rj)
        J = ref.pose_vertices(m, rest[:, sub], pose, sub, rj)[4]
        assert rel(out.jacobian, J) < 1e-12
        if step == 1:
            ids.copy_(torch.randperm(m.num_vertices, generator=gen)[:200])  # same storage, new values


@pytest.mark.parametrize("seed", [50, 51, 52])
@pytest.mark.parametrize("B", [1, 3, 8])
def test_pose_vertices_bags_match_reference_seeds(body_model64, B, seed):
    """pose_vertices of a tracking-sized vertex subset (the bag-sum subset Jacobian, one-product
    Rodrigues) against the slow twin in float64: one body with B poses and B bodies, with and without
    Jacobian, with normals; and the subset Jacobian against the grouped products it replaced."""
    m = body_model64
    gen = torch.Generator().manual_seed(seed)
    shape, pose = torch.randn(B, 13, generator=gen, dtype=torch.float64), random_pose(B, gen)
    ids = torch.randperm(m.num_vertices, generator=gen)[:600]
    rest = m.rest_vertices(shape)
    normals = kin.vertex_normals(rest, m.faces)
    for body in (slice(0, 1), slice(None)):
        rv, rn, rj = rest[body][:, ids], normals[body][:, ids], m.rest_joints(rest[body])
        for jac in (True, False):
            out = m.pose_vertices(rv, pose, ids, jacobian=jac, rest_joints=rj, rest_normals=rn)
            v, n, k, T, J = ref.pose_vertices(m, rv, pose, ids, rj, rn, jacobian=jac)
            for a, b in ((out.vertices, v), (out.normals, n), (out.kinematics.positions, k.positions),
                         (out.kinematics.rotations, k.rotations), (out.transforms, T)):
                assert rel(a, b) < 1e-12
            assert (out.jacobian is None) if not jac else (out.jacobian.is_contiguous() and rel(out.jacobian, J) < 1e-12)
        t = m._tables(pose.dtype, pose.device)
        H = m._pose_blocks(m._pose(rj.expand(B, -1, -1), pose, fast=True), t)[0].reshape(B, -1, 4, 93)
        grouped = ref.subset_pose_jacobian_grouped(m, rv, H, ids)
        assert rel(m.pose_vertices(rv, pose, ids, jacobian=True, rest_joints=rj).jacobian.view(B, 600, 93), grouped) < 1e-12


def test_slot_rotations_match_elementwise_rodrigues(body_model64):
    """The one-product slot rotations of the small-batch kinematics equal the elementwise Rodrigues
    formula they replaced, and are exact rotations (float64)."""
    m = body_model64
    gen = torch.Generator().manual_seed(53)
    pose = random_pose(4, gen)
    t = m._tables(pose.dtype, pose.device)
    G = m._pose(m.shape_rest_joints(torch.zeros(4, 13, dtype=torch.float64)), pose, fast=True).G
    slots = m.rotating_slots
    valid = (slots >= 0)[..., None]
    axes = torch.where(valid, m.unit_slot_axes(torch.float64)[slots.clamp_min(0)], 0.0).reshape(-1, 3)
    twist = torch.where(valid, m.coupling[slots.clamp_min(0)].double(), 0.0).reshape(-1, 31)
    K = kin.skew(axes)
    E_ref = ref.padded_slot_rotations(pose @ twist.T, K, K @ K, torch.eye(3, dtype=torch.float64))
    a = pose @ t.angle_map
    sc = torch.cat([torch.sin(a), 1 - torch.cos(a)], 1)
    E = torch.addmm(t.rodrigues_eye, sc, t.rodrigues).view(4, -1, 3, 3)
    assert rel(E, E_ref) < 1e-14
    assert rel(E @ E.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(E)) < 1e-14
    assert G.shape == (4, E.shape[1] + 1, 4, 4)

"""The bag-sum paths of the whole mesh (issue #19: ``torchtrack.body.bags``) against independent
references: dense products of the same sparsity, the runs / coordinate-major / gather-normal
twins they replaced (``reference_body``), the slow twin, and reverse-mode autograd; float64."""

import copy

import pytest
import reference_body as ref
import torch
from test_model import random_pose

from torchtrack.body import bags
from torchtrack.body import kinematics as kin

SEEDS = [40, 41, 42]


def rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


def dense_of(plan, num_bags, weight):
    """The plan as a dense (M, N) matrix (entries summed where they repeat)."""
    bag = torch.repeat_interleave(torch.arange(num_bags), torch.diff(plan.offsets, append=torch.tensor([plan.index.numel()])))
    return torch.zeros(num_bags, plan.num_rows, dtype=weight.dtype).index_put_((bag, plan.index), weight, accumulate=True)


@pytest.mark.parametrize("seed", SEEDS)
def test_bag_sum_equals_dense_products(seed):
    gen = torch.Generator().manual_seed(seed)
    M, N, nnz, C, B = 40, 25, 150, 7, 3
    bag = torch.randint(0, M - 3, (nnz,), generator=gen)  # bags M-3.. stay empty: zero rows
    idx = torch.randint(0, N, (nnz,), generator=gen)
    w = torch.randn(nnz, generator=gen, dtype=torch.float64)
    plan = bags.bag_plan(bag, idx, w, M, N)
    table = torch.randn(B, N, C, generator=gen, dtype=torch.float64)
    A = dense_of(plan, M, plan.weight)
    assert rel(bags.bag_sum(plan, table), A @ table) < 1e-14  # per-body tables, plan weights
    assert rel(bags.bag_sum(plan, table[0]), (A @ table[0])[None]) < 1e-14  # shared table
    W = torch.randn(B, nnz, generator=gen, dtype=torch.float64)  # weights per call and body
    for b in range(B):
        Ab = dense_of(plan, M, W[b])
        assert rel(bags.bag_sum(plan, table, W)[b], Ab @ table[b]) < 1e-14
        assert rel(bags.bag_sum(plan, table[0], W)[b], Ab @ table[0]) < 1e-14
        assert rel(bags.bag_sum(plan, table[b:b + 1], W[b:b + 1])[0], Ab @ table[b]) < 1e-14
    assert (bags.bag_sum(plan, table)[:, M - 3:] == 0).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_mesh_normals_match_scatter_and_gather(body_model64, seed):
    m = body_model64
    gen = torch.Generator().manual_seed(seed)
    B = 3
    v = m(torch.randn(B, 13, generator=gen, dtype=torch.float64), random_pose(B, gen), normals=False).vertices
    plan = bags.normal_plan(m.faces, m.num_vertices)
    n = bags.mesh_normals(v, plan)
    assert n.shape == (B, m.num_vertices, 3) and n.dtype == torch.float64
    assert rel(n, kin.vertex_normals(v, m.faces)) < 1e-12  # scatter
    assert rel(n, kin.vertex_normals(v, m.faces, m.vertex_faces)) < 1e-12  # gather
    assert rel(bags.mesh_normals(v[1:2], plan)[0], n[1]) < 1e-14  # batched equals per item


@pytest.mark.parametrize("seed", SEEDS)
def test_whole_mesh_terms_match_replaced_twins(body_model64, seed):
    """Pose Jacobian, shape Jacobian, skinning and regressor of the bag paths against the runs /
    coordinate-major / dense-blend formulations they replaced, B = 1 and B = 3."""
    m = body_model64
    gen = torch.Generator().manual_seed(seed)
    for B in (1, 3):
        shape = torch.randn(B, 13, generator=gen, dtype=torch.float64)
        pose = random_pose(B, gen)
        rest = m.rest_vertices(shape)
        t = m._tables(pose.dtype, pose.device)
        joints0 = bags.bag_sum(t.regressor, rest)
        assert rel(joints0, ref.regress(m, rest)) < 1e-14
        p = m._pose(joints0, pose, fast=True)
        H = m._pose_blocks(p, t)[0].reshape(B, -1, 4, 93)
        xw = bags.entry_features(t.skin, rest)
        jv = m._mesh_pose_jacobian(xw, H, t)
        assert rel(jv, ref.mesh_pose_jacobian_runs(m, rest, H)) < 1e-13
        jvs = m._shape_terms(p, t, None, 13, pose.dtype)[0]
        dt = t.subtree @ ((p.G.index_select(1, t.parent)[..., :3, :3] - p.transforms[..., :3])
                          @ ref.regress(m, m.shape_dirs[:13].double())[:, m.rotating].permute(1, 2, 0)).reshape(B, -1, 39)
        assert rel(jvs, ref.vertex_shape_jacobian_coordinate_major(m, p.transforms[..., :3], dt, 13)) < 1e-13
        v = bags.bag_sum(t.skin.homogeneous, p.transforms.transpose(-1, -2).reshape(B, -1, 3), xw)
        assert rel(v, m.skin(rest, p.transforms)) < 1e-14


@pytest.mark.parametrize("seed", SEEDS)
def test_forward_with_jacobian_whole_mesh_matches_slow_twin(body_model64, seed):
    m = body_model64
    gen = torch.Generator().manual_seed(seed)
    B = 1 + seed % 3
    shape, pose = torch.randn(B, 13, generator=gen, dtype=torch.float64), random_pose(B, gen)
    out, jac = m.forward_with_jacobian(shape, pose)
    v, joints, jvs, jvp, jjs, jjp = ref.forward_with_jacobian(m, shape, pose)
    for a, b in ((out.vertices, v), (out.joints, joints), (jac.vertices_shape, jvs), (jac.vertices_pose, jvp),
                 (jac.joints_shape, jjs), (jac.joints_pose, jjp)):
        assert a.is_contiguous() and rel(a, b) < 1e-12
    assert rel(out.normals, kin.vertex_normals(v, m.faces)) < 1e-12
    fwd = m(shape, pose)  # forward keeps its own (dense) skinning and gather normals
    assert rel(out.vertices, fwd.vertices) < 1e-13 and rel(out.normals, fwd.normals) < 1e-12


def test_forward_with_jacobian_reverse_mode(body_model64):
    """Reverse mode through the bag skinning of forward_with_jacobian equals the analytic
    Jacobians contracted with a random cotangent; gradcheck on a few vertices."""
    m = body_model64
    gen = torch.Generator().manual_seed(43)
    shape = torch.randn(1, 13, generator=gen, dtype=torch.float64).requires_grad_()
    pose = random_pose(1, gen).requires_grad_()
    out, jac = m.forward_with_jacobian(shape, pose)
    c = torch.randn(out.vertices.shape, generator=gen, dtype=torch.float64)
    gs, gp = torch.autograd.grad((out.vertices * c).sum(), (shape, pose))
    assert rel(gp[0], torch.einsum("vi,vid->d", c[0], jac.vertices_pose[0].detach())) < 1e-10
    assert rel(gs[0], torch.einsum("vi,vis->s", c[0], jac.vertices_shape[0].detach())) < 1e-10
    ids = torch.arange(0, m.num_vertices, 997)
    assert torch.autograd.gradcheck(lambda s, q: m.forward_with_jacobian(s, q)[0].vertices[:, ids],
                                    (shape.detach().clone().requires_grad_(), pose.detach().clone().requires_grad_()))


def test_float32_tables_follow_double(body_model):
    """The bag plans are rebuilt in the new dtype after .double()."""
    m = copy.deepcopy(body_model)
    gen = torch.Generator().manual_seed(44)
    shape, pose = torch.randn(1, 13, generator=gen), random_pose(1, gen, torch.float32)
    a = m.forward_with_jacobian(shape, pose)[1].vertices_pose
    m.double()
    b = m.forward_with_jacobian(shape.double(), pose.double())[1].vertices_pose
    assert b.dtype == torch.float64 and rel(a.double(), b) < 1e-5


@pytest.mark.parametrize("B", [1, 4])
def test_pose_vertices_whole_mesh_jacobian_matches_slow_twin(body_model64, B):
    m = body_model64
    gen = torch.Generator().manual_seed(45 + B)
    rest = m.rest_vertices(torch.randn(1, 13, generator=gen, dtype=torch.float64))
    pose = random_pose(B, gen)
    out = m.pose_vertices(rest, pose, jacobian=True)
    v, _, _, _, J = ref.pose_vertices(m, rest, pose, None, m.rest_joints(rest))
    assert rel(out.vertices, v) < 1e-12 and out.jacobian.shape == (B, m.num_vertices, 3, 31)
    assert rel(out.jacobian, J) < 1e-12
    jr = m.pose_jacobian_rest(rest, pose)  # explicit rest meshes, the same bags
    assert rel(jr.vertices_pose, J) < 1e-12

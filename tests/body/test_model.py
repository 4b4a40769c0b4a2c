"""BodyModel: rest pose, batching, Jacobians vs autograd, joints inside the mesh."""

import copy
import math

import pytest
import torch
from torch.func import jacfwd

from torchtrack.body import skeleton as sk
from torchtrack.body import kinematics as kin


def random_pose(B, gen, dtype=torch.float64, at_limits=False):
    lo, hi = sk.dof_limits(dtype)
    lo = torch.where(torch.isinf(lo), torch.full_like(lo, -math.pi), lo)
    hi = torch.where(torch.isinf(hi), torch.full_like(hi, math.pi), hi)
    u = torch.rand(B, sk.NUM_DOF, generator=gen, dtype=dtype)
    if at_limits:
        u = (u > 0.5).to(dtype)
    pose = lo + (hi - lo) * u
    pose[:, :3] = torch.randn(B, 3, generator=gen, dtype=dtype) * 0.5
    return pose


def rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()


def test_rest_pose_reproduces_template(model_on, device, dtype):
    m = model_on
    out = m(torch.zeros(1, 13, dtype=dtype, device=device), torch.zeros(1, sk.NUM_DOF, dtype=dtype, device=device))
    assert out.vertices.shape == (1, 6449, 3) and out.vertices.dtype == dtype
    assert (out.vertices[0] - m.template).abs().max() < 1e-5
    assert torch.allclose(out.joints[0], m.joint_template, atol=1e-5)
    eye = torch.eye(3, dtype=dtype, device=device).expand(51, 3, 3)
    assert torch.allclose(out.rotations[0], eye, atol=1e-6)


def test_translation_and_yaw_are_rigid(model_on, device, dtype):
    m = model_on
    pose = torch.zeros(1, sk.NUM_DOF, dtype=dtype, device=device)
    pose[0, :3] = torch.tensor([0.3, -1.0, 0.2])
    pose[0, 3] = math.pi / 2
    v = m(torch.zeros(1, 13, dtype=dtype, device=device), pose).vertices[0]
    root = m.joint_template[0]
    c, s = 0.0, 1.0
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device)
    expected = (m.template - root) @ R.T + root + pose[0, :3]
    assert (v - expected).abs().max() < 1e-5


@pytest.mark.parametrize("at_limits", [False, True])
def test_analytic_jacobians_match_autograd(body_model64, at_limits):
    m = body_model64
    gen = torch.Generator().manual_seed(1 + at_limits)
    for trial in range(2):
        shape = torch.randn(1, 13, generator=gen, dtype=torch.float64)
        pose = random_pose(1, gen, at_limits=at_limits)
        idx = torch.randperm(m.num_vertices, generator=gen)[:400]
        jac = m.jacobian(shape, pose, idx)

        def verts(s, p):
            return m(s[None], p[None], normals=False).vertices[0, idx]

        def joints(s, p):
            return m(s[None], p[None], normals=False).joints[0]

        jvs, jvp = jacfwd(verts, argnums=(0, 1))(shape[0], pose[0])
        jjs, jjp = jacfwd(joints, argnums=(0, 1))(shape[0], pose[0])
        assert rel_err(jac.vertices_shape[0], jvs) < 1e-8
        assert rel_err(jac.vertices_pose[0], jvp) < 1e-8
        assert rel_err(jac.joints_shape[0], jjs) < 1e-8
        assert rel_err(jac.joints_pose[0], jjp) < 1e-8
        # explicit rest meshes: pose-only Jacobian agrees too
        rest = m.rest_vertices(shape)
        jr = m.pose_jacobian_rest(rest, pose, idx)
        assert rel_err(jr.vertices_pose[0], jvp) < 1e-8


def test_full_jacobian_default_indices(body_model):
    gen = torch.Generator().manual_seed(3)
    jac = body_model.jacobian(torch.zeros(1, 13), random_pose(1, gen, torch.float32))
    assert jac.vertices_pose.shape == (1, 6449, 3, 31)
    assert jac.vertices_shape.shape == (1, 6449, 3, 13)
    assert torch.isfinite(jac.vertices_pose).all()


def test_batched_equals_per_item(body_model64):
    m = body_model64  # float64, so that batched and per-item agree to rounding
    gen = torch.Generator().manual_seed(4)
    shape = torch.randn(4, 13, generator=gen, dtype=torch.float64)
    pose = random_pose(4, gen)
    out = m(shape, pose)
    fast = m.joints(shape, pose)
    sub = torch.arange(0, 6449, 50)
    jac = m.jacobian(shape, pose, sub)
    for b in range(4):
        one = m(shape[b:b + 1], pose[b:b + 1])
        assert torch.allclose(out.vertices[b], one.vertices[0], atol=1e-10)
        assert torch.allclose(out.normals[b], one.normals[0], atol=1e-8)
        assert torch.allclose(out.joints[b], one.joints[0], atol=1e-10)
        j1 = m.jacobian(shape[b:b + 1], pose[b:b + 1], sub)
        assert torch.allclose(jac.vertices_pose[b], j1.vertices_pose[0], atol=1e-10)
        assert torch.allclose(jac.vertices_shape[b], j1.vertices_shape[0], atol=1e-10)
    # the joints-only fast path uses float32 precomputed joint bases
    assert torch.allclose(fast, out.joints, atol=1e-5)


def test_normals_are_unit_and_outward(body_model):
    m = body_model
    out = m(torch.zeros(1, 13), torch.zeros(1, sk.NUM_DOF))
    n, v = out.normals[0], out.vertices[0]
    assert torch.allclose(n.norm(dim=-1), torch.ones(6449), atol=1e-4)
    import trimesh

    mesh = trimesh.Trimesh(v.numpy(), m.faces.numpy(), process=False)
    assert mesh.is_watertight and mesh.volume > 0  # consistent outward winding
    # slow twin: area-weighted sum of trimesh's face normals per vertex
    import numpy as np

    acc = np.zeros((len(v), 3))
    for k in range(3):
        np.add.at(acc, mesh.faces[:, k], mesh.face_normals * mesh.area_faces[:, None])
    ref = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    assert np.abs(n.numpy() - ref).max() < 1e-4


def test_joints_inside_mesh_for_random_shapes(body_model):
    import trimesh

    m = body_model
    gen = torch.Generator().manual_seed(5)
    shapes = (torch.rand(6, 13, generator=gen) * 2 - 1) * 3.0
    shapes[0] = 3.0
    shapes[1] = -3.0
    faces = m.faces.numpy()
    for s in shapes:
        rest = m.rest_vertices(s[None])[0]
        joints = m.rest_joints(rest[None])[0].numpy()
        mesh = trimesh.Trimesh(rest.numpy(), faces, process=False)
        inside = mesh.contains(joints)
        assert inside.all(), [sk.JOINT_NAMES[i] for i in (~inside).nonzero()[0]]


def test_dtype_and_device_follow_inputs(model_on, device, dtype):
    """Outputs follow the model's buffers: forward, normals, joints and the Jacobian on ``device`` in
    ``dtype`` agree with the float64 CPU evaluation (a slow twin on another device)."""
    m = model_on
    gen = torch.Generator().manual_seed(11)
    shape64 = torch.randn(2, 13, generator=gen, dtype=torch.float64)
    pose64 = random_pose(2, gen)
    out = m(shape64.to(device, dtype), pose64.to(device, dtype))
    assert out.vertices.dtype == dtype and out.vertices.device.type == device.type
    assert out.vertices.shape == (2, 6449, 3) and out.normals.dtype == dtype
    ref = copy.deepcopy(m).to("cpu", torch.float64)(shape64, pose64)
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    assert (out.vertices.cpu().double() - ref.vertices).abs().max() < tol
    assert (out.joints.cpu().double() - ref.joints).abs().max() < tol
    idx = torch.arange(0, 6449, 97, device=device)
    jac = m.jacobian(shape64[:1].to(device, dtype), pose64[:1].to(device, dtype), idx)
    jref = copy.deepcopy(m).to("cpu", torch.float64).jacobian(shape64[:1], pose64[:1], idx.cpu())
    assert jac.vertices_pose.dtype == dtype and jac.vertices_pose.device.type == device.type
    assert rel_err(jac.vertices_pose.cpu().double(), jref.vertices_pose) < (1e-10 if dtype == torch.float64 else 1e-4)
    # a shape vector of fewer components than the model's: the rest are zero
    short = m(torch.zeros(2, 5, dtype=dtype, device=device), torch.zeros(1, 31, dtype=dtype, device=device))
    assert short.vertices.shape[0] == 2 and short.vertices.dtype == dtype


def test_bad_pose_width_is_a_clear_error(body_model):
    with pytest.raises(ValueError, match="pose must be"):
        body_model(torch.zeros(1, 13), torch.zeros(1, 30))


def test_actor_lookup(body_model):
    assert body_model.actor_vertices("F1").shape == (6449, 3)
    with pytest.raises(KeyError, match="unknown actor"):
        body_model.actor_vertices("X9")


def test_forward_with_jacobian_float32_batch_matches_autograd(body_model):
    """The float32 buffers path (per-rotating-joint weights, cached joint directions) at B=2 with
    a vertex subset against jacfwd of the forward pass, item by item."""
    gen = torch.Generator().manual_seed(7)
    shape = torch.randn(2, 13, generator=gen)
    pose = random_pose(2, gen, at_limits=False).float()
    idx = torch.randperm(body_model.num_vertices, generator=gen)[:300]
    out, jac = body_model.forward_with_jacobian(shape, pose, idx)
    ref = body_model(shape, pose)
    assert (out.vertices - ref.vertices).abs().max() < 1e-6
    for b in range(2):
        jvs, jvp = jacfwd(lambda s, q: body_model(s[None], q[None], normals=False).vertices[0, idx],
                          argnums=(0, 1))(shape[b], pose[b])
        assert rel_err(jac.vertices_shape[b].double(), jvs.double()) < 1e-4
        assert rel_err(jac.vertices_pose[b].double(), jvp.double()) < 1e-4
    # skinning per rotating joint equals skinning over all 51 joint transforms
    k = body_model.joint_kinematics(shape, pose)
    joints0 = body_model.shape_rest_joints(shape)
    dense = kin.blend_skin(body_model.rest_vertices(shape), kin.skinning_transforms(k, joints0),
                           body_model.dense_weights)
    assert (dense - out.vertices).abs().max() < 1e-5


def test_vertex_normals_gather_equals_scatter(body_model):
    v = body_model(torch.zeros(1, 13), torch.zeros(1, 31), normals=False).vertices
    scatter = kin.vertex_normals(v, body_model.faces)
    gather = kin.vertex_normals(v, body_model.faces, body_model.vertex_faces)
    assert (scatter - gather).abs().max() < 1e-5

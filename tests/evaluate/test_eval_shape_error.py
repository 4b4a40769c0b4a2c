import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.evaluate import compensate_pose, head_vertex_mask, model_head_mask, shape_v2v_error


@pytest.fixture(scope="module")
def model64(body_model):
    import copy

    return copy.deepcopy(body_model).double()


def _pose(dtype=torch.float64) -> torch.Tensor:
    q = torch.zeros(sk.NUM_DOF, dtype=dtype)
    q[0:3] = torch.tensor([0.04, -0.03, 0.02])
    q[sk.dof_index("root_yaw")] = 0.3
    q[sk.dof_index("spine_flex")] = 0.15
    q[sk.dof_index("shoulder_l_abduct")] = 0.4
    q[sk.dof_index("elbow_r_flex")] = 0.7
    q[sk.dof_index("hip_l_flex")] = 0.3
    q[sk.dof_index("knee_l_flex")] = 0.5
    return q


def test_head_mask_from_dominant_skin_joint(body_model):
    joints = torch.tensor([[50, 1], [3, 0], [0, 50]])
    weights = torch.tensor([[0.6, 0.4], [0.9, 0.1], [0.45, 0.55]])
    head = sk.JOINT_NAMES.index("head")
    assert head_vertex_mask(joints, weights, head_joint=50).tolist() == [True, False, True]
    mask = model_head_mask(body_model)
    assert mask.shape == (body_model.num_vertices,)
    # Head vertices sit above the shoulders of the template.
    z = body_model.template[:, 2]
    assert 0 < int(mask.sum()) < body_model.num_vertices // 2
    assert float(z[mask].min()) > float(z[~mask].median())
    assert head == sk.JOINT_NAMES.index("head")


def test_same_body_in_two_poses_gives_zero_after_compensation(model64, body_model):
    # The estimated mesh is the ground-truth body, but posed: compensation must find the
    # pose and leave ~0 error; without compensation the error is large.
    rest = model64.rest_vertices(0.8 * torch.randn(1, 13, generator=torch.Generator().manual_seed(0),
                                                   dtype=torch.float64))[0]
    q = _pose()
    posed = model64.pose_rest(rest[None], q[None]).vertices[0]
    some = torch.zeros(rest.shape[0], dtype=torch.bool)
    some[::3] = True  # a third of the vertices pins the pose down (and keeps the test fast)
    fit = compensate_pose(model64, rest, posed, fit_mask=some)
    assert fit.converged
    assert float(fit.rms) < 1e-9 and float((fit.vertices - posed).norm(dim=-1).max()) < 1e-9
    assert float((fit.pose - q).abs().max()) < 1e-7
    # shape_v2v_error starting from another pose returns to the standard pose: error ~0
    # (float32 model: float precision).
    err = shape_v2v_error(body_model, rest.float(), rest.float(), init_pose=q.float())
    assert float(err.max) < 2e-5 and float(err.fit.pose.abs().max()) < 1e-4
    assert float(shape_v2v_error(model64, rest, rest, compensate=False).max) == 0.0


def test_constant_offset_closed_form(model64):
    rest = model64.template
    delta = torch.tensor([0.003, -0.004, 0.012], dtype=torch.float64)  # |delta| = 13 mm
    plain = shape_v2v_error(model64, rest + delta, rest, compensate=False)
    # (skin weights sum to 1 to float32 precision: ~1e-7 relative on vertex positions)
    assert abs(float(plain.mean) - 0.013) < 1e-6
    assert abs(float(plain.max) - 0.013) < 1e-6 and float(plain.std) < 1e-6
    # The root translation absorbs a rigid shift: ~0 after compensation, pose[0:3] = -delta.
    comp = shape_v2v_error(model64, rest + delta, rest)
    assert float(comp.max) < 1e-6
    assert torch.allclose(comp.fit.pose[:3], -delta, atol=1e-6)


def test_local_bump_is_measured_and_head_excluded(model64, body_model):
    rest = model64.template
    head = model_head_mask(model64)
    bump = torch.zeros_like(rest)
    bump[head, 1] = 0.05  # a 5 cm nose on the whole head: excluded
    err = shape_v2v_error(model64, rest + bump, rest)
    assert float(err.max) < 1e-6  # the body is untouched, and the head left out of the fit
    assert int(err.mask.sum()) == int((~head).sum())
    assert torch.allclose(err.per_vertex[head], torch.full((int(head.sum()),), 0.05, dtype=torch.float64), atol=1e-6)
    plain = shape_v2v_error(model64, rest + bump, rest, exclude_head=False, compensate=False)
    assert abs(float(plain.max) - 0.05) < 1e-6
    # Fitting the pose to the head too tilts the body: the error leaks onto it.
    leak = shape_v2v_error(body_model, (rest + bump).float(), rest.float(), fit_mask=torch.ones_like(head))
    assert float(leak.max) > 0.01
    # float32 model: same numbers to float precision
    bump[~head, 2] = 0.004 * torch.sin(20 * rest[~head, 0])  # and a body change that counts
    err32 = shape_v2v_error(body_model, (rest + bump).float(), rest.float())
    # Least squares: the fitted RMS is at most the RMS at pose 0 (the bump itself); a wavy
    # change cannot be posed away, so most of it stays (mean |bump| is 2.6 mm).
    rms_bump = float(bump[~head, 2].pow(2).mean().sqrt())
    assert float(err32.fit.rms) <= rms_bump + 1e-6
    assert 0.5 * float(bump[~head, 2].abs().mean()) < float(err32.mean) < float(bump[~head, 2].abs().mean())


import math

import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.errors import TorchtrackError
from torchtrack.evaluate import joint_tracking_error


def _rotations(T: int, J: int, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """Random rotations (T, J, 3, 3) from QR of Gaussian matrices (det +1)."""
    q, r = torch.linalg.qr(torch.randn(T, J, 3, 3, generator=gen, dtype=dtype))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[..., None, :]
    return q * torch.sign(torch.linalg.det(q))[..., None, None]


def _sequence(T=40, J=sk.NUM_JOINTS, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    gt = torch.randn(T, J, 3, generator=gen, dtype=dtype)
    return gt, _rotations(T, J, gen, dtype), gen


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_constant_local_offset_is_removed_exactly(dtype):
    gt, R, gen = _sequence(dtype=dtype)
    local = 0.05 * torch.randn(gt.shape[1], 3, generator=gen, dtype=dtype)  # fixed in each joint's frame
    tracked = gt + torch.einsum("tjab,jb->tja", R, local)
    err = joint_tracking_error(tracked, gt, R)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert float(err.mean) < tol
    assert float(err.per_frame.abs().max()) < tol
    assert torch.allclose(err.offsets, local[list(sk.EVAL_JOINT_INDICES)], atol=tol)
    # Plain error: the offset norm of each joint, every frame.
    expected = local[list(sk.EVAL_JOINT_INDICES)].norm(dim=-1)
    assert torch.allclose(err.per_joint_plain, expected, atol=tol)
    assert math.isclose(float(err.mean_plain), float(expected.mean()), rel_tol=1e-5)
    assert err.joint_names == tuple(sk.EVAL_JOINTS)
    assert err.per_frame.shape == (gt.shape[0],) and err.per_joint.shape == (20,)


def test_world_constant_offset_under_rotation_is_not_removed():
    # The same offset fixed in the WORLD frame looks time-varying in rotating joint frames.
    gt, R, _ = _sequence()
    offset = torch.tensor([0.03, 0.0, 0.04], dtype=torch.float64)
    err = joint_tracking_error(gt + offset, gt, R)
    assert math.isclose(float(err.mean_plain), 0.05, rel_tol=1e-12)
    assert 0.02 < float(err.mean) < 0.05
    # Identity rotations: a world offset is also a local one and disappears.
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    assert float(joint_tracking_error(gt + offset, gt, eye).mean) < 1e-12


def test_time_varying_error_is_kept_closed_form():
    # Local displacement alternating +a / -a along x: the mean is 0, nothing is removed.
    gt, R, _ = _sequence(T=40)
    a = 0.02
    sign = torch.tensor([1.0, -1.0], dtype=torch.float64).repeat(20)
    local = torch.zeros(40, gt.shape[1], 3, dtype=torch.float64)
    local[..., 0] = a * sign[:, None]
    tracked = gt + torch.einsum("tjab,tjb->tja", R, local)
    err = joint_tracking_error(tracked, gt, R)
    assert math.isclose(float(err.mean), a, rel_tol=1e-12)
    assert math.isclose(float(err.mean_plain), a, rel_tol=1e-12)
    # Mean local displacement (c, 0, 0) plus alternating +-a: normalised error = a exactly.
    local[..., 0] += 0.07
    tracked = gt + torch.einsum("tjab,tjb->tja", R, local)
    err = joint_tracking_error(tracked, gt, R)
    assert math.isclose(float(err.mean), a, rel_tol=1e-12)
    assert torch.allclose(err.offsets[:, 0], torch.full((20,), 0.07, dtype=torch.float64))


def test_matches_slow_twin_on_random_data():
    gt, R, gen = _sequence(T=25, J=7, seed=3)
    tracked = gt + 0.1 * torch.randn(gt.shape, generator=gen, dtype=torch.float64)
    err = joint_tracking_error(tracked, gt, R, joint_indices=None)
    # Loop-by-loop twin of the paper's procedure.
    total, count = 0.0, 0
    for j in range(7):
        d = [R[t, j].T @ (tracked[t, j] - gt[t, j]) for t in range(25)]
        mean_d = sum(d) / 25
        for t in range(25):
            p = tracked[t, j] - R[t, j] @ mean_d
            total += float((p - gt[t, j]).norm())
            count += 1
    assert math.isclose(float(err.mean), total / count, rel_tol=1e-12)
    assert err.joint_names == tuple(f"joint_{i}" for i in range(7))


def test_invalid_samples_are_left_out():
    gt, R, gen = _sequence(T=30)
    tracked = gt + 0.01
    ref = joint_tracking_error(tracked[:20], gt[:20], R[:20])
    gt_gap = gt.clone()
    gt_gap[20:] = float("nan")  # mocap gap at the end
    err = joint_tracking_error(tracked, gt_gap, R)
    assert math.isclose(float(err.mean), float(ref.mean), rel_tol=1e-12)
    assert torch.isnan(err.per_frame[20:]).all()
    valid = torch.arange(30) < 20
    err2 = joint_tracking_error(tracked, gt, R, valid=valid)
    assert math.isclose(float(err2.mean), float(ref.mean), rel_tol=1e-12)


def test_shape_errors():
    gt, R, _ = _sequence(T=5)
    with pytest.raises(TorchtrackError):
        joint_tracking_error(gt[:, :10], gt, R)
    with pytest.raises(TorchtrackError):
        joint_tracking_error(gt[:, :10], gt[:, :10], R[:, :10])  # default indices need 51 joints

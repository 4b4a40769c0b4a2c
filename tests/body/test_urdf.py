"""The exported URDF, loaded by pytorch-kinematics, reproduces our forward kinematics."""

import math

import pytorch_kinematics as pk
import torch

from torchtrack.body import skeleton as sk
from torchtrack.body.urdf import slot_angles, to_urdf, urdf_joint_names


def test_fk_matches_pytorch_kinematics(body_model64):
    m = body_model64
    gen = torch.Generator().manual_seed(7)
    shape = torch.randn(1, 13, generator=gen, dtype=torch.float64)
    chain = pk.build_chain_from_urdf(to_urdf(m, m.shape_rest_joints(shape)[0])).to(dtype=torch.float64)
    names = chain.get_joint_parameter_names()
    assert sorted(names) == sorted(urdf_joint_names(m))
    lo, hi = sk.dof_limits(torch.float64)
    lo = torch.where(torch.isinf(lo), torch.full_like(lo, -math.pi), lo)
    hi = torch.where(torch.isinf(hi), torch.full_like(hi, math.pi), hi)
    pose = lo + (hi - lo) * torch.rand(5, 31, generator=gen, dtype=torch.float64)
    pose[:, :3] = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    values = slot_angles(m, pose)
    order = [urdf_joint_names(m).index(n) for n in names]
    fk = chain.forward_kinematics(values[:, order])
    ours = m.joint_kinematics(shape, pose)
    for j, jname in enumerate(sk.JOINT_NAMES):
        M = fk[jname].get_matrix()
        assert (M[:, :3, 3] - ours.positions[:, j]).abs().max() < 1e-6, jname
        assert (M[:, :3, :3] - ours.rotations[:, j]).abs().max() < 1e-6, jname

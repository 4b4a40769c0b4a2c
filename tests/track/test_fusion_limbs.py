"""Per-limb fusion hypotheses: each composite takes exactly one limb from its donor, the same limb."""

import torch

from torchtrack.body import skeleton as sk
from torchtrack.track import fusion as fu

# The DoFs of each limb by name (an independent reference for fusion.LIMB_DOFS).
LIMB_JOINTS = {"arm_l": ("shoulder_l", "elbow_l", "wrist_l"), "arm_r": ("shoulder_r", "elbow_r", "wrist_r"),
               "leg_l": ("hip_l", "knee_l", "ankle_l"), "leg_r": ("hip_r", "knee_r", "ankle_r")}


def test_limb_dofs_are_the_limbs_by_name():
    for limb, joints in LIMB_JOINTS.items():
        named = tuple(i for i, n in enumerate(sk.DOF_NAMES) if n.startswith(joints))
        assert fu.LIMB_DOFS[limb] == named, limb


def test_limb_composites_take_one_limb_of_each_donor():
    g = torch.Generator().manual_seed(0)
    base, donors = torch.randn(31, generator=g), torch.randn(3, 31, generator=g)
    out = fu.limb_composites(base, donors)
    assert out.shape == (4 * 3, 31)
    for li, limb in enumerate(LIMB_JOINTS):  # limb-major: all donors' left arms first
        dofs = [i for i, n in enumerate(sk.DOF_NAMES) if n.startswith(LIMB_JOINTS[limb])]
        rest = [i for i in range(31) if i not in dofs]
        for d in range(3):
            q = out[li * 3 + d]
            assert torch.equal(q[dofs], donors[d, dofs]), (limb, d)  # the donor's same limb
            assert torch.equal(q[rest], base[rest]), (limb, d)       # everything else from the base

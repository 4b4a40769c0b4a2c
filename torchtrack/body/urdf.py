"""Export the skeleton of one body shape as URDF (for pytorch-kinematics and other tools).

Coupling resolved: every rotation slot becomes its own revolute joint (named
``<joint>__<k>``) with the slot's axis; the root's translation becomes three
prismatic joints. Set the URDF joint values to ``slot_angles(pose)`` (the
coupled spine then gets 1/3 of each spine DoF per joint). Links are named after
the skeleton joints and sit at the joint positions; rest frames are parallel to
the world axes.
"""

from __future__ import annotations

import torch

from . import skeleton as sk
from .model import BodyModel


def slot_angles(model: BodyModel, pose: torch.Tensor) -> torch.Tensor:
    """URDF joint values (B, 3 + n): root translation, then one angle per rotation slot."""
    return torch.cat([pose[:, :3], pose @ model.coupling.T.to(pose.dtype)], -1)


def urdf_joint_names(model: BodyModel) -> list[str]:
    """URDF joint names in the order of :func:`slot_angles`."""
    names = ["root__tx", "root__ty", "root__tz"]
    for s in range(len(model.slot_joint)):
        names.append(f"{sk.JOINT_NAMES[int(model.slot_joint[s])]}__{int(model.slot_pos[s])}")
    return names


def to_urdf(model: BodyModel, rest_joints: torch.Tensor, name: str = "torchtrack_body") -> str:
    """URDF text for rest joints (J, 3) of one body (e.g. ``model.shape_rest_joints(shape)[0]``)."""
    o = rest_joints.detach().double().cpu()
    axes = model.unit_slot_axes(torch.float64).cpu()
    lines = ['<?xml version="1.0"?>', f'<robot name="{name}">', '  <link name="world"/>']
    parent = "world"
    for k, axis in enumerate(("1 0 0", "0 1 0", "0 0 1")):
        link = f"root__t{k}"
        xyz = _xyz(o[0]) if k == 0 else "0 0 0"
        lines += [f'  <link name="{link}"/>', _joint(f"root__t{'xyz'[k]}", "prismatic", parent, link, xyz, axis)]
        parent = link
    for j, jname in enumerate(sk.JOINT_NAMES):
        p = sk.JOINT_PARENTS[j]
        parent = "root__t2" if p < 0 else sk.JOINT_NAMES[p]
        xyz = "0 0 0" if p < 0 else _xyz(o[j] - o[p])
        slots = [s for s in range(len(model.slot_joint)) if int(model.slot_joint[s]) == j]
        if not slots:
            lines += [f'  <link name="{jname}"/>', _joint(f"{jname}__fixed", "fixed", parent, jname, xyz, None)]
            continue
        for i, s in enumerate(slots):
            child = jname if i == len(slots) - 1 else f"{jname}__slot{i}"
            lines += [f'  <link name="{child}"/>',
                      _joint(f"{jname}__{int(model.slot_pos[s])}", "revolute", parent, child,
                             xyz if i == 0 else "0 0 0", _xyz(axes[s]))]
            parent = child
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _xyz(v: torch.Tensor) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _joint(name, kind, parent, child, xyz, axis) -> str:
    limit = '    <limit lower="-1e3" upper="1e3" effort="1" velocity="1"/>\n' if kind != "fixed" else ""
    axis_xml = f'    <axis xyz="{axis}"/>\n' if axis else ""
    return (f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
            f'    <origin xyz="{xyz}" rpy="0 0 0"/>\n{axis_xml}{limit}  </joint>')

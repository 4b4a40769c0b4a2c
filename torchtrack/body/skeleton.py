"""The 51-joint skeleton and its 31 degrees of freedom.

World frame (the project's, inherited from anny): metres, +Z up, the body
faces -Y in the rest pose, so +X is the body's left. The floor of the mean
body is z = 0. Joint rest frames are parallel to the world axes; every joint
rotation is a product of rotations about fixed axes given in that rest frame.

Joints are anny's ``game_engine`` rig without its weightless ``Root`` bone and
with ``neck_01`` merged into ``spine_03`` (its skin weights go to the chest), so
the ``head`` joint at the skull base carries the neck DoF. Fingers, clavicles
and toes (``ball``) are fixed joints (no DoF) that follow their parent.

DoF (index: name, axis, range in degrees). Positive angles mean: flexion or
forward bend for ``*_flex``, the limb moving away from the midline for
``*_abduct``, a left turn (seen from above) for twists of midline joints.

====  ==================  =========================================  ==============
 0-2  root_tx/ty/tz       translation of the pelvis, metres          unbounded
 3    root_yaw            pelvis, about +Z                           unbounded
 4    root_pitch          pelvis, about +X (forward lean positive)   [-90, 90]
 5    root_roll           pelvis, about +Y                           [-90, 90]
 6    spine_flex          +X, split 1/3 each over spine_01..03       [-30, 60]
 7    spine_lateral       +Y, split 1/3 each                         [-40, 40]
 8    spine_twist         +Z, split 1/3 each                         [-45, 45]
 9    head_flex           head, +X                                   [-45, 60]
10    head_turn           head, +Z                                   [-70, 70]
11-13 shoulder_l_*        upperarm_l: flex (-X), abduct (-Y), twist  see table
14    elbow_l_flex        lowerarm_l, hinge from the rest geometry   [-45, 145]
15    wrist_l_flex        hand_l, same hinge axis as the elbow       [-70, 70]
16-20 right arm, mirrored
21-23 hip_l_*             thigh_l: flex (-X), abduct (-Y), twist +Z  see table
24    knee_l_flex         calf_l, +X                                 [0, 150]
25    ankle_l_flex        foot_l, -X (toes up positive)              [-45, 30]
26-30 right leg, mirrored
====  ==================  =========================================  ==============

The coupling from the 31 DoF to the per-joint rotation angles is the fixed
linear map :func:`coupling_matrix` (only the spine couples several joints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

FINGERS = ("index", "middle", "pinky", "ring", "thumb")


def _arm(side: str) -> list[tuple[str, str]]:
    out = [(f"clavicle_{side}", "spine_03"), (f"upperarm_{side}", f"clavicle_{side}"),
           (f"lowerarm_{side}", f"upperarm_{side}"), (f"hand_{side}", f"lowerarm_{side}")]
    for finger in FINGERS:
        parent = f"hand_{side}"
        for k in (1, 2, 3):
            name = f"{finger}_0{k}_{side}"
            out.append((name, parent))
            parent = name
    return out


def _leg(side: str) -> list[tuple[str, str]]:
    return [(f"thigh_{side}", "pelvis"), (f"calf_{side}", f"thigh_{side}"),
            (f"foot_{side}", f"calf_{side}"), (f"ball_{side}", f"foot_{side}")]


_JOINTS: list[tuple[str, str | None]] = (
    [("pelvis", None), ("spine_01", "pelvis"), ("spine_02", "spine_01"), ("spine_03", "spine_02")]
    + _arm("l") + _arm("r") + [("head", "spine_03")] + _leg("l") + _leg("r")
)

JOINT_NAMES: tuple[str, ...] = tuple(n for n, _ in _JOINTS)
JOINT_PARENTS: tuple[int, ...] = tuple(-1 if p is None else JOINT_NAMES.index(p) for _, p in _JOINTS)
NUM_JOINTS = len(JOINT_NAMES)
assert NUM_JOINTS == 51

# The 20 semantic joints of the paper's joint tracking error (Sect. IV-B):
# evaluation name -> skeleton joint. "hand" is the knuckle of the middle finger.
EVAL_JOINTS: dict[str, str] = {
    "lower_back": "spine_01", "middle_back": "spine_02", "upper_back": "spine_03", "head": "head",
    **{f"{part}_{s}": joint for s in ("l", "r") for part, joint in (
        ("shoulder", f"upperarm_{s}"), ("elbow", f"lowerarm_{s}"), ("wrist", f"hand_{s}"),
        ("hand", f"middle_01_{s}"), ("hip", f"thigh_{s}"), ("knee", f"calf_{s}"),
        ("ankle", f"foot_{s}"), ("foot", f"ball_{s}"))},
}
EVAL_JOINT_INDICES: tuple[int, ...] = tuple(JOINT_NAMES.index(j) for j in EVAL_JOINTS.values())

# Five end effectors of Baak et al.: head, hands, feet (joint names).
END_EFFECTORS: tuple[str, ...] = ("head", "middle_01_l", "middle_01_r", "ball_l", "ball_r")


@dataclass(frozen=True)
class Dof:
    """One degree of freedom: its name, limits (radians or metres) and rotation slots.

    ``slots`` lists ``(joint, axis, coefficient)``: the DoF rotates ``joint``
    about ``axis`` (a name resolved by :func:`resolve_axes`) by
    ``coefficient * value``.
    """

    name: str
    lower: float
    upper: float
    slots: tuple[tuple[str, str, float], ...] = ()


_D = math.radians
_INF = math.inf


def _limb_dofs(side: str) -> list[Dof]:
    # Mirroring: for the right side the abduction axis flips sign (the arm moves to -X),
    # and so does a twist about +Z (so positive means "outward" on both sides).
    m = "" if side == "l" else "m"
    return [
        Dof(f"shoulder_{side}_flex", _D(-60), _D(170), ((f"upperarm_{side}", "-x", 1.0),)),
        Dof(f"shoulder_{side}_abduct", _D(-40), _D(130), ((f"upperarm_{side}", f"{m}-y", 1.0),)),
        Dof(f"shoulder_{side}_twist", _D(-80), _D(80), ((f"upperarm_{side}", f"bone:upperarm_{side}", 1.0),)),
        # the rest pose bends the elbow by 41 deg: -41 is a straight arm, -45 a slight hyperextension
        Dof(f"elbow_{side}_flex", _D(-45), _D(145), ((f"lowerarm_{side}", f"hinge:elbow_{side}", 1.0),)),
        Dof(f"wrist_{side}_flex", _D(-70), _D(70), ((f"hand_{side}", f"hinge:elbow_{side}", 1.0),)),
    ]


def _leg_dofs(side: str) -> list[Dof]:
    m = "" if side == "l" else "m"
    return [
        Dof(f"hip_{side}_flex", _D(-30), _D(120), ((f"thigh_{side}", "-x", 1.0),)),
        Dof(f"hip_{side}_abduct", _D(-30), _D(70), ((f"thigh_{side}", f"{m}-y", 1.0),)),
        Dof(f"hip_{side}_twist", _D(-45), _D(45), ((f"thigh_{side}", f"{m}z", 1.0),)),
        Dof(f"knee_{side}_flex", _D(0), _D(150), ((f"calf_{side}", "x", 1.0),)),
        Dof(f"ankle_{side}_flex", _D(-45), _D(30), ((f"foot_{side}", "-x", 1.0),)),
    ]


_SPINE = ("spine_01", "spine_02", "spine_03")
DOFS: tuple[Dof, ...] = tuple(
    [Dof("root_tx", -_INF, _INF), Dof("root_ty", -_INF, _INF), Dof("root_tz", -_INF, _INF),
     Dof("root_yaw", -_INF, _INF, (("pelvis", "z", 1.0),)),
     Dof("root_pitch", _D(-90), _D(90), (("pelvis", "x", 1.0),)),
     Dof("root_roll", _D(-90), _D(90), (("pelvis", "y", 1.0),)),
     Dof("spine_flex", _D(-30), _D(60), tuple((j, "x", 1 / 3) for j in _SPINE)),
     Dof("spine_lateral", _D(-40), _D(40), tuple((j, "y", 1 / 3) for j in _SPINE)),
     Dof("spine_twist", _D(-45), _D(45), tuple((j, "z", 1 / 3) for j in _SPINE)),
     Dof("head_flex", _D(-45), _D(60), (("head", "x", 1.0),)),
     Dof("head_turn", _D(-70), _D(70), (("head", "z", 1.0),))]
    + _limb_dofs("l") + _limb_dofs("r") + _leg_dofs("l") + _leg_dofs("r")
)
NUM_DOF = len(DOFS)
assert NUM_DOF == 31
DOF_NAMES: tuple[str, ...] = tuple(d.name for d in DOFS)
TRANSLATION_DOFS = (0, 1, 2)


def dof_index(name: str) -> int:
    return DOF_NAMES.index(name)


def dof_limits(dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper limits (31,) each; translations and yaw are unbounded (inf)."""
    lo = torch.tensor([d.lower for d in DOFS], dtype=dtype, device=device)
    hi = torch.tensor([d.upper for d in DOFS], dtype=dtype, device=device)
    return lo, hi


@dataclass(frozen=True)
class SlotTable:
    """Rotation slots in application order: joint j's rotation is the ordered
    product of its slots' axis rotations, R_j = prod_s exp(theta_s [a_s]_x).

    joint (n,) joint index per slot; axis_name per slot; coupling (n, 31): theta = q @ coupling.T
    """

    joint: tuple[int, ...]
    axis_name: tuple[str, ...]
    coupling: torch.Tensor


def slot_table() -> SlotTable:
    """Build the slot table from :data:`DOFS` (slots of one joint stay in DoF order)."""
    keyed: dict[tuple[str, str], int] = {}
    entries: list[tuple[int, str]] = []
    for d in DOFS:
        for joint, axis, _ in d.slots:
            if (joint, axis) not in keyed:
                keyed[(joint, axis)] = len(entries)
                entries.append((JOINT_NAMES.index(joint), axis))
    order = sorted(range(len(entries)), key=lambda i: (entries[i][0], i))
    remap = {old: new for new, old in enumerate(order)}
    coupling = torch.zeros(len(entries), NUM_DOF, dtype=torch.float64)
    for k, d in enumerate(DOFS):
        for joint, axis, coef in d.slots:
            coupling[remap[keyed[(joint, axis)]], k] += coef
    return SlotTable(joint=tuple(entries[i][0] for i in order),
                     axis_name=tuple(entries[i][1] for i in order), coupling=coupling)


def resolve_axes(axis_names: tuple[str, ...], rest_joints: torch.Tensor) -> torch.Tensor:
    """Unit axes (n, 3) for slot axis names, using rest joint positions (J, 3).

    Names: ``x``, ``-y``, ``mz`` (mirrored: sign flipped, for the right side), ``m-y``;
    ``bone:J`` (from joint J towards its first child); ``hinge:elbow_S``
    (the elbow's flexion axis, normal to upper arm and forearm, oriented so that
    positive angles bend the forearm forwards).
    """
    return torch.stack([_axis(name, rest_joints) for name in axis_names])


def _axis(name: str, rest: torch.Tensor) -> torch.Tensor:
    basis = {"x": 0, "y": 1, "z": 2}
    sign = 1.0
    if name.startswith("m"):
        name, sign = name[1:], -1.0
    if name.startswith("-"):
        name, sign = name[1:], -sign
    if name in basis:
        v = torch.zeros(3, dtype=rest.dtype, device=rest.device)
        v[basis[name]] = sign
        return v
    kind, _, joint = name.partition(":")
    j = lambda n: rest[JOINT_NAMES.index(n)]  # noqa: E731
    if kind == "bone":
        child = JOINT_PARENTS.index(JOINT_NAMES.index(joint))
        return sign * _unit(rest[child] - j(joint))
    if kind == "hinge":
        side = joint[-1]
        upper = _unit(j(f"lowerarm_{side}") - j(f"upperarm_{side}"))
        fwd = torch.tensor([0.0, -1.0, 0.0], dtype=rest.dtype, device=rest.device)
        # flexion rotates the forearm from "along the upper arm" towards the front
        return sign * _unit(torch.linalg.cross(upper, fwd))
    raise ValueError(f"unknown axis name {name!r}")


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm()

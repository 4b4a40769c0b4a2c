"""Declarative skeleton maps: how a BVH rig's joints correspond to our 51-joint skeleton.

Built-in maps (:data:`SKELETON_MAPS`): ``torchtrack`` (our own :func:`~torchtrack.synth.bvh.write_bvh`
files), ``cmu`` (CMU as converted to BVH: ``Hips``, ``LeftUpLeg``, ``LeftHip``/``LeftElbow``
variants), ``cc_base`` (the iClone / Character Creator ``CC_Base_*`` rig, e.g. the IClone-CMU-Mocap
conversion, with or without an ``RL_BoneRoot`` above ``CC_Base_Hip``) and ``mixamo``
(``mixamorig:Hips``, ``mixamorig:LeftArm``, ...). :func:`detect_map` picks the one that matches
most of a file's joint names; a user's own rig comes as a JSON file (:func:`load_skeleton_map`).

JSON format (one object; only ``name`` and ``joints`` are required, every other key takes the
:class:`SkeletonMap` default, or the value of the built-in map named by ``"base"``; the ``#``
notes below explain the keys and are not part of the file)::

    {
      "name": "myrig",                        # free text, shown in logs and results
      "base": "cmu",                          # optional: start from this built-in map
      "joints": {"pelvis": ["Hips"], "thigh_l": ["L_Thigh", "LeftUpLeg"], ...},
                                              # our joint -> source names, first present wins
      "position_weights": {"thigh_l": 1.0, "thigh_r": 1.0},
      "bones": [["thigh_l", "calf_l", 1.0], ...],   # [our joint, our joint, weight]
      "head": ["Head"],                       # source joints whose rotation turns our head
      "head_weight": 1.0,
      "prior_weights": {"root_pitch": 0.05},  # DoF name -> pull towards 0 (metres per radian)
      "relative_bones": [["pelvis", "spine_03"], ...],
      "rest_pose": "zero",                    # "zero" or "motion" (see SkeletonMap)
      "rest_directions": [["pelvis", "spine_03", [0.0, -0.04, 1.0]], ...],
      "namespace": "",                        # e.g. "mixamorig": preferred on detection
      "leading_tpose": false,                 # drop leading T-pose frames by default
      "metres_per_unit": 0.01                 # file units; null = detect from the skeleton
    }

Our joint names are :data:`torchtrack.body.skeleton.JOINT_NAMES`, DoF names
:data:`~torchtrack.body.skeleton.DOF_NAMES`. Source names match case-insensitively, after
dropping a ``namespace:`` prefix. Directions are in our frame (metres, +Z up, facing -Y).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from ..body import skeleton as sk
from ..errors import DataFileError, TorchtrackError
from ..io_utils import atomic_write_text

#: CMU units to metres (the CMU database's documented scale).
CMU_METRES_PER_UNIT = 0.056444

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class SkeletonMap:
    """How a source skeleton corresponds to ours.

    joints: our joint -> candidate source names (the first present is used; names
    match case-insensitively, after dropping a ``namespace:`` prefix);
    position_weights: our joint -> weight of its position residual (absent = 0);
    bones: (our joint, our joint, weight) whose direction is matched to the source's;
    head: candidate source joints whose rotation drives our head orientation (the joint's
    global rotation must be the identity when the source stands in its rest posture);
    prior_weights: DoF name -> weight of a pull towards 0 (metres per radian), which
    settles redundancies such as pelvis pitch against spine flexion;
    relative_bones: bones whose direction is transferred *relative to the rest poses*
    (our rest direction turned by the rotation that takes the source's rest direction to
    its current one, both rest directions first turned to the frame's heading, the yaw of
    the source's hip line), for bones whose rest directions differ by skeleton design (the
    spine's curve, the feet) while both rest poses mean the same posture; the other
    bones copy the source's absolute direction (limbs, whose rest poses differ: A-pose
    against arms down or T-pose);
    rest_pose: ``"zero"`` when every channel at zero is the source's rest posture (CMU,
    Mixamo, ours); ``"motion"`` when it is not a posture at all (CC_Base, whose bones all
    point along their parent's +Y at zero): bone lengths are then the median over the
    motion, foot heights its 5 % levels, and relative bones need ``rest_directions``;
    rest_directions: (our joint, our joint, unit direction (3,) in our frame) of the source
    in its rest posture, replacing the zero-channel direction of a relative bone;
    namespace: the ``namespace:`` prefix this rig's files carry (detection prefers the map);
    leading_tpose: the rig's files may start with T-pose frames that are not motion
    (:func:`torchtrack.synth.retarget.import_bvh` drops them by default);
    metres_per_unit: the file units in metres (None: detect from the skeleton's height).
    """

    name: str
    joints: dict[str, tuple[str, ...]]
    position_weights: dict[str, float] = field(default_factory=dict)
    bones: tuple[tuple[str, str, float], ...] = ()
    head: tuple[str, ...] = ()
    head_weight: float = 1.0
    prior_weights: dict[str, float] = field(default_factory=dict)
    relative_bones: tuple[tuple[str, str], ...] = ()
    rest_pose: str = "zero"
    rest_directions: tuple[tuple[str, str, Vec3], ...] = ()
    namespace: str = ""
    leading_tpose: bool = False
    metres_per_unit: float | None = None


# ------------------------------------------------------------------------------ built-in maps
def _torchtrack_map() -> SkeletonMap:
    names = sk.JOINT_NAMES
    bones = tuple((names[p], names[j], 1.0) for j, p in enumerate(sk.JOINT_PARENTS) if p >= 0)
    return SkeletonMap("torchtrack", {n: (n,) for n in names}, {n: 1.0 for n in names}, bones, ("head",),
                       metres_per_unit=0.01)


def _humanoid_bones() -> tuple[tuple[str, str, float], ...]:
    """The bones matched for a humanoid rig: hip and shoulder lines, trunk, neck, limbs."""
    bones = [("thigh_l", "thigh_r", 1.0), ("upperarm_r", "upperarm_l", 1.0), ("pelvis", "spine_03", 1.0),
             ("spine_03", "head", 1.0)]
    for s in "lr":
        bones += [(f"thigh_{s}", f"calf_{s}", 1.0), (f"calf_{s}", f"foot_{s}", 1.0), (f"foot_{s}", f"ball_{s}", 0.5),
                  (f"upperarm_{s}", f"lowerarm_{s}", 1.0), (f"lowerarm_{s}", f"hand_{s}", 1.0),
                  (f"hand_{s}", f"middle_01_{s}", 0.3)]  # our wrist is a hinge: the hand only roughly follows
    return tuple(bones)


# The source's hip joints place the pelvis; everything else follows bone directions only,
# as the proportions differ (CMU's trunk is short, its hip joints sit low; CC_Base's legs are long).
_HIP_WEIGHTS = {"thigh_l": 1.0, "thigh_r": 1.0}
_TRUNK_PRIOR = {n: 0.05 for n in ("root_pitch", "root_roll", "spine_flex", "spine_lateral", "spine_twist")}
_RELATIVE = (("pelvis", "spine_03"), ("spine_03", "head"), ("foot_l", "ball_l"), ("foot_r", "ball_r"))


def _cmu_map() -> SkeletonMap:
    """CMU as converted to BVH (classic ``LeftUpLeg`` names and the ``LeftHip``/``LeftElbow`` variant);
    it also matches un-namespaced Mixamo-style names."""
    j: dict[str, tuple[str, ...]] = {"pelvis": ("Hips", "Hip", "pelvis"),
                                     "spine_03": ("Spine2", "Spine1", "Chest2", "Chest"), "head": ("Head",)}
    for s, side in (("l", "Left"), ("r", "Right")):
        c = side[0]
        j |= {f"thigh_{s}": (f"{side}UpLeg", f"{side}Hip"), f"calf_{s}": (f"{side}Leg", f"{side}Knee"),
              f"foot_{s}": (f"{side}Foot", f"{side}Ankle"), f"ball_{s}": (f"{side}ToeBase", f"{side}Toe"),
              f"upperarm_{s}": (f"{side}Arm", f"{side}Shoulder"), f"lowerarm_{s}": (f"{side}ForeArm", f"{side}Elbow"),
              f"hand_{s}": (f"{side}Hand", f"{side}Wrist"),
              f"middle_01_{s}": (f"{side}HandMiddle1", f"{side}FingerBase", f"{c}Fingers", f"{side}HandIndex1")}
    return SkeletonMap("cmu", j, dict(_HIP_WEIGHTS), _humanoid_bones(), ("Head",), prior_weights=dict(_TRUNK_PRIOR),
                       relative_bones=_RELATIVE, metres_per_unit=CMU_METRES_PER_UNIT)


def _mixamo_map() -> SkeletonMap:
    """Mixamo (``mixamorig:Hips``, ``mixamorig:LeftArm``, ...): every channel zero is its T-pose."""
    j: dict[str, tuple[str, ...]] = {"pelvis": ("Hips",), "spine_03": ("Spine2", "Spine1"), "head": ("Head",)}
    for s, side in (("l", "Left"), ("r", "Right")):
        j |= {f"thigh_{s}": (f"{side}UpLeg",), f"calf_{s}": (f"{side}Leg",), f"foot_{s}": (f"{side}Foot",),
              f"ball_{s}": (f"{side}ToeBase",), f"upperarm_{s}": (f"{side}Arm",),
              f"lowerarm_{s}": (f"{side}ForeArm",), f"hand_{s}": (f"{side}Hand",),
              f"middle_01_{s}": (f"{side}HandMiddle1", f"{side}HandIndex1")}
    return SkeletonMap("mixamo", j, dict(_HIP_WEIGHTS), _humanoid_bones(), ("Head",),
                       prior_weights=dict(_TRUNK_PRIOR), relative_bones=_RELATIVE, namespace="mixamorig")


# CC_Base rest directions (our frame), measured on the T-pose frame that the IClone-CMU-Mocap
# conversion puts first (frame 0 of cmu-cc/007_03.bvh; identical in every file that has it):
# the trunk leans 2.4 deg forward, the neck 4.9 deg back, the feet point 10.5 deg down, 7 deg out.
_CC_REST = (("pelvis", "spine_03", (0.001, -0.0422, 0.9991)), ("spine_03", "head", (0.0, 0.086, 0.9963)),
            ("foot_l", "ball_l", (0.1171, -0.976, -0.1837)), ("foot_r", "ball_r", (-0.116, -0.9767, -0.1803)))


def _cc_base_map() -> SkeletonMap:
    """The iClone / Character Creator ``CC_Base`` rig (99 joints with twist, finger and ShareBone
    helpers; centimetres). Its zero pose is no posture (every bone along its parent's +Y), so the
    rest geometry comes from the motion and :data:`_CC_REST`."""
    j: dict[str, tuple[str, ...]] = {"pelvis": ("CC_Base_Hip", "CC_Base_Pelvis"), "spine_03": ("CC_Base_Spine02",),
                                     "head": ("CC_Base_Head",)}
    for s, c in (("l", "L"), ("r", "R")):
        p = f"CC_Base_{c}_"
        j |= {f"thigh_{s}": (p + "Thigh",), f"calf_{s}": (p + "Calf",), f"foot_{s}": (p + "Foot",),
              f"ball_{s}": (p + "ToeBase",), f"upperarm_{s}": (p + "Upperarm",),
              f"lowerarm_{s}": (p + "Forearm",), f"hand_{s}": (p + "Hand",),
              f"middle_01_{s}": (p + "Mid1", p + "Index1")}
    return SkeletonMap("cc_base", j, dict(_HIP_WEIGHTS), _humanoid_bones(), ("CC_Base_Head",),
                       prior_weights=dict(_TRUNK_PRIOR), relative_bones=_RELATIVE, rest_pose="motion",
                       rest_directions=_CC_REST, leading_tpose=True, metres_per_unit=0.01)


SKELETON_MAPS: dict[str, SkeletonMap] = {"torchtrack": _torchtrack_map(), "cmu": _cmu_map(),
                                         "cc_base": _cc_base_map(), "mixamo": _mixamo_map()}


# ------------------------------------------------------------------------------ resolving
class ResolvedMap(NamedTuple):
    """A map applied to one file: our (M,) and source (M,) joint indices, position weights (M,),
    bones (B, 2) into the M mapped joints, their weights (B,) and relative flags (B,) bool,
    source head joint (-1 = none), prior weights (31,), rest directions (B, 3) from the map
    (zero rows: take the file's zero pose), and the map's ``rest_pose``."""

    name: str
    ours: torch.Tensor
    source: torch.Tensor
    weights: torch.Tensor
    bones: torch.Tensor
    bone_weights: torch.Tensor
    relative: torch.Tensor
    head: int
    prior: torch.Tensor
    rest_directions: torch.Tensor
    rest_pose: str


def _key(name: str) -> str:
    return name.rsplit(":", 1)[-1].lower()


def _lookup(bvh) -> dict[str, int]:
    return {_key(n): i for i, n in enumerate(bvh.names) if not bvh.joints[i].is_end}


def _matches(smap: SkeletonMap, lookup: dict[str, int]) -> tuple[list[int], list[int]]:
    ours, src = [], []
    for our_name, candidates in smap.joints.items():
        hit = next((lookup[_key(c)] for c in candidates if _key(c) in lookup), None)
        if hit is not None:
            ours.append(sk.JOINT_NAMES.index(our_name))
            src.append(hit)
    return ours, src


def resolve_map(smap: SkeletonMap, bvh) -> ResolvedMap:
    """Look the map's source names up in ``bvh`` (raises when fewer than 8 joints match)."""
    lookup = _lookup(bvh)
    ours, src = _matches(smap, lookup)
    if len(ours) < 8:
        raise TorchtrackError(f"{bvh.path or 'BVH'}: only {len(ours)} joints match the {smap.name!r} skeleton map")
    ix = sk.JOINT_NAMES.index
    pos = {o: k for k, o in enumerate(ours)}
    bones = [(pos[a], pos[b], w) for a, b, w in ((ix(x), ix(y), w) for x, y, w in smap.bones) if a in pos and b in pos]
    head = next((lookup[_key(c)] for c in smap.head if _key(c) in lookup), -1)
    weights = [smap.position_weights.get(sk.JOINT_NAMES[o], 0.0) for o in ours]
    prior = torch.tensor([smap.prior_weights.get(n, 0.0) for n in sk.DOF_NAMES], dtype=torch.float64)
    f64 = lambda a: torch.tensor(a, dtype=torch.float64)
    relative = {(ix(x), ix(y)) for x, y in smap.relative_bones}
    rest_dirs = {(ix(x), ix(y)): d for x, y, d in smap.rest_directions}
    pair = lambda bone: (ours[bone[0]], ours[bone[1]])
    rest = [rest_dirs.get(pair(b), (0.0, 0.0, 0.0)) for b in bones]
    return ResolvedMap(smap.name, torch.tensor(ours), torch.tensor(src), f64(weights),
                       torch.tensor([b[:2] for b in bones], dtype=torch.long).reshape(-1, 2),
                       f64([b[2] for b in bones]), torch.tensor([pair(b) in relative for b in bones], dtype=torch.bool),
                       head, prior, f64(rest).reshape(-1, 3), smap.rest_pose)


def _namespace(bvh) -> str:
    spaces = {n.rsplit(":", 1)[0].lower() for n in bvh.names if ":" in n}
    return spaces.pop() if len(spaces) == 1 else ""


def _unmapped_names(bvh, smap: SkeletonMap | None, limit: int = 40) -> str:
    used = set(_matches(smap, _lookup(bvh))[1]) if smap is not None else set()
    names = [n for i, n in enumerate(bvh.names) if not bvh.joints[i].is_end and i not in used]
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def detect_map(bvh) -> SkeletonMap:
    """The built-in skeleton map matching the largest fraction of its joints in the file
    (ties: the map whose ``namespace`` the file's names carry).

    Raises :class:`TorchtrackError` naming the file and listing the joint names no map could
    take when every map matches fewer than 8 joints.
    """
    lookup, space = _lookup(bvh), _namespace(bvh)
    best, score, best_count = None, (-1.0, False), 0
    for smap in SKELETON_MAPS.values():
        n = len(_matches(smap, lookup)[0])
        s = (n / len(smap.joints), bool(smap.namespace) and smap.namespace.lower() == space)
        if n >= 8 and s > score:
            best, score = smap, s
        best_count = max(best_count, n)
    if best is None:
        raise TorchtrackError(
            f"{bvh.path or 'BVH'}: unknown skeleton: no built-in map ({', '.join(SKELETON_MAPS)}) matches more "
            f"than {best_count} of its joints (8 needed). Joint names it could not map: {_unmapped_names(bvh, None)}. "
            "Pass skeleton_map= a SkeletonMap or a JSON map file (see torchtrack.synth.skeleton_maps)")
    return best


def describe_unmapped(bvh, smap: SkeletonMap) -> tuple[list[str], str]:
    """Our joints of ``smap`` that found no source joint, and the file's joint names the map leaves unused."""
    ours, _ = _matches(smap, _lookup(bvh))
    missing = [n for n in smap.joints if sk.JOINT_NAMES.index(n) not in ours]
    return missing, _unmapped_names(bvh, smap)


# ------------------------------------------------------------------------------ JSON
_FIELDS = {f.name for f in dataclasses.fields(SkeletonMap)}


def skeleton_map_to_dict(smap: SkeletonMap) -> dict:
    """A JSON-ready dict of ``smap`` (the format of the module docstring, without ``base``)."""
    d = dataclasses.asdict(smap)
    d["joints"] = {k: list(v) for k, v in smap.joints.items()}
    d["bones"] = [list(b) for b in smap.bones]
    d["head"] = list(smap.head)
    d["relative_bones"] = [list(b) for b in smap.relative_bones]
    d["rest_directions"] = [[a, b, list(v)] for a, b, v in smap.rest_directions]
    return d


def save_skeleton_map(path: str | os.PathLike, smap: SkeletonMap) -> Path:
    """Write ``smap`` as a JSON map file, atomically."""
    return atomic_write_text(path, json.dumps(skeleton_map_to_dict(smap), indent=2) + "\n")


def load_skeleton_map(path: str | os.PathLike) -> SkeletonMap:
    """Read a JSON map file (format: module docstring); :class:`DataFileError` naming the file on bad content."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DataFileError(path, f"cannot read skeleton map ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFileError(path, f"skeleton map is not valid JSON ({exc})") from None
    try:
        return skeleton_map_from_dict(raw)
    except (TypeError, ValueError, KeyError) as exc:
        raise DataFileError(path, f"bad skeleton map: {exc}") from None


def skeleton_map_from_dict(raw: object) -> SkeletonMap:
    """A checked :class:`SkeletonMap` from a parsed JSON object (ValueError/TypeError on bad content)."""
    if not isinstance(raw, dict):
        raise TypeError(f"expected a JSON object, found {type(raw).__name__}")
    unknown = sorted(set(raw) - _FIELDS - {"base"})
    if unknown:
        raise ValueError(f"unknown keys {unknown}; allowed: base, {', '.join(sorted(_FIELDS))}")
    base = raw.get("base")
    if base is not None and base not in SKELETON_MAPS:
        raise ValueError(f"'base' must be one of {list(SKELETON_MAPS)}, got {base!r}")
    d = skeleton_map_to_dict(SKELETON_MAPS[base]) if base else {}
    d |= {k: v for k, v in raw.items() if k != "base"}
    for key in ("name", "joints"):
        if key not in d:
            raise ValueError(f"missing required key {key!r}")
    return _checked(d)


def _str(v, what: str) -> str:
    if not isinstance(v, str):
        raise TypeError(f"{what} must be a string, got {v!r}")
    return v


def _num(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise TypeError(f"{what} must be a finite number, got {v!r}")
    return float(v)


def _our_joint(v, what: str) -> str:
    if _str(v, what) not in sk.JOINT_NAMES:
        raise ValueError(f"{what}: {v!r} is not one of our joints ({', '.join(sk.JOINT_NAMES)})")
    return v


def _list(v, what: str, length: int | None = None) -> list:
    if not isinstance(v, list) or (length is not None and len(v) != length):
        raise TypeError(f"{what} must be a list{'' if length is None else f' of {length} items'}, got {v!r}")
    return v


def _dict(v, what: str) -> dict:
    if not isinstance(v, dict):
        raise TypeError(f"{what} must be an object, got {v!r}")
    return v


def _checked(d: dict) -> SkeletonMap:
    joints = {}
    for k, v in _dict(d["joints"], "joints").items():
        names = [v] if isinstance(v, str) else _list(v, f"joints[{k!r}]")
        joints[_our_joint(k, "joints key")] = tuple(_str(n, f"joints[{k!r}] entry") for n in names)
    if not joints:
        raise ValueError("joints is empty")
    weights = {_our_joint(k, "position_weights key"): _num(v, f"position_weights[{k!r}]")
               for k, v in _dict(d.get("position_weights", {}), "position_weights").items()}
    bones = tuple((_our_joint(b[0], "bone"), _our_joint(b[1], "bone"), _num(b[2], "bone weight"))
                  for b in (_list(x, "each bone", 3) for x in _list(d.get("bones", []), "bones")))
    prior = {}
    for k, v in _dict(d.get("prior_weights", {}), "prior_weights").items():
        if k not in sk.DOF_NAMES:
            raise ValueError(f"prior_weights: {k!r} is not one of our DoF ({', '.join(sk.DOF_NAMES)})")
        prior[k] = _num(v, f"prior_weights[{k!r}]")
    relative = tuple((_our_joint(b[0], "relative bone"), _our_joint(b[1], "relative bone"))
                     for b in (_list(x, "each relative bone", 2) for x in _list(d.get("relative_bones", []),
                                                                              "relative_bones")))
    rest_dirs = tuple(_rest_direction(x) for x in _list(d.get("rest_directions", []), "rest_directions"))
    rest_pose = _str(d.get("rest_pose", "zero"), "rest_pose")
    if rest_pose not in ("zero", "motion"):
        raise ValueError(f"rest_pose must be 'zero' or 'motion', got {rest_pose!r}")
    given = {(a, b) for a, b, _ in rest_dirs}
    if rest_pose == "motion" and not set(relative) <= given:
        raise ValueError(f"rest_pose 'motion' needs rest_directions for every relative bone; missing "
                         f"{sorted(set(relative) - given)}")
    mpu = d.get("metres_per_unit")
    if mpu is not None and not _num(mpu, "metres_per_unit") > 0:
        raise ValueError(f"metres_per_unit must be positive, got {mpu!r}")
    leading = d.get("leading_tpose", False)
    if not isinstance(leading, bool):
        raise TypeError(f"leading_tpose must be true or false, got {leading!r}")
    return SkeletonMap(_str(d["name"], "name"), joints, weights, bones,
                       tuple(_str(h, "head entry") for h in _list(d.get("head", []), "head")),
                       _num(d.get("head_weight", 1.0), "head_weight"), prior, relative, rest_pose, rest_dirs,
                       _str(d.get("namespace", ""), "namespace"), leading, None if mpu is None else float(mpu))


def _rest_direction(x) -> tuple[str, str, Vec3]:
    a, b, v = _list(x, "each rest direction", 3)
    v = tuple(_num(c, "rest direction component") for c in _list(v, "rest direction vector", 3))
    if float(np.linalg.norm(v)) < 1e-6:
        raise ValueError(f"rest direction of {a}-{b} is zero")  # normalised where it is used
    return _our_joint(a, "rest direction"), _our_joint(b, "rest direction"), v


def as_skeleton_map(spec: SkeletonMap | str | os.PathLike) -> SkeletonMap:
    """A map from a :class:`SkeletonMap`, a built-in name or the path of a JSON map file."""
    if isinstance(spec, SkeletonMap):
        return spec
    if isinstance(spec, str) and spec in SKELETON_MAPS:
        return SKELETON_MAPS[spec]
    if isinstance(spec, os.PathLike) or str(spec).lower().endswith(".json") or os.path.exists(str(spec)):
        return load_skeleton_map(spec)
    raise TorchtrackError(f"unknown skeleton map {spec!r}: pass one of {list(SKELETON_MAPS)}, a SkeletonMap "
                          "or a JSON map file")

"""Skeleton maps on synthetic rigs (no real data): CC_Base, Mixamo and CMU names on one T-pose
skeleton, unknown rigs, JSON maps."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from torchtrack.body import skeleton as sk
from torchtrack.errors import DataFileError, TorchtrackError
from torchtrack.synth import bvh
from torchtrack.synth.motions import posed_joints
from torchtrack.synth.retarget import detect_units, import_bvh, leading_tpose_frames
from torchtrack.synth.skeleton_maps import (SKELETON_MAPS, detect_map, load_skeleton_map, resolve_map,
                                            save_skeleton_map, skeleton_map_from_dict)

YUP = bvh.OURS_TO_YUP  # our frame -> the file's Y-up frame


def _file_dir(name: str) -> np.ndarray:
    """The cc_base map's rest direction of a relative bone, in the file's frame."""
    d = {(a, b): v for a, b, v in SKELETON_MAPS["cc_base"].rest_directions}[tuple(name.split(">"))]
    return YUP @ np.asarray(d)


# CC_Base-like skeleton in a T-pose, centimetres, Y up, facing +Z: (name, parent, offset). The trunk,
# neck and feet lean like the CC_Base rest directions, so every rig naming below means one posture.
def _skeleton() -> list[tuple[str, str | None, np.ndarray]]:
    trunk, neck = _file_dir("pelvis>spine_03"), _file_dir("spine_03>head")
    out = [("Hip", None, np.zeros(3)), ("Pelvis", "Hip", np.zeros(3)), ("Waist", "Hip", 8 * trunk),
           ("Spine01", "Waist", 7 * trunk), ("Spine02", "Spine01", 13 * trunk), ("NeckTwist01", "Spine02", 20 * neck),
           ("Head", "NeckTwist01", 9 * neck)]
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        toe = _file_dir(f"foot_{side.lower()}>ball_{side.lower()}")
        out += [(f"{side}_Thigh", "Pelvis", np.array([sgn * 9.5, -2.0, 0.0])), (f"{side}_Calf", f"{side}_Thigh", [0, -45.0, 0]),
                (f"{side}_Foot", f"{side}_Calf", [0, -44.0, 0]), (f"{side}_ToeBase", f"{side}_Foot", 13 * toe),
                (f"{side}_Clavicle", "Spine02", [sgn * 5.0, 19.0, 0]), (f"{side}_Upperarm", f"{side}_Clavicle", [sgn * 13.0, 0, 0]),
                (f"{side}_UpperarmTwist01", f"{side}_Upperarm", [sgn * 12.0, 0, 0]),
                (f"{side}_Forearm", f"{side}_Upperarm", [sgn * 26.0, 0, 0]), (f"{side}_Hand", f"{side}_Forearm", [sgn * 25.0, 0, 0]),
                (f"{side}_Mid1", f"{side}_Hand", [sgn * 10.0, 0, 0])]
    return [(n, p, np.asarray(o, dtype=np.float64)) for n, p, o in out]


def _local_rotations(t: float) -> dict[str, np.ndarray]:
    """Local rotations of a walk-like frame at phase t in [0, 1] (elbows stay bent: our elbow cannot
    straighten past 31 deg)."""
    R = lambda axis, deg: Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    swing = 25 * math.sin(2 * math.pi * t)
    return {"Hip": R("y", 30 * t), "Spine01": R("x", 8 * t), "Head": R("y", 20 * t) @ R("x", -10 * t),
            "L_Upperarm": R("z", -55 - 10 * t), "R_Upperarm": R("z", 55 + 10 * t),
            "L_Forearm": R("y", -50 - 30 * t), "R_Forearm": R("y", 50 + 30 * t),
            "L_Thigh": R("x", -swing), "R_Thigh": R("x", swing), "L_Calf": R("x", 10 + 40 * t),
            "R_Calf": R("x", 50 - 40 * t), "L_Foot": R("x", 10 * math.sin(2 * math.pi * t))}


def make_bvh(rename: dict[str, str] | None = None, prefix: str = "CC_Base_", frames: int = 24, tpose: bool = True,
             bone_root: bool = False) -> str:
    """A synthetic BVH of the skeleton above (frame 0 a T-pose when ``tpose``), names ``prefix + name``
    unless ``rename`` maps them; ``bone_root`` adds an ``RL_BoneRoot`` turned -90 deg about X above the hips."""
    skel = _skeleton()
    name = lambda n: rename.get(n, prefix + n) if rename is not None else prefix + n
    children = {n: [c for c, p, _ in skel if p == n] for n, _, _ in skel}
    offsets = {n: o for n, _, o in skel}
    hip_height = 92.0
    lines, order = ["HIERARCHY"], []
    rot = "CHANNELS 3 Zrotation Yrotation Xrotation"

    def node(n: str, depth: int, root: bool) -> None:
        ind = "  " * depth
        off = [0.0, 0.0, hip_height] if (bone_root and n == "Hip") else offsets[n]
        lines.extend([f"{ind}{'ROOT' if root else 'JOINT'} {name(n)}", f"{ind}{{",
                      f"{ind}  OFFSET {' '.join(f'{v:.6f}' for v in off)}",
                      f"{ind}  {'CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation' if root else rot}"])
        order.append(n)
        for c in children[n]:
            node(c, depth + 1, False)
        if not children[n]:
            lines.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET 0 5 0", f"{ind}  }}"])
        lines.append(f"{ind}}}")

    if bone_root:
        lines.extend(["ROOT RL_BoneRoot", "{", "  OFFSET 0 0 0",
                      "  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation"])
        node("Hip", 1, False)
        lines.append("}")
    else:
        node("Hip", 0, True)
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.03333340"]
    euler = lambda m: Rotation.from_matrix(m).as_euler("ZYX", degrees=True)
    to_x = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    for f in range(frames):
        t = (f - 1) / max(frames - 2, 1)
        local = {} if (tpose and f == 0) else _local_rotations(max(t, 0.0))
        pos = np.array([2.0 * t, hip_height + 2 * math.sin(4 * math.pi * t), 60.0 * t]) if local else np.array([0, hip_height, 0])
        row = []
        if bone_root:  # the extra root turns -90 deg about X; the hips turn back by +90 deg
            row += [*(pos - [0, hip_height, 0]), *euler(to_x.T)]
        else:
            row += list(pos)
        for n in order:
            m = local.get(n, np.eye(3))
            row += list(euler(to_x @ m if (bone_root and n == "Hip") else m))
        lines.append(" ".join(f"{v:.6f}" for v in row))
    return "\n".join(lines) + "\n"


_MIXAMO = {"Hip": "Hips", "Pelvis": "HipsHelper", "Waist": "Spine", "Spine01": "Spine1", "Spine02": "Spine2",
           "NeckTwist01": "Neck", "Head": "Head"}
for _s, _side in (("L", "Left"), ("R", "Right")):
    _MIXAMO |= {f"{_s}_Thigh": f"{_side}UpLeg", f"{_s}_Calf": f"{_side}Leg", f"{_s}_Foot": f"{_side}Foot",
                f"{_s}_ToeBase": f"{_side}ToeBase", f"{_s}_Clavicle": f"{_side}Shoulder", f"{_s}_Upperarm": f"{_side}Arm",
                f"{_s}_UpperarmTwist01": f"{_side}ArmTwist", f"{_s}_Forearm": f"{_side}ForeArm",
                f"{_s}_Hand": f"{_side}Hand", f"{_s}_Mid1": f"{_side}HandMiddle1"}
MIXAMO = {k: f"mixamorig:{v}" for k, v in _MIXAMO.items()}
UNKNOWN = {n: f"Bone_{k:03d}" for k, (n, _, _) in enumerate(_skeleton())}

# Bones our 31 DoF can follow closely; the hand (hinge wrist, no deviation) and the foot (1-DoF ankle)
# only roughly.
LIMB_BONES = [("thigh_l", "thigh_r"), ("upperarm_r", "upperarm_l"), ("pelvis", "spine_03"), ("spine_03", "head")] + [
    (f"{a}_{s}", f"{b}_{s}") for s in "lr" for a, b in (("thigh", "calf"), ("calf", "foot"), ("upperarm", "lowerarm"),
                                                       ("lowerarm", "hand"))]


def _parse(text, tmp_path, name):
    path = tmp_path / name
    path.write_text(text)
    return bvh.read_bvh(path)


def bone_angles(body_model, data, smap, res):
    """Per-bone angles (T, B) in degrees between our retargeted bones and the source's, for LIMB_BONES;
    the source's directions come from the file's own FK (frame, heading, and rest directions for the
    relative bones), independently of the importer's targets."""
    pos, _ = bvh.forward_kinematics(data)
    pos = pos[res.dropped_frames:] @ YUP
    step = max(1, round(data.fps / res.motion.fps))
    pos = pos[::step][:res.motion.num_frames]
    rmap = resolve_map(smap, data)
    ix = {sk.JOINT_NAMES[o]: s for o, s in zip(rmap.ours.tolist(), rmap.source.tolist())}
    v = pos[0, ix["thigh_l"]] - pos[0, ix["thigh_r"]]
    c, s = math.cos(-math.atan2(v[1], v[0])), math.sin(-math.atan2(v[1], v[0]))
    pos = pos @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    joints = posed_joints(body_model, body_model.template, res.motion.poses)[0].double().numpy()
    rest = body_model.rest_joints(body_model.template[None])[0].double().numpy()
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)
    rel = {(a, b): d for a, b, d in smap.rest_directions}
    hips = pos[:, ix["thigh_l"]] - pos[:, ix["thigh_r"]]
    heading = Rotation.from_euler("z", np.arctan2(hips[:, 1], hips[:, 0])[:, None])  # per frame
    out = []
    for a, b in LIMB_BONES:
        src = unit(pos[:, ix[b]] - pos[:, ix[a]])
        j = sk.JOINT_NAMES.index
        if (a, b) in smap.relative_bones:  # our rest direction turned like the source's from its rest,
            r0 = unit(np.asarray(rel[(a, b)])) if (a, b) in rel else unit(  # both faced the frame's heading
                (bvh.rest_positions(data)[ix[b]] - bvh.rest_positions(data)[ix[a]]) @ YUP)
            ours0 = unit(rest[j(b)] - rest[j(a)])
            src = np.stack([Rotation.align_vectors([d], [h.apply(r0)])[0].apply(h.apply(ours0))
                            for d, h in zip(src, heading)])
        ours = unit(joints[:, j(b)] - joints[:, j(a)])
        out.append(np.degrees(np.arccos(np.clip((src * ours).sum(-1), -1, 1))))
    return np.stack(out, 1)


def test_builtin_maps_detected_by_names(tmp_path):
    cases = {"cc.bvh": (make_bvh(), "cc_base"), "cc_root.bvh": (make_bvh(bone_root=True), "cc_base"),
             "mixamo.bvh": (make_bvh(MIXAMO), "mixamo")}
    for fname, (text, expected) in cases.items():
        data = _parse(text, tmp_path, fname)
        assert detect_map(data).name == expected, fname
    assert len(resolve_map(SKELETON_MAPS["cc_base"], _parse(make_bvh(), tmp_path, "a.bvh")).ours) == 19


def test_cc_base_synthetic_import(tmp_path, body_model):
    """A CC_Base-named rig (centimetres, T-pose frame 0, helper joints) retargets with its units detected,
    the T-pose dropped and the limb bones within 5 deg of the source's; an RL_BoneRoot changes nothing."""
    data = _parse(make_bvh(), tmp_path, "cc.bvh")
    assert leading_tpose_frames(data, resolve_map(SKELETON_MAPS["cc_base"], data)) == 1
    res = import_bvh(data, body_model, iterations=15)
    assert res.map_name == "cc_base" and res.dropped_frames == 1 and res.motion.num_frames == 23
    assert res.units == "cm" and res.metres_per_unit == 0.01 and 1.4 < res.source_height_m < 1.7
    ang = bone_angles(body_model, data, SKELETON_MAPS["cc_base"], res)
    assert float(ang.mean(0).max()) < 5.0, ang.mean(0).round(1)
    rooted = import_bvh(_parse(make_bvh(bone_root=True), tmp_path, "root.bvh"), body_model, iterations=15)
    assert rooted.dropped_frames == 1
    assert float((rooted.motion.poses - res.motion.poses).abs().max()) < 1e-3


def test_mixamo_names_same_motion(tmp_path, body_model):
    """The same skeleton under Mixamo names (zero pose = rest) gives the same limb directions."""
    data = _parse(make_bvh(MIXAMO), tmp_path, "mixamo.bvh")
    res = import_bvh(data, body_model, iterations=15, drop_tpose=True)
    assert res.map_name == "mixamo" and res.dropped_frames == 1 and res.units == "cm"
    assert float(bone_angles(body_model, data, SKELETON_MAPS["mixamo"], res).mean(0).max()) < 5.0
    keep = import_bvh(data, body_model, iterations=5)
    assert keep.dropped_frames == 0 and keep.motion.num_frames == 24   # Mixamo files keep frame 0 by default


def test_unknown_rig_lists_unmapped_names(tmp_path, body_model):
    path = tmp_path / "strange_rig.bvh"
    path.write_text(make_bvh(UNKNOWN))
    with pytest.raises(TorchtrackError, match=r"strange_rig.bvh: unknown skeleton.*Bone_000, Bone_001.*Bone_"
                                              r".*JSON map") as info:
        import_bvh(path, body_model)
    assert all(n in str(info.value) for n in UNKNOWN.values())
    with pytest.raises(TorchtrackError, match=r"strange_rig.bvh: the skeleton map 'cmu' does not fit.*no joint for "
                                              r"pelvis, spine_03, head.*Bone_000"):
        import_bvh(path, body_model, skeleton_map="cmu")


def test_json_map_round_trip(tmp_path, body_model):
    for smap in SKELETON_MAPS.values():
        assert load_skeleton_map(save_skeleton_map(tmp_path / f"{smap.name}.json", smap)) == smap
    # a user's rig: the CC_Base map with the joint names replaced, written by hand as JSON
    cc = SKELETON_MAPS["cc_base"]
    joints = {ours: [UNKNOWN[names[0].removeprefix("CC_Base_")]] for ours, names in cc.joints.items()}
    user = tmp_path / "my_rig.json"
    user.write_text(json.dumps({"name": "my_rig", "base": "cc_base", "joints": joints,
                                "head": [UNKNOWN["Head"]]}))
    smap = load_skeleton_map(user)
    assert smap.name == "my_rig" and smap.rest_pose == "motion" and smap.bones == cc.bones
    data = _parse(make_bvh(UNKNOWN), tmp_path, "strange.bvh")
    res = import_bvh(data, body_model, skeleton_map=user, iterations=15)
    ref = import_bvh(_parse(make_bvh(), tmp_path, "cc.bvh"), body_model, iterations=15)
    assert res.map_name == "my_rig" and res.dropped_frames == 1
    assert float((res.motion.poses - ref.motion.poses).abs().max()) < 1e-5


@pytest.mark.parametrize("content, problem", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"name": "x"}', "missing required key 'joints'"),
    ('{"name": "x", "joints": {"elbow": ["E"]}}', "'elbow' is not one of our joints"),
    ('{"name": "x", "joints": {"pelvis": ["H"]}, "bones": [["pelvis", "head"]]}', "each bone must be a list of 3"),
    ('{"name": "x", "joints": {"pelvis": ["H"]}, "prior_weights": {"knee": 1}}', "'knee' is not one of our DoF"),
    ('{"name": "x", "joints": {"pelvis": ["H"]}, "colour": 1}', "unknown keys \\['colour'\\]"),
    ('{"name": "x", "joints": {"pelvis": ["H"]}, "rest_pose": "motion", "relative_bones": [["pelvis", "head"]]}',
     "needs rest_directions"),
    ('{"name": "x", "base": "nobody", "joints": {}}', "'base' must be one of"),
])
def test_json_map_errors_name_the_file(tmp_path, content, problem):
    path = tmp_path / "bad_map.json"
    path.write_text(content)
    with pytest.raises(DataFileError, match=f"bad_map.json: .*{problem}"):
        load_skeleton_map(path)


def test_units_from_head_height():
    assert detect_units(150.0) == ("cm", 0.01)
    assert detect_units(1.5) == ("m", 1.0)
    assert detect_units(1500.0) == ("mm", 0.001)
    assert detect_units(1.43 / 0.056444)[0] == "cmu"
    assert detect_units(58.0)[0] == "inch"
    assert detect_units(8.0)[0] == ""


def test_map_from_dict_defaults():
    smap = skeleton_map_from_dict({"name": "tiny", "joints": {"pelvis": "Root", "head": ["Head", "head"]}})
    assert smap.joints == {"pelvis": ("Root",), "head": ("Head", "head")} and smap.rest_pose == "zero"
    assert smap.metres_per_unit is None and not smap.leading_tpose

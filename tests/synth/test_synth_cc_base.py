"""The CC_Base rig of ../shared/data/cmu-cc (CMU subjects 1, 3, 6, 7 as converted by IClone-CMU-Mocap)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from torchtrack.body import skeleton as sk
from torchtrack.synth import bvh
from torchtrack.synth.motions import posed_joints
from torchtrack.synth.retarget import import_bvh, leading_tpose_frames
from torchtrack.synth.skeleton_maps import SKELETON_MAPS, detect_map, resolve_map

sys.path.insert(0, str(Path(__file__).parent))
from test_synth_skeleton_maps import LIMB_BONES, bone_angles  # noqa: E402


def _trial(shared_data, name):
    path = shared_data / "cmu-cc" / f"{name}.bvh"
    if not path.exists():
        pytest.skip(f"{path} not present")
    return bvh.read_bvh(path)


@pytest.mark.realdata
def test_every_trial_detected_as_cc_base(shared_data):
    files = sorted((shared_data / "cmu-cc").glob("*.bvh"))
    if not files:
        pytest.skip("no cmu-cc files")
    drops = {}
    for path in files:
        data = bvh.read_bvh(path)
        smap = detect_map(data)
        assert smap.name == "cc_base", path.name
        drops[path.stem] = leading_tpose_frames(data, resolve_map(smap, data))
    # the conversion's T-pose: frame 0 of 007_03..007_12, 25 frames of 003_02 (arms held while the
    # legs walk), none in the others (their frame 0 is already motion)
    assert drops.get("003_02", 25) == 25 and drops.get("007_03", 1) == 1 and drops.get("001_01", 0) == 0
    assert set(drops.values()) <= {0, 1, 25}


@pytest.mark.realdata
def test_cc_base_trial_keeps_bone_directions(shared_data, body_model):
    """Subject 6, dribbling: the mapped bones our 31 DoF can follow stay within 5 deg of the source's."""
    data = _trial(shared_data, "006_01")
    res = import_bvh(data, body_model)
    assert res.map_name == "cc_base" and res.units == "cm" and 1.45 < res.source_height_m < 1.75
    ang = bone_angles(body_model, data, SKELETON_MAPS["cc_base"], res)
    per_bone = {f"{a}-{b}": round(float(e), 2) for (a, b), e in zip(LIMB_BONES, ang.mean(0))}
    print("CC_Base 006_01 bone direction error (deg, mean over frames):", per_bone)
    assert float(ang.mean(0).max()) < 5.0, per_bone
    q = res.motion.poses
    lo, hi = sk.dof_limits()
    assert bool(((q >= lo) & (q <= hi)).all())
    joints, _ = posed_joints(body_model, body_model.template, q)
    head = joints[:, sk.JOINT_NAMES.index("head"), 2]
    assert 1.3 < float(head.median()) < 1.8


@pytest.mark.realdata
def test_cc_base_written_back_reimports_within_1mm(shared_data, body_model, tmp_path):
    data = _trial(shared_data, "007_03")
    cropped = bvh.BvhData(data.joints, data.motion[:121], data.frame_time, data.path)   # 2 s at 60 fps
    res = import_bvh(cropped, body_model)
    assert res.dropped_frames == 1 and res.motion.num_frames == 60
    path = bvh.write_bvh(tmp_path / "007_03_ours.bvh", body_model, res.motion.poses, fps=30.0)
    back = import_bvh(path, body_model, fps=30.0, align_heading=False, recenter=False, ground="none")
    assert back.map_name == "torchtrack"
    a, _ = posed_joints(body_model, body_model.template, res.motion.poses)
    b, _ = posed_joints(body_model, body_model.template, back.motion.poses)
    err = (a - b).norm(dim=-1)
    print(f"CC_Base 007_03 re-import: max joint error {1000 * float(err.max()):.3f} mm")
    assert float(err.max()) < 1e-3


@pytest.mark.realdata
def test_cc_base_extra_root(shared_data, body_model):
    """007_01 has RL_BoneRoot (turned -90 deg about X) above CC_Base_Hip: same rig, same result quality."""
    data = _trial(shared_data, "007_01")
    assert data.names[0] == "RL_BoneRoot"
    res = import_bvh(bvh.BvhData(data.joints, data.motion[:90], data.frame_time, data.path), body_model)
    assert res.map_name == "cc_base" and res.units == "cm"
    joints, _ = posed_joints(body_model, body_model.template, res.motion.poses)
    feet = joints[:, [sk.JOINT_NAMES.index(n) for n in ("foot_l", "ball_l", "foot_r", "ball_r")], 2].min(1).values
    assert float(feet.min()) > -0.02 and 1.3 < float(joints[:, sk.JOINT_NAMES.index("head"), 2].median()) < 1.8
    ang = bone_angles(body_model, data, SKELETON_MAPS["cc_base"], res)
    thighs_shins = [k for k, (a, b) in enumerate(LIMB_BONES) if a.startswith(("thigh", "calf"))]
    assert float(np.median(ang[:, thighs_shins])) < 3.0

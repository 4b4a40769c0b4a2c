"""Standard joint sets against the skeleton (left is left, lengths plausible) and on a tracked clip."""

import numpy as np
import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.errors import TorchtrackError
from torchtrack.export import joint_sets as js

K4A_ORDER = ("PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK", "CLAVICLE_LEFT", "SHOULDER_LEFT", "ELBOW_LEFT",
             "WRIST_LEFT", "HAND_LEFT", "HANDTIP_LEFT", "THUMB_LEFT", "CLAVICLE_RIGHT", "SHOULDER_RIGHT",
             "ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT", "HANDTIP_RIGHT", "THUMB_RIGHT", "HIP_LEFT", "KNEE_LEFT",
             "ANKLE_LEFT", "FOOT_LEFT", "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT", "FOOT_RIGHT", "HEAD", "NOSE",
             "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT")  # k4abt_joint_id_t
COCO_ORDER = ("nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
              "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee",
              "right_knee", "left_ankle", "right_ankle")
SMPL_ORDER = ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
              "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
              "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
              "left_hand", "right_hand")
ORDERS = {"k4a": K4A_ORDER, "coco17": COCO_ORDER, "smpl24": SMPL_ORDER}
# (set, a, b, lower m, upper m): segment lengths of an adult (anthropometric ranges)
LENGTHS = [("k4a", "SHOULDER_LEFT", "ELBOW_LEFT", 0.22, 0.36), ("k4a", "ELBOW_RIGHT", "WRIST_RIGHT", 0.2, 0.32),
           ("k4a", "HIP_LEFT", "KNEE_LEFT", 0.33, 0.52), ("k4a", "KNEE_RIGHT", "ANKLE_RIGHT", 0.33, 0.5),
           ("k4a", "SHOULDER_LEFT", "SHOULDER_RIGHT", 0.28, 0.45), ("coco17", "left_hip", "right_hip", 0.15, 0.32),
           ("coco17", "left_eye", "right_eye", 0.045, 0.08), ("coco17", "left_ear", "right_ear", 0.12, 0.19),
           ("smpl24", "neck", "head", 0.05, 0.18), ("smpl24", "pelvis", "spine3", 0.18, 0.35),
           ("k4a", "HEAD", "NOSE", 0.06, 0.16)]


def _rest(body_model, m1, name):
    rest = m1.rest_vertices[None]
    joints = body_model.rest_joints(rest).numpy()
    return js.map_joints(name, joints, js.landmark_positions(body_model, rest.numpy()))[0]


@pytest.mark.parametrize("name", list(ORDERS))
def test_sets_follow_the_published_order_and_name_their_sources(name):
    s = js.joint_set(name)
    assert tuple(j.name for j in s) == ORDERS[name]
    for j in s:
        assert j.kind in js.KINDS
        if j.kind == "surface":
            assert j.sources[0] in js.LANDMARKS
        else:
            assert all(src in sk.JOINT_NAMES for src in j.sources) and 0 <= j.w < 1
    with pytest.raises(TorchtrackError, match="unknown joint set 'h36m'"):
        js.joint_set("h36m")


@pytest.mark.parametrize("name", list(ORDERS))
def test_left_is_left_on_the_rest_body(body_model, m1, name):
    """The rest body faces -Y, so the person's left is +X."""
    p = _rest(body_model, m1, name)
    for k, j in enumerate(js.joint_set(name)):
        low = j.name.lower()
        if "left" in low or low.endswith("_l"):
            assert p[k, 0] > 0.02, j.name
        if "right" in low:
            assert p[k, 0] < -0.02, j.name


@pytest.mark.parametrize("name,a,b,lo,hi", LENGTHS)
def test_segment_lengths_are_plausible(body_model, m1, name, a, b, lo, hi):
    p = _rest(body_model, m1, name)
    names = ORDERS[name]
    d = np.linalg.norm(p[names.index(a)] - p[names.index(b)])
    assert lo < d < hi, (a, b, d)


def test_face_landmarks_and_neck_are_where_a_face_and_neck_are(body_model, m1):
    p = dict(zip(K4A_ORDER, _rest(body_model, m1, "k4a")))
    assert p["NOSE"][1] < p["EYE_LEFT"][1] and p["NOSE"][1] < p["HEAD"][1] - 0.05  # in front (-Y)
    assert p["EYE_LEFT"][2] > p["NOSE"][2] and abs(p["EYE_LEFT"][2] - p["EAR_LEFT"][2]) < 0.03
    assert abs(p["EAR_LEFT"][0]) > abs(p["EYE_LEFT"][0]) + 0.03
    assert p["SPINE_CHEST"][2] < p["NECK"][2] < p["HEAD"][2]
    clav = (p["CLAVICLE_LEFT"][2] + p["CLAVICLE_RIGHT"][2]) / 2
    assert abs(p["NECK"][2] - clav) < 0.06  # the base of the neck, level with the clavicles


def test_mapped_joints_equal_their_skeleton_sources_and_confidence_follows(body_model, m1):
    from torchtrack.synth.motions import generate_motion

    q = generate_motion("D2", 0.5, 1, model=body_model).poses[:5]
    with torch.no_grad():
        out = body_model.pose_rest(m1.rest_vertices[None], q, normals=False)
    J, V = out.joints.double().numpy(), out.vertices.double().numpy()
    p = js.map_joints("smpl24", J, None)
    idx = sk.JOINT_NAMES.index
    assert np.array_equal(p[:, SMPL_ORDER.index("left_knee")], J[:, idx("calf_l")])
    neck = (1 - js.NECK_W) * J[:, idx("spine_03")] + js.NECK_W * J[:, idx("head")]
    assert np.allclose(p[:, SMPL_ORDER.index("neck")], neck)
    c = js.map_joints("coco17", J, js.landmark_positions(body_model, V))
    assert np.array_equal(c[:, 0], V[:, js.landmark_vertices(body_model)["nose"]])
    with pytest.raises(TorchtrackError, match="landmarks"):
        js.map_joints("coco17", J)
    conf = np.random.default_rng(0).random((5, 51))
    mc = js.map_confidence("smpl24", conf)
    assert np.array_equal(mc[:, SMPL_ORDER.index("neck")], np.minimum(conf[:, idx("spine_03")], conf[:, idx("head")]))
    assert np.array_equal(js.map_confidence("coco17", conf)[:, 0], conf[:, idx("head")])


def test_sets_on_a_tracked_clip(tracked, export_clip, body_model):
    """Files of `track --joints`: CSV equals the npz arrays; the tracked set joints are near the
    same set mapped from the ground truth; bone lengths stay rigid over the clip."""
    out, res = tracked
    _, poses, gt = export_clip
    from torchtrack.body import Actor

    lm_gt = js.posed_landmarks(body_model, Actor.benchmark(body_model, "M1"), poses)
    for name, order in ORDERS.items():
        got = res[f"joints_{name}"]
        assert got.shape == (len(res["frames"]), len(order), 3)
        assert tuple(res[f"joint_names_{name}"]) == order
        ref = js.map_joints(name, gt, lm_gt)
        err = np.linalg.norm(got - ref, axis=-1)
        assert err.mean() < 0.04 and np.median(err) < 0.03, (name, err.mean())
        table = np.loadtxt(out / f"joints_{name}.csv", delimiter=",", skiprows=1)
        head = (out / f"joints_{name}.csv").read_text().splitlines()[0].split(",")
        assert head[:4] == ["frame", "time_s", "lost", f"{order[0]}_x"] and table.shape[0] == len(res["frames"])
        xyz = table[:, 3:3 + 4 * len(order)].reshape(len(res["frames"]), len(order), 4)
        assert np.allclose(xyz[..., :3], got, atol=1e-5)
        assert np.allclose(xyz[..., 3], res[f"joint_confidence_{name}"], atol=1e-4)
        cam = table[:, 3 + 4 * len(order):].reshape(got.shape)
        assert np.allclose(cam, res[f"joints_{name}_camera"], atol=1e-5)
    k = res["joints_k4a"]
    arm = np.linalg.norm(k[:, K4A_ORDER.index("SHOULDER_LEFT")] - k[:, K4A_ORDER.index("ELBOW_LEFT")], axis=-1)
    assert arm.max() - arm.min() < 1e-3

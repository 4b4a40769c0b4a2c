"""Standard joint sets: the tracked 51-joint skeleton mapped by name to the conventions users' tools expect.

Sets: ``k4a`` (Azure Kinect Body Tracking SDK, 32 joints, ``K4ABT_JOINT_*`` order), ``coco17``
(COCO keypoints, 17) and ``smpl24`` (SMPL's 24 joints). "Left" is always the person's left
(torchtrack's ``*_l`` joints, +X of the rest body). Every target joint is one of three kinds,
recorded per joint in the outputs (``joints_<set>_kind``), so nothing is invented silently:

* ``joint``: a skeleton joint (its position, exactly);
* ``interpolated``: a point on the segment between two skeleton joints,
  ``(1 - w) a + w b``; only the neck: the skeleton's ``spine_03`` -> ``head`` bone spans the
  chest to the skull base (anny's ``neck_01`` is merged into ``spine_03``), and the base of the
  neck lies at w = 0.72 of it on the rest body (level with the clavicles);
* ``surface``: a landmark on the tracked person's own mesh (nose tip, eyes, ears, which no
  skeleton joint represents), one vertex chosen on the template by a geometric rule
  (:func:`landmark_vertices`) and skinned with the body, so it follows the person's shape.

Mapping tables (target <- source; ``a~b@w`` interpolated, ``surface:x`` a landmark):

=================  ====================  =========================================================
k4a                source                note
=================  ====================  =========================================================
PELVIS             pelvis
SPINE_NAVEL        spine_02              at navel height on the rest body
SPINE_CHEST        spine_03              ~10 cm lower than the SDK's chest joint
NECK               spine_03~head@0.72    interpolated (no neck joint)
CLAVICLE_L/R       clavicle_l/r
SHOULDER_L/R       upperarm_l/r
ELBOW_L/R          lowerarm_l/r
WRIST_L/R          hand_l/r
HAND_L/R           middle_01_l/r         knuckle of the middle finger
HANDTIP_L/R        middle_03_l/r         last middle-finger joint (the tip is ~2 cm further)
THUMB_L/R          thumb_03_l/r
HIP_L/R            thigh_l/r
KNEE_L/R           calf_l/r
ANKLE_L/R          foot_l/r
FOOT_L/R           ball_l/r
HEAD               head                  the skull base (the SDK's HEAD is ~5 cm higher)
NOSE               surface:nose
EYE_L/R            surface:eye_l/r
EAR_L/R            surface:ear_l/r
=================  ====================  =========================================================

coco17: nose, left/right eye, left/right ear (surface landmarks), shoulders (upperarm), elbows
(lowerarm), wrists (hand), hips (thigh), knees (calf), ankles (foot).

smpl24: pelvis, left/right_hip (thigh), spine1/2/3 (spine_01/02/03), left/right_knee (calf),
left/right_ankle (foot), left/right_foot (ball), neck (spine_03~head@0.72), left/right_collar
(clavicle), head (head), left/right_shoulder (upperarm), left/right_elbow (lowerarm),
left/right_wrist (hand), left/right_hand (middle_01).

A mapped joint's confidence (:func:`map_confidence`) is its source joint's; the lower of the
two for an interpolated joint; the head's for the face landmarks.

Shapes: T frames, J = 51 skeleton joints, K joints of a set, P vertices.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from ..body import skeleton as sk
from ..errors import TorchtrackError

__all__ = ["JOINT_SETS", "KINDS", "LANDMARKS", "SetJoint", "joint_set", "landmark_positions", "landmark_vertices",
           "map_confidence", "map_joints", "posed_landmarks"]

KINDS = ("joint", "interpolated", "surface")
NECK_W = 0.72
LANDMARKS = ("nose", "eye_l", "eye_r", "ear_l", "ear_r")


@dataclass(frozen=True)
class SetJoint:
    """One joint of a standard set: ``name``; ``kind`` (a :data:`KINDS` entry); ``sources``:
    one skeleton joint (joint), two (interpolated, weight ``w`` towards the second) or a
    landmark name of :data:`LANDMARKS` (surface); ``note`` how it differs from the convention."""

    name: str
    kind: str
    sources: tuple[str, ...]
    w: float = 0.0
    note: str = ""


def _j(name: str, joint: str, note: str = "") -> SetJoint:
    return SetJoint(name, "joint", (joint,), 0.0, note)


def _neck(name: str) -> SetJoint:
    return SetJoint(name, "interpolated", ("spine_03", "head"), NECK_W, "base of the neck, no skeleton joint")


def _lm(name: str, landmark: str) -> SetJoint:
    return SetJoint(name, "surface", (landmark,), 0.0, "a vertex of the tracked mesh")


def _k4a() -> tuple[SetJoint, ...]:
    side = lambda s: ("LEFT", "l") if s == "l" else ("RIGHT", "r")  # noqa: E731
    arm = lambda s: [_j(f"CLAVICLE_{side(s)[0]}", f"clavicle_{s}"), _j(f"SHOULDER_{side(s)[0]}", f"upperarm_{s}"),  # noqa: E731
                     _j(f"ELBOW_{side(s)[0]}", f"lowerarm_{s}"), _j(f"WRIST_{side(s)[0]}", f"hand_{s}"),
                     _j(f"HAND_{side(s)[0]}", f"middle_01_{s}", "knuckle of the middle finger"),
                     _j(f"HANDTIP_{side(s)[0]}", f"middle_03_{s}", "last finger joint, ~2 cm short of the tip"),
                     _j(f"THUMB_{side(s)[0]}", f"thumb_03_{s}")]
    leg = lambda s: [_j(f"HIP_{side(s)[0]}", f"thigh_{s}"), _j(f"KNEE_{side(s)[0]}", f"calf_{s}"),  # noqa: E731
                     _j(f"ANKLE_{side(s)[0]}", f"foot_{s}"), _j(f"FOOT_{side(s)[0]}", f"ball_{s}")]
    return tuple([_j("PELVIS", "pelvis"), _j("SPINE_NAVEL", "spine_02"),
                  _j("SPINE_CHEST", "spine_03", "~10 cm below the SDK's chest joint"), _neck("NECK")]
                 + arm("l") + arm("r") + leg("l") + leg("r")
                 + [_j("HEAD", "head", "skull base; the SDK's HEAD is ~5 cm higher"), _lm("NOSE", "nose"),
                    _lm("EYE_LEFT", "eye_l"), _lm("EAR_LEFT", "ear_l"), _lm("EYE_RIGHT", "eye_r"),
                    _lm("EAR_RIGHT", "ear_r")])


def _coco17() -> tuple[SetJoint, ...]:
    out = [_lm("nose", "nose"), _lm("left_eye", "eye_l"), _lm("right_eye", "eye_r"), _lm("left_ear", "ear_l"),
           _lm("right_ear", "ear_r")]
    for part, joint in (("shoulder", "upperarm"), ("elbow", "lowerarm"), ("wrist", "hand"), ("hip", "thigh"),
                        ("knee", "calf"), ("ankle", "foot")):
        out += [_j(f"left_{part}", f"{joint}_l"), _j(f"right_{part}", f"{joint}_r")]
    return tuple(out)


def _smpl24() -> tuple[SetJoint, ...]:
    lr = lambda part, joint: [_j(f"left_{part}", f"{joint}_l"), _j(f"right_{part}", f"{joint}_r")]  # noqa: E731
    return tuple([_j("pelvis", "pelvis")] + lr("hip", "thigh") + [_j("spine1", "spine_01")] + lr("knee", "calf")
                 + [_j("spine2", "spine_02")] + lr("ankle", "foot") + [_j("spine3", "spine_03")]
                 + lr("foot", "ball") + [_neck("neck")] + lr("collar", "clavicle") + [_j("head", "head")]
                 + lr("shoulder", "upperarm") + lr("elbow", "lowerarm") + lr("wrist", "hand")
                 + lr("hand", "middle_01"))


#: name -> the set's joints in the convention's order
JOINT_SETS: dict[str, tuple[SetJoint, ...]] = {"k4a": _k4a(), "coco17": _coco17(), "smpl24": _smpl24()}
assert [len(v) for v in JOINT_SETS.values()] == [32, 17, 24]


def joint_set(name: str) -> tuple[SetJoint, ...]:
    """The joints of set ``name`` (a key of :data:`JOINT_SETS`), with a clear error otherwise."""
    if name not in JOINT_SETS:
        raise TorchtrackError(f"unknown joint set {name!r}; choose from {', '.join(JOINT_SETS)}")
    return JOINT_SETS[name]


@functools.lru_cache(maxsize=4)
def _landmarks_cached(key: str, template_bytes: bytes, weights_bytes: bytes, shape: tuple) -> tuple[int, ...]:
    V = np.frombuffer(template_bytes, np.float32).reshape(shape[0], 3)
    W = np.frombuffer(weights_bytes, np.float32).reshape(shape)
    head = np.where(W[:, sk.JOINT_NAMES.index("head")] > 0.9)[0]
    mid = head[np.abs(V[head, 0]) < 0.01]
    if not len(mid):
        raise TorchtrackError("the body model has no head vertices on the midline (no face landmarks)")
    nose = int(mid[np.argmin(V[mid, 1])])  # most forward (the body faces -Y)
    eye_z = V[nose, 2] + 0.035
    out = [nose]
    for s in (1.0, -1.0):  # left (+X), then right
        c = head[(np.abs(V[head, 0] - s * 0.032) < 0.01) & (np.abs(V[head, 2] - eye_z) < 0.01)]
        ear = head[np.abs(V[head, 2] - (eye_z - 0.01)) < 0.015]
        if not len(c) or not len(ear):
            raise TorchtrackError("the body model's head has no vertices where eyes and ears are looked for")
        out += [int(c[np.argmin(V[c, 1])]), int(ear[np.argmax(s * V[ear, 0])])]
    nose_, eye_l, ear_l, eye_r, ear_r = out
    return (nose_, eye_l, eye_r, ear_l, ear_r)


def landmark_vertices(model) -> dict[str, int]:
    """Vertex index of each face landmark of :data:`LANDMARKS` on the model's template.

    Rules (template metres, +Z up, facing -Y; head vertices: skin weight > 0.9 on ``head``):
    nose = the most forward head vertex within 1 cm of the midline; eyes = the most forward head
    vertex within 1 cm of x = +-3.2 cm and 3.5 +- 1 cm above the nose tip; ears = the outermost
    head vertex 2.5 +- 1.5 cm above the nose tip.
    """
    V = model.template.detach().cpu().float().numpy()
    W = model.dense_weights.detach().cpu().float().numpy()
    idx = _landmarks_cached(model.model_checksum, V.tobytes(), W.tobytes(), W.shape)
    return dict(zip(LANDMARKS, idx))


def _source_index(sj: SetJoint) -> tuple[int, int, float]:
    """(a, b, w) skeleton indices and weight of a joint or interpolated target."""
    a = sk.JOINT_NAMES.index(sj.sources[0])
    b = sk.JOINT_NAMES.index(sj.sources[-1])
    return a, b, sj.w


def landmark_positions(model, vertices) -> np.ndarray:
    """Face landmarks (T, 5, 3) in :data:`LANDMARKS` order from posed vertices (T, P, 3)."""
    return np.asarray(vertices)[:, list(landmark_vertices(model).values())]


def posed_landmarks(model, actor, poses: torch.Tensor, chunk: int = 256) -> np.ndarray:
    """Face landmarks (T, 5, 3) of ``actor`` posed by poses (T, 31) (for stored results)."""
    idx = list(landmark_vertices(model).values())
    rest = actor.rest_vertices.to(model.template)[None]
    out = [np.zeros((0, len(idx), 3))]
    with torch.no_grad():
        for s in range(0, poses.shape[0], chunk):
            v = model.pose_rest(rest, poses[s:s + chunk].to(model.template), normals=False).vertices
            out.append(v[:, idx].double().cpu().numpy())
    return np.concatenate(out)


def map_joints(name: str, joints, landmarks=None) -> np.ndarray:
    """Joints (T, K, 3) of set ``name`` from skeleton joints (T, J, 3) and, for sets with face
    landmarks, the landmarks (T, 5, 3) of the same frames (:func:`landmark_positions`,
    :func:`posed_landmarks`). Rows with NaN joints stay NaN."""
    joints = np.asarray(joints, np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (sk.NUM_JOINTS, 3):
        raise TorchtrackError(f"joints must be (T, {sk.NUM_JOINTS}, 3), got {joints.shape}")
    sj = joint_set(name)
    out = np.empty((joints.shape[0], len(sj), 3))
    for k, s in enumerate(sj):
        if s.kind == "surface":
            if landmarks is None:
                raise TorchtrackError(f"joint set {name!r} has face landmarks: it needs the posed landmarks")
            out[:, k] = np.asarray(landmarks, np.float64)[:, LANDMARKS.index(s.sources[0])]
        else:
            a, b, w = _source_index(s)
            out[:, k] = (1.0 - w) * joints[:, a] + w * joints[:, b]
    return out


def map_confidence(name: str, confidence) -> np.ndarray:
    """Per-joint confidence (T, K) of set ``name`` from the skeleton's (T, J): the source joint's,
    the lower of an interpolated joint's two, the head's for face landmarks."""
    c = np.asarray(confidence, np.float64)
    head = sk.JOINT_NAMES.index("head")
    cols = []
    for s in joint_set(name):
        if s.kind == "surface":
            cols.append(c[:, head])
        else:
            a, b, _ = _source_index(s)
            cols.append(np.minimum(c[:, a], c[:, b]))
    return np.stack(cols, 1)

"""glTF export: the GLB read back by independent code (trimesh, and a numpy parser of the binary
buffer with our own linear blend skinning of the glTF data) reproduces torchtrack's posed mesh."""

import json
import struct

import numpy as np
import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.errors import TorchtrackError

pytest.importorskip("pygltflib")

_DTYPES = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def read_glb(path):
    """(json dict, accessor(i) -> array) of a GLB, parsed from the bytes (glTF 2.0 spec)."""
    data = open(path, "rb").read()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data)
    n, kind = struct.unpack_from("<I4s", data, 12)
    assert kind == b"JSON"
    doc = json.loads(data[20:20 + n])
    m, kind2 = struct.unpack_from("<I4s", data, 20 + n)
    assert kind2 == b"BIN\x00"
    blob = data[28 + n:28 + n + m]

    def accessor(i):
        a = doc["accessors"][i]
        v = doc["bufferViews"][a["bufferView"]]
        w = _WIDTH[a["type"]]
        arr = np.frombuffer(blob, _DTYPES[a["componentType"]], a["count"] * w,
                            v.get("byteOffset", 0) + a.get("byteOffset", 0))
        return arr.reshape(a["count"], w) if w > 1 else arr
    return doc, accessor


def _quat_matrix(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_from_file(path, frame: int) -> np.ndarray:
    """Skinned vertices (P, 3) at keyframe ``frame``, in torchtrack's world (Z up), computed from
    the glTF data alone: node TRS (animated at that keyframe), the node tree, inverse bind
    matrices, JOINTS_0 / WEIGHTS_0."""
    doc, acc = read_glb(path)
    nodes = doc["nodes"]
    local = []
    for node in nodes:
        M = np.eye(4)
        if "rotation" in node:
            M[:3, :3] = _quat_matrix(np.asarray(node["rotation"], float))
        M[:3, 3] = node.get("translation", [0, 0, 0])
        local.append(M)
    for ch in doc["animations"][0]["channels"]:
        s = doc["animations"][0]["samplers"][ch["sampler"]]
        value = acc(s["output"])[frame].astype(float)
        M = local[ch["target"]["node"]]
        if ch["target"]["path"] == "rotation":
            M[:3, :3] = _quat_matrix(value)
        else:
            M[:3, 3] = value
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    world = [None] * len(nodes)

    def glob(i):
        if world[i] is None:
            world[i] = (glob(parent[i]) if i in parent else np.eye(4)) @ local[i]
        return world[i]
    skin = doc["skins"][0]
    ibm = acc(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    joint_mats = np.stack([glob(j) @ ibm[k] for k, j in enumerate(skin["joints"])])
    prim = doc["meshes"][0]["primitives"][0]["attributes"]
    v = acc(prim["POSITION"]).astype(float)
    J, W = acc(prim["JOINTS_0"]).astype(int), acc(prim["WEIGHTS_0"]).astype(float)
    vh = np.concatenate([v, np.ones((len(v), 1))], 1)
    out = np.einsum("pk,pkab,pb->pa", W, joint_mats[J], vh)[:, :3]
    return out @ np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # glTF Y up -> Z up (inverse rotation)


@pytest.fixture(scope="module")
def motion(body_model, m1):
    from torchtrack.synth.motions import generate_motion

    return generate_motion("D3", 1.0, 3, model=body_model).poses[::3][:10]


@pytest.fixture(scope="module")
def glb(tmp_path_factory, body_model, m1, motion):
    from torchtrack.export.gltf import skinned_animation, write_gltf

    path = tmp_path_factory.mktemp("gltf") / "m1.glb"
    times = 0.5 + np.arange(motion.shape[0]) / 10.0
    return write_gltf(path, skinned_animation(body_model, m1, motion, times))


def test_glb_structure_read_by_trimesh_and_pygltflib(glb, body_model, motion):
    import pygltflib
    import trimesh

    scene = trimesh.load(glb)
    (geom,) = scene.geometry.values()
    assert geom.vertices.shape == (body_model.num_vertices, 3) and geom.faces.shape == tuple(body_model.faces.shape)
    doc = pygltflib.GLTF2().load(str(glb))
    assert len(doc.skins) == 1 and len(doc.skins[0].joints) == sk.NUM_JOINTS
    assert [doc.nodes[j].name for j in doc.skins[0].joints] == list(sk.JOINT_NAMES)
    anim = doc.animations[0]
    assert len(anim.channels) == sk.NUM_JOINTS + 1  # a rotation per joint, the root translation
    t = doc.accessors[anim.samplers[0].input]
    assert t.count == motion.shape[0] and t.min == [0.0] and t.max[0] == pytest.approx(0.9)
    _, acc = read_glb(glb)
    w = acc(doc.meshes[0].primitives[0].attributes.WEIGHTS_0)
    assert np.allclose(w.sum(1), 1, atol=1e-6) and (w >= 0).all()


def test_posing_from_the_file_reproduces_torchtrack_within_the_four_weight_error(glb, body_model, m1, motion):
    from torchtrack.export.gltf import four_weight_error

    with torch.no_grad():
        ref = body_model.pose_rest(m1.rest_vertices[None], motion, normals=False).vertices.double().numpy()
    bound = four_weight_error(body_model, m1.rest_vertices, motion)  # (T,) metres, the 4-weight limit
    for f in (0, 4, motion.shape[0] - 1):
        err = np.linalg.norm(pose_from_file(glb, f) - ref[f], axis=1)
        assert err.max() <= max(1e-3, bound[f] + 1e-4), (f, err.max(), bound[f])
        assert np.median(err) < 1e-4  # most vertices have at most 4 influences: exact up to float32


def test_four_weights_are_exact_where_four_suffice(body_model, m1, motion):
    from torchtrack.export.gltf import four_weights, lbs, rotating_source

    j4, w4 = four_weights(body_model.skin_joints.numpy(), body_model.skin_weights.numpy())
    assert j4.shape == (body_model.num_vertices, 4) and np.allclose(w4.sum(1), 1)
    src = rotating_source()
    assert src[sk.JOINT_NAMES.index("index_02_l")] == sk.JOINT_NAMES.index("hand_l")
    merged = src[body_model.skin_joints.numpy()]
    few = np.array([len(set(r[w > 0])) <= 4 for r, w in zip(merged, body_model.skin_weights.numpy())])
    with torch.no_grad():
        out = body_model.pose_rest(m1.rest_vertices[None], motion[:2], normals=False)
        o = body_model.rest_joints(m1.rest_vertices[None])[0].double().numpy()
    mine = lbs(m1.rest_vertices.double().numpy(), o, out.rotations.double().numpy(), out.joints.double().numpy(),
               j4, w4)
    err = np.linalg.norm(mine - out.vertices.double().numpy(), axis=-1)
    assert err[:, few].max() < 1e-5 and few.mean() > 0.95


def test_tracked_run_glb_reproduces_the_tracked_meshes(tracked, body_model):
    """The GLB written by `track --gltf`, posed from the file at three frames, against the
    tracker's own meshes (meshes/frame_*.ply)."""
    import trimesh

    out, res = tracked
    T = len(res["frames"])
    for f in (0, T // 2, T - 1):
        ply = trimesh.load(out / "meshes" / f"frame_{f:06d}.ply", process=False)
        err = np.linalg.norm(pose_from_file(out / "track.glb", f) - np.asarray(ply.vertices), axis=1)
        assert err.max() < 5e-3 and np.median(err) < 2e-4, (f, err.max())


def test_bad_inputs_give_clear_errors(body_model, m1, motion, tmp_path):
    from torchtrack.export.gltf import skinned_animation, write_gltf

    with pytest.raises(TorchtrackError, match="increase strictly"):
        skinned_animation(body_model, m1, motion[:3], np.array([0.0, 0.1, 0.1]))
    with pytest.raises(TorchtrackError, match=r"\(T, 31\)"):
        skinned_animation(body_model, m1, motion[:3, :5], np.arange(3.0))
    anim = skinned_animation(body_model, m1, motion[:2], np.arange(2.0))
    with pytest.raises(TorchtrackError, match="must end in .glb"):
        write_gltf(tmp_path / "x.obj", anim)
    assert write_gltf(tmp_path / "x.gltf", anim).read_text().startswith("{")


def test_export_command_writes_glb_and_joint_sets_and_names_bad_folders(tracked, tmp_path):
    from .conftest import run_cli

    out, res = tracked
    dest = tmp_path / "exp"
    assert run_cli(["export", str(out), "--gltf", str(dest / "again.glb"), "--joints", "coco17",
                    "--out", str(dest)]) == 0
    for f in (0, len(res["frames"]) - 1):
        assert np.abs(pose_from_file(dest / "again.glb", f) - pose_from_file(out / "track.glb", f)).max() < 1e-6
    with np.load(dest / "joints_coco17.npz", allow_pickle=False) as z:
        assert np.array_equal(z["joints_coco17"], res["joints_coco17"])
    with pytest.raises(TorchtrackError, match=r"tracking.npz: missing"):
        run_cli(["export", str(tmp_path), "--gltf", str(tmp_path / "x.glb")])
    from torchtrack.cli import UsageError

    with pytest.raises(UsageError, match="not the body"):
        run_cli(["export", str(out), "--gltf", str(tmp_path / "x.glb"), "--actor", "F1"])
    with pytest.raises(UsageError, match="nothing to export"):
        run_cli(["export", str(out)])


def test_chosen_four_influences_beat_the_four_largest(body_model, m1):
    from torchtrack.export.gltf import fit_four_weights, four_weights, lbs
    from torchtrack.synth.motions import generate_motion

    q = generate_motion("D2", 3.0, 5, model=body_model).poses[::3]  # not one of the sample poses
    with torch.no_grad():
        out = body_model.pose_rest(m1.rest_vertices[None], q, normals=False)
        o = body_model.rest_joints(m1.rest_vertices[None])[0].double().numpy()
    args = (m1.rest_vertices.double().numpy(), o, out.rotations.double().numpy(), out.joints.double().numpy())
    ref = out.vertices.double().numpy()
    top = np.linalg.norm(lbs(*args, *four_weights(body_model.skin_joints.numpy(),
                                                    body_model.skin_weights.numpy())) - ref, axis=-1).max()
    j, w = fit_four_weights(body_model, m1.rest_vertices)
    fit = np.linalg.norm(lbs(*args, j, w) - ref, axis=-1).max()
    assert np.allclose(w.sum(1), 1) and (w >= 0).all() and fit < 0.8 * top, (fit, top)  # measured 0.88 vs 1.47 mm

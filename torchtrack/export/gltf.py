"""glTF 2.0 / GLB export of the tracked person's own skinned, animated mesh (written with pygltflib).

What the file holds:

* one mesh: the actor's rest vertices (P, 3), vertex normals, the triangles (F, 3);
* one skin over the 51 joints of :mod:`torchtrack.body.skeleton` (nodes named like the
  joints, the hierarchy of :data:`~torchtrack.body.skeleton.JOINT_PARENTS`), with inverse
  bind matrices (the rest joint frames are parallel to the world axes, so each is a pure
  translation by minus the rest joint position);
* ``JOINTS_0`` / ``WEIGHTS_0``: at most 4 influences per vertex, as glTF requires. A joint
  without DoF (fingers, clavicles, toes) moves rigidly with its nearest rotating
  ancestor-or-self, so its weight is first added to that joint's (exact: both have the same
  skinning transform); a vertex with more than 4 merged influences (about 3 % of them) keeps
  the 4 whose renormalised skinning is closest to the full one over sample poses
  (:func:`fit_four_weights`). :func:`four_weight_error` measures what the limit costs;
* one animation ("track"): a rotation per joint per frame (LINEAR, quaternions of the joint's
  rotation relative to its parent) and the root (pelvis) translation, at the recording's
  timestamps minus the first one (seconds).

Axes: glTF is +Y up with the front of an asset facing +Z; torchtrack's world is +Z up with
the body facing -Y. Every position and rotation is converted by :data:`Y_UP_FROM_Z_UP`
(x, y, z) -> (x, z, -y) before it is written, so Blender, three.js and Unity show the person
upright, facing the viewer; nothing in the file relies on a parent transform. Metres.

Shapes: T frames, P vertices, F faces, J = 51 joints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..body import skeleton as sk
from ..errors import TorchtrackError
from ..io_utils import atomic_write_bytes

__all__ = ["Y_UP_FROM_Z_UP", "SkinnedAnimation", "four_weight_error", "fit_four_weights", "four_weights", "rotating_source",
           "skinned_animation", "write_gltf"]

#: (3, 3) rotation taking torchtrack world coordinates (+Z up, facing -Y) to glTF's (+Y up, facing +Z).
Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# glTF enums (the spec's numbers)
_FLOAT, _UBYTE, _UINT = 5126, 5121, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass(frozen=True)
class SkinnedAnimation:
    """Everything a glTF file of the tracked person holds, in torchtrack's world frame (metres).

    rest_vertices (P, 3), rest_normals (P, 3), faces (F, 3) int, skin_joints (P, 4) int and
    skin_weights (P, 4) (rows sum to 1), rest_joints (J, 3), times (T,) seconds from the first
    frame, local_rotations (T, J, 3, 3) (a joint's rotation relative to its parent; the root's is
    global), root_translation (T, 3) (the pelvis position).
    """

    name: str
    rest_vertices: np.ndarray
    rest_normals: np.ndarray
    faces: np.ndarray
    skin_joints: np.ndarray
    skin_weights: np.ndarray
    rest_joints: np.ndarray
    times: np.ndarray
    local_rotations: np.ndarray
    root_translation: np.ndarray


def rotating_source() -> np.ndarray:
    """(J,) int: each joint's nearest ancestor-or-self with DoF (the joint whose skinning
    transform it shares)."""
    rotating = set(sk.slot_table().joint)
    out = []
    for j in range(sk.NUM_JOINTS):
        a = j
        while a not in rotating:
            a = sk.JOINT_PARENTS[a]
        out.append(a)
    return np.asarray(out, np.int64)


def four_weights(skin_joints: np.ndarray, skin_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Influences (P, K) joints and weights -> (P, 4) joints, (P, 4) weights: fixed joints
    merged into their rotating source, the 4 largest kept, renormalised (unused slots weight 0,
    joint 0)."""
    src = rotating_source()[np.asarray(skin_joints)]
    P = src.shape[0]
    dense = np.zeros((P, sk.NUM_JOINTS))
    np.add.at(dense, (np.arange(P)[:, None].repeat(src.shape[1], 1), src), np.asarray(skin_weights, np.float64))
    order = np.argsort(-dense, axis=1, kind="stable")[:, :4]
    w = np.take_along_axis(dense, order, axis=1)
    total = w.sum(1, keepdims=True)
    if (total <= 0).any():
        raise TorchtrackError(f"{int((total <= 0).sum())} vertices have no skin weight")
    w = w / total
    return np.where(w > 0, order, 0), w


def _sample_poses(model) -> torch.Tensor:
    """Poses (S, 31) the choice of 4 influences is made over: procedural D1-D4 motions of seeds
    the benchmark does not use, every 2nd frame of 3 s each."""
    from ..synth.motions import generate_motion

    return torch.cat([generate_motion(d, 3.0, s + k, model=model).poses[::2]
                      for s in (7919, 104729, 31337) for k, d in enumerate(("D1", "D2", "D3", "D4"))])


def fit_four_weights(model, rest_vertices: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(P, 4) joints and weights for glTF: :func:`four_weights`, except that a vertex with more
    than 4 (merged) influences keeps the 4 of them (weights renormalised) whose skinning is
    closest to the full one at worst over :func:`_sample_poses`, not simply the 4 largest.
    Vertices with at most 4 influences keep their exact weights."""
    import itertools

    joints = model.skin_joints.cpu().numpy()
    j4, w4 = four_weights(joints, model.skin_weights.cpu().numpy())
    src = rotating_source()[joints]
    P = src.shape[0]
    dense = np.zeros((P, sk.NUM_JOINTS))
    np.add.at(dense, (np.arange(P)[:, None].repeat(src.shape[1], 1), src), model.skin_weights.cpu().numpy())
    many = np.where((dense > 0).sum(1) > 4)[0]
    if not len(many):
        return j4, w4
    rest = rest_vertices.to(model.template)[None]
    with torch.no_grad():
        out = model.pose_rest(rest, _sample_poses(model).to(model.template), normals=False)
    R, g = out.rotations.double().cpu().numpy(), out.joints.double().cpu().numpy()
    o = model.rest_joints(rest)[0].double().cpu().numpy()
    V, target = rest[0].double().cpu().numpy(), out.vertices.double().cpu().numpy()
    j4, w4 = j4.copy(), w4.copy()
    for p in many:
        inf = np.where(dense[p] > 0)[0]
        u = np.einsum("skab,kb->ska", R[:, inf], V[p] - o[inf]) + g[:, inf]  # (S, K, 3) per influence
        subs = np.asarray(list(itertools.combinations(range(len(inf)), 4)))  # (n, 4)
        w = dense[p, inf][subs]
        w = w / w.sum(1, keepdims=True)
        moved = np.einsum("nk,snka->sna", w, u[:, subs])  # (S, n, 3)
        err = np.linalg.norm(moved - target[:, p, None], axis=-1).max(0)
        best = int(np.argmin(err))
        j4[p], w4[p] = inf[subs[best]], w[best]
    return j4, w4


def four_weight_error(model, rest_vertices: torch.Tensor, poses: torch.Tensor) -> np.ndarray:
    """Per-frame largest vertex distance (T,) metres between the model's skinning (all
    influences) and the 4-influence skinning written to glTF (:func:`fit_four_weights`), for
    poses (T, 31)."""
    j4, w4 = fit_four_weights(model, rest_vertices)
    rest = rest_vertices.to(model.template)[None]
    with torch.no_grad():
        out = model.pose_rest(rest, poses.to(model.template), normals=False)
    R, g = out.rotations.double().cpu().numpy(), out.joints.double().cpu().numpy()
    o = model.rest_joints(rest)[0].double().cpu().numpy()
    v0 = rest[0].double().cpu().numpy()
    mine = lbs(v0, o, R, g, j4, w4)
    return np.linalg.norm(mine - out.vertices.double().cpu().numpy(), axis=-1).max(-1)


def lbs(rest_vertices: np.ndarray, rest_joints: np.ndarray, rotations: np.ndarray, positions: np.ndarray,
        joints: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Linear blend skinning with sparse influences: rest (P, 3), rest joints (J, 3), global
    rotations (T, J, 3, 3) and positions (T, J, 3), joints/weights (P, K) -> (T, P, 3)."""
    local = rest_vertices[None, :, None, :] - rest_joints[joints][None]  # (1, P, K, 3)
    Rk, gk = rotations[:, joints], positions[:, joints]  # (T, P, K, 3, 3), (T, P, K, 3)
    moved = np.einsum("tpkab,tpkb->tpka", Rk, np.broadcast_to(local, gk.shape)) + gk
    return (moved * weights[None, :, :, None]).sum(2)


def skinned_animation(model, actor, poses: torch.Tensor, times: np.ndarray, name: str = "") -> SkinnedAnimation:
    """The :class:`SkinnedAnimation` of ``actor`` (a :class:`~torchtrack.body.Actor`) posed by
    poses (T, 31) at times (T,) seconds (strictly increasing)."""
    poses = torch.as_tensor(poses)
    times = np.asarray(times, np.float64).reshape(-1)
    if poses.ndim != 2 or poses.shape[1] != sk.NUM_DOF or poses.shape[0] != times.shape[0] or not len(times):
        raise TorchtrackError(f"poses {tuple(poses.shape)} and times {times.shape}: expected (T, {sk.NUM_DOF}) "
                              "and (T,) with T >= 1")
    if not (np.isfinite(times).all() and torch.isfinite(poses).all()):
        raise TorchtrackError("poses and timestamps must be finite (drop frames without a pose first)")
    if (np.diff(times) <= 0).any():
        raise TorchtrackError("timestamps must increase strictly (glTF keyframe times)")
    rest = actor.rest_vertices.to(model.template)[None]
    with torch.no_grad():
        at_rest = model.pose_rest(rest, torch.zeros(1, sk.NUM_DOF).to(model.template))
        rest_joints = model.rest_joints(rest)
        kin = model.pose_joints(rest_joints, poses.to(model.template))
    R = kin.rotations.double().cpu().numpy()  # (T, J, 3, 3) global
    parents = np.asarray([max(p, 0) for p in sk.JOINT_PARENTS])
    local = np.einsum("tjba,tjbc->tjac", R[:, parents], R)  # R_parent^T R_j
    local[:, 0] = R[:, 0]
    j4, w4 = fit_four_weights(model, actor.rest_vertices)
    return SkinnedAnimation(name or actor.name, rest[0].double().cpu().numpy(),
                            at_rest.normals[0].double().cpu().numpy(), model.faces.cpu().numpy(), j4, w4,
                            rest_joints[0].double().cpu().numpy(), times - times[0], local,
                            kin.positions[:, 0].double().cpu().numpy())


# ------------------------------------------------------------------------------ writing
def _quaternions(rotations: np.ndarray) -> np.ndarray:
    """Unit quaternions (T, J, 4) x, y, z, w of rotations (T, J, 3, 3), signs kept continuous
    over time (so that LINEAR interpolation takes the short way)."""
    from scipy.spatial.transform import Rotation

    T, J = rotations.shape[:2]
    q = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_quat().reshape(T, J, 4)
    for t in range(1, T):
        flip = (q[t] * q[t - 1]).sum(-1) < 0
        q[t, flip] *= -1
    return q


class _Blob:
    """The binary buffer and its views and accessors, as pygltflib objects."""

    def __init__(self, gltf):
        self.gltf, self.data = gltf, bytearray()

    def add(self, array: np.ndarray, kind: str, component: int, target: int | None = None,
            bounds: bool = False) -> int:
        import pygltflib as g

        a = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        view = g.BufferView(buffer=0, byteOffset=len(self.data), byteLength=a.nbytes, target=target)
        self.data.extend(a.tobytes())
        self.gltf.bufferViews.append(view)
        flat = a.reshape(a.shape[0], -1)
        acc = g.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=a.shape[0],
                         type=kind, min=flat.min(0).tolist() if bounds else None,
                         max=flat.max(0).tolist() if bounds else None)
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def gltf_document(anim: SkinnedAnimation):
    """The pygltflib ``GLTF2`` document (binary blob set) of ``anim``."""
    import pygltflib as g

    C = Y_UP_FROM_Z_UP
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    doc = g.GLTF2(asset=g.Asset(generator="torchtrack", version="2.0"), scene=0)
    blob = _Blob(doc)
    pos = blob.add(f32(anim.rest_vertices @ C.T), g.VEC3, _FLOAT, _ARRAY_BUFFER, bounds=True)
    nrm = blob.add(f32(anim.rest_normals @ C.T), g.VEC3, _FLOAT, _ARRAY_BUFFER)
    jnt = blob.add(anim.skin_joints.astype(np.uint8), g.VEC4, _UBYTE, _ARRAY_BUFFER)
    wgt = blob.add(f32(anim.skin_weights), g.VEC4, _FLOAT, _ARRAY_BUFFER)
    idx = blob.add(anim.faces.astype(np.uint32).reshape(-1), g.SCALAR, _UINT, _ELEMENT_ARRAY_BUFFER, bounds=True)
    attrs = g.Attributes(POSITION=pos, NORMAL=nrm, JOINTS_0=jnt, WEIGHTS_0=wgt)
    doc.meshes.append(g.Mesh(name=anim.name, primitives=[g.Primitive(attributes=attrs, indices=idx)]))
    J = sk.NUM_JOINTS
    rest = anim.rest_joints @ C.T
    children = [[c for c in range(J) if sk.JOINT_PARENTS[c] == j] for j in range(J)]
    for j in range(J):
        p = sk.JOINT_PARENTS[j]
        t = rest[j] - (rest[p] if p >= 0 else 0.0)
        doc.nodes.append(g.Node(name=sk.JOINT_NAMES[j], translation=t.tolist(), children=children[j] or None))
    ibm = np.tile(np.eye(4), (J, 1, 1))
    ibm[:, :3, 3] = -rest
    # glTF matrices are column-major: the transpose of a row-major array, flattened
    ibm_acc = blob.add(f32(ibm.transpose(0, 2, 1)), g.MAT4, _FLOAT)
    doc.skins.append(g.Skin(name=f"{anim.name}_skeleton", joints=list(range(J)), skeleton=0,
                            inverseBindMatrices=ibm_acc))
    doc.nodes.append(g.Node(name=anim.name, mesh=0, skin=0))
    doc.scenes.append(g.Scene(name=anim.name, nodes=[0, J]))
    _animation(doc, blob, anim)
    doc.buffers.append(g.Buffer(byteLength=len(blob.data)))
    doc.set_binary_blob(bytes(blob.data))
    return doc


def _animation(doc, blob: _Blob, anim: SkinnedAnimation) -> None:
    import pygltflib as g

    C = Y_UP_FROM_Z_UP
    times = blob.add(anim.times.astype(np.float32), g.SCALAR, _FLOAT, bounds=True)
    quats = _quaternions(np.einsum("ab,tjbc,dc->tjad", C, anim.local_rotations, C))
    samplers, channels = [], []
    for j in range(sk.NUM_JOINTS):
        out = blob.add(quats[:, j].astype(np.float32), g.VEC4, _FLOAT)
        samplers.append(g.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=j, target=g.AnimationChannelTarget(node=j, path="rotation")))
    out = blob.add((anim.root_translation @ C.T).astype(np.float32), g.VEC3, _FLOAT)
    samplers.append(g.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
    channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                       target=g.AnimationChannelTarget(node=0, path="translation")))
    doc.animations.append(g.Animation(name="track", samplers=samplers, channels=channels))


def write_gltf(path: str | os.PathLike, anim: SkinnedAnimation) -> Path:
    """Write ``anim`` as a binary glTF (``.glb``) atomically; a ``.gltf`` path gets the JSON with
    the buffer embedded as a data URI. Needs the ``gltf`` extra (pygltflib)."""
    try:
        import pygltflib  # noqa: F401
    except ImportError as exc:
        raise TorchtrackError("glTF export needs pygltflib: pip install 'torchtrack[gltf]'") from exc
    path = Path(path)
    doc = gltf_document(anim)
    if path.suffix.lower() == ".gltf":
        doc.convert_buffers(pygltflib.BufferFormat.DATAURI)
        return atomic_write_bytes(path, doc.gltf_to_json().encode("utf-8"))
    if path.suffix.lower() != ".glb":
        raise TorchtrackError(f"{path}: a glTF file must end in .glb (binary) or .gltf (JSON)")
    return atomic_write_bytes(path, b"".join(doc.save_to_bytes()))

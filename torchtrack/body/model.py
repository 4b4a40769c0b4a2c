"""``BodyModel``: PCA shape space, 51-joint skeleton, linear blend skinning, analytic Jacobians.

Shapes: B batch, P = 6449 vertices, F faces, J = 51 joints, S shape components
(in units of standard deviations), 31 pose DoF (see :mod:`torchtrack.body.skeleton`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from . import bags
from . import kinematics as kin
from . import skeleton as sk
from .model_data import BodyModelData, load_body_model_data
from .posing import PoseTables as _Tables
from .posing import Posing as _Posing


class BodyOutput(NamedTuple):
    """Posed body: vertices (B, P, 3), unit normals (B, P, 3), joints (B, J, 3), rotations (B, J, 3, 3)."""

    vertices: torch.Tensor
    normals: torch.Tensor
    joints: torch.Tensor
    rotations: torch.Tensor


class PosedVertices(NamedTuple):
    """A posed vertex subset of B bodies (what :meth:`BodyModel.pose_vertices` returns):
    vertices (B, V, 3); normals (B, V, 3) the given rest normals turned by the blended
    skinning rotation and renormalised (standard LBS normals), or None; kinematics: global
    joint rotations (B, J, 3, 3) and positions (B, J, 3); transforms (B, R, 3, 4) the skinning
    transforms of the R rotating joints (:meth:`BodyModel.skin` applies them to any vertices);
    jacobian (B, V, 3, 31) d vertices / d pose, or None."""

    vertices: torch.Tensor
    normals: torch.Tensor | None
    kinematics: kin.Kinematics
    transforms: torch.Tensor
    jacobian: torch.Tensor | None


class BodyJacobian(NamedTuple):
    """Derivatives of posed vertices/joints: vertices_shape (B, V, 3, S), vertices_pose (B, V, 3, 31),
    joints_shape (B, J, 3, S), joints_pose (B, J, 3, 31). Shape terms are None for explicit rest meshes.
    """

    vertices_shape: torch.Tensor | None
    vertices_pose: torch.Tensor
    joints_shape: torch.Tensor | None
    joints_pose: torch.Tensor


class BodyModel(nn.Module):
    """The parametric body (buffers only; device and dtype follow ``.to()`` and the inputs).

    ``forward(shape (B, S'), pose (B, 31)) -> BodyOutput`` for any S' <= S.
    Normals come from the triangulation of the posed mesh; the Jacobians treat
    them as constant (the fitting energy re-evaluates them once per iteration).
    """

    def __init__(self, data: BodyModelData, num_components: int | None = None):
        super().__init__()
        S = data.num_components if num_components is None else min(num_components, data.num_components)
        f32 = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
        P, J = data.template.shape[0], sk.NUM_JOINTS
        self.model_path, self.model_checksum = data.path, data.checksum
        self.actor_names, self.actor_sex = data.actor_names, data.actor_sex
        self.register_buffer("template", f32(data.template))
        self.register_buffer("faces", torch.as_tensor(data.faces, dtype=torch.long))
        self.register_buffer("shape_dirs", f32(data.shape_basis[:S] * data.shape_std[:S, None, None]))
        self.register_buffer("shape_std", f32(data.shape_std[:S]))
        self.register_buffer("skin_joints", torch.as_tensor(data.skin_joints, dtype=torch.long))
        self.register_buffer("skin_weights", f32(data.skin_weights))
        dense = torch.zeros(P, J).index_put_((torch.arange(P)[:, None].expand_as(self.skin_joints),
                                              self.skin_joints), self.skin_weights, accumulate=True)
        self.register_buffer("dense_weights", dense)
        self.register_buffer("regressor_vertices", torch.as_tensor(data.regressor_vertices, dtype=torch.long))
        self.register_buffer("regressor_weights", f32(data.regressor_weights))
        self.register_buffer("actor_rest_vertices", f32(data.actor_vertices))
        # slot-major storage: vertex_normals reads it as vertex_faces.T without a copy
        self.register_buffer("vertex_faces", kin.vertex_face_table(self.faces, P).T.contiguous().T, persistent=False)
        self.register_buffer("joint_template", self._regress(self.template[None])[0])
        self.register_buffer("joint_dirs", self._regress(self.shape_dirs))
        self._init_skeleton()

    @classmethod
    def load(cls, path=None, num_components: int | None = None) -> "BodyModel":
        """Load ``models/body_model.npz`` (or ``path`` / ``$TORCHTRACK_MODEL``), checked."""
        return cls(load_body_model_data(path), num_components)

    def _init_skeleton(self) -> None:
        table = sk.slot_table()
        J, n = sk.NUM_JOINTS, len(table.joint)
        slot_joint = torch.tensor(table.joint)
        joint_slots = torch.full((J, 3), -1, dtype=torch.long)
        slot_pos = torch.zeros(n, dtype=torch.long)
        for s, j in enumerate(table.joint):
            k = int((joint_slots[j] >= 0).sum())
            joint_slots[j, k], slot_pos[s] = s, k
        anc = kin.ancestor_matrix(sk.JOINT_PARENTS)
        self.register_buffer("slot_axes", sk.resolve_axes(table.axis_name, self.joint_template))
        self.register_buffer("coupling", table.coupling.float())
        self.register_buffer("slot_joint", slot_joint)
        self.register_buffer("slot_pos", slot_pos)
        self.register_buffer("joint_slots", joint_slots)
        self.register_buffer("parents", torch.tensor([max(p, 0) for p in sk.JOINT_PARENTS]))
        # strict[i, s]: slot s rotates a proper ancestor of joint i (so it moves joint i)
        strict = anc[:, slot_joint] & (torch.arange(J)[:, None] != slot_joint[None])
        self.register_buffer("strict_ancestor", strict)
        rot_joints = torch.tensor(sorted(set(table.joint)))
        self.register_buffer("slot_rotating", torch.searchsorted(rot_joints, slot_joint))  # slot -> r
        rotating = sorted(set(table.joint))
        index = kin.skeleton_index(sk.JOINT_PARENTS, rotating)
        self.register_buffer("rotating", index.rotating)
        self.register_buffer("rotation_source", index.rotation_source)
        self.register_buffer("position_source", index.position_source)
        for d, (idx, par) in enumerate(index.levels):
            self.register_buffer(f"_level{d}_idx", idx, persistent=False)
            self.register_buffer(f"_level{d}_par", par, persistent=False)
        self._num_levels, self._root = d + 1, index.root
        self.register_buffer("rotating_slots", joint_slots[index.rotating])
        # slot_of_rotating[r, s] = 1 when slot s rotates rotating joint r
        self.register_buffer("slot_of_rotating", (self.slot_rotating[None] == torch.arange(len(rot_joints))[:, None]).float())
        self.register_buffer("strict_ancestor_rot", anc[:, rot_joints] & (torch.arange(J)[:, None] != rot_joints[None]))
        # A fixed joint moves rigidly with its nearest rotating ancestor-or-self a, so its skinning
        # transform equals a's: skinning needs weights per rotating joint only.
        P = self.num_vertices
        rot_source = index.rotation_source[self.skin_joints]  # (P, K) rotating position
        R = len(rotating)
        rot_w = torch.zeros(P, R).index_put_((torch.arange(P)[:, None].expand_as(rot_source), rot_source),
                                             self.skin_weights, accumulate=True)
        self.register_buffer("rotating_weights", rot_w)  # (P, R)
        # rotating_subtree[a, r] = 1 when rotating joint r is an ancestor-or-self of rotating joint a
        self.register_buffer("rotating_subtree", anc[rot_joints][:, rot_joints].float())
        self.register_buffer("subtree_weight_sum", rot_w @ self.rotating_subtree)  # (P, R)

    # ----------------------------------------------------------------- sizes
    @property
    def num_vertices(self) -> int:
        return self.template.shape[0]

    @property
    def num_components(self) -> int:
        return self.shape_dirs.shape[0]

    @property
    def skeleton_index(self) -> kin.SkeletonIndex:
        levels = [(getattr(self, f"_level{d}_idx"), getattr(self, f"_level{d}_par")) for d in range(self._num_levels)]
        return kin.SkeletonIndex(self.rotating, levels, self.rotation_source, self.position_source, self._root)

    # ----------------------------------------------------------------- shape
    def _regress(self, vertices: torch.Tensor) -> torch.Tensor:
        """Joints (B, J, 3) as fixed vertex combinations of vertices (B, P, 3)."""
        return (vertices[:, self.regressor_vertices] * self.regressor_weights[..., None]).sum(2)

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        """Rest-pose vertices (B, P, 3) of shape coefficients (B, S')."""
        S = shape.shape[-1]
        return self.template + torch.einsum("bs,spc->bpc", shape, self.shape_dirs[:S].to(shape.dtype))

    def rest_joints(self, rest_vertices: torch.Tensor) -> torch.Tensor:
        """Rest joints (B, J, 3) of rest vertices (B, P, 3)."""
        return self._regress(rest_vertices)

    def shape_rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """Rest joints (B, J, 3) straight from shape (B, S'): cheaper than regressing vertices."""
        S = shape.shape[-1]
        return self.joint_template + torch.einsum("bs,sjc->bjc", shape, self.joint_dirs[:S].to(shape.dtype))

    def actor_vertices(self, name: str) -> torch.Tensor:
        """Rest vertices (P, 3) of a held-out benchmark actor ("M1".."F2")."""
        if name not in self.actor_names:
            raise KeyError(f"unknown actor {name!r}; the model holds {', '.join(self.actor_names)}")
        return self.actor_rest_vertices[self.actor_names.index(name)]

    def project_shape(self, rest_vertices: torch.Tensor, num_components: int | None = None) -> torch.Tensor:
        """Least-squares shape coefficients (B, S') of rest vertices (B, P, 3) (the span's best fit)."""
        S = num_components or self.num_components
        D = self.shape_dirs[:S].reshape(S, -1).to(rest_vertices.dtype)
        r = (rest_vertices - self.template).reshape(rest_vertices.shape[0], -1)
        return torch.linalg.solve(D @ D.T, D @ r.T).T

    # ----------------------------------------------------------------- pose
    # Two forward kinematics: the broadcast one of :mod:`kinematics` (fastest for thousands of
    # poses) and, up to _SMALL_BATCH poses, a few-op one on pose-independent tables cached per
    # dtype and device (:meth:`_tables`): at tracking batch sizes every torch op costs about 3 us
    # and the arithmetic is negligible. Both give the same kinematics to rounding.
    def _kinematics(self, rest_joints: torch.Tensor, pose: torch.Tensor) -> tuple[kin.Kinematics, torch.Tensor]:
        angles = pose @ self.coupling.T.to(pose.dtype)
        E = kin.axis_rotations(self.unit_slot_axes(pose.dtype), angles)
        local = kin.local_rotations(E, self.rotating_slots)
        return kin.forward_kinematics(local, rest_joints, pose[:, :3], self.skeleton_index), E

    def _apply(self, fn, *args, **kwargs):
        self._table_cache = {}  # .to() / .double() / .cuda(): the tables follow the new buffers
        return super()._apply(fn, *args, **kwargs)

    def _tables(self, dtype, device) -> _Tables:
        """Pose-independent tables in ``dtype`` on ``device`` (built once, then cached)."""
        cache = self.__dict__.setdefault("_table_cache", {})
        key = (dtype, torch.device(device))
        if key not in cache:
            cache[key] = self._build_tables(dtype, key[1])
        return cache[key]

    def _build_tables(self, dtype, device) -> _Tables:
        slots = self.rotating_slots  # (R, 3) slot per position of each rotating joint, -1 = none
        valid = (slots >= 0)[..., None]
        axes = torch.where(valid, self.unit_slot_axes(torch.float64)[slots.clamp_min(0)], 0.0)  # (R, 3, 3)
        twist = torch.where(valid, self.coupling[slots.clamp_min(0)].double(), 0.0)  # (R, 3, 31)
        K = kin.skew(axes.reshape(-1, 3)).reshape(-1, 9)  # (3R, 9)
        n = K.shape[0]
        # Rodrigues E_s = I + sin(t) K + (1 - cos(t)) K^2 for all slots as one product with [sin(t), 1 - cos(t)]
        rod = torch.zeros(2 * n, n, 9, dtype=torch.float64)
        rod[torch.arange(n), torch.arange(n)] = K
        rod[n + torch.arange(n), torch.arange(n)] = (K.view(-1, 3, 3) @ K.view(-1, 3, 3)).reshape(-1, 9)
        R = slots.shape[0]
        parent = [-1] * R
        for members, par in self.skeleton_index.levels[1:]:
            for m_, p_ in zip(members.tolist(), par.tolist()):
                parent[m_] = p_
        # FK runs over 3R slot nodes: node 3r + k rotates by slot k of rotating joint r about o_r; its
        # parent is the previous slot of r, or the last slot of r's parent (-1: the world)
        node_parent = [3 * r + k - 1 if k else (3 * parent[r] + 2 if parent[r] >= 0 else -1)
                       for r in range(R) for k in range(3)]
        last = [3 * r + 2 for r in range(R)] + [3 * R]  # a joint's transform: its last slot; 3R = identity
        eps = torch.zeros(3, 3, 3, dtype=torch.float64)  # eps[k] = [e_k]x, so c @ eps = [c]x
        eps[0, 2, 1], eps[0, 1, 2], eps[1, 0, 2], eps[1, 2, 0], eps[2, 1, 0], eps[2, 0, 1] = 1, -1, 1, -1, 1, -1
        pick = torch.zeros(12, 3, dtype=torch.float64)  # rows (k = 3, i) take minus the second half
        pick[9:, :] = -torch.eye(3, dtype=torch.float64)
        trans = torch.zeros(3, sk.NUM_DOF, dtype=torch.float64)
        trans[[0, 1, 2], [0, 1, 2]] = 1.0  # d x / d root translation = I
        f = lambda a: a.to(device=device, dtype=dtype).contiguous()  # noqa: E731
        w = self._rotating_weights_only(dtype).to(device)
        P = self.num_vertices
        return _Tables(
            angle_map=f(twist.reshape(-1, sk.NUM_DOF).T), rodrigues=f(rod.reshape(2 * n, -1)),
            rodrigues_eye=f(torch.eye(3, dtype=torch.float64).reshape(-1).repeat(n)),
            axes=f(axes), twist=f(twist),
            jumps=[a.to(device) for a in kin.doubling_jumps(node_parent)],
            last_slot=torch.tensor(last[:R], device=device),
            joint_node=torch.tensor(last[:R], device=device)[self.rotation_source],
            slot_joint=torch.tensor(self.rotating.tolist(), device=device).repeat_interleave(3),
            parent=torch.tensor([last[p] for p in parent], device=device),
            subtree=f(self.rotating_subtree), strict=f(self.strict_ancestor_rot), weights=w, weights_T=w.T.contiguous(),
            eye=torch.eye(4, dtype=dtype, device=device),
            skew=f(-eps.reshape(3, 9)), trans=f(trans), pick=f(pick),
            trans6=f(torch.cat([torch.zeros_like(trans), -trans])), skin=bags.skin_bags(w),
            regressor=bags.regressor_bags(self.regressor_vertices.to(device), f(self.regressor_weights), P),
            normals=bags.normal_plan(self.faces.to(device), P), dirs={}, subsets={})

    def _pose(self, rest_joints: torch.Tensor, pose: torch.Tensor, fast: bool = False, small: bool = True) -> _Posing:
        """Kinematics and skinning transforms of rest joints (B, J, 3) posed by pose (B, 31): the
        few-op path when ``fast`` (the Jacobians need its slot rotations) or for small batches
        (``small``), else the level-by-level one."""
        if fast or (small and pose.shape[0] <= _SMALL_BATCH):
            return self._pose_small(rest_joints, pose, self._tables(pose.dtype, pose.device))
        k = self._kinematics(rest_joints, pose)[0]
        return _Posing(k, self._transforms(k, rest_joints), None)

    def _joint_kinematics(self, rest_joints: torch.Tensor, pose: torch.Tensor) -> kin.Kinematics:
        """Kinematics only (no skinning transforms: large batches skip them)."""
        if pose.shape[0] <= _SMALL_BATCH:
            return self._pose_small(rest_joints, pose, self._tables(pose.dtype, pose.device)).kinematics
        return self._kinematics(rest_joints, pose)[0]

    def _pose_small(self, rest_joints: torch.Tensor, pose: torch.Tensor, t: _Tables) -> _Posing:
        # slot rotations (B, 3R, 3, 3) as one product with [sin(t), 1 - cos(t)] (B, 6R) (a zero axis
        # with angle 0, the padding of the slot tables, gives exactly I)
        a = pose @ t.angle_map
        sc = torch.cat([torch.sin(a), 1 - torch.cos(a)], 1)
        E = torch.addmm(t.rodrigues_eye, sc, t.rodrigues).view(pose.shape[0], -1, 3, 3)
        local = kin.local_skin_transforms(E, rest_joints.index_select(1, t.slot_joint), pose[:, :3], t.eye)
        G = kin.compose_to_root(local, t.jumps)  # (B, 3R + 1, 4, 4) global transforms of the slot nodes
        Sj = G.index_select(1, t.joint_node)[:, :, :3]  # (B, J, 3, 4): fixed joints follow their source
        rot = Sj[..., :3].contiguous()
        pos = (rot * rest_joints[..., None, :]).sum(-1) + Sj[..., 3]  # g_j = S_src(j) o_j
        return _Posing(kin.Kinematics(rot, pos), G.index_select(1, t.last_slot)[:, :, :3].contiguous(), G)

    def pose_joints(self, rest_joints: torch.Tensor, pose: torch.Tensor) -> kin.Kinematics:
        """Forward kinematics of explicit rest joints (B, J, 3) with pose (B, 31): global joint
        rotations (B, J, 3, 3) and positions (B, J, 3)."""
        rest_joints, pose = _broadcast(rest_joints, pose)
        return self._joint_kinematics(rest_joints, pose)

    def _transforms(self, k: kin.Kinematics, joints0: torch.Tensor) -> torch.Tensor:
        """Skinning transforms (B, R, 3, 4) of the rotating joints (a fixed joint's transform equals
        its rotating source's, so skinning needs those only)."""
        rot = self.rotating
        return kin.skinning_transforms(kin.Kinematics(k.rotations[:, rot], k.positions[:, rot]), joints0[:, rot])

    def pose_transforms(self, rest_joints: torch.Tensor, pose: torch.Tensor) -> tuple[kin.Kinematics, torch.Tensor]:
        """Joint kinematics (rotations (B, J, 3, 3), positions (B, J, 3)) of rest joints (B|1, J, 3)
        posed by pose (B, 31), and the rotating joints' skinning transforms (B, R, 3, 4) for :meth:`skin`."""
        rest_joints, pose = _broadcast(rest_joints, pose)
        p = self._pose(rest_joints, pose)
        return p.kinematics, p.transforms

    def skin(self, rest_vertices: torch.Tensor, transforms: torch.Tensor,
             vertex_ids: torch.Tensor | None = None) -> torch.Tensor:
        """Linear blend skinning (the one of the package): rest positions (B, V, 3) of vertices
        ``vertex_ids`` (V,) (None: all P) moved by rotating-joint transforms (B, R, 3, 4)
        (:attr:`PosedVertices.transforms`) -> (B, V, 3)."""
        w = self._tables(transforms.dtype, transforms.device).weights
        return kin.blend_skin(rest_vertices, transforms, w if vertex_ids is None else w[vertex_ids])

    def pose_vertices(self, rest_vertices: torch.Tensor, pose: torch.Tensor, vertex_ids: torch.Tensor | None = None,
                      jacobian: bool = False, rest_joints: torch.Tensor | None = None,
                      rest_normals: torch.Tensor | None = None) -> PosedVertices:
        """Pose vertices ``vertex_ids`` (V,) (None: all P) of B bodies with poses (B, 31): one
        forward kinematics pass, skinning of those vertices only and, with ``jacobian``, their
        analytic pose Jacobian (the terms of :meth:`pose_jacobian_rest`).

        rest_vertices (B|1, V, 3) the rest positions of those vertices; rest_joints (B|1, J, 3)
        (default: regressed from rest_vertices, which then must be the whole mesh);
        rest_normals (B|1, V, 3) unit rest normals to turn with the skinning (optional).
        """
        if rest_joints is None:
            if vertex_ids is not None:
                raise ValueError("pose_vertices needs rest_joints for a vertex subset")
            rest_joints = self.rest_joints(rest_vertices)
        pose = _broadcast(rest_vertices, pose)[1]
        rest_joints, pose = _broadcast(rest_joints, pose)
        B, V = pose.shape[0], rest_vertices.shape[1]
        t = self._tables(pose.dtype, pose.device)
        p = self._pose(rest_joints, pose, fast=jacobian)
        w = t.weights if vertex_ids is None else t.weights.index_select(0, vertex_ids)  # (V, R)
        wT = t.weights_T if vertex_ids is None else w.T.contiguous()
        if not jacobian and B * V > _FEATURE_MAX and rest_vertices.shape[0] > 1:
            # many bodies and poses: blend the transforms (memory B V 12; per-body features would be B V 4R)
            A = kin.blend_transforms(p.transforms, w)  # (B, V, 3, 4)
            v = kin.matvec3(A[..., :3], rest_vertices.expand(B, -1, -1)) + A[..., 3]
            n = None if rest_normals is None else kin.matvec3(A[..., :3], rest_normals.expand(B, -1, -1))
            n = None if n is None else n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        else:  # v = sum_a w_a S_a [x; 1]: stacked transforms (B, 3, 4R) @ per-vertex features (B|1, 4R, V)
            feats = kin.skin_features(wT, rest_vertices, 1.0)
            v = kin.times_features(kin.stack_columns(p.transforms), feats).transpose(1, 2).contiguous()
            n = None
            if rest_normals is not None:
                n = kin.times_features(kin.stack_columns(p.transforms[..., :3]), kin.skin_features(wT, rest_normals, None))
                # |n| over the coordinate dim; torch's norm over a non-last dim is ~10x slower
                n = (n / n.square().sum(1, keepdim=True).clamp_min(1e-24).sqrt()).transpose(1, 2).contiguous()
        jac = None
        if jacobian:
            H = self._pose_blocks(p, t)[0].reshape(B, -1, 4, 3 * sk.NUM_DOF)
            if vertex_ids is None:
                jac = self._mesh_pose_jacobian(bags.entry_features(t.skin, rest_vertices), H, t)
            else:  # (with a Jacobian the features above always exist)
                jac = self._subset_jacobian(feats, H, t, vertex_ids)
            jac = jac.view(B, V, 3, sk.NUM_DOF)
        return PosedVertices(v, n, p.kinematics, p.transforms, jac)

    def _skin(self, rest_vertices: torch.Tensor, joints0: torch.Tensor, p: _Posing, normals: bool) -> BodyOutput:
        """Skin rest vertices (B, P, 3) with the posing of their rest joints (B, J, 3)."""
        v = self.skin(rest_vertices, p.transforms)
        n = kin.vertex_normals(v, self.faces, self.vertex_faces) if normals else torch.zeros_like(v)
        return BodyOutput(v, n, p.kinematics.positions, p.kinematics.rotations)

    def pose_rest(self, rest_vertices: torch.Tensor, pose: torch.Tensor, normals: bool = True) -> BodyOutput:
        """Pose explicit rest meshes (B, P, 3) with pose (B, 31)."""
        rest_vertices, pose = _broadcast(rest_vertices, pose)
        joints0 = self.rest_joints(rest_vertices)
        return self._skin(rest_vertices, joints0, self._pose(joints0, pose, small=False), normals)

    def forward(self, shape: torch.Tensor, pose: torch.Tensor, normals: bool = True) -> BodyOutput:
        return self.pose_rest(self.rest_vertices(shape), pose, normals)

    def joints(self, shape: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """Joints-only forward kinematics: posed joints (B, J, 3), no skinning."""
        shape, pose = _broadcast(shape, pose)
        return self._joint_kinematics(self.shape_rest_joints(shape), pose).positions

    def joint_kinematics(self, shape: torch.Tensor, pose: torch.Tensor) -> kin.Kinematics:
        """Global joint rotations (B, J, 3, 3) and positions (B, J, 3)."""
        shape, pose = _broadcast(shape, pose)
        return self._joint_kinematics(self.shape_rest_joints(shape), pose)

    # ----------------------------------------------------------------- Jacobians
    def jacobian(self, shape: torch.Tensor, pose: torch.Tensor, vertex_indices: torch.Tensor | None = None) -> BodyJacobian:
        """Analytic derivatives w.r.t. shape (B, S') and pose (B, 31) for vertices ``vertex_indices`` (V,)."""
        return self.forward_with_jacobian(shape, pose, vertex_indices, posed=False)[1]

    def forward_with_jacobian(self, shape: torch.Tensor, pose: torch.Tensor,
                              vertex_indices: torch.Tensor | None = None, normals: bool = True,
                              posed: bool = True) -> tuple[BodyOutput | None, BodyJacobian]:
        """``forward`` and ``jacobian`` in one pass that shares the kinematics (what a fitter needs)."""
        shape, pose = _broadcast(shape, pose)
        t = self._tables(pose.dtype, pose.device)
        S = shape.shape[-1]  # rest_vertices(shape) as one product with the (3P, S) directions
        rest = torch.addmm(self.template.view(-1, 1).to(shape.dtype), self._dirs_flat(t, S), shape.T).T.reshape(
            shape.shape[0], -1, 3)
        joints0 = bags.bag_sum(t.regressor, rest)  # = rest_joints(rest), one op
        p = self._pose(joints0, pose, fast=True)
        xw = bags.entry_features(t.skin, rest)
        jv_pose, jj_pose = self._pose_terms(rest, p, t, vertex_indices, xw)
        jv_shape, jj_shape = self._shape_terms(p, t, vertex_indices, shape.shape[-1], pose.dtype)
        out = None
        if posed:  # the same skinning as :meth:`skin`, by bag sums over the features of the Jacobian
            v = bags.bag_sum(t.skin.homogeneous, p.transforms.transpose(-1, -2).reshape(pose.shape[0], -1, 3), xw)
            n = bags.mesh_normals(v, t.normals) if normals else torch.zeros_like(v)
            out = BodyOutput(v, n, p.kinematics.positions, p.kinematics.rotations)
        return out, BodyJacobian(jv_shape, jv_pose, jj_shape, jj_pose)

    def pose_jacobian_rest(self, rest_vertices: torch.Tensor, pose: torch.Tensor,
                           vertex_indices: torch.Tensor | None = None) -> BodyJacobian:
        """Pose-only derivatives for explicit rest meshes (B, P, 3) (shape terms are None)."""
        rest_vertices, pose = _broadcast(rest_vertices, pose)
        p = self._pose(self.rest_joints(rest_vertices), pose, fast=True)
        t = self._tables(pose.dtype, pose.device)
        jv, jj = self._pose_terms(rest_vertices, p, t, vertex_indices,
                                  bags.entry_features(t.skin, rest_vertices) if vertex_indices is None else None)
        return BodyJacobian(None, jv, None, jj)

    def _rotating_weights_only(self, dtype) -> torch.Tensor:
        """Skin weights per rotating joint (P, R), summed in dtype."""
        if dtype == torch.float32:
            return self.rotating_weights
        src = self.rotation_source[self.skin_joints]
        rows = torch.arange(self.num_vertices, device=src.device)[:, None].expand_as(src)
        return torch.zeros(self.num_vertices, self.rotating.shape[0], dtype=dtype, device=src.device).index_put_(
            (rows, src), self.skin_weights.to(dtype), accumulate=True)

    def unit_slot_axes(self, dtype=torch.float32) -> torch.Tensor:
        """Rotation axes of the slots (n, 3) in ``dtype``, normalised in float64 (Rodrigues needs
        exact unit axes)."""
        a = self.slot_axes.double()
        return (a / a.norm(dim=-1, keepdim=True)).to(dtype)

    def _pose_blocks(self, p: _Posing, t: _Tables) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pose-derivative blocks of the rotating joints: H (B, R, 4, 3, 31), Omega and Omega x g (B, R, 3, 31).

        Omega[r, :, d] = sum over the slots s of r of C_sd w_s (w_s the slot's world axis): DoF d
        turns everything below r about its pivot g_r with angular velocity Omega[r, :, d]. A point
        skinned to rotating joint a sits at y_a = S_a [x; 1] and moves by
        sum_{r <= a} Omega_r x (y_a - g_r) = -[y_a]x Osub_a + sum_{r <= a} g_r x Omega_r, Osub_a the
        subtree sum; so the vertex Jacobian is sum_a w_a sum_k [x; 1]_k H[a, k] with
        H[a, k] = -[S_a[:, k]]x Osub_a (+ the g x Omega sum and d/d translation = I for k = 3),
        all of H in one product of stacked (12, 6) matrices with the subtree sums [Osub; ...].
        """
        B, R = p.transforms.shape[:2]
        g = p.kinematics.positions.index_select(1, self.rotating)  # (B, R, 3) pivots
        # slot k of joint r turns about its world axis G_(r,k) a_k (= G_(r,k-1) a_k: E_k a_k = a_k)
        axes = (p.G[:, :-1, :3, :3] * t.axes.view(-1, 1, 3)).sum(-1)  # (B, 3R, 3)
        omega = axes.view(B, R, 3, 3).transpose(-1, -2) @ t.twist  # (B, R, 3, 31)
        omega_x_g = (g @ t.skew).view(B, R, 3, 3) @ omega  # -[g]x Omega = Omega x g
        # subtree sums of [Omega; Omega x g] (B, R, 6, 31), - d/d translation in the second half
        sub = (t.subtree @ torch.cat([omega, omega_x_g], 2).view(B, R, -1)).view(B, R, 6, -1) + t.trans6
        # rows (k, i): -[S_a[:, k]]x Osub, and for k = 3 also - (sum of Omega x g) + I (``pick`` = -I)
        K = torch.cat([(p.transforms.transpose(-1, -2) @ t.skew).view(B, R, 12, 3), t.pick.expand(B, R, 12, 3)], 3)
        H = (K @ sub).view(B, R, 4, 3, -1)  # (B, R, 4, 3, 31)
        return H, omega, omega_x_g

    def _pose_terms(self, rest_v: torch.Tensor, p: _Posing, t: _Tables, idx: torch.Tensor | None,
                    xw: torch.Tensor | None = None):
        """d/d pose of vertices ``idx`` (B, V, 3, 31) (rest_v (B|1, P, 3) the whole rest mesh; xw its
        :func:`bags.entry_features` for idx None) and of all joints (B, J, 3, 31), from the blocks of
        :meth:`_pose_blocks`."""
        B, R, J = *p.transforms.shape[:2], p.kinematics.positions.shape[1]
        H, omega, omega_x_g = self._pose_blocks(p, t)
        H = H.reshape(B, -1, 4, 3 * sk.NUM_DOF)
        if idx is None:
            jv = self._mesh_pose_jacobian(xw, H, t)
        else:
            feats = kin.skin_features(t.weights.index_select(0, idx).T.contiguous(), rest_v.index_select(1, idx), 1.0)
            jv = self._subset_jacobian(feats, H, t, idx)
        # joint j: sum over rotating strict ancestors r of Omega_r x (g_j - g_r), + I for the translation
        g = p.kinematics.positions
        both = (t.strict @ torch.cat([omega, omega_x_g], 2).view(B, R, -1)).view(B, J, 6, -1)
        jj = (g @ t.skew).view(B, J, 3, 3) @ both[:, :, :3] - both[:, :, 3:] + t.trans
        return jv.view(B, -1, 3, sk.NUM_DOF), jj

    def _subset_jacobian(self, feats: torch.Tensor, H: torch.Tensor, t: _Tables, ids: torch.Tensor) -> torch.Tensor:
        """Pose Jacobian (B, V, 93) of the vertices ``ids`` (V,) from their skinning features feats
        (B|1, 4R, V) (:func:`kinematics.skin_features`) and the blocks H (B, R, 4, 93).

        On the CPU one bag sum with the skin's sparsity (vertex v's row is sum over its rotating
        influences a and k of (w_a [x; 1]_k) H[a, k]: about 2.3 influences per tracking vertex
        against 17), its weights picked straight out of the features; its plan is cached per ids
        (:meth:`_subset_bags`). Elsewhere one dense product with the features (cheap on a GPU,
        where the cache check would synchronise)."""
        B = H.shape[0]
        H = H.reshape(B, -1, H.shape[-1])
        if feats.device.type != "cpu":
            return kin.features_times(feats, H)
        plan, flat = self._subset_bags(t, ids)
        return bags.bag_sum(plan, H, feats.reshape(feats.shape[0], -1).index_select(1, flat))

    def _subset_bags(self, t: _Tables, ids: torch.Tensor) -> tuple[bags.BagPlan, torch.Tensor]:
        """Bag plan of the subset Jacobian for ids (V,) (CPU): entries (v, a, k) over the rows 4 a + k
        of H, and where their weights sit in the flattened (4R, V) features ((4 a + k) V + v).
        Cached by the ids' storage and checked against a copy of their values (so an ids tensor
        changed in place gets a new plan)."""
        key = (ids.data_ptr(), ids.numel(), ids.stride(0))
        hit = t.subsets.get(key)
        if hit is None or not torch.equal(hit[0], ids):
            V, R = ids.shape[0], t.weights.shape[1]
            vertex, joint = (t.weights.index_select(0, ids) != 0).nonzero(as_tuple=True)  # vertex-major
            row = (joint[:, None] * 4 + torch.arange(4, device=ids.device)).reshape(-1)  # (4E,) rows 4 a + k
            vertex = vertex.repeat_interleave(4)  # sorted: the plan keeps this order
            hit = (ids.clone(), (bags.bag_plan(vertex, row, None, V, 4 * R), row * V + vertex))
            if len(t.subsets) >= 8:
                t.subsets.pop(next(iter(t.subsets)))
            t.subsets[key] = hit
        return hit[1]

    def _mesh_pose_jacobian(self, xw: torch.Tensor, H: torch.Tensor, t: _Tables) -> torch.Tensor:
        """Pose Jacobian (B, P, 93) of the whole mesh from its skinning features xw (B|1, 4E) and the
        blocks H (B, R, 4, 93): vertex v's row is sum over its influences a and k of
        (w_a [x; 1]_k) H[a, k], one bag sum (1.5 influences per vertex on average, against 17)."""
        return bags.bag_sum(t.skin.homogeneous, H.reshape(H.shape[0], -1, H.shape[-1]), xw)

    def _joint_dirs(self, t: _Tables, S: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest-joint shape directions of the first S components (cached): (R, 3, S) of the rotating
        joints and (J, 3, S) of all (regressed in the tables' dtype)."""
        key = ("joints", S)
        if key not in t.dirs:
            D = self.shape_dirs[:S].to(t.weights.dtype)
            dO = (self.joint_dirs[:S] if D.dtype == torch.float32 else self._regress(D)).permute(1, 2, 0)
            t.dirs[key] = (dO.index_select(0, self.rotating).contiguous(), dO.contiguous())
        return t.dirs[key]

    def _dirs_flat(self, t: _Tables, S: int) -> torch.Tensor:
        """Shape directions (3P, S) of the first S components, rows (vertex, coordinate) (cached)."""
        if S not in t.dirs:
            t.dirs[S] = self.shape_dirs[:S].to(t.weights.dtype).permute(1, 2, 0).reshape(-1, S).contiguous()
        return t.dirs[S]

    def _shape_terms(self, p: _Posing, t: _Tables, idx: torch.Tensor | None, S: int, dtype):
        """d/d shape of vertices (B, V, 3, S) and joints (B, J, 3, S).

        Rest vertices move by D_s, rest joints by dO_s (regressed). The skinning translation of
        rotating joint a is t_a = sum_{r <= a} (R_parent(r) - R_r) o_r (+ the root translation),
        linear in the rest joints; a joint sits at R_src o_j + t_src and a vertex at
        sum_a w_a (R_a x + t_a).
        """
        dO_rot, dO = self._joint_dirs(t, S)  # (R, 3, S), (J, 3, S)
        B = p.transforms.shape[0]
        Rr = p.transforms[..., :3]
        Q = p.G.index_select(1, t.parent)[..., :3, :3] - Rr  # (B, R, 3, 3); the root's parent is I
        dt = t.subtree @ (Q @ dO_rot).reshape(B, -1, 3 * S)
        dg = p.kinematics.rotations @ dO + dt.index_select(1, self.rotation_source).view(B, -1, 3, S)
        if idx is None:  # bag sums: [Rbar_v, dtbar_v] = sum_a w_a [R_a, dt_a] in one (a bag costs per entry,
            # hardly per column), then Rbar_v D_v, one bag of 3 entries per row (v, i) of the (3P, S) directions
            blend = bags.bag_sum(t.skin.blend, torch.cat([Rr.reshape(B, -1, 9), dt], -1))  # (B, P, 9 + 3S)
            jv = bags.bag_sum(t.skin.shape_block, self._dirs_flat(t, S), blend[..., :9].reshape(B, -1))  # (B, 3P, S)
            return jv.view(B, -1, 3, S).add_(blend[..., 9:].view(B, -1, 3, S)), dg
        # vertices, in coordinate-major layout (long rows): jv[i, s, v] = sum_c Rbar[v, i, c] D[c, s, v] + dt
        wT = t.weights.index_select(0, idx).T.contiguous()  # (R, V)
        DT = self.shape_dirs[:S].to(dtype).index_select(1, idx).permute(2, 0, 1)  # (3, S, V)
        Rbar = (Rr.reshape(B, -1, 9).transpose(1, 2) @ wT).view(B, 3, 3, 1, -1)  # (B, 3, 3, 1, V)
        jv = (dt.transpose(1, 2) @ wT).view(B, 3, S, -1)
        for c in range(3):
            jv = torch.addcmul(jv, Rbar[:, :, c], DT[c])
        jv = jv.permute(0, 3, 1, 2).contiguous()  # (B, V, 3, S)
        return jv, dg


_SMALL_BATCH = 64  # up to this many poses, the few-op forward kinematics of _pose_small
_FEATURE_MAX = 1 << 14  # up to this many posed vertices B V of B bodies without Jacobian, skin by features
# (one body's features serve any number of poses in one (3B, 4R) @ (4R, V) product: 3.7x faster than
# blending at 256 poses x 1,510 vertices, one thread)


def _broadcast(a: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Broadcast the leading batch dim of ``a`` and ``pose`` (B=1 expands); check the pose width."""
    if pose.shape[-1] != sk.NUM_DOF:
        raise ValueError(f"pose must be (B, {sk.NUM_DOF}), got {tuple(pose.shape)}")
    B = max(a.shape[0], pose.shape[0])
    return a.expand(B, *a.shape[1:]), pose.expand(B, pose.shape[-1])

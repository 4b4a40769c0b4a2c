"""``BodyModel``: PCA shape space, 51-joint skeleton, linear blend skinning, analytic Jacobians.

Shapes: B batch, P = 6449 vertices, F faces, J = 51 joints, S shape components
(in units of standard deviations), 31 pose DoF (see :mod:`torchtrack.body.skeleton`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from . import kinematics as kin
from . import skeleton as sk
from .model_data import BodyModelData, load_body_model_data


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
        self.register_buffer("vertex_faces", kin.vertex_face_table(self.faces, P), persistent=False)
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
    def _kinematics(self, rest_joints: torch.Tensor, pose: torch.Tensor) -> tuple[kin.Kinematics, torch.Tensor]:
        angles = pose @ self.coupling.T.to(pose.dtype)
        E = kin.axis_rotations(self.unit_slot_axes(pose.dtype), angles)
        local = kin.local_rotations(E, self.rotating_slots)
        return kin.forward_kinematics(local, rest_joints, pose[:, :3], self.skeleton_index), E

    def pose_joints(self, rest_joints: torch.Tensor, pose: torch.Tensor) -> kin.Kinematics:
        """Forward kinematics of explicit rest joints (B, J, 3) with pose (B, 31): global joint
        rotations (B, J, 3, 3) and positions (B, J, 3)."""
        rest_joints, pose = _broadcast(rest_joints, pose)
        return self._kinematics(rest_joints, pose)[0]

    def _transforms(self, k: kin.Kinematics, joints0: torch.Tensor) -> torch.Tensor:
        """Skinning transforms (B, R, 3, 4) of the rotating joints (a fixed joint's transform equals
        its rotating source's, so skinning needs those only)."""
        rot = self.rotating
        return kin.skinning_transforms(kin.Kinematics(k.rotations[:, rot], k.positions[:, rot]), joints0[:, rot])

    def pose_transforms(self, rest_joints: torch.Tensor, pose: torch.Tensor) -> tuple[kin.Kinematics, torch.Tensor]:
        """Joint kinematics (rotations (B, J, 3, 3), positions (B, J, 3)) of rest joints (B|1, J, 3)
        posed by pose (B, 31), and the rotating joints' skinning transforms (B, R, 3, 4) for :meth:`skin`."""
        rest_joints, pose = _broadcast(rest_joints, pose)
        k = self._kinematics(rest_joints, pose)[0]
        return k, self._transforms(k, rest_joints)

    def skin(self, rest_vertices: torch.Tensor, transforms: torch.Tensor,
             vertex_ids: torch.Tensor | None = None) -> torch.Tensor:
        """Linear blend skinning (the one of the package): rest positions (B, V, 3) of vertices
        ``vertex_ids`` (V,) (None: all P) moved by rotating-joint transforms (B, R, 3, 4)
        (:attr:`PosedVertices.transforms`) -> (B, V, 3)."""
        w = self._rotating_weights_only(transforms.dtype)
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
        B = pose.shape[0]
        rest_v = rest_vertices.expand(B, -1, -1)
        k, E = self._kinematics(rest_joints, pose)
        T = self._transforms(k, rest_joints)
        w = self._rotating_weights_only(pose.dtype)
        A = kin.blend_transforms(T, w if vertex_ids is None else w[vertex_ids])  # (B, V, 3, 4)
        v = kin.matvec3(A[..., :3], rest_v) + A[..., 3]
        n = None
        if rest_normals is not None:
            n = kin.matvec3(A[..., :3], rest_normals.expand(B, -1, -1))
            n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        jac = self._pose_terms(rest_v, rest_joints, k, E, vertex_ids)[0] if jacobian else None
        return PosedVertices(v, n, k, T, jac)

    def _skin(self, rest_vertices: torch.Tensor, joints0: torch.Tensor, k: kin.Kinematics,
              normals: bool) -> BodyOutput:
        """Skin rest vertices (B, P, 3) with the kinematics of rest joints (B, J, 3)."""
        v = self.skin(rest_vertices, self._transforms(k, joints0))
        n = kin.vertex_normals(v, self.faces, self.vertex_faces) if normals else torch.zeros_like(v)
        return BodyOutput(v, n, k.positions, k.rotations)

    def pose_rest(self, rest_vertices: torch.Tensor, pose: torch.Tensor, normals: bool = True) -> BodyOutput:
        """Pose explicit rest meshes (B, P, 3) with pose (B, 31)."""
        rest_vertices, pose = _broadcast(rest_vertices, pose)
        joints0 = self.rest_joints(rest_vertices)
        return self._skin(rest_vertices, joints0, self._kinematics(joints0, pose)[0], normals)

    def forward(self, shape: torch.Tensor, pose: torch.Tensor, normals: bool = True) -> BodyOutput:
        return self.pose_rest(self.rest_vertices(shape), pose, normals)

    def joints(self, shape: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """Joints-only forward kinematics: posed joints (B, J, 3), no skinning."""
        shape, pose = _broadcast(shape, pose)
        return self._kinematics(self.shape_rest_joints(shape), pose)[0].positions

    def joint_kinematics(self, shape: torch.Tensor, pose: torch.Tensor) -> kin.Kinematics:
        """Global joint rotations (B, J, 3, 3) and positions (B, J, 3)."""
        shape, pose = _broadcast(shape, pose)
        return self._kinematics(self.shape_rest_joints(shape), pose)[0]

    # ----------------------------------------------------------------- Jacobians
    def jacobian(self, shape: torch.Tensor, pose: torch.Tensor, vertex_indices: torch.Tensor | None = None) -> BodyJacobian:
        """Analytic derivatives w.r.t. shape (B, S') and pose (B, 31) for vertices ``vertex_indices`` (V,)."""
        return self.forward_with_jacobian(shape, pose, vertex_indices, posed=False)[1]

    def forward_with_jacobian(self, shape: torch.Tensor, pose: torch.Tensor,
                              vertex_indices: torch.Tensor | None = None, normals: bool = True,
                              posed: bool = True) -> tuple[BodyOutput | None, BodyJacobian]:
        """``forward`` and ``jacobian`` in one pass that shares the kinematics (what a fitter needs)."""
        shape, pose = _broadcast(shape, pose)
        rest = self.rest_vertices(shape)
        joints0 = self.rest_joints(rest)
        k, E = self._kinematics(joints0, pose)
        idx = vertex_indices  # None: all vertices
        jv_pose, jj_pose = self._pose_terms(rest if idx is None else rest[:, idx], joints0, k, E, idx)
        jv_shape, jj_shape = self._shape_terms(k, idx, shape.shape[-1], pose.dtype)
        out = self._skin(rest, joints0, k, normals) if posed else None
        return out, BodyJacobian(jv_shape, jv_pose, jj_shape, jj_pose)

    def pose_jacobian_rest(self, rest_vertices: torch.Tensor, pose: torch.Tensor,
                           vertex_indices: torch.Tensor | None = None) -> BodyJacobian:
        """Pose-only derivatives for explicit rest meshes (B, P, 3) (shape terms are None)."""
        rest_vertices, pose = _broadcast(rest_vertices, pose)
        joints0 = self.rest_joints(rest_vertices)
        k, E = self._kinematics(joints0, pose)
        idx = vertex_indices  # None: all vertices
        jv, jj = self._pose_terms(rest_vertices if idx is None else rest_vertices[:, idx], joints0, k, E, idx)
        return BodyJacobian(None, jv, None, jj)

    def _slot_axes_world(self, k: kin.Kinematics, E: torch.Tensor) -> torch.Tensor:
        """World axis (B, n, 3) of every rotation slot: R_parent @ (earlier slots of the joint) @ a_s."""
        B = E.shape[0]
        eye = torch.eye(3, dtype=E.dtype, device=E.device)
        Rp = k.rotations[:, self.parents].clone()
        Rp[:, 0] = eye  # the root's "parent" is the world
        padded = torch.cat([E, eye.expand(B, 1, 3, 3)], 1)
        slots = torch.where(self.joint_slots < 0, E.shape[1], self.joint_slots)
        prefix = [Rp]
        for pos in range(2):
            prefix.append(kin.matmul3(prefix[-1], padded[:, slots[:, pos]]))
        pre = torch.stack(prefix, 2)[:, self.slot_joint, self.slot_pos]  # (B, n, 3, 3)
        return kin.matvec3(pre, self.unit_slot_axes(E.dtype))

    def _rotating_weights(self, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Skin weights per rotating joint (P, R) and their subtree sums (P, R), summed in dtype."""
        if dtype == torch.float32:
            return self.rotating_weights, self.subtree_weight_sum
        w = self._rotating_weights_only(dtype)
        return w, w @ self.rotating_subtree.to(dtype)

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

    def _pose_terms(self, rest_v, joints0, k, E, idx):
        """d/d pose of vertices (B, V, 3, 31) and joints (B, J, 3, 31).

        A slot s rotating joint r about world axis w_s moves a point x skinned to r's
        subtree by w_s x (x - g_r). Summed over influences and slots and pushed through
        the coupling C: dv/dq_d = sum_r M_rd (m_r - W_r g_r), with M_rd = sum_{s of r} C_sd [w_s]x,
        m_r the weighted sum of the vertex moved by each rotating joint of r's subtree,
        W_r the sum of those weights.
        """
        dt = E.dtype
        B, V = rest_v.shape[:2]
        R = self.rotating.shape[0]
        omega = self._slot_axes_world(k, E)  # (B, n, 3)
        # M[b, c, r, i, d] = sum over the slots s of r: C_sd [w_s]x[i, c]
        M = torch.einsum("rs,sd,bsic->bcrid", self.slot_of_rotating.to(dt), self.coupling.to(dt), kin.skew(omega))
        R_rot, pivot = k.rotations[:, self.rotating], k.positions[:, self.rotating]  # (B, R, 3, 3), (B, R, 3)
        t_rot = pivot - kin.matvec3(R_rot, joints0[:, self.rotating])
        # With x the rest vertex, m_r = sum_a anc[a, r] w_a (R_a x + t_a), so the whole term is one
        # product of per-vertex features [w_a x_k, w_a, W_r] (V, 5R) with a pose-only matrix (5R, 3*31).
        Msub = torch.einsum("ar,bcrid->bcaid", self.rotating_subtree.to(dt), M)
        N = torch.einsum("back,bcaid->bakid", R_rot, Msub)  # (B, R, 3, 3, 31)
        u = torch.einsum("bac,bcaid->baid", t_rot, Msub)  # (B, R, 3, 31)
        Mg = torch.einsum("brc,bcrid->brid", pivot, M)  # (B, R, 3, 31)
        G = torch.cat([N.reshape(B, 3 * R, -1), u.reshape(B, R, -1), -Mg.reshape(B, R, -1)], 1)
        full = idx is None  # vertex ids (V,), or None for all vertices
        w, wsub = self._rotating_weights(dt)
        w, wsub = (w, wsub) if full else (w[idx], wsub[idx])  # (V, R) each
        feats = torch.cat([(w[:, :, None] * rest_v[:, :, None]).reshape(B, V, 3 * R),
                           w.expand(B, V, R), wsub.expand(B, V, R)], -1)  # (B, V, 5R)
        jv = (feats @ G).reshape(B, V, 3, sk.NUM_DOF)
        eye = torch.eye(3, dtype=dt, device=E.device)
        jv[..., :3] = w.sum(-1)[None, :, None, None] * eye  # sum of weights: 1 up to the data's rounding
        rj = (k.positions[:, :, None] - pivot[:, None]) * self.strict_ancestor_rot[None, ..., None]
        jj = torch.einsum("bjrc,bcrid->bjid", rj, M)
        jj[..., :3] = eye
        return jv, jj

    def _shape_terms(self, k: kin.Kinematics, idx: torch.Tensor | None, S: int, dtype):
        """d/d shape of vertices (B, V, 3, S) and joints (B, J, 3, S).

        Rest vertices move by D_s, rest joints by dO_s (regressed); the joint positions'
        derivative dg follows the same placement recursion as the positions, and a
        vertex moves by sum_a w_a (R_a D_s + dt_a) over the rotating joints a, with
        t_a = g_a - R_a o_a the translation of a's skinning transform.
        """
        D = self.shape_dirs[:S].to(dtype)  # (S, P, 3)
        dO = self.joint_dirs[:S] if dtype == torch.float32 else self._regress(D)  # (S, J, 3)
        B, J = k.rotations.shape[:2]
        R_rot = k.rotations[:, self.rotating]  # global rotations of the rotating joints
        R_rep = R_rot.repeat_interleave(S, 0) if B > 1 else R_rot.expand(S, -1, -1, -1)
        dO_b = dO.repeat(B, 1, 1)  # (B*S, J, 3), batch-major
        dg = kin.place_joints(R_rep, dO_b, dO_b[:, int(self.rotating[0])], self.skeleton_index)
        dg = dg.reshape(B, S, J, 3).permute(0, 2, 3, 1)  # (B, J, 3, S)
        dO_rot = dO[:, self.rotating].permute(1, 2, 0)  # (R, 3, S)
        dt_rot = dg[:, self.rotating] - R_rot @ dO_rot  # (B, R, 3, S)
        full = idx is None  # vertex ids (V,), or None for all vertices
        w = self._rotating_weights_only(dtype)
        w = w if full else w[idx]  # (V, R)
        Rbar = (w @ R_rot.reshape(B, -1, 9)).reshape(B, -1, 3, 3)  # (B, V, 3, 3)
        Dv = (D if full else D[:, idx]).permute(1, 2, 0)  # (V, 3, S)
        jv = (w @ dt_rot.reshape(B, -1, 3 * S)).reshape(B, -1, 3, S)
        for c in range(3):
            jv = jv + Rbar[..., c, None] * Dv[None, :, None, c]
        return jv, dg


def _broadcast(a: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Broadcast the leading batch dim of ``a`` and ``pose`` (B=1 expands); check the pose width."""
    if pose.shape[-1] != sk.NUM_DOF:
        raise ValueError(f"pose must be (B, {sk.NUM_DOF}), got {tuple(pose.shape)}")
    B = max(a.shape[0], pose.shape[0])
    return a.expand(B, *a.shape[1:]), pose.expand(B, pose.shape[-1])

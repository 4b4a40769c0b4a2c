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
        # subtree weight of each influence: w_pk if slot s's joint is an ancestor-or-self of j_pk
        in_subtree = anc[self.skin_joints][:, :, slot_joint]  # (P, K, n)
        self.register_buffer("subtree_weights", self.skin_weights[..., None] * in_subtree)
        rotating = sorted(set(table.joint))
        index = kin.skeleton_index(sk.JOINT_PARENTS, rotating)
        self.register_buffer("rotating", index.rotating)
        self.register_buffer("rotation_source", index.rotation_source)
        self.register_buffer("position_source", index.position_source)
        for d, (idx, par) in enumerate(index.levels):
            self.register_buffer(f"_level{d}_idx", idx, persistent=False)
            self.register_buffer(f"_level{d}_par", par, persistent=False)
        self._num_levels = d + 1
        self.register_buffer("rotating_slots", joint_slots[index.rotating])
        # full-tree levels for the shape-derivative recursion
        depth = []
        for p in sk.JOINT_PARENTS:
            depth.append(0 if p < 0 else depth[p] + 1)
        self._tree_levels = [(torch.tensor([j for j in range(J) if depth[j] == d]),
                              torch.tensor([max(sk.JOINT_PARENTS[j], 0) for j in range(J) if depth[j] == d]))
                             for d in range(max(depth) + 1)]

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
        return kin.SkeletonIndex(self.rotating, levels, self.rotation_source, self.position_source)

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
        E = kin.axis_rotations(self._unit_axes(pose.dtype), angles)
        local = kin.local_rotations(E, self.rotating_slots)
        return kin.forward_kinematics(local, rest_joints, pose[:, :3], self.skeleton_index), E

    def pose_rest(self, rest_vertices: torch.Tensor, pose: torch.Tensor, normals: bool = True) -> BodyOutput:
        """Pose explicit rest meshes (B, P, 3) with pose (B, 31)."""
        rest_vertices, pose = _broadcast(rest_vertices, pose)
        joints0 = self.rest_joints(rest_vertices)
        k, _ = self._kinematics(joints0, pose)
        T = kin.skinning_transforms(k, joints0)
        v = kin.blend_skin(rest_vertices, T, self._dense_weights(pose.dtype))
        n = kin.vertex_normals(v, self.faces) if normals else torch.zeros_like(v)
        return BodyOutput(v, n, k.positions, k.rotations)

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
        shape, pose = _broadcast(shape, pose)
        rest = self.rest_vertices(shape)
        joints0 = self.rest_joints(rest)
        k, E = self._kinematics(joints0, pose)
        idx = torch.arange(self.num_vertices, device=pose.device) if vertex_indices is None else vertex_indices
        jv_pose, jj_pose = self._pose_terms(rest[:, idx], joints0, k, E, idx)
        jv_shape, jj_shape = self._shape_terms(k, idx, shape.shape[-1], pose.dtype)
        return BodyJacobian(jv_shape, jv_pose, jj_shape, jj_pose)

    def pose_jacobian_rest(self, rest_vertices: torch.Tensor, pose: torch.Tensor,
                           vertex_indices: torch.Tensor | None = None) -> BodyJacobian:
        """Pose-only derivatives for explicit rest meshes (B, P, 3) (shape terms are None)."""
        rest_vertices, pose = _broadcast(rest_vertices, pose)
        joints0 = self.rest_joints(rest_vertices)
        k, E = self._kinematics(joints0, pose)
        idx = torch.arange(self.num_vertices, device=pose.device) if vertex_indices is None else vertex_indices
        jv, jj = self._pose_terms(rest_vertices[:, idx], joints0, k, E, idx)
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
        return kin.matvec3(pre, self._unit_axes(E.dtype))

    def _dense_weights(self, dtype) -> torch.Tensor:
        """Skin weights as a dense (P, J) matrix; rebuilt in dtype so that duplicate
        influences add up exactly as in the sparse Jacobian path."""
        if dtype == torch.float32:
            return self.dense_weights
        P = self.num_vertices
        rows = torch.arange(P, device=self.skin_joints.device)[:, None].expand_as(self.skin_joints)
        return torch.zeros(P, self.dense_weights.shape[1], dtype=dtype, device=self.skin_joints.device).index_put_(
            (rows, self.skin_joints), self.skin_weights.to(dtype), accumulate=True)

    def _unit_axes(self, dtype) -> torch.Tensor:
        """Slot axes (n, 3), re-normalised in the working dtype (Rodrigues needs exact unit axes)."""
        a = self.slot_axes.to(dtype)
        return a / a.norm(dim=-1, keepdim=True)

    def _pose_terms(self, rest_v, joints0, k, E, idx):
        omega = self._slot_axes_world(k, E)  # (B, n, 3)
        T = kin.skinning_transforms(k, joints0)  # (B, J, 3, 4)
        Tv = T[:, self.skin_joints[idx]]  # (B, V, K, 3, 4)
        v_inf = kin.matvec3(Tv[..., :3], rest_v[:, :, None]) + Tv[..., 3]  # (B, V, K, 3)
        sub = self.subtree_weights[idx].to(E.dtype)  # (V, K, n)
        m = torch.einsum("vkn,bvkc->bvnc", sub, v_inf)
        pivot = k.positions[:, self.slot_joint]  # (B, n, 3)
        r = m - sub.sum(1)[None, ..., None] * pivot[:, None]
        d_theta = kin.cross3(omega[:, None], r)  # (B, V, n, 3)
        jv = torch.einsum("bvnc,nd->bvcd", d_theta, self.coupling.to(E.dtype))
        rj = (k.positions[:, :, None] - pivot[:, None]) * self.strict_ancestor[None, ..., None]
        jj = torch.einsum("bjnc,nd->bjcd", kin.cross3(omega[:, None], rj),
                          self.coupling.to(E.dtype))
        eye = torch.eye(3, dtype=E.dtype, device=E.device)
        wsum = self.skin_weights[idx].to(E.dtype).sum(-1)  # 1 up to the data's rounding
        jv = torch.cat([wsum[None, :, None, None] * eye.expand(*jv.shape[:2], 3, 3), jv[..., 3:]], -1)
        jj = torch.cat([eye.expand(*jj.shape[:2], 3, 3), jj[..., 3:]], -1)
        return jv, jj

    def _shape_terms(self, k: kin.Kinematics, idx: torch.Tensor, S: int, dtype):
        D = self.shape_dirs[:S].to(dtype).permute(1, 2, 0)  # (P, 3, S)
        dO = self._regress(self.shape_dirs[:S].to(dtype)).permute(1, 2, 0)  # (J, 3, S)
        B = k.rotations.shape[0]
        dev = dO.device
        root, _ = self._tree_levels[0]
        dg = dO.new_zeros(B, *dO.shape).index_copy(1, root.to(dev), dO[root].expand(B, -1, -1, -1))
        for lidx, par in self._tree_levels[1:]:
            lidx, par = lidx.to(dev), par.to(dev)
            dg = dg.index_copy(1, lidx, dg[:, par] + k.rotations[:, par] @ (dO[lidx] - dO[par]))
        c = dg - k.rotations @ dO  # (B, J, 3, S)
        w = self.skin_weights[idx].to(dtype)  # (V, K)
        sj = self.skin_joints[idx]
        Rbar = torch.einsum("vk,bvkij->bvij", w, k.rotations[:, sj])
        jv = Rbar @ D[idx] + torch.einsum("vk,bvkcs->bvcs", w, c[:, sj])
        return jv, dg


def _broadcast(a: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Broadcast the leading batch dim of ``a`` and ``pose`` (B=1 expands); check the pose width."""
    if pose.shape[-1] != sk.NUM_DOF:
        raise ValueError(f"pose must be (B, {sk.NUM_DOF}), got {tuple(pose.shape)}")
    B = max(a.shape[0], pose.shape[0])
    return a.expand(B, *a.shape[1:]), pose.expand(B, pose.shape[-1])

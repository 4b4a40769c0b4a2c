"""Slow twin of the body model's pose path: the formulation before the small-batch fast path
(issue #19), kept verbatim as a reference: broadcast forward kinematics level by level, slot
axes from prefix products, dense pose Jacobian over all rotating joints, shape Jacobian through
:func:`kinematics.place_joints`. Only public buffers of the model are read."""

from __future__ import annotations

import torch

from torchtrack.body import kinematics as kin
from torchtrack.body import skeleton as sk


def regress(m, vertices):
    return (vertices[:, m.regressor_vertices] * m.regressor_weights[..., None]).sum(2)


def rotating_weights(m, dtype):
    src = m.rotation_source[m.skin_joints]
    rows = torch.arange(m.num_vertices)[:, None].expand_as(src)
    return torch.zeros(m.num_vertices, m.rotating.shape[0], dtype=dtype).index_put_(
        (rows, src), m.skin_weights.to(dtype), accumulate=True)


def kinematics(m, rest_joints, pose):
    angles = pose @ m.coupling.T.to(pose.dtype)
    E = kin.axis_rotations(m.unit_slot_axes(pose.dtype), angles)
    local = kin.local_rotations(E, m.rotating_slots)
    return kin.forward_kinematics(local, rest_joints, pose[:, :3], m.skeleton_index), E


def transforms(m, k, joints0):
    rot = m.rotating
    return kin.skinning_transforms(kin.Kinematics(k.rotations[:, rot], k.positions[:, rot]), joints0[:, rot])


def slot_axes_world(m, k, E):
    B = E.shape[0]
    eye = torch.eye(3, dtype=E.dtype)
    Rp = k.rotations[:, m.parents].clone()
    Rp[:, 0] = eye
    padded = torch.cat([E, eye.expand(B, 1, 3, 3)], 1)
    slots = torch.where(m.joint_slots < 0, E.shape[1], m.joint_slots)
    prefix = [Rp]
    for pos in range(2):
        prefix.append(kin.matmul3(prefix[-1], padded[:, slots[:, pos]]))
    pre = torch.stack(prefix, 2)[:, m.slot_joint, m.slot_pos]
    return kin.matvec3(pre, m.unit_slot_axes(E.dtype))


def pose_terms(m, rest_v, joints0, k, E, idx):
    dt = E.dtype
    B, V = rest_v.shape[:2]
    R = m.rotating.shape[0]
    omega = slot_axes_world(m, k, E)
    M = torch.einsum("rs,sd,bsic->bcrid", m.slot_of_rotating.to(dt), m.coupling.to(dt), kin.skew(omega))
    R_rot, pivot = k.rotations[:, m.rotating], k.positions[:, m.rotating]
    t_rot = pivot - kin.matvec3(R_rot, joints0[:, m.rotating])
    Msub = torch.einsum("ar,bcrid->bcaid", m.rotating_subtree.to(dt), M)
    N = torch.einsum("back,bcaid->bakid", R_rot, Msub)
    u = torch.einsum("bac,bcaid->baid", t_rot, Msub)
    Mg = torch.einsum("brc,bcrid->brid", pivot, M)
    G = torch.cat([N.reshape(B, 3 * R, -1), u.reshape(B, R, -1), -Mg.reshape(B, R, -1)], 1)
    w = rotating_weights(m, dt)
    wsub = w @ m.rotating_subtree.to(dt)
    w, wsub = (w, wsub) if idx is None else (w[idx], wsub[idx])
    feats = torch.cat([(w[:, :, None] * rest_v[:, :, None]).reshape(B, V, 3 * R),
                       w.expand(B, V, R), wsub.expand(B, V, R)], -1)
    jv = (feats @ G).reshape(B, V, 3, sk.NUM_DOF)
    eye = torch.eye(3, dtype=dt)
    jv[..., :3] = w.sum(-1)[None, :, None, None] * eye
    rj = (k.positions[:, :, None] - pivot[:, None]) * m.strict_ancestor_rot[None, ..., None]
    jj = torch.einsum("bjrc,bcrid->bjid", rj, M)
    jj[..., :3] = eye
    return jv, jj


def shape_terms(m, k, idx, S, dtype):
    D = m.shape_dirs[:S].to(dtype)
    dO = regress(m, D)
    B, J = k.rotations.shape[:2]
    R_rot = k.rotations[:, m.rotating]
    R_rep = R_rot.repeat_interleave(S, 0) if B > 1 else R_rot.expand(S, -1, -1, -1)
    dO_b = dO.repeat(B, 1, 1)
    dg = kin.place_joints(R_rep, dO_b, dO_b[:, int(m.rotating[0])], m.skeleton_index)
    dg = dg.reshape(B, S, J, 3).permute(0, 2, 3, 1)
    dO_rot = dO[:, m.rotating].permute(1, 2, 0)
    dt_rot = dg[:, m.rotating] - R_rot @ dO_rot
    w = rotating_weights(m, dtype)
    w = w if idx is None else w[idx]
    Rbar = (w @ R_rot.reshape(B, -1, 9)).reshape(B, -1, 3, 3)
    Dv = (D if idx is None else D[:, idx]).permute(1, 2, 0)
    jv = (w @ dt_rot.reshape(B, -1, 3 * S)).reshape(B, -1, 3, S)
    for c in range(3):
        jv = jv + Rbar[..., c, None] * Dv[None, :, None, c]
    return jv, dg


def pose_vertices(m, rest_vertices, pose, vertex_ids, rest_joints, rest_normals=None, jacobian=True):
    """(vertices (B, V, 3), normals or None, kinematics, transforms (B, R, 3, 4), jacobian or None)."""
    B = max(rest_vertices.shape[0], rest_joints.shape[0], pose.shape[0])
    pose, rest_joints, rest_v = pose.expand(B, -1), rest_joints.expand(B, -1, -1), rest_vertices.expand(B, -1, -1)
    k, E = kinematics(m, rest_joints, pose)
    T = transforms(m, k, rest_joints)
    w = rotating_weights(m, pose.dtype)
    A = kin.blend_transforms(T, w if vertex_ids is None else w[vertex_ids])
    v = kin.matvec3(A[..., :3], rest_v) + A[..., 3]
    n = None
    if rest_normals is not None:
        n = kin.matvec3(A[..., :3], rest_normals.expand(B, -1, -1))
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    jac = pose_terms(m, rest_v, rest_joints, k, E, vertex_ids)[0] if jacobian else None
    return v, n, k, T, jac


def forward_with_jacobian(m, shape, pose, idx=None):
    """(vertices (B, P, 3), joints, jv_shape, jv_pose, jj_shape, jj_pose)."""
    B = max(shape.shape[0], pose.shape[0])
    shape, pose = shape.expand(B, -1), pose.expand(B, -1)
    rest = m.template + torch.einsum("bs,spc->bpc", shape, m.shape_dirs[:shape.shape[-1]].to(shape.dtype))
    joints0 = regress(m, rest)
    k, E = kinematics(m, joints0, pose)
    jv_pose, jj_pose = pose_terms(m, rest if idx is None else rest[:, idx], joints0, k, E, idx)
    jv_shape, jj_shape = shape_terms(m, k, idx, shape.shape[-1], pose.dtype)
    v = kin.blend_skin(rest, transforms(m, k, joints0), rotating_weights(m, pose.dtype))
    return v, k.positions, jv_shape, jv_pose, jj_shape, jj_pose


# ----------------------------------------------------------------------------------------------
# Twins of the whole-mesh paths that bag sums (torchtrack.body.bags) replaced (issue #19): the
# pose Jacobian by runs of consecutive vertices, the shape Jacobian coordinate-major, verbatim.

def skin_segments(mask: torch.Tensor, overhead: float = 500.0) -> list[tuple[int, int, list[int]]]:
    """Cut the vertices (mask (P, R) bool: their rotating influences) into runs of consecutive
    vertices for the sparse mesh Jacobian: (start, end, joints: the union over the run). Runs of
    equal influence sets first (about a thousand), then neighbours are merged greedily while that
    lowers the estimated cost, ``overhead`` + vertices x joints per run (one product costs about
    as much as 500 vertex-joint blocks of 4 x 93): about 20 runs of 2.4 joints per vertex on
    average, against 17 for the dense product."""
    segs: list[list[int]] = []  # [start, end, joint bits]
    for v, row in enumerate(mask.tolist()):
        bits = sum(1 << r for r, x in enumerate(row) if x)
        if segs and segs[-1][2] == bits:
            segs[-1][1] = v + 1
        else:
            segs.append([v, v + 1, bits])
    cost = lambda a, b, bits: overhead + (b - a) * bits.bit_count()  # noqa: E731
    gain = lambda x, y: cost(*x) + cost(*y) - cost(x[0], y[1], x[2] | y[2])  # noqa: E731
    gains = [gain(segs[i], segs[i + 1]) for i in range(len(segs) - 1)]
    while gains:
        i = max(range(len(gains)), key=gains.__getitem__)
        if gains[i] <= 0:
            break
        right = segs.pop(i + 1)
        segs[i] = [segs[i][0], right[1], segs[i][2] | right[2]]
        gains.pop(i)
        if i < len(gains):
            gains[i] = gain(segs[i], segs[i + 1])
        if i > 0:
            gains[i - 1] = gain(segs[i - 1], segs[i])
    R = mask.shape[1]
    return [(a, b, [r for r in range(R) if bits >> r & 1]) for a, b, bits in segs]


def mesh_plan(segments: list[tuple[int, int, list[int]]], weights: torch.Tensor) -> tuple:
    """Index tables of the whole-mesh Jacobian of :class:`BodyModel` for weights (P, R): entry vertices (E,)
    and weights (E,) (run by run, vertex by vertex, joint by joint), the runs' joints (sum s,),
    and per run (entry offset, vertices n, joints s, joint offset)."""
    ev, ej, joints, spec = [], [], [], []
    for a, b, js in segments:
        spec.append((len(ev), b - a, len(js), len(joints)))
        ev += [v for v in range(a, b) for _ in js]
        ej += js * (b - a)
        joints += js
    ev_t, ej_t = torch.tensor(ev, device=weights.device), torch.tensor(ej, device=weights.device)
    return ev_t, weights[ev_t, ej_t], torch.tensor(joints, device=weights.device), spec


def mesh_pose_jacobian_runs(m, rest_v, H):
    """Pose Jacobian (B, P, 93) of the whole mesh, rest_v (B|1, P, 3), blocks H (B, R, 4, 93), by
    runs of consecutive vertices each multiplying only its joints' blocks."""
    w = rotating_weights(m, H.dtype)
    entry_vertex, entry_weight, joint_index, spec = mesh_plan(skin_segments(w != 0), w)
    B = H.shape[0]
    F = rest_v.index_select(1, entry_vertex)
    F = torch.cat([F, torch.ones_like(F[..., :1])], -1) * entry_weight[:, None]  # (B|1, E, 4)
    Hj = H.index_select(1, joint_index)
    out = [F[:, e:e + n * s].reshape(F.shape[0], n, 4 * s) @ Hj[:, j:j + s].reshape(B, 4 * s, -1)
           for e, n, s, j in spec]
    return torch.cat(out, 1)


def vertex_shape_jacobian_coordinate_major(m, R_rot, dt, S):
    """d vertices / d shape (B, P, 3, S) of the whole mesh from the rotating joints' rotations
    R_rot (B, R, 3, 3) and skinning-translation directions dt (B, R, 3 S), coordinate-major."""
    B = R_rot.shape[0]
    wT = rotating_weights(m, R_rot.dtype).T.contiguous()  # (R, P)
    DT = m.shape_dirs[:S].to(R_rot.dtype).permute(2, 0, 1).contiguous()  # (3, S, P)
    Rbar = (R_rot.reshape(B, -1, 9).transpose(1, 2) @ wT).view(B, 3, 3, 1, -1)  # (B, 3, 3, 1, P)
    jv = (dt.transpose(1, 2) @ wT).view(B, 3, S, -1)
    for c in range(3):
        jv = torch.addcmul(jv, Rbar[:, :, c], DT[c])
    return jv.permute(0, 3, 1, 2).contiguous()  # (B, P, 3, S)


# ----------------------------------------------------------------------------------------------
# Twins of the vertex-subset paths that bag sums and one-product Rodrigues replaced (issue #19,
# pose_vertices): the subset pose Jacobian by groups of vertices with equal influence sets, and
# the slot rotations elementwise, verbatim.

def padded_slot_rotations(angles, K, K2, eye):
    """Rodrigues rotations (B, n, 3, 3): I + sin(t) K + (1 - cos(t)) K^2."""
    s = torch.sin(angles)[..., None, None]
    cm = (1 - torch.cos(angles))[..., None, None]
    return s * K + cm * K2 + eye


def skin_groups(mask, overhead):
    """Group vertices (mask (V, R) bool) for the grouped subset Jacobian: (joints, vertex rows) per group."""
    sets = {}
    for v, row in enumerate(mask.tolist()):
        sets.setdefault(sum(1 << r for r, x in enumerate(row) if x), []).append(v)
    groups = [[bits, verts] for bits, verts in sets.items()]
    cost = lambda bits, n: overhead + n * bits.bit_count()  # noqa: E731
    while len(groups) > 1:
        gain, i, j = max((cost(a[0], len(a[1])) + cost(b[0], len(b[1])) - cost(a[0] | b[0], len(a[1]) + len(b[1])), i, j)
                         for i, a in enumerate(groups) for j, b in enumerate(groups) if i < j)
        if gain <= 0:
            break
        groups[i] = [groups[i][0] | groups[j][0], groups[i][1] + groups[j][1]]
        del groups[j]
    R = mask.shape[1]
    return [([r for r in range(R) if bits >> r & 1], verts) for bits, verts in groups]


def group_plan(groups, w):
    """Entry rows and weights, the groups' joints, per group (entry offset, n, s, joint offset), inverse order."""
    ev, ej, joints, spec, order = [], [], [], [], []
    for js, verts in groups:
        spec.append((len(ev), len(verts), len(js), len(joints)))
        ev += [v for v in verts for _ in js]
        ej += js * len(verts)
        joints += js
        order += verts
    ev_t, ej_t = torch.tensor(ev), torch.tensor(ej)
    inverse = torch.empty(len(order), dtype=torch.long)
    inverse[torch.tensor(order, dtype=torch.long)] = torch.arange(len(order))
    return ev_t, w[ev_t, ej_t], torch.tensor(joints), spec, inverse


def subset_pose_jacobian_grouped(m, rest_v, H, ids):
    """Pose Jacobian (B, V, 93) of vertices ids (V,) at rest positions rest_v (B|1, V, 3) from the
    blocks H (B, R, 4, 93): each group of vertices multiplies only its joints' blocks."""
    B = H.shape[0]
    w = rotating_weights(m, H.dtype)[ids]
    entry_vertex, entry_weight, joint_index, spec, inverse = group_plan(skin_groups(w != 0, 800.0 / min(B, 16)), w)
    F = rest_v.index_select(1, entry_vertex)
    F = torch.cat([F, torch.ones_like(F[..., :1])], -1) * entry_weight[:, None]  # (B|1, E, 4)
    Hj = H.index_select(1, joint_index)  # (B, sum s, 4, 93)
    if F.shape[0] == 1:
        Hj = Hj.permute(1, 2, 0, 3).reshape(-1, B * H.shape[-1])
        out = torch.cat([F[0, e:e + n * s].view(n, 4 * s) @ Hj[4 * j:4 * (j + s)] for e, n, s, j in spec])
        out = out.index_select(0, inverse)
        return out[None] if B == 1 else out.view(out.shape[0], B, -1).transpose(0, 1).contiguous()
    out = [F[:, e:e + n * s].reshape(B, n, 4 * s) @ Hj[:, j:j + s].reshape(B, 4 * s, -1) for e, n, s, j in spec]
    return torch.cat(out, 1).index_select(1, inverse)

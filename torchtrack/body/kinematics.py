"""Pure functional forward kinematics and linear blend skinning.

Glossary: B batch, P vertices, J joints (51), n rotation slots, K skin influences.
Joint rest frames are parallel to the world axes, so a joint's rest transform is
a translation to its rest position ``o_j``. Global transforms:

    R_j = R_parent(j) @ L_j,     g_j = g_parent(j) + R_parent(j) @ (o_j - o_parent(j))
    R_root = L_root,             g_root = o_root + t

and a vertex skinned to joint j moves to ``R_j (v - o_j) + g_j``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class Kinematics(NamedTuple):
    """Global joint rotations (B, J, 3, 3) and positions (B, J, 3)."""

    rotations: torch.Tensor
    positions: torch.Tensor


def matmul3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched product of small matrices (..., i, k) @ (..., k, j) by broadcasting.

    Much faster than ``torch.matmul`` for millions of 3x3 products on the CPU.
    """
    return sum(a[..., :, k, None] * b[..., None, k, :] for k in range(a.shape[-1]))


def matvec3(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched (..., i, k) @ (..., k) -> (..., i) by broadcasting."""
    return sum(a[..., :, k] * v[..., None, k] for k in range(a.shape[-1]))


def cross3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last dim (size 3) with broadcasting."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def skew(w: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): ``skew(w) @ x = w x x``."""
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*w.shape[:-1], 3, 3)


def axis_rotations(axes: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rodrigues rotations about unit ``axes`` (n, 3) by ``angles`` (B, n) -> (B, n, 3, 3).

    R = cos(t) I + sin(t) [a]x + (1 - cos(t)) a a^T, which needs exactly unit axes.
    """
    aaT = axes[:, :, None] * axes[:, None, :]
    s = torch.sin(angles)[..., None, None]
    c = torch.cos(angles)[..., None, None]
    eye = torch.eye(3, dtype=angles.dtype, device=angles.device)
    return c * eye + s * skew(axes) + (1 - c) * aaT


def local_rotations(slot_rotations: torch.Tensor, joint_slots: torch.Tensor) -> torch.Tensor:
    """Local rotations (B, R, 3, 3) of the rotating joints as ordered products of slot rotations.

    slot_rotations (B, n, 3, 3); joint_slots (R, 3) long, slot index per position, -1 = none.
    """
    B = slot_rotations.shape[0]
    eye = torch.eye(3, dtype=slot_rotations.dtype, device=slot_rotations.device)
    padded = torch.cat([slot_rotations, eye.expand(B, 1, 3, 3)], 1)  # index n = identity
    idx = torch.where(joint_slots < 0, slot_rotations.shape[1], joint_slots)
    R = padded.index_select(1, idx[:, 0])
    for k in range(1, idx.shape[1]):
        if bool((joint_slots[:, k] >= 0).any()):
            R = matmul3(R, padded.index_select(1, idx[:, k]))
    return R


class SkeletonIndex(NamedTuple):
    """Index tables for forward kinematics over the R rotating joints (those with DoF).

    A fixed joint's global rotation is that of its nearest rotating ancestor, so FK
    runs over the rotating joints only and places all J joints in one step:
    ``g_j = g_a + R_a (o_j - o_a)`` with a the nearest rotating strict ancestor of j.

    rotating (R,) joint ids, topologically ordered, rotating[0] = root;
    levels: per depth of the reduced tree, (positions in ``rotating``, parent positions);
    rotation_source (J,) position of the nearest rotating ancestor-or-self;
    position_source (J,) position of the nearest rotating strict ancestor (0 for the root);
    root: the root's joint id (``rotating[0]``, as a Python int).
    """

    rotating: torch.Tensor
    levels: list[tuple[torch.Tensor, torch.Tensor]]
    rotation_source: torch.Tensor
    position_source: torch.Tensor
    root: int = 0


def skeleton_index(parents: tuple[int, ...], rotating: list[int]) -> SkeletonIndex:
    """Build :class:`SkeletonIndex` for a tree (``parents``, -1 = root) and its rotating joints."""
    rotating = sorted(rotating)
    if parents[rotating[0]] != -1:
        raise ValueError("the root joint must be rotating")
    pos = {j: k for k, j in enumerate(rotating)}

    def nearest(j: int, strict: bool) -> int:
        a = parents[j] if strict else j
        while a >= 0 and a not in pos:
            a = parents[a]
        return pos[a] if a >= 0 else 0

    depth = {}
    for j in rotating:
        depth[j] = 0 if parents[j] < 0 else depth[rotating[nearest(j, True)]] + 1
    levels = []
    for d in range(max(depth.values()) + 1):
        members = [pos[j] for j in rotating if depth[j] == d]
        par = [nearest(rotating[k], True) for k in members]
        levels.append((torch.tensor(members), torch.tensor(par)))
    J = len(parents)
    return SkeletonIndex(torch.tensor(rotating), levels,
                         torch.tensor([nearest(j, False) for j in range(J)]),
                         torch.tensor([nearest(j, True) for j in range(J)]), rotating[0])


def place_joints(R_rot: torch.Tensor, rest: torch.Tensor, root_position: torch.Tensor,
                 index: SkeletonIndex) -> torch.Tensor:
    """Joint positions (B, J, 3) from rotating-joint rotations (B, R, 3, 3) and rest positions (B, J, 3).

    g_j = g_a + R_a (o_j - o_a), a = nearest rotating strict ancestor; g_root = root_position (B, 3).
    Linear in (rest, root_position), so it also propagates their derivatives.
    """
    o_rot = rest.index_select(1, index.rotating)
    g_rot = torch.zeros_like(o_rot)
    g_rot[:, index.levels[0][0]] = root_position[:, None]
    for members, par in index.levels[1:]:
        o_par = o_rot.index_select(1, par)
        g_rot.index_copy_(1, members, g_rot.index_select(1, par)
                          + matvec3(R_rot.index_select(1, par), o_rot.index_select(1, members) - o_par))
    src = index.position_source
    g = g_rot.index_select(1, src) + matvec3(R_rot.index_select(1, src), rest - o_rot.index_select(1, src))
    g[:, index.root] = g_rot[:, 0]
    return g


def forward_kinematics(local: torch.Tensor, rest_joints: torch.Tensor, translation: torch.Tensor,
                       index: SkeletonIndex) -> Kinematics:
    """Global transforms of all J joints (the one forward kinematics of the package).

    local (B, R, 3, 3) local rotations of the rotating joints; rest_joints (B, J, 3);
    translation (B, 3) of the root. Level by level over the rotating joints (every joint
    of a level takes its parent's final rotation and position), then every joint placed
    from its nearest rotating strict ancestor: g_j = g_a + R_a (o_j - o_a). In-place level
    updates with ``@`` are the fastest form at tracking batch sizes on the CPU.
    """
    Rg = torch.empty_like(local)
    Rg[:, 0] = local[:, 0]
    o = rest_joints[:, index.rotating]
    g = torch.empty_like(o)
    g[:, 0] = o[:, 0] + translation
    for members, parents in index.levels[1:]:
        Rp = Rg[:, parents]
        Rg[:, members] = Rp @ local[:, members]
        g[:, members] = g[:, parents] + (Rp @ (o[:, members] - o[:, parents])[..., None])[..., 0]
    src = index.position_source
    joints = g[:, src] + (Rg[:, src] @ (rest_joints - o[:, src])[..., None])[..., 0]
    joints[:, index.root] = g[:, 0]
    return Kinematics(Rg[:, index.rotation_source], joints)


def skinning_transforms(kin: Kinematics, rest_joints: torch.Tensor) -> torch.Tensor:
    """Per-joint skinning transforms (B, J, 3, 4): v -> R_j v + (g_j - R_j o_j)."""
    t = kin.positions - matvec3(kin.rotations, rest_joints)
    return torch.cat([kin.rotations, t[..., None]], -1)


def blend_transforms(transforms: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Per-vertex blended transforms (B, P, 3, 4) of joint transforms (B, J, 3, 4), weights (P, J)."""
    B, J = transforms.shape[:2]
    return (weights @ transforms.reshape(B, J, 12)).reshape(B, -1, 3, 4)


def blend_skin(rest_vertices: torch.Tensor, transforms: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning: rest vertices (B, P, 3), transforms (B, J, 3, 4), dense weights (P, J)."""
    M = blend_transforms(transforms, weights)
    return matvec3(M[..., :3], rest_vertices) + M[..., 3]


_GATHER_MAX_BATCH = 16


def vertex_face_table(faces: torch.Tensor, num_vertices: int, pad: int | None = None) -> torch.Tensor:
    """Incident faces per vertex (P, D) long (D = the largest valence), padded with ``pad``
    (default F, an index past the last face, which :func:`vertex_normals` relies on; -1 for
    tables read as "no face")."""
    F = faces.shape[0]
    vert = faces.reshape(-1)
    face = torch.arange(F, device=faces.device).repeat_interleave(3)
    order = torch.argsort(vert, stable=True)
    vert, face = vert[order], face[order]
    counts = torch.bincount(vert, minlength=num_vertices)
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(vert.shape[0], device=faces.device) - start[vert]
    width = max(int(counts.max()) if counts.numel() else 0, 1)
    table = torch.full((num_vertices, width), F if pad is None else pad, dtype=torch.long, device=faces.device)
    table[vert, slot] = face
    return table


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor, vertex_faces: torch.Tensor | None = None) -> torch.Tensor:
    """Area-weighted unit vertex normals (B, P, 3) of vertices (B, P, 3), faces (F, 3).

    ``vertex_faces`` (P, D) from :func:`vertex_face_table` turns the scatter into a gather, faster
    for small batches; its (B, D, P, 3) temporary is D times the output, so batches above
    ``_GATHER_MAX_BATCH`` keep the scatter. Gathering slot-major and summing over the outer
    dim is about twice as fast as a (P, D) gather summed over its middle dim.
    """
    if vertex_faces is None or vertices.shape[0] > _GATHER_MAX_BATCH:
        a, b, c = (vertices[:, faces[:, k]] for k in range(3))
        fn = torch.linalg.cross(b - a, c - a)
        n = torch.zeros_like(vertices)
        for k in range(3):
            n = n.index_add(1, faces[:, k], fn)
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    B, P, F = *vertices.shape[:2], faces.shape[0]
    a, b, c = vertices.index_select(1, faces.reshape(-1)).view(B, F, 3, 3).unbind(2)
    fn = torch.cat([cross3(b - a, c - a), vertices.new_zeros(B, 1, 3)], 1)  # face F: the table's padding
    n = fn.index_select(1, vertex_faces.T.reshape(-1)).view(B, -1, P, 3).sum(1)  # sum over the D slots
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def ancestor_matrix(parents: tuple[int, ...]) -> torch.Tensor:
    """anc (J, J) bool: anc[i, j] is True when j is i or an ancestor of i."""
    J = len(parents)
    anc = torch.zeros(J, J, dtype=torch.bool)
    for i in range(J):
        j = i
        while j >= 0:
            anc[i, j] = True
            j = parents[j]
    return anc


# ----------------------------------------------------------------------------------------------
# Small-batch forward kinematics. At tracking batch sizes every torch op costs about 3 us while
# the arithmetic is negligible, so these forms minimise the number of ops: every rotation slot is
# a node of the kinematic tree (so the world axis of every slot comes out of the same pass), all
# slot rotations in one Rodrigues call, 4x4 homogeneous transforms composed by pointer doubling
# (log2 of the depth rounds instead of a loop over tree levels). Large batches keep
# :func:`local_rotations` / :func:`forward_kinematics` (broadcast products are faster there).

def local_skin_transforms(L: torch.Tensor, o_rot: torch.Tensor, translation: torch.Tensor,
                          eye: torch.Tensor) -> torch.Tensor:
    """Homogeneous local skinning transforms (B, N + 1, 4, 4) of N nodes with a final identity (the
    parent of the root for :func:`compose_to_root`).

    Node r rotates about its rest pivot: x -> L_r (x - o_r) + o_r; the root (node 0) also
    translates by ``translation`` (B, 3). L (B, N, 3, 3); o_rot (B, N, 3) pivots; eye (4, 4).
    The global skinning transform of r is the product of these along its path to the root.
    """
    B, R = L.shape[:2]
    t = o_rot - (L * o_rot[..., None, :]).sum(-1)
    t[:, 0] += translation
    top = torch.cat([L, t[..., None]], -1)  # (B, R, 3, 4)
    T = torch.cat([top, eye[3:].expand(B, R, 1, 4)], 2)
    return torch.cat([T, eye.expand(B, 1, 4, 4)], 1)


def compose_to_root(T: torch.Tensor, jumps: list[torch.Tensor]) -> torch.Tensor:
    """Global transforms by pointer doubling: T (B, N + 1, 4, 4) local transforms (last: identity);
    jumps[i] (N + 1,) the 2^i-th ancestor of each node (N past the root), log2(depth) rounds. After the rounds,
    T_r = T_root @ ... @ T_parent @ T_r for every r (products associate differently from a
    sequential pass, so results agree to rounding)."""
    B, N = T.shape[:2]
    if B == 1:  # one body: two ops a round
        T = T.reshape(N, 4, 4)
        for a in jumps:
            T = torch.bmm(T.index_select(0, a), T)
        return T.view(1, N, 4, 4)
    T = T.reshape(B, N, 16)
    for a in jumps:  # bmm on flat (B N, 4, 4) views: fewer ops than a broadcasting matmul
        T = torch.bmm(T.index_select(1, a).view(-1, 4, 4), T.view(-1, 4, 4)).view(B, N, 16)
    return T.view(B, N, 4, 4)


def doubling_jumps(parent: list[int]) -> list[torch.Tensor]:
    """Ancestor tables for :func:`compose_to_root`: parent[r] (N,) with -1 at the root(s)."""
    R = len(parent)
    a = [p if p >= 0 else R for p in parent] + [R]
    jumps = []
    while any(x != R for x in a[:R]):  # some position still has a 2^i-th ancestor
        jumps.append(torch.tensor(a))
        a = [a[x] for x in a]
    return jumps


# ----------------------------------------------------------------------------------------------
# Skinning by per-vertex features.

def skin_features(wT: torch.Tensor, points: torch.Tensor, last: float | None) -> torch.Tensor:
    """Per-vertex features (B, 4R, V) [w_a x; w_a] (``last`` = 1) or (B, 3R, V) [w_a x] (None) of
    weights wT (R, V) (contiguous) and points (B, V, 3), rows ordered (a, k): stacked transforms
    (:func:`stack_columns`) @ features = blended transforms applied to the points. Vertex-minor,
    so that the broadcast product runs over long rows (a vertex-major (V, R, 4) one is 4x slower)."""
    pts = points.transpose(1, 2)
    pts = pts.contiguous() if last is None else torch.nn.functional.pad(pts, (0, 0, 0, 1), value=last)
    R, V = wT.shape
    return (wT.view(1, R, 1, V) * pts.unsqueeze(1)).view(pts.shape[0], -1, V)


def times_features(M: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    """M (B, 3, F) @ features (B|1, F, V) -> (B, 3, V); one body's features serve all B as one
    (3B, F) @ (F, V) product (a broadcast batched product would copy them B times)."""
    if feats.shape[0] == 1:
        return (M.reshape(-1, M.shape[-1]) @ feats[0]).view(M.shape[0], 3, -1)
    return torch.bmm(M, feats)


def features_times(feats: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """features (B|1, F, V) transposed @ H (B, F, C) -> (B, V, C) (plain 2D products for B = 1)."""
    if feats.shape[0] == H.shape[0] == 1:
        return (feats[0].T @ H[0])[None]
    return feats.transpose(1, 2) @ H


def stack_columns(S: torch.Tensor) -> torch.Tensor:
    """Transforms S (B, R, 3, c) side by side (B, 3, R c), columns ordered (a, k)."""
    return S.permute(0, 2, 1, 3).reshape(S.shape[0], 3, -1)

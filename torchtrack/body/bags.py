"""Sparse products of the body model as weighted bag sums (``embedding_bag``).

Glossary: B batch, P vertices, F faces, R rotating joints, N table rows, M bags (output rows).

Skinning, its Jacobians, the joint regressor and the vertex normals are sparse products with a
fixed sparsity pattern: output row m is sum over its entries e of ``weight_e * table[index_e]``
(about 1.5 rotating influences per vertex against 17 joints, 6 faces per vertex against 12,894).
``embedding_bag(mode="sum", per_sample_weights=...)`` is exactly that product, with a fused kernel
that writes each output row once: on one CPU thread it is about 3x faster than a CSR ``@`` (which
zero-fills and copies its output) and 6x faster than the runs of dense products it replaces. B
bodies are folded into one call: body b's entries index rows ``b N + index`` of the stacked tables
(B N, C) and fill bags ``b M ..``; a table shared by all bodies is indexed without the offset.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as nnf


class BagPlan(NamedTuple):
    """A fixed sparsity pattern: M bags over a table of N rows; entries sorted by bag.

    index (nnz,) long table rows; offsets (M,) long first entry of each bag; weight (nnz,) or None
    (unweighted sums, or weights given per call); folded: B -> (index, offsets) for B bodies
    (filled on first use)."""

    index: torch.Tensor
    offsets: torch.Tensor
    weight: torch.Tensor | None
    num_rows: int
    folded: dict


def bag_plan(bag: torch.Tensor, index: torch.Tensor, weight: torch.Tensor | None, num_bags: int,
             num_rows: int) -> BagPlan:
    """Plan of the entries (bag (nnz,), table row index (nnz,), weight (nnz,) or None); the entries
    are stably sorted by bag (so a bag's entries keep their given order)."""
    order = torch.argsort(bag, stable=True)
    counts = torch.bincount(bag, minlength=num_bags)
    offsets = torch.cumsum(counts, 0) - counts
    return BagPlan(index[order].contiguous(), offsets, None if weight is None else weight[order].contiguous(),
                   num_rows, {})


def regressor_bags(vertices: torch.Tensor, weights: torch.Tensor, num_vertices: int) -> BagPlan:
    """A joint regressor as bags: joint j = sum over k of weights[j, k] x vertex vertices[j, k] (J, K)."""
    J, K = vertices.shape
    bag = torch.arange(J, device=vertices.device).repeat_interleave(K)
    return bag_plan(bag, vertices.reshape(-1), weights.reshape(-1), J, num_vertices)


def _folded(plan: BagPlan, B: int, shared: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices and offsets of B bodies' bags in one call (cached for a few small B: B nnz each)."""
    key = (B, shared)
    hit = plan.folded.get(key)
    if hit is None:
        nnz, dev = plan.index.shape[0], plan.index.device
        body = torch.arange(B, device=dev)[:, None]
        index = plan.index if shared else (plan.index + body * plan.num_rows)
        hit = (index.expand(B, -1).reshape(-1), (plan.offsets + body * nnz).reshape(-1))
        if B <= _FOLD_CACHE_MAX_BATCH:
            if len(plan.folded) >= 4:
                plan.folded.pop(next(iter(plan.folded)))
            plan.folded[key] = hit
    return hit


_FOLD_CACHE_MAX_BATCH = 16


def bag_sum(plan: BagPlan, table: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Bag sums (B, M, C): row m of body b is sum over the entries e of bag m of
    ``weight[b, e] * table[b, index_e]``.

    table (B, N, C) per body, or (N, C) shared by all bodies; weight (B|1, nnz) per call, or None
    for the plan's own weights (None there too: plain sums). B comes from the table or weight.
    """
    shared = table.dim() == 2
    B = max(1 if shared else table.shape[0], 1 if weight is None else weight.shape[0])
    if weight is None:
        psw = plan.weight if plan.weight is None or B == 1 else plan.weight.repeat(B)
    else:
        psw = weight.expand(B, -1).reshape(-1)
    if psw is not None and psw.dtype != table.dtype:
        psw = psw.to(table.dtype)
    flat = table if shared else table.reshape(-1, table.shape[-1])
    if B == 1:
        index, offsets = plan.index, plan.offsets
    else:
        index, offsets = _folded(plan, B, shared)
    out = nnf.embedding_bag(index, flat, offsets, mode="sum", per_sample_weights=psw)
    return out.view(B, -1, table.shape[-1])


class NormalPlan(NamedTuple):
    """Index tables of :func:`mesh_normals`: corners (3F,) the faces' vertices corner-major; roll
    (6,) the coordinate order (1, 2, 0, 2, 0, 1) of the cross products; incidence: faces of each
    vertex as a bag plan over the face normals."""

    corners: torch.Tensor
    roll: torch.Tensor
    incidence: BagPlan


def normal_plan(faces: torch.Tensor, num_vertices: int) -> NormalPlan:
    """Plan of the area-weighted vertex normals of a triangle mesh, faces (F, 3)."""
    F = faces.shape[0]
    face = torch.arange(F, device=faces.device).repeat_interleave(3)
    inc = bag_plan(faces.reshape(-1), face, None, num_vertices, F)
    return NormalPlan(faces.T.reshape(-1).contiguous(), torch.tensor([1, 2, 0, 2, 0, 1], device=faces.device), inc)


def mesh_normals(vertices: torch.Tensor, plan: NormalPlan) -> torch.Tensor:
    """Area-weighted unit vertex normals (B, P, 3) of vertices (B, P, 3) (those of
    :func:`kinematics.vertex_normals`, to rounding).

    Face normals (b - a) x (c - a) coordinate-major (B, 3, F), where every op runs over long
    contiguous rows (vertex-major (F, 3) slices are several times slower on the CPU); transposed
    by copying into a transposed view (the fast direction of a strided copy); summed per vertex
    over its faces by one bag sum; normalised.
    """
    B, P = vertices.shape[:2]
    F = plan.corners.shape[0] // 3
    vT = vertices.new_empty(B, 3, P)
    vT.transpose(1, 2).copy_(vertices)
    # (index_select over the last dim of a 2D tensor: the fast gather; a 3D one's is ten times slower)
    x = vT.view(3 * B, P).index_select(1, plan.corners).view(B, 3, 3, F)  # (coordinate, corner, face)
    d = (x[:, :, 1:] - x[:, :, :1]).view(B, 3, 2 * F).index_select(1, plan.roll).view(B, 6, 2, F)  # edges, rolled
    fnT = torch.addcmul(d[:, :3, 0] * d[:, 3:, 1], d[:, 3:, 0], d[:, :3, 1], value=-1)  # (B, 3, F)
    fn = vertices.new_empty(B, F, 3)
    fn.transpose(1, 2).copy_(fnT)
    n = bag_sum(plan.incidence, fn)  # (B, P, 3)
    # |n|^2 by a product with ones: a reduction over a last dim of 3 is several times slower
    return n * ((n * n) @ n.new_ones(3, 1)).clamp_min(1e-24).rsqrt()


class SkinBags(NamedTuple):
    """Bag plans of skin weights w (P, R) over their E nonzero entries (vertex-major): vertex (E,)
    and weight (E,) of each entry; homogeneous: per vertex, rows 4 a + k of a (B, 4R, C) table
    (weights per call: the entries' w_a [x; 1]_k); blend: per vertex, rows a of a (B, R, C) table
    with weights w_a; shape_block: per row (v, i) of a (B, 3P, S) result, rows 3 v + c of the
    (3P, S) shape directions (weights per call: a blended rotation's entries [v, i, c])."""

    vertex: torch.Tensor
    weight: torch.Tensor
    homogeneous: BagPlan
    blend: BagPlan
    shape_block: BagPlan


def skin_bags(w: torch.Tensor) -> SkinBags:
    """:class:`SkinBags` of skin weights w (P, R) (their exact zeros are left out)."""
    P, R = w.shape
    vertex, joint = (w != 0).nonzero(as_tuple=True)  # vertex-major
    weight = w[vertex, joint]
    k = torch.arange(4, device=w.device)
    homogeneous = bag_plan(vertex.repeat_interleave(4), (joint[:, None] * 4 + k).reshape(-1), None, P, 4 * R)
    blend = bag_plan(vertex, joint, weight, P, R)
    c = torch.arange(3, device=w.device)
    rows = torch.arange(3 * P, device=w.device)  # (v, i)
    shape_block = bag_plan(rows.repeat_interleave(3), ((rows // 3)[:, None] * 3 + c).reshape(-1), None, 3 * P, 3 * P)
    return SkinBags(vertex, weight, homogeneous, blend, shape_block)


def entry_features(skin: SkinBags, rest_vertices: torch.Tensor) -> torch.Tensor:
    """Per-entry skinning features (B|1, 4E) w_a [x; 1] of rest vertices (B|1, P, 3): the weights of
    the ``homogeneous`` bags (entry e: vertex v, joint a), which skin (with the transforms) and give
    the pose Jacobian (with its blocks)."""
    x = nnf.pad(rest_vertices, (0, 1), value=1.0).index_select(1, skin.vertex)  # (B|1, E, 4)
    return (x * skin.weight[:, None]).reshape(rest_vertices.shape[0], -1)

"""Per-actor pose database (Baak et al. 2011, personalised as in Helten et al. 2013).

Build steps (:meth:`PoseDatabase.build`):

1. Pose candidates (:func:`candidate_poses`): take 1 of the synthetic motion library
   over all difficulty classes, optional BVH motions, their left/right mirror
   images, then poses from a sampler that fills gaps (perturbed motion poses and
   random poses inside the joint limits, biased towards a neutral stance).
2. Thinning (:func:`thin_poses`): greedy, in priority order (motion poses first), a
   candidate is kept only if no kept pose lies within ``min_distance`` (RMS over nine
   joints of the mean body: head, elbows, hands, knees, toes; positions relative to
   the pelvis' horizontal position, in the feature frame). Sampler rounds continue
   until ``size`` poses are kept. The pose set does not depend on the actor, so
   the personalised and the mean-body databases hold the same poses.
3. Grounding for the actor (pelvis height so that the lowest foot joint stands at
   its rest height above z = 0, plus the motion's jump ``lift``), then features of
   the actor's own rest mesh (:mod:`.features`), in chunks, on any device.
4. Depth descriptors (:mod:`.depth_descriptor`): a coarse normalised depth image of the
   camera-facing surface of every pose, stored as int8 codes, with a PCA projection and a
   second faiss index over the projected descriptors.
5. A faiss index over the features (:mod:`.index`).

Lookups: :meth:`PoseDatabase.query_points` (effector features only) and
:meth:`PoseDatabase.query_cloud` (candidates from both indices, re-ranked by effector
distance plus a weighted descriptor distance against the observed point cloud).

The file (``.posedb.npz``, pickle-free, checksummed) stores poses, features and
frame data; loading refuses a database made for another actor (name and rest-mesh
checksum), another body model or another feature version.

Shapes: N poses, D feature dimension, Q queries, k neighbours, V label variants.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..body import skeleton as sk
from ..errors import DataFileError, TorchtrackError
from ..io_utils import load_npz_checked, save_npz_checked
from . import depth_descriptor as dd
from . import features as ft
from .database_file import DB_NDIM, check_db_arrays, db_config, index_from_bytes
from .index import FeatureIndex
from .pose_sources import (FOOT_JOINTS, SOURCE_NAMES, THIN_JOINTS, PoseSet, bvh_poses,  # noqa: F401  (re-exported)
                           candidate_poses, ground_and_describe, ground_height, library_poses, mirror_poses,
                           mocap_pose_set, sample_poses, source_counts, thin_poses)

log = logging.getLogger(__name__)

DB_FORMAT_VERSION = 1
#: Weight of the descriptor distance in :meth:`PoseDatabase.query_cloud`'s combined score
#: (effector distance + weight x descriptor distance, both metres). Chosen on rendered,
#: noise-free take-1 motion frames of a 2,000-pose M1 database (80 frames, not the test's):
#: first hit = rendered pose in 65 / 84 / 87.5 / 87.5 % for weights 8 / 32 / 128 / 10^4 (the
#: misses at 128 are near-twin poses, 2-16 mm pelvis-aligned joint error); effector distances
#: then only break ties between poses that look alike.
RERANK_WEIGHT = 128.0
#: Dimension of the PCA projection of the descriptors indexed for candidate proposals.
DESCRIPTOR_PCA_DIMS = 32
#: Poses per LBS pass of :meth:`PoseDatabase.from_poses` on the CPU when descriptors are made
#: (1,505 vertices per pose): the (B, V, 3, 4) blended transforms of 256 poses stay in cache;
#: measured 2.5x faster per pose than 2,048 (one thread, 8,192 poses: 0.9 s against 2.3 s).
CPU_DESCRIPTOR_CHUNK = 256


class PoseLookup(NamedTuple):
    """indices (Q, k) int64 database rows; distances (Q, k) Euclidean feature distances
    (metres, ascending); poses (Q, k, 31); variant (Q, k) index of the label permutation
    that matched (0 when none were given)."""

    indices: torch.Tensor
    distances: torch.Tensor
    poses: torch.Tensor
    variant: torch.Tensor


def rest_checksum(rest_vertices: torch.Tensor) -> str:
    """SHA-256 of the float32 rest vertices (P, 3): identifies an actor's body."""
    a = np.ascontiguousarray(rest_vertices.detach().cpu().numpy(), dtype=np.float32)
    return hashlib.sha256(a.tobytes()).hexdigest()


# ---------------------------------------------------------------------------- database
@dataclass
class PoseDatabase:
    """Poses (N, 31) for one actor, their features (N, D) and the faiss index.

    origins (N, 3) and frame_yaw (N,) are each pose's feature frame in the world
    (see :mod:`.features`); vertex_ids (5,) the feature vertices; weights (5,).
    descriptors (N, C) int8 depth-descriptor codes (:func:`depth_descriptor.dequantise`
    gives metres), desc_vertex_ids (V,) the splatted vertices, desc_mean (C,) and
    desc_basis (C, d) the PCA projection behind desc_index (faiss over (N, d)).
    """

    poses: torch.Tensor
    features: torch.Tensor
    origins: torch.Tensor
    frame_yaw: torch.Tensor
    lift: torch.Tensor
    source: torch.Tensor
    vertex_ids: torch.Tensor
    weights: torch.Tensor
    rest_root: torch.Tensor
    actor_name: str
    actor_checksum: str
    model_checksum: str
    frame: str = "view"
    index_kind: str = "flat"
    config: dict = field(default_factory=dict)
    index: FeatureIndex | None = None
    descriptors: torch.Tensor | None = None
    desc_vertex_ids: torch.Tensor | None = None
    desc_mean: torch.Tensor | None = None
    desc_basis: torch.Tensor | None = None
    desc_index: FeatureIndex | None = None

    @property
    def size(self) -> int:
        return self.poses.shape[0]

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, model, actor, poses: PoseSet | torch.Tensor | None = None, size: int = 50_000, seed: int = 0,
              device: str | torch.device = "cpu", frame: str = "view", index: str = "hnsw",
              bvh: Sequence[str | os.PathLike] = (), min_distance: float = 0.01, library_seconds: float = 180.0,
              chunk: int = 8192, progress: bool = True, mocap: bool = True,
              exclude_subjects: Sequence[int] = ()) -> "PoseDatabase":
        """Build the database of ``actor`` (its rest_vertices (P, 3)).

        ``poses``: a ready pose set (PoseSet, or poses (N, 31) used as given, no
        thinning); default: :func:`candidate_poses` from the motion library (take 1,
        ``library_seconds`` per class), the shipped real-motion pose set (``mocap``; CMU
        subjects ``exclude_subjects`` left out, see :func:`mocap_pose_set`), ``bvh`` files
        and the sampler; ``db.config["sources"]`` counts the poses of each. ``index``: "hnsw"
        (default; measured 20x faster lookups than "flat" at recall 0.996-0.999 for k <= 32
        and 50,000 poses, for 1-8 s more build time) or "flat" (exact).
        """
        if frame not in ft.FRAMES:
            raise TorchtrackError(f"frame must be one of {ft.FRAMES}, got {frame!r}")
        t0 = time.perf_counter()
        if poses is None:
            lib = library_poses(1, library_seconds, seed, model)
            extras = [p for p in (mocap_pose_set(exclude_subjects) if mocap else None,
                                  bvh_poses(bvh, model) if bvh else None) if p is not None]
            extra = PoseSet(*(torch.cat(t) for t in zip(*extras))) if extras else None
            poses = candidate_poses(model, size, seed, frame, lib, extra, min_distance, progress=progress)
        elif isinstance(poses, torch.Tensor):
            n = poses.shape[0]
            poses = PoseSet(poses.float(), torch.zeros(n), torch.zeros(n, dtype=torch.int8))
        t1 = time.perf_counter()
        db = cls.from_poses(model, actor, poses, device=device, frame=frame, index=index, chunk=chunk,
                            progress=progress)
        db.config.update(size=int(size), seed=int(seed), min_distance=float(min_distance),
                         library_seconds=float(library_seconds), bvh=[str(p) for p in bvh], mocap=bool(mocap),
                         exclude_subjects=[int(x) for x in exclude_subjects],
                         sources=source_counts(db.source),
                         pose_set_s=round(t1 - t0, 3), features_s=round(time.perf_counter() - t1, 3))
        return db

    @classmethod
    def from_poses(cls, model, actor, poses: PoseSet, device="cpu", frame: str = "view", index: str = "hnsw",
                   chunk: int = 8192, weights: torch.Tensor | None = None, vertex_ids: torch.Tensor | None = None,
                   progress: bool = True, descriptors: bool = True) -> "PoseDatabase":
        """Ground the pose set for the actor and compute its features (chunked, on ``device``).

        ``weights`` (5,) scale the effectors' coordinates; ``vertex_ids`` (5,) override the
        feature vertices (default :func:`features.feature_vertex_ids`). ``descriptors``:
        also compute the depth descriptors and their index (needed by :meth:`query_cloud`)."""
        dev = torch.device(device)
        m = model if model.template.device == dev else copy.deepcopy(model).to(dev)
        rest = actor.rest_vertices.to(device=dev, dtype=torch.float32)
        ids = ft.feature_vertex_ids(m) if vertex_ids is None else vertex_ids.to(dev)
        w = torch.ones(5) if weights is None else weights.float().cpu()
        q_all = poses.poses.float()
        foot = [sk.JOINT_NAMES.index(n) for n in FOOT_JOINTS]
        foot_rest = m.rest_joints(rest[None])[0, foot, 2] - rest[:, 2].min()
        dids = dd.descriptor_vertex_ids(m) if descriptors else None
        # one LBS pass poses the feature vertices and the descriptor vertices together
        posed_ids = torch.cat([ids, dids.to(dev)]) if descriptors else ids
        step = min(chunk, CPU_DESCRIPTOR_CHUNK) if descriptors and dev.type == "cpu" else chunk
        out_q, out_f, out_o, out_y, out_d, desc_s, t_start = [], [], [], [], [], 0.0, time.perf_counter()
        for i in tqdm(range(0, q_all.shape[0], step), desc=f"features {actor.name}", disable=not progress,
                      leave=False, mininterval=0.5):
            q = q_all[i:i + step].to(dev).clone()
            q[:, 2] = 0.0
            pts, joints = ft.posed_effectors(m, rest[None], q, posed_ids)
            # Grounding: translation moves every joint and vertex alike, so one FK pass serves both.
            q[:, 2] = poses.lift[i:i + step].to(dev) - (joints[:, foot, 2] - foot_rest).min(1).values
            pts[..., 2] += q[:, 2:3]
            yaw = q[:, 3] if frame == "root" else torch.zeros_like(q[:, 3])
            fs = ft.features_from_points(pts[:, :ids.numel()], yaw, w.to(dev))
            out_q.append(q.cpu())
            out_f.append(fs.features.cpu())
            out_o.append(fs.origin.cpu())
            out_y.append(fs.yaw.cpu())
            if descriptors:
                t0 = time.perf_counter()
                out_d.append(dd.quantise(dd.points_descriptor(pts[:, ids.numel():], fs.origin, fs.yaw)).cpu())
                desc_s += time.perf_counter() - t0
        rest_root = m.rest_joints(rest[None])[0, 0].cpu()
        db = cls(torch.cat(out_q), torch.cat(out_f).contiguous(), torch.cat(out_o), torch.cat(out_y),
                 poses.lift.float(), poses.source, ids.cpu(), w, rest_root, actor.name,
                 rest_checksum(actor.rest_vertices), model.model_checksum, frame, index,
                 {"feature_version": ft.FEATURE_VERSION, "descriptor_version": dd.DESCRIPTOR_VERSION,
                  "descriptor_grid": dd.DEFAULT_GRID.to_json()})
        t0 = time.perf_counter()
        db.index = FeatureIndex.build(db.features, index)
        # seconds per step: posing_s FK + LBS + features, descriptors_s splatting the posed vertices
        db.config.update(posing_s=round(t0 - t_start - desc_s, 3), feature_index_s=round(time.perf_counter() - t0, 3))
        if descriptors:
            t0 = time.perf_counter()
            db.descriptors, db.desc_vertex_ids = torch.cat(out_d), dids.cpu()
            metres = dd.dequantise(db.descriptors)
            db.desc_mean, db.desc_basis = dd.fit_projection(metres, DESCRIPTOR_PCA_DIMS)
            db.desc_index = FeatureIndex.build(db.project_descriptors(metres), index)
            db.config.update(descriptors_s=round(desc_s, 3), descriptor_index_s=round(time.perf_counter() - t0, 3))
        return db

    def project_descriptors(self, descriptors: torch.Tensor) -> torch.Tensor:
        """PCA projections (Q, d) of descriptors (Q, C) metres."""
        return ((descriptors.float() - self.desc_mean) @ self.desc_basis).contiguous()

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the database file (npz, no pickle, checksummed, atomic)."""
        arrays = {
            "format_version": np.array(DB_FORMAT_VERSION), "feature_version": np.array(ft.FEATURE_VERSION),
            "poses": self.poses.numpy().astype(np.float32), "features": self.features.numpy().astype(np.float32),
            "origins": self.origins.numpy().astype(np.float32), "frame_yaw": self.frame_yaw.numpy().astype(np.float32),
            "lift": self.lift.numpy().astype(np.float32), "source": self.source.numpy().astype(np.int8),
            "vertex_ids": self.vertex_ids.numpy().astype(np.int64), "weights": self.weights.numpy().astype(np.float32),
            "rest_root": self.rest_root.numpy().astype(np.float32), "actor_name": np.array(self.actor_name),
            "actor_checksum": np.array(self.actor_checksum), "model_checksum": np.array(self.model_checksum),
            "frame": np.array(self.frame), "index_kind": np.array(self.index_kind),
            "config_json": np.array(json.dumps(self.config, sort_keys=True)),
        }
        if self.index is not None and self.index_kind != "flat":
            arrays["index_bytes"] = self.index.to_bytes()
        arrays["descriptor_version"] = np.array(dd.DESCRIPTOR_VERSION)
        if self.descriptors is not None:
            arrays.update(descriptors=self.descriptors.numpy().astype(np.int8),
                          desc_vertex_ids=self.desc_vertex_ids.numpy().astype(np.int64),
                          desc_mean=self.desc_mean.numpy().astype(np.float32),
                          desc_basis=self.desc_basis.numpy().astype(np.float32))
            if self.desc_index is not None and self.index_kind != "flat":
                arrays["desc_index_bytes"] = self.desc_index.to_bytes()
        return save_npz_checked(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike, model, actor) -> "PoseDatabase":
        """Load a database file, refusing one made for another actor, model or feature version."""
        a = load_npz_checked(path, DB_NDIM, what="pose database")
        check_db_arrays(path, a, model)
        if int(a["format_version"]) != DB_FORMAT_VERSION:
            raise DataFileError(path, f"pose database format {int(a['format_version'])}, "
                                      f"this torchtrack reads {DB_FORMAT_VERSION}")
        if int(a["feature_version"]) != ft.FEATURE_VERSION:
            raise DataFileError(path, f"pose database has feature version {int(a['feature_version'])}, "
                                      f"this torchtrack computes version {ft.FEATURE_VERSION}: rebuild it "
                                      "with `torchtrack build-db`")
        if str(a["model_checksum"]) != model.model_checksum:
            raise DataFileError(path, f"pose database was built with another body model "
                                      f"({str(a['model_checksum'])[:12]}..., loaded model "
                                      f"{model.model_checksum[:12]}...): rebuild it")
        name, checksum = str(a["actor_name"]), str(a["actor_checksum"])
        if name != actor.name or checksum != rest_checksum(actor.rest_vertices):
            why = "name" if name != actor.name else "body (rest-mesh checksum)"
            raise DataFileError(path, f"pose database was built for actor {name!r} "
                                      f"({checksum[:12]}...), not for actor {actor.name!r}: the {why} differs; "
                                      "build one for this actor with `torchtrack build-db`")
        t = lambda k: torch.from_numpy(a[k].copy())  # noqa: E731
        db = cls(t("poses"), t("features"), t("origins"), t("frame_yaw"), t("lift"), t("source"), t("vertex_ids"),
                 t("weights"), t("rest_root"), name, checksum, str(a["model_checksum"]), str(a["frame"]),
                 str(a["index_kind"]), db_config(path, a))
        if "index_bytes" in a:
            db.index = index_from_bytes(path, a["index_bytes"], db.index_kind, db.size)
        else:
            db.index = FeatureIndex.build(db.features, db.index_kind)
        version = int(a["descriptor_version"]) if "descriptor_version" in a else 0
        if version != dd.DESCRIPTOR_VERSION:
            raise DataFileError(path, f"pose database has depth-descriptor version {version} (0: none), this "
                                      f"torchtrack computes version {dd.DESCRIPTOR_VERSION}: rebuild it "
                                      "with `torchtrack build-db`")
        if "descriptors" in a:
            db.descriptors, db.desc_vertex_ids = t("descriptors"), t("desc_vertex_ids")
            db.desc_mean, db.desc_basis = t("desc_mean"), t("desc_basis")
            if "desc_index_bytes" in a:
                db.desc_index = index_from_bytes(path, a["desc_index_bytes"], db.index_kind, db.size)
            else:
                db.desc_index = FeatureIndex.build(db.project_descriptors(dd.dequantise(db.descriptors)), db.index_kind)
        return db

    # ------------------------------------------------------------------ queries
    def query(self, features: torch.Tensor, k: int = 16) -> PoseLookup:
        """k nearest database poses of query features (Q, D); poses as stored (database frame)."""
        if self.index is None:
            self.index = FeatureIndex.build(self.features, self.index_kind)
        nb = self.index.search(features, min(k, self.size))
        idx = nb.indices.cpu()
        return PoseLookup(idx, nb.sq_distances.cpu().clamp(min=0).sqrt(), self.poses[idx.clamp(min=0)],
                          torch.zeros_like(idx))

    def query_points(self, points: torch.Tensor, yaw: torch.Tensor | float, k: int = 16,
                     permutations: torch.Tensor | None = None, place: bool = True) -> PoseLookup:
        """Look up labelled effector points (Q, 5, 3) (world frame, :data:`EFFECTOR_LABELS`
        order) seen in a frame of heading ``yaw`` (Q,) or a float (see :mod:`.features`).

        ``permutations`` (V, 5) queries every relabelling ``points[:, perm]`` too (e.g.
        :func:`features.side_swap_permutations`) and keeps the k best distinct poses.
        With ``place`` the poses are moved into the query's frame (its origin and
        heading), so they overlay the observed body.
        """
        Q = points.shape[0]
        perms = torch.arange(5)[None] if permutations is None else permutations.cpu()
        V = perms.shape[0]
        pts = points.float().cpu()[:, perms].reshape(Q * V, 5, 3)
        yaw_t = torch.as_tensor(yaw, dtype=torch.float32).expand(Q)
        fs = ft.features_from_points(pts, yaw_t.repeat_interleave(V), self.weights)
        kk = min(k, self.size)
        raw = self.query(fs.features, kk)
        idx, dist, var = _merge_variants(raw.indices.reshape(Q, V * kk), raw.distances.reshape(Q, V * kk),
                                         torch.arange(V).repeat_interleave(kk).expand(Q, -1), kk)
        poses = self.poses[idx.clamp(min=0)]
        if place:
            dst_o = fs.origin.reshape(Q, V, 3)[:, 0]  # the centroid is the same for every relabelling
            poses = ft.place_poses(poses, self.rest_root, self.origins[idx.clamp(min=0)],
                                   self.frame_yaw[idx.clamp(min=0)], dst_o[:, None], yaw_t[:, None])
        return PoseLookup(idx, dist, poses, var)

    def query_cloud(self, points: torch.Tensor, clouds: Sequence[torch.Tensor], yaw: torch.Tensor | float,
                    k: int = 16, permutations: torch.Tensor | None = None, candidates: int = 64,
                    place: bool = True, weight: float = RERANK_WEIGHT,
                    cloud_desc: torch.Tensor | None = None) -> PoseLookup:
        """Look up labelled effector points (Q, 5, 3) (world, as :meth:`query_points`) with the
        observed person's point clouds (a list of Q world-frame arrays (N_i, 3), metres).

        Stage 1: ``candidates`` distinct poses from the effector index (every label variant
        of ``permutations`` (V, 5)) and ``candidates`` from the descriptor index (PCA of
        the cloud's descriptor). Stage 2: every candidate is scored by its effector distance
        (the best variant's, metres) plus ``weight`` x the truncated descriptor distance
        (:func:`depth_descriptor.descriptor_distance`, metres); the k best distinct poses
        are returned, ascending. ``distances`` (Q, k) holds the combined score, ``variant``
        the best label variant. ``cloud_desc`` (Q, C): descriptors already computed with
        :func:`depth_descriptor.cloud_descriptors` at the effector centroid (skips that step).
        """
        if self.descriptors is None:
            raise TorchtrackError("this pose database has no depth descriptors: build it with descriptors=True")
        if self.frame != "view":
            raise TorchtrackError(f"depth re-ranking needs a 'view'-frame database (descriptors are taken along "
                                  f"the camera's heading); this one uses frame {self.frame!r}: use query_points")
        Q = points.shape[0]
        perms = torch.arange(5)[None] if permutations is None else permutations.cpu()
        V = perms.shape[0]
        yaw_t = torch.as_tensor(yaw, dtype=torch.float32).expand(Q)
        fs = ft.features_from_points(points.float().cpu()[:, perms].reshape(Q * V, 5, 3),
                                     yaw_t.repeat_interleave(V), self.weights)
        origin = fs.origin.reshape(Q, V, 3)[:, 0]
        if cloud_desc is None:
            cloud_desc = dd.cloud_descriptors([c.cpu() for c in clouds], origin, yaw_t)
        c = min(candidates, self.size)
        eff = self.index.search(fs.features, c).indices.reshape(Q, V * c)
        by_shape = self.desc_index.search(self.project_descriptors(cloud_desc), c).indices
        # distinct candidates: sort the ids, drop repeats (their scores would tie) by an inf score
        idx = torch.cat([eff, by_shape], 1).sort(dim=1).values                             # (Q, M)
        dup = torch.cat([torch.zeros_like(idx[:, :1], dtype=torch.bool), idx[:, 1:] == idx[:, :-1]], 1)
        dup |= idx < 0  # faiss pads missing neighbours with -1
        idx = idx.clamp(min=0)
        d_eff, var = torch.cdist(fs.features.reshape(Q, V, -1), self.features[idx]).min(1)  # (Q, M)
        d_desc = dd.descriptor_distance(cloud_desc[:, None], dd.dequantise(self.descriptors[idx]))
        score = (d_eff + weight * d_desc).masked_fill(dup, float("inf"))
        score, order = torch.topk(score, min(k, self.size, score.shape[1]), dim=1, largest=False, sorted=True)
        idx, var = torch.gather(idx, 1, order), torch.gather(var, 1, order)
        poses = self.poses[idx]
        if place:
            poses = ft.place_poses(poses, self.rest_root, self.origins[idx], self.frame_yaw[idx], origin[:, None],
                                   yaw_t[:, None])
        return PoseLookup(idx, score, poses, var)


def _merge_variants(idx: torch.Tensor, dist: torch.Tensor, var: torch.Tensor, k: int):
    """Per row, the k best distinct indices of candidates idx/dist/var (Q, C)."""
    order = torch.argsort(dist, dim=1, stable=True)
    idx, dist, var = (torch.gather(t, 1, order) for t in (idx, dist, var))
    C = idx.shape[1]
    earlier = torch.tril(torch.ones(C, C, dtype=torch.bool), diagonal=-1)
    dup = ((idx[:, :, None] == idx[:, None, :]) & earlier).any(2) | (idx < 0)
    key = dup.to(torch.float32) * 1e9 + torch.arange(C, dtype=torch.float32)
    sel = torch.argsort(key, dim=1, stable=True)[:, :k]
    return tuple(torch.gather(t, 1, sel) for t in (idx, dist, var))

"""Where the tracker's whole-body hypotheses come from (stage 4 of :mod:`.tracker_core`):
database lookups per stream, and standing poses for a (re-)initialisation.

* :func:`database_hypotheses`: each stream queries its structure-labelled geodesic extrema
  (left/right swaps when a side is ambiguous) and, while tracking, the same extrema labelled by
  the nearest end effectors of its last pose; one faiss query serves all streams sharing a
  database; streams that (re-)initialise also query as if seen from ``init_lookup_yaws``
  further round (:func:`turned_hypotheses`).
* :func:`standing_feet`: for a body cut by the bottom of the image, the feet of the standing
  rest pose under the cloud replace the lowest extrema (they lie on the cut).
* :func:`standing_poses`: the calibration pose at the cloud, facing the camera and turned by
  ``init_yaws``.

Streams are :class:`~.tracker_records.StreamState`; poses (k', 31) in model space.
"""

from __future__ import annotations

import math

import torch

from ..body import poses as named_poses
from ..body import skeleton as sk
from . import fusion as fu
from .features import camera_yaw, effector_joint_points, side_swap_permutations
from .geodesic import label_by_reference

__all__ = ["database_hypotheses", "standing_feet", "standing_poses", "turned_hypotheses"]


def database_hypotheses(streams, active, obs, crops, config, like: torch.Tensor, clock) -> dict:
    """Placed database poses per stream: {b: (k', 31)} (dtype and device of ``like``) for the
    streams ``active`` with their observations ``obs`` and (mask, cloud) ``crops``; laps
    ``clock`` at "features" and "lookup"."""
    cfg = config
    queries: dict[int, list] = {}
    for b in active:
        s = streams[b]
        mask, pts = crops[b]
        found = fu.extrema_points(mask, pts, camera_yaw(s.camera), cfg.geodesic_max_pixels, cfg.geodesic_max_edge)
        if found is None:
            continue
        if bool(mask[-1].any()):  # cut by the bottom border: the feet are not what the extrema found
            found = (standing_feet(s, found[0], obs[b]), found[1])
        rows = [found[0]]
        if s.held is not None and s.pose is not None:
            ref = s.space.to_model(effector_joint_points(s.held.joints[None])[0])
            rows.append(found[0][label_by_reference(found[0], ref).order])
        queries.setdefault(id(s.database), []).append((b, rows, found[1]))
    clock.lap("features")
    out = {}
    for group in queries.values():
        db = streams[group[0][0]].database
        pts = torch.stack([r for _, rows, _ in group for r in rows]).float()
        owner = [b for b, rows, _ in group for _ in rows]
        yaw = torch.tensor([camera_yaw(streams[b].camera) for b in owner])
        amb = any(a for _, _, a in group)
        perms = side_swap_permutations() if (cfg.side_swaps and amb) else None
        if cfg.depth_rerank and getattr(db, "descriptors", None) is not None and db.frame == "view":
            clouds = [crops[b][1] for b in owner]
            res = db.query_cloud(pts, clouds, yaw, k=cfg.k, permutations=perms,
                                 candidates=cfg.rerank_candidates, place=True)
        else:
            res = db.query_points(pts, yaw, k=cfg.k, permutations=perms, place=True)
        out.update(_best_per_stream(res, owner, cfg.k, like))
        fresh = [(b, rows[0]) for b, rows, _ in group if streams[b].pose is None]
        if fresh and cfg.init_lookup_yaws:
            for b, turned in turned_hypotheses(streams, db, fresh, perms, config, like).items():
                out[b] = torch.cat([out[b], turned])
    clock.lap("lookup")
    return out


def turned_hypotheses(streams, db, fresh: list, perms, config, like: torch.Tensor) -> dict:
    """{b: (k', 31)} database poses for the streams that (re-)initialise, ``fresh`` [(b, extrema
    (5, 3))], queried as if the camera looked from ``init_lookup_yaws`` further round (radians):
    a database of mostly camera-facing motion then answers for a body seen side-on or from
    behind (features and placement turn together). Effector distances only (the depth
    descriptor describes the camera-facing surface); the fusion scores decide."""
    turns = torch.tensor(config.init_lookup_yaws, dtype=torch.float32)
    pts = torch.stack([p for _, p in fresh]).float().repeat_interleave(turns.numel(), 0)
    yaw = (torch.tensor([camera_yaw(streams[b].camera) for b, _ in fresh])[:, None] + turns).reshape(-1)
    res = db.query_points(pts, yaw, k=config.k, permutations=perms, place=True)
    return _best_per_stream(res, [b for b, _ in fresh for _ in range(turns.numel())], config.k, like)


def _best_per_stream(res, owner: list[int], k: int, like: torch.Tensor) -> dict:
    """{b: (k', 31)} the k best distinct poses of each stream's query rows (``owner``: the stream
    of each row of the lookup ``res``)."""
    out = {}
    for b in dict.fromkeys(owner):
        sel = [i for i, o in enumerate(owner) if o == b]
        out[b] = fu.best_distinct(res.indices[sel], res.distances[sel], res.poses[sel], k).to(like)
    return out


def standing_feet(stream, points: torch.Tensor, obs) -> torch.Tensor:
    """Effector points (5, 3) with the two feet replaced by those of the standing rest pose
    under the cloud, facing the camera: for a body cut by the bottom of the image, whose
    lowest geodesic extrema lie on the cut, not on the feet (unobserved, so a prior)."""
    rest = stream.template.rest_joints[0]
    feet = [sk.JOINT_NAMES.index(n) for n in sk.END_EFFECTORS[3:]]
    off = (rest[feet] - rest[0]).to(points)
    yaw = camera_yaw(stream.camera)
    c, s_ = math.cos(yaw), math.sin(yaw)
    x, y = c * off[:, 0] - s_ * off[:, 1], s_ * off[:, 0] + c * off[:, 1]
    out = points.clone()
    out[3:, 0] = obs.centroid[0].to(points) + x
    out[3:, 1] = obs.centroid[1].to(points) + y
    out[3:, 2] = rest[feet, 2].to(points)
    return out


def standing_poses(stream, obs, init_yaws, dtype: torch.dtype) -> torch.Tensor:
    """Standing calibration poses at the cloud (Y, 31), facing the camera and turned by the
    ``init_yaws`` (radians; a person may re-enter the view side-on or from behind)."""
    yaws = torch.tensor((0.0, *init_yaws), dtype=dtype)
    q = named_poses.calibration_pose(dtype=dtype).expand(yaws.shape[0], -1).clone()
    q[:, 3] = camera_yaw(stream.camera) + yaws
    root = stream.template.rest_joints[0, 0]
    q[:, :2] = obs.centroid[:2] - root[:2]
    return q

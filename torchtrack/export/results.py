"""Exports of a tracked sequence's results (what ``torchtrack track`` and ``torchtrack export`` write).

``res`` below is a dict of the per-frame arrays of ``tracking.npz``: frames (T,), timestamps
(T,) s, pose (T, 31), joints and joints_camera (T, 51, 3) metres, T_cam_from_world_per_frame
(T, 4, 4), lost (T,), source (T,), joint_confidence (T, 51) (see
:mod:`torchtrack.cli.track`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..body import skeleton as sk
from ..errors import TorchtrackError
from ..io_utils import atomic_open, write_ply
from . import joint_sets as js
from .gltf import skinned_animation, write_gltf
from .joint_confidence import joint_confidence
from .smoothing import OutputSmoother, smooth_outputs, smoothing_preset

__all__ = ["ChunkSmoother", "frame_joint_confidence", "joint_set_arrays", "write_joint_set_csv",
           "write_smoothed_meshes", "write_track_gltf"]


def frame_joint_confidence(model, depth: torch.Tensor, camera, result) -> np.ndarray:
    """Per-joint confidence (51,) of one tracker result (``vertices`` (P, 3) world, ``confidence``,
    ``lost``, ``T_cam_from_world``) against its depth frame (H, W) metres; zeros when lost or
    without a mesh."""
    if result.lost or result.vertices is None:
        return np.zeros(sk.NUM_JOINTS, np.float32)
    cam = camera.with_extrinsics(result.T_cam_from_world) if result.T_cam_from_world is not None else camera
    conf = joint_confidence(model, torch.as_tensor(depth).float(), cam, result.vertices.detach().cpu(),
                            [float(result.confidence)])
    return conf[0].numpy()


class ChunkSmoother:
    """Output smoothing (``track --smooth``) of a run's chunks, in order: ``smoother(arrays)``
    returns the chunk's arrays with pose, joints and joints_camera filtered; the filter state
    carries over from chunk to chunk (it is causal, so this equals smoothing frame by frame)."""

    def __init__(self, model, actor, preset: str = "off"):
        self.model, self.actor = model, actor
        self.config = smoothing_preset(preset)
        self.smoother = OutputSmoother(self.config)
        self.last_time: float | None = None

    def __call__(self, a: dict) -> dict:
        if not self.config.enabled:
            return a
        q = torch.from_numpy(np.asarray(a["pose"], np.float64))
        ok = torch.isfinite(q).all(1)
        out = q.clone()
        for t in range(q.shape[0]):
            time = float(a["timestamps"][t])
            dt = 1.0 / 30.0 if self.last_time is None else time - self.last_time
            self.last_time = time
            if bool(ok[t]):
                out[t] = self.smoother(q[t], str(a["source"][t]), dt)
            else:  # no pose (a bad frame before the first tracked one): the next one starts afresh
                self.smoother.filter.reset()
        a = dict(a)
        if bool(ok.any()):
            rest = self.actor.rest_vertices
            J = torch.from_numpy(np.asarray(a["joints"], np.float64))
            Js, _ = smooth_outputs(self.model, rest, q[ok].float(), out[ok].float(), J[ok])
            J[ok] = Js.to(J)
            T = np.asarray(a["T_cam_from_world_per_frame"], np.float64)
            a["joints"] = J.numpy().astype(np.float32)
            a["joints_camera"] = (np.einsum("tab,tjb->tja", T[:, :3, :3], J.numpy()) + T[:, None, :3, 3]).astype(
                np.float32)
        a["pose"] = out.numpy().astype(np.float32)
        return a


def _posed_ok(res: dict) -> np.ndarray:
    return np.isfinite(np.asarray(res["pose"])).all(1)


def joint_set_arrays(name: str, res: dict, model, actor) -> dict[str, np.ndarray]:
    """Arrays of joint set ``name`` for ``tracking.npz``: joints_<name> and joints_<name>_camera
    (T, K, 3), joint_confidence_<name> (T, K), joint_names_<name> (K,), joint_kinds_<name> (K,)
    (see :mod:`.joint_sets`). Frames without a pose are NaN."""
    s = js.joint_set(name)
    joints = np.asarray(res["joints"], np.float64)
    ok = _posed_ok(res)
    lm = None
    if any(j.kind == "surface" for j in s):  # face landmarks: vertices of the tracker's body
        lm = np.full((len(joints), len(js.LANDMARKS), 3), np.nan)
        if ok.any():
            lm[ok] = js.posed_landmarks(model, actor, torch.from_numpy(np.asarray(res["pose"], np.float32)[ok]))
    world = js.map_joints(name, joints, lm)
    T = np.asarray(res["T_cam_from_world_per_frame"], np.float64)
    cam = np.einsum("tab,tjb->tja", T[:, :3, :3], world) + T[:, None, :3, 3]
    conf = js.map_confidence(name, res.get("joint_confidence", np.zeros(joints.shape[:2])))
    return {f"joints_{name}": world.astype(np.float32), f"joints_{name}_camera": cam.astype(np.float32),
            f"joint_confidence_{name}": conf.astype(np.float32),
            f"joint_names_{name}": np.asarray([j.name for j in s], dtype=str),
            f"joint_kinds_{name}": np.asarray([j.kind for j in s], dtype=str)}


def write_joint_set_csv(path: str | os.PathLike, name: str, arrays: dict, res: dict) -> Path:
    """``joints_<name>.csv``: frame, time_s, lost, then per joint x, y, z (world, metres) and its
    confidence, then the camera-frame x, y, z with a ``cam_`` prefix; written atomically."""
    names = [str(n) for n in arrays[f"joint_names_{name}"]]
    world, cam = arrays[f"joints_{name}"], arrays[f"joints_{name}_camera"]
    conf = arrays[f"joint_confidence_{name}"]
    head = ["frame", "time_s", "lost"] + [f"{n}_{c}" for n in names for c in ("x", "y", "z", "conf")] + \
        [f"cam_{n}_{c}" for n in names for c in "xyz"]
    with atomic_open(path) as f:
        f.write(",".join(head) + "\n")
        for t in range(len(world)):
            w = np.concatenate([world[t], conf[t][:, None]], 1).reshape(-1)
            cells = [f"{v:.5f}" for v in w] + [f"{v:.5f}" for v in cam[t].reshape(-1)]
            f.write(f"{int(res['frames'][t])},{float(res['timestamps'][t]):.6f},{int(res['lost'][t])},"
                    + ",".join(cells) + "\n")
    return Path(path)


def write_track_gltf(path: str | os.PathLike, res: dict, model, actor) -> Path:
    """The GLB (or .gltf) of the tracked sequence: ``actor``'s mesh posed by every frame with a
    pose (a lost frame holds the last pose, as in ``tracking.npz``), at its timestamps."""
    ok = _posed_ok(res)
    if not ok.any():
        raise TorchtrackError(f"{path}: no frame with a pose to export")
    times = np.asarray(res["timestamps"], np.float64)[ok]
    if (np.diff(times) <= 0).any():
        raise TorchtrackError(f"{path}: the tracked frames' timestamps do not increase strictly")
    anim = skinned_animation(model, actor, torch.from_numpy(np.asarray(res["pose"], np.float32)[ok]), times,
                             actor.name)
    return write_gltf(path, anim)


def write_smoothed_meshes(out: Path, res: dict, model, actor, every: int) -> None:
    """meshes/frame_NNNNNN.ply of every ``every``-th tracked frame, posed from the (smoothed) poses."""
    rest = actor.rest_vertices.to(model.template)[None]
    for n in range(0, len(res["frames"]), every):
        if res["lost"][n] or not np.isfinite(res["pose"][n]).all():
            continue
        with torch.no_grad():
            v = model.pose_rest(rest, torch.from_numpy(np.asarray(res["pose"][n:n + 1])).to(model.template),
                                normals=False).vertices[0]
        write_ply(Path(out) / "meshes" / f"frame_{int(res['frames'][n]):06d}.ply", v, model.faces)

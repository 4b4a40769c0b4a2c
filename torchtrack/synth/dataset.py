"""Synthetic benchmark data: depth renderings of an actor performing a motion, with ground truth.

A dataset folder (``make_dataset``) holds::

    <out>/calibration/front/   sequence (torchtrack.sensor.depth_io format): calibration pose, facing the camera
    <out>/calibration/back/    the same pose turned away (yaw = pi)
    <out>/sequence/            the motion, with ground_truth.npz
    <out>/synth.json           what was rendered: actor, difficulty, take, seeds, camera, noise, scene,
                               motion segments (label, first frame, end frame), seat boxes

Every ``ground_truth.npz`` (pickle-free, checksummed) holds ``pose`` (T, 31),
``joints`` (T, 51, 3) metres, ``rotations`` (T, 51, 3, 3) global joint rotations,
``rest_vertices`` (P, 3) and, for actors with shape coefficients, ``shape`` (S,).

Rendering: the actor's rest mesh is posed (linear blend skinning), grounded for that
body (its soles on z = 0, see :func:`motions.ground_poses`), rendered in chunks by the
z-buffer renderer (:func:`sensor.scene.render_scene`, with an optional floor and back
wall), then Kinect v1 noise is applied frame by frame with a generator seeded from
``(seed, stream, frame)``, so the noise of a frame does not depend on the chunk size.
:func:`render_clip` does the same in memory for benchmark code.

Seat box (option): for every ``sit_down`` segment of a motion, a box is placed under the
seated body (its top at the lowest point of the pelvis and thighs in the deepest-seated
frame) and rendered for the frames of that segment only (the motion's walking circle may
cross the spot at other times).

Shapes: T frames, H x W image, P vertices.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tqdm.auto import tqdm

from ..body import Actor
from ..body import poses as named_poses
from ..errors import TorchtrackError
from ..io_utils import atomic_write_text, load_npz_checked
from ..sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, PinholeCamera, camera_preset, look_at
from ..sensor.depth_io import GROUND_TRUTH_KEYS, GroundTruth, SequenceWriter
from ..sensor.noise import KinectV1Noise
from ..sensor.scene import Plane, SceneRender, floor_plane, render_scene, wall_plane
from .motions import Motion, ground_poses, posed_joints

log = logging.getLogger(__name__)

STREAMS = {"front": 1, "back": 2, "sequence": 3}


def benchmark_camera(preset: str = "kinect_v1", eye: Sequence[float] = BENCHMARK_EYE,
                     target: Sequence[float] = BENCHMARK_TARGET) -> PinholeCamera:
    """A preset camera (default Kinect v1, 640x480) at ``eye`` looking at ``target`` (default: from
    (0, -2.6, 1) along +Y)."""
    return camera_preset(preset, look_at(eye, target))


def scene_planes(floor: bool = False, wall: bool = False, wall_y: float = 1.0) -> tuple[Plane, ...]:
    """The optional floor z = 0 and back wall y = ``wall_y`` (facing the camera)."""
    return tuple(p for p, on in ((floor_plane(0.0), floor), (wall_plane(wall_y), wall)) if on)


#: the sequence format's ground truth (rotations included); the name is kept for existing callers
SynthGroundTruth = GroundTruth


class SeatBox(NamedTuple):
    """A box rendered for frames start..stop-1: lo (3,), hi (3,) world corners, metres."""

    start: int
    stop: int
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


# Box triangles over corners i = x + 2 y + 4 z (bits: lo/hi), counter-clockwise seen from outside.
_BOX_FACES = torch.tensor([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                           [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])


def box_mesh(lo, hi, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed, outward-oriented box: vertices (8, 3), faces (12, 3)."""
    lo_t, hi_t = (torch.as_tensor(v, dtype=dtype, device=device) for v in (lo, hi))
    bits = torch.tensor([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=dtype, device=device)
    return lo_t + bits * (hi_t - lo_t), _BOX_FACES.to(device)


def seat_boxes(model, actor: Actor, poses: torch.Tensor, labels: Sequence[str], label: str = "sit_down",
               margin: float = 0.005) -> list[SeatBox]:
    """A seat box per ``label`` segment of grounded poses (T, 31), under the deepest-seated frame."""
    from ..body import skeleton as sk

    out, T = [], len(labels)
    seat_joints = torch.tensor([sk.JOINT_NAMES.index(n) for n in ("pelvis", "thigh_l", "thigh_r")])
    dominant = model.skin_joints.gather(1, model.skin_weights.argmax(1, keepdim=True))[:, 0]
    seat = torch.isin(dominant, seat_joints.to(dominant.device))
    t = 0
    while t < T:
        if labels[t] != label:
            t += 1
            continue
        stop = t
        while stop < T and labels[stop] == label:
            stop += 1
        with torch.no_grad():
            joints, _ = posed_joints(model, actor.rest_vertices, poses[t:stop])
            k = t + int(joints[:, 0, 2].argmin())
            verts = model.pose_rest(actor.rest_vertices.to(model.template)[None], poses[k:k + 1].to(model.template),
                                    normals=False).vertices[0]
        pelvis = joints[k - t, 0].tolist()
        top = float(verts[seat, 2].min()) - margin
        if top > 0.15:  # a real seat, not a shallow crouch
            out.append(SeatBox(t, stop, (pelvis[0] - 0.22, pelvis[1] - 0.12, 0.0), (pelvis[0] + 0.22, pelvis[1] + 0.3, top)))
        t = stop
    return out


class ClipRender(NamedTuple):
    """depth (T, H, W) float32 metres (0 = no return, noisy unless noise is off);
    body_mask (T, H, W) bool: pixels where the body is the visible surface (clean render)."""

    depth: torch.Tensor
    body_mask: torch.Tensor


def frame_generator(seed: int, stream: int, frame: int, device=None) -> torch.Generator:
    """The noise generator of one frame: seeded from (seed, stream, frame)."""
    state = np.random.SeedSequence([int(seed), int(stream), int(frame)]).generate_state(2, dtype=np.uint32)
    return torch.Generator(device=device or "cpu").manual_seed(int(state[0]) << 31 ^ int(state[1]))


def _with_boxes(verts: torch.Tensor, faces: torch.Tensor, start: int, boxes: Sequence[SeatBox]):
    """Append one box per frame to vertices (b, P, 3): the active box, or a collapsed (dropped) one."""
    b = verts.shape[0]
    corners = torch.full((b, 8, 3), -1e3, dtype=verts.dtype, device=verts.device)  # degenerate, never drawn
    for box in boxes:
        lo, hi = max(box.start - start, 0), min(box.stop - start, b)
        if lo < hi:
            corners[lo:hi] = box_mesh(box.lo, box.hi, verts.dtype, verts.device)[0]
    return torch.cat([verts, corners], 1), torch.cat([faces, _BOX_FACES.to(faces.device) + verts.shape[1]])


def scene_chunks(model, actor: Actor, poses: torch.Tensor, camera: PinholeCamera, *,
                 planes: Sequence[Plane] = (), chunk: int = 8, boxes: Sequence[SeatBox] = (),
                 **render_kwargs) -> Iterator[tuple[int, SceneRender]]:
    """The one path from motion to depth: poses (T, 31) of ``actor`` as given (no grounding),
    posed by linear blend skinning and rendered noise-free with the planes (and seat boxes)
    in chunks of ``chunk`` frames: yields (first frame, :class:`SceneRender` of b frames).
    ``render_kwargs`` go to the renderer. Device and dtype follow ``model``."""
    rest = actor.rest_vertices.to(model.template)[None]
    poses = poses.to(model.template)
    with torch.no_grad():
        for start in range(0, poses.shape[0], chunk):
            verts, faces = model.pose_rest(rest, poses[start:start + chunk], normals=False).vertices, model.faces
            if boxes:
                verts, faces = _with_boxes(verts, faces, start, boxes)
            yield start, render_scene(verts, faces, camera, planes, **render_kwargs)


def iter_clip(model, actor: Actor, poses: torch.Tensor, camera: PinholeCamera, *,
              noise: KinectV1Noise | None = None, planes: Sequence[Plane] = (), seed: int = 0,
              stream: int = STREAMS["sequence"], chunk: int = 8, progress: bool = False,
              desc: str = "render", boxes: Sequence[SeatBox] = ()) -> Iterator[tuple[int, torch.Tensor, torch.Tensor]]:
    """Render poses (T, 31) of ``actor`` as given (no grounding) in chunks (:func:`scene_chunks`),
    with noise seeded per frame (:func:`frame_generator`): yields (first frame, depth (b, H, W)
    metres, body mask (b, H, W)). Device and dtype follow ``model``."""
    T, F = poses.shape[0], model.faces.shape[0]
    chunks = scene_chunks(model, actor, poses, camera, planes=planes, chunk=chunk, boxes=boxes,
                          cull_backfaces=True, visibility=False)
    with tqdm(total=T, desc=desc, unit="frame", disable=not progress, leave=False) as bar, torch.no_grad():
        for start, scene in chunks:
            q = poses[start:start + chunk]
            body_mask = scene.body_mask & (scene.body.face_index < F)
            depth = scene.depth
            if noise is not None and noise.enabled:
                depth = torch.stack([noise.apply(depth[i], camera, generator=frame_generator(
                    seed, stream, start + i, depth.device)) for i in range(len(q))])
            bar.update(len(q))
            yield start, depth.float(), body_mask


def render_clip(model, actor: Actor, poses: torch.Tensor, camera: PinholeCamera, *,
                noise: KinectV1Noise | None = None, planes: Sequence[Plane] = (), seed: int = 0,
                stream: int = STREAMS["sequence"], chunk: int = 8, progress: bool = False,
                boxes: Sequence[SeatBox] = ()) -> ClipRender:
    """Depth frames of poses (T, 31) of ``actor`` (rendered as given; ground them with
    :func:`motions.ground_poses` first). Returns :class:`ClipRender` (T, H, W) in memory."""
    parts = list(iter_clip(model, actor, poses, camera, noise=noise, planes=planes, seed=seed, stream=stream,
                           chunk=chunk, progress=progress, boxes=boxes))
    if not parts:
        H, W = camera.shape
        return ClipRender(torch.zeros(0, H, W), torch.zeros(0, H, W, dtype=torch.bool))
    return ClipRender(torch.cat([p[1] for p in parts]), torch.cat([p[2] for p in parts]))


def ground_truth(model, actor: Actor, poses: torch.Tensor) -> GroundTruth:
    """Ground truth of poses (T, 31): joints (T, 51, 3), rotations (T, 51, 3, 3), rest vertices, shape."""
    with torch.no_grad():
        joints, rots = posed_joints(model, actor.rest_vertices, poses)
    np32 = lambda t: t.detach().cpu().float().numpy()
    return GroundTruth(pose=np32(poses), joints=np32(joints), rest_vertices=np32(actor.rest_vertices),
                            shape=None if actor.shape is None else np32(actor.shape), rotations=np32(rots))


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a sequence's ``ground_truth.npz`` (the folder or the file), rotations included when present."""
    path = Path(path)
    if path.is_dir():
        path = path / "ground_truth.npz"
    a = load_npz_checked(path, {"pose": 2}, what="ground truth")
    gt = GroundTruth(**{k: a[k] for k in GROUND_TRUTH_KEYS if k in a})
    gt.check(len(gt.pose), path)
    if gt.rotations is not None and gt.rotations.shape != (len(gt.pose), 51, 3, 3):
        raise TorchtrackError(f"{path}: rotations have shape {gt.rotations.shape}, expected (T, 51, 3, 3)")
    return gt


def write_clip(path: str | Path, model, actor: Actor, poses: torch.Tensor, camera: PinholeCamera, *,
               noise: KinectV1Noise | None = None, planes: Sequence[Plane] = (), seed: int = 0,
               stream: int = STREAMS["sequence"], fps: float = 30.0, chunk: int = 8, progress: bool = False,
               overwrite: bool = False, boxes: Sequence[SeatBox] = ()) -> Path:
    """Render poses (T, 31) (as given) into a sequence folder with ground truth; returns its path."""
    with SequenceWriter(path, camera, fps=fps, overwrite=overwrite) as writer:
        for _, depth, _ in iter_clip(model, actor, poses, camera, noise=noise, planes=planes, seed=seed,
                                     stream=stream, chunk=chunk, progress=progress, desc=Path(path).name,
                                     boxes=boxes):
            for frame in depth.cpu():
                writer.append(frame)
        writer.set_ground_truth(ground_truth(model, actor, poses))
    return Path(path)


def calibration_poses(model, actor: Actor, frames: int = 1) -> dict[str, torch.Tensor]:
    """Grounded calibration poses of the actor: {"front": (frames, 31), "back": (frames, 31)}."""
    out = {}
    for view in ("front", "back"):
        q = named_poses.calibration_pose(view).to(model.template).expand(frames, -1).clone()
        out[view] = ground_poses(model, actor.rest_vertices, q, torch.zeros(frames))
    return out


@dataclass(frozen=True)
class SynthOptions:
    """How a dataset is rendered: camera preset, noise, scene, seeds, chunking."""

    camera: str = "kinect_v1"
    noise: bool = True
    floor: bool = False
    wall: bool = False
    wall_y: float = 1.0
    seed: int = 0
    fps: float = 30.0
    chunk: int = 8
    calibration_frames: int = 1
    seat_box: bool = False


class DatasetPaths(NamedTuple):
    """Folders written by :func:`make_dataset`: front, back, sequence; and the manifest file."""

    front: Path
    back: Path
    sequence: Path
    manifest: Path


def make_dataset(out: str | Path, model, actor: Actor, motion: Motion, options: SynthOptions = SynthOptions(), *,
                 info: dict | None = None, progress: bool = True, overwrite: bool = False) -> DatasetPaths:
    """Render calibration front/back and ``motion`` (grounded for ``actor``) into ``out``."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise TorchtrackError(f"{out} exists and is not empty; pass overwrite=True (CLI: --overwrite)")
    camera = benchmark_camera(options.camera)
    noise = KinectV1Noise() if options.noise else None
    planes = scene_planes(options.floor, options.wall, options.wall_y)
    kw = {"noise": noise, "planes": planes, "seed": options.seed, "fps": options.fps, "chunk": options.chunk,
          "progress": progress, "overwrite": overwrite}
    calib = calibration_poses(model, actor, options.calibration_frames)
    front = write_clip(out / "calibration" / "front", model, actor, calib["front"], camera,
                       stream=STREAMS["front"], **kw)
    back = write_clip(out / "calibration" / "back", model, actor, calib["back"], camera,
                      stream=STREAMS["back"], **kw)
    poses = ground_poses(model, actor.rest_vertices, motion.poses.to(model.template), motion.lift)
    boxes = seat_boxes(model, actor, poses, motion.labels) if options.seat_box else []
    seq = write_clip(out / "sequence", model, actor, poses, camera, stream=STREAMS["sequence"], boxes=boxes, **kw)
    manifest = {"format": "torchtrack-synth", "version": 1, "actor": actor.name, "actor_source": actor.source,
                "model_checksum": model.model_checksum, "motion": motion.name, "difficulty": motion.difficulty,
                "motion_seed": motion.seed, "num_frames": motion.num_frames, "fps": motion.fps,
                "options": asdict(options), "camera": camera.to_dict(),
                "segments": [list(s) for s in motion.segments()],
                "seat_boxes": [{"start": b.start, "stop": b.stop, "lo": list(b.lo), "hi": list(b.hi)} for b in boxes],
                **(info or {})}
    path = atomic_write_text(out / "synth.json", json.dumps(manifest, indent=2) + "\n")
    log.info("wrote %s (%d frames, %.1f s)", out, motion.num_frames, motion.duration)
    return DatasetPaths(front, back, seq, path)


def person_depth_stats(depth: torch.Tensor) -> tuple[int, float]:
    """(number of pixels with a return, their median depth in metres) of depth (H, W)."""
    valid = depth > 0
    n = int(valid.sum())
    return n, (float(depth[valid].median()) if n else math.nan)

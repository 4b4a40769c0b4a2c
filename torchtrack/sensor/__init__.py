"""Sensor stage: pinhole cameras, batched depth rasteriser, Kinect v1 noise, scene planes,
depth sequence I/O and foreground segmentation.

Conventions: OpenCV pinhole camera (x right, y down, z forward; depth = camera z;
pixel u's centre at image coordinate u), extrinsics ``T_cam_from_world`` (4, 4),
metres everywhere except depth files (millimetres by default).
"""

from .camera import (BENCHMARK_EYE, BENCHMARK_TARGET, CAMERA_PRESETS, PinholeCamera, Projection,
                     camera_preset, look_at, transform_points)
from .depth_io import (ArraySequence, DepthSequence, Frame, GroundTruth, RawSequence, Sequence,
                       SequenceWriter, load_depth_array, open_sequence, read_depth_png, read_raw_depth,
                       write_sequence)
from .mannequin import mannequin_mesh
from .noise import KinectV1Noise
from .render import RenderResult, render_depth, vertex_visibility
from .scene import Plane, SceneRender, default_room, floor_plane, render_planes, render_scene, wall_plane
from .segment import Segmentation, segment_foreground
from . import sources  # noqa: E402,F401 - registers the recording and live-camera openers with open_sequence

__all__ = [
    "PinholeCamera", "Projection", "CAMERA_PRESETS", "camera_preset", "look_at", "transform_points",
    "BENCHMARK_EYE", "BENCHMARK_TARGET",
    "RenderResult", "render_depth", "vertex_visibility",
    "KinectV1Noise",
    "Plane", "floor_plane", "wall_plane", "default_room", "render_planes", "SceneRender", "render_scene",
    "Frame", "GroundTruth", "DepthSequence", "Sequence", "ArraySequence", "RawSequence", "SequenceWriter",
    "write_sequence", "open_sequence", "read_depth_png", "read_raw_depth", "load_depth_array",
    "Segmentation", "segment_foreground",
    "mannequin_mesh",
]

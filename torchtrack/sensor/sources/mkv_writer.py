"""A minimal Matroska writer with the Azure Kinect recording layout (depth track only).

What ``k4arecord`` writes for depth, reproduced element for element so that readers of real
recordings read this too: an EBML header (DocType ``matroska``), segment Info with
TimecodeScale 1000 ns (timestamps in microseconds), a video track named ``DEPTH`` with
CodecID ``V_MS/VFW/FOURCC`` and a BITMAPINFOHEADER whose compression is ``b16g`` (16-bit
grey, **big-endian**, millimetres), the calibration JSON as an attachment
``calibration.json`` tagged ``K4A_CALIBRATION_FILE``, K4A_* tags (``K4A_DEPTH_MODE`` on the
track, ``K4A_START_OFFSET_NS`` and the device serial globally), and one cluster per frame
holding a SimpleBlock (keyframe). Block timestamps are device time minus the start offset.

Used by the tests to make recordings from rendered depth; not a general muxer.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ...errors import TorchtrackError
from ...io_utils import atomic_open

__all__ = ["write_k4a_mkv", "k4a_calibration_json"]

# Matroska element IDs (the ID bytes include their length marker).
EBML, SEGMENT, INFO, TRACKS, TRACK_ENTRY, VIDEO, CLUSTER = 0x1A45DFA3, 0x18538067, 0x1549A966, 0x1654AE6B, 0xAE, 0xE0, 0x1F43B675
ATTACHMENTS, ATTACHED_FILE, TAGS, TAG, TARGETS, SIMPLE_TAG = 0x1941A469, 0x61A7, 0x1254C367, 0x7373, 0x63C0, 0x67C8


def _id(value: int) -> bytes:
    return value.to_bytes((value.bit_length() + 7) // 8, "big")


def _size(n: int) -> bytes:
    """EBML variable-length size, always 8 bytes (0x01 marker): simple and valid."""
    return bytes([0x01]) + n.to_bytes(7, "big")


def _el(eid: int, payload: bytes) -> bytes:
    return _id(eid) + _size(len(payload)) + payload


def _uint(eid: int, v: int) -> bytes:
    return _el(eid, int(v).to_bytes(max(1, (int(v).bit_length() + 7) // 8), "big"))


def _str(eid: int, s: str) -> bytes:
    return _el(eid, s.encode("utf-8"))


def _float(eid: int, v: float) -> bytes:
    return _el(eid, struct.pack(">d", v))


def _simple_tag(name: str, value: str) -> bytes:
    return _el(SIMPLE_TAG, _str(0x45A3, name) + _str(0x4487, value))


def _tag(target: bytes, **tags: str) -> bytes:
    return _el(TAG, _el(TARGETS, target) + b"".join(_simple_tag(k, v) for k, v in tags.items()))


def _bitmap_info_header(width: int, height: int) -> bytes:
    return struct.pack("<IiiHH4sIiiII", 40, width, height, 1, 16, b"b16g", width * height * 2, 0, 0, 0, 0)


def k4a_calibration_json(fx: float, fy: float, cx: float, cy: float, depth_mode: str = "NFOV_UNBINNED") -> str:
    """A calibration JSON in the Azure Kinect layout whose depth camera has these pixel
    intrinsics in ``depth_mode`` (the inverse of the SDK's mode-specific calibration:
    normalised to the 1024 x 1024 sensor, 0-cornered)."""
    from .k4a_mkv import DEPTH_MODES

    binned, (ox, oy), _ = DEPTH_MODES[depth_mode]
    params = [(cx + 0.5 + ox) / binned[0], (cy + 0.5 + oy) / binned[1], fx / binned[0], fy / binned[1]] + [0.0] * 10
    camera = {"Intrinsics": {"ModelParameterCount": 14, "ModelParameters": params,
                             "ModelType": "CALIBRATION_LensDistortionModelBrownConrady"},
              "Location": "CALIBRATION_CameraLocationD0", "Purpose": "CALIBRATION_CameraPurposeDepth",
              "MetricRadius": 1.74, "Rt": {"Rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1], "Translation": [0, 0, 0]},
              "SensorHeight": 1024, "SensorWidth": 1024}
    return json.dumps({"CalibrationInformation": {"Cameras": [camera], "InertialSensors": [],
                                                  "Metadata": {"SerialId": "000000000000"}}})


def write_k4a_mkv(path: str | Path, depth_mm: np.ndarray, timestamps_us, calibration: str,
                  depth_mode: str = "NFOV_UNBINNED", start_offset_us: int = 0, serial: str = "000000000000",
                  fps: int = 30) -> Path:
    """Write depth (T, H, W) uint16 millimetres with device timestamps (T,) microseconds into a
    Matroska file with the Azure Kinect depth-track layout (see the module doc); atomic."""
    frames = np.asarray(depth_mm)
    if frames.ndim != 3 or frames.dtype != np.uint16:
        raise TorchtrackError(f"expected uint16 depth (T, H, W) millimetres, got {frames.dtype} {frames.shape}")
    T, H, W = frames.shape
    ts = np.asarray(timestamps_us, dtype=np.int64) - int(start_offset_us)
    if len(ts) != T or (ts < 0).any() or (np.diff(ts) <= 0).any():
        raise TorchtrackError("timestamps must be one per frame, increasing, not before the start offset")
    track_uid, att_uid = 455224094056465970, 0x4B3441
    info = _uint(0x2AD7B1, 1000) + _str(0x4D80, "torchtrack") + _str(0x5741, "torchtrack") + _str(0x7BA9, "Azure Kinect") \
        + _float(0x4489, float(ts[-1] + 1e6 / fps))
    video = _uint(0xB0, W) + _uint(0xBA, H)
    track = (_uint(0xD7, 1) + _uint(0x73C5, track_uid) + _uint(0x83, 1) + _str(0x536E, "DEPTH") + _uint(0x9C, 0)
             + _str(0x86, "V_MS/VFW/FOURCC") + _el(0x63A2, _bitmap_info_header(W, H)) + _uint(0x23E383, int(1e9 / fps))
             + _el(VIDEO, video))
    attachment = _el(ATTACHED_FILE, _str(0x466E, "calibration.json") + _str(0x4660, "application/octet-stream")
                     + _el(0x465C, calibration.encode()) + _uint(0x46AE, att_uid))
    tags = (_tag(b"", K4A_DEVICE_SERIAL_NUMBER=serial, K4A_START_OFFSET_NS=str(int(start_offset_us) * 1000))
            + _tag(_uint(0x63C5, track_uid), K4A_DEPTH_MODE=depth_mode)
            + _tag(_uint(0x63C6, att_uid), K4A_CALIBRATION_FILE="calibration.json"))
    head = _el(INFO, info) + _el(TRACKS, _el(TRACK_ENTRY, track)) + _el(ATTACHMENTS, attachment) + _el(TAGS, tags)
    clusters = b"".join(_el(CLUSTER, _uint(0xE7, int(t)) + _el(0xA3, b"\x81" + struct.pack(">hB", 0, 0x80)
                                                            + frames[i].astype(">u2").tobytes()))
                        for i, t in enumerate(ts))
    header = _el(EBML, _uint(0x4286, 1) + _uint(0x42F7, 1) + _uint(0x42F2, 4) + _uint(0x42F3, 8)
                 + _str(0x4282, "matroska") + _uint(0x4287, 4) + _uint(0x4285, 2))
    with atomic_open(path, "wb") as f:
        f.write(header + _el(SEGMENT, head + clusters))
    return Path(path)

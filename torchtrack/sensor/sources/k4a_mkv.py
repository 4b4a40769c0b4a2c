"""Azure Kinect / Orbbec Femto ``.mkv`` recordings without the native SDK (extra ``k4a``: PyAV).

A ``k4arecord`` file is Matroska: a ``DEPTH`` video track (CodecID ``V_MS/VFW/FOURCC``,
FourCC ``b16g``: 16-bit big-endian millimetres), IR, colour and IMU tracks, K4A_* tags and
the factory calibration as an attachment (``calibration.json``, tag ``K4A_CALIBRATION_FILE``).
PyAV (its wheels bundle FFmpeg) demuxes it; the depth blocks are read as raw bytes, so a frame
comes back exactly as recorded. Orbbec's K4A wrapper writes the same layout.

Intrinsics: the depth camera's Brown-Conrady parameters in the calibration are normalised to
the 1024 x 1024 sensor and 0-cornered; the SDK's mode-specific calibration scales them to the
binned resolution, subtracts the mode's crop offset and 0.5 px (OpenCV's pixel-centre
convention), exactly as :data:`DEPTH_MODES` and :func:`depth_camera_from_calibration` do here.
Lens distortion is not modelled by :class:`~torchtrack.sensor.camera.PinholeCamera`; the
coefficients are kept in ``metadata["distortion"]``.

Timestamps: device time = block timestamp + ``K4A_START_OFFSET_NS`` (what the SDK's playback
reports as ``depth_timestamp_usec``), in seconds.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ...errors import DataFileError
from ..camera import PinholeCamera
from ._common import FrameStore, RecordedSequence, increasing, require

__all__ = ["DEPTH_MODES", "read_k4a_mkv", "depth_camera_from_calibration"]

log = logging.getLogger(__name__)

#: depth mode -> (calibration binned resolution, crop offset, output resolution), from the
#: Azure Kinect SDK's transformation_get_mode_specific_depth_camera_calibration.
DEPTH_MODES = {
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "PASSIVE_IR": ((1024, 1024), (0, 0), (1024, 1024)),
}
_PARAM_NAMES = ("cx", "cy", "fx", "fy", "k1", "k2", "k3", "k4", "k5", "k6", "codx", "cody", "p2", "p1")


def _mode_for(mode: str | None, width: int, height: int, path) -> str:
    if mode in DEPTH_MODES and DEPTH_MODES[mode][2] == (width, height):
        return mode
    for name, (_, _, out) in DEPTH_MODES.items():
        if out == (width, height):
            if mode:
                log.warning("%s: depth mode %r does not match %dx%d frames; using %s", path, mode, width, height, name)
            return name
    raise DataFileError(path, f"depth frames are {width}x{height}, which is no Azure Kinect depth mode "
                              f"({', '.join(f'{k} {v[2][0]}x{v[2][1]}' for k, v in DEPTH_MODES.items())})")


def depth_camera_from_calibration(calibration: str | dict, depth_mode: str, source="calibration") -> tuple[PinholeCamera, dict]:
    """(PinholeCamera of the depth camera in ``depth_mode``, the distortion parameters) from an
    Azure Kinect calibration JSON (text or parsed)."""
    try:
        cal = json.loads(calibration) if isinstance(calibration, (str, bytes)) else calibration
        cams = cal["CalibrationInformation"]["Cameras"]
        cam = next(c for c in cams if c.get("Purpose") == "CALIBRATION_CameraPurposeDepth"
                   or c.get("Location") == "CALIBRATION_CameraLocationD0")
        p = dict(zip(_PARAM_NAMES, (float(v) for v in cam["Intrinsics"]["ModelParameters"])))
        sensor = (int(cam.get("SensorWidth", 1024)), int(cam.get("SensorHeight", 1024)))
    except (ValueError, KeyError, TypeError, StopIteration) as exc:
        raise DataFileError(source, f"calibration is not an Azure Kinect calibration JSON with a depth camera "
                                    f"({type(exc).__name__}: {exc})") from None
    if sensor != (1024, 1024):
        raise DataFileError(source, f"depth sensor calibration is {sensor[0]}x{sensor[1]}, expected 1024x1024")
    (bw, bh), (ox, oy), (w, h) = DEPTH_MODES[depth_mode]
    # float64 (the SDK computes in float32; the difference is below 1e-4 px)
    camera = PinholeCamera(fx=p["fx"] * bw, fy=p["fy"] * bh, cx=p["cx"] * bw - ox - 0.5, cy=p["cy"] * bh - oy - 0.5,
                           width=w, height=h, name=f"Azure Kinect depth {depth_mode}")
    return camera, {k: p[k] for k in _PARAM_NAMES[4:]}


def _depth_stream(container, path):
    for s in container.streams.video:
        md = {k.upper(): v for k, v in s.metadata.items()}
        tag = str(getattr(s, "codec_tag", "") or "")
        if md.get("TITLE") == "DEPTH" or "K4A_DEPTH_MODE" in md or tag == "b16g" and md.get("TITLE") != "IR":
            return s, md
    raise DataFileError(path, "no depth track (an Azure Kinect recording has a 'DEPTH' track, b16g)")


def _calibration(container, path) -> str:
    for s in container.streams:
        if s.type == "attachment" and (s.metadata.get("filename") == "calibration.json"
                                       or "K4A_CALIBRATION_FILE" in s.metadata):
            return bytes(s.data).decode("utf-8", errors="replace")
    raise DataFileError(path, "no calibration attachment (K4A_CALIBRATION_FILE); pass camera=... with the "
                              "depth intrinsics")


def _open(av, path: Path):
    if not path.exists():
        raise DataFileError(path, "Azure Kinect recording not found")
    if path.is_dir():
        raise DataFileError(path, "is a folder, expected an Azure Kinect .mkv recording")
    if path.stat().st_size == 0:
        raise DataFileError(path, "Azure Kinect recording is empty (0 bytes)")
    try:
        return av.open(str(path), "r")
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise DataFileError(path, f"not a readable Matroska (.mkv) recording ({exc})") from None


def read_k4a_mkv(path: str | Path, camera: PinholeCamera | None = None) -> RecordedSequence:
    """An Azure Kinect / Orbbec Femto .mkv -> :class:`RecordedSequence` (depth metres, intrinsics from
    the calibration attachment unless ``camera`` is given, device timestamps). A frame whose block
    is damaged raises :class:`~torchtrack.sensor.depth_io.FrameError` when read (the rest plays)."""
    av = require("av", "reading Azure Kinect .mkv recordings")
    path = Path(path)
    with _open(av, path) as container:
        stream, md = _depth_stream(container, path)
        W, H = stream.codec_context.width, stream.codec_context.height
        mode = _mode_for(md.get("K4A_DEPTH_MODE"), W, H, path)
        distortion = None
        if camera is None:
            camera, distortion = depth_camera_from_calibration(_calibration(container, path), mode, path)
        tags = {k: v for k, v in container.metadata.items() if k.startswith("K4A_")}
        offset_us = int(tags.get("K4A_START_OFFSET_NS", "0") or 0) / 1000.0
        frames, stamps, bad = FrameStore((H, W)), [], {}
        try:
            for packet in container.demux(stream):
                if packet.size == 0 or packet.pts is None:
                    continue  # the demuxer's end-of-stream flush packet
                data = bytes(packet)
                t = float(packet.pts * packet.time_base) + offset_us * 1e-6
                if len(data) != W * H * 2:
                    bad[len(stamps)] = f"depth block has {len(data)} bytes, expected {W}x{H}x2 = {W * H * 2}"
                    frames.append(np.zeros((H, W), np.uint16))
                else:
                    frames.append(np.frombuffer(data, ">u2").reshape(H, W))
                stamps.append(t)
        except (av.FFmpegError, OSError) as exc:
            if not stamps:
                raise DataFileError(path, f"no depth frame could be read ({exc})") from None
            log.warning("%s: reading stopped after %d depth frames (%s)", path, len(stamps), exc)
    if not stamps:
        raise DataFileError(path, "the recording holds no depth frames")
    ts = np.round(np.asarray(stamps) * 1e6) / 1e6  # microsecond device clock
    keep = increasing(ts)
    frames.keep(keep)
    meta = {"device": "Azure Kinect", "depth_mode": mode, "tags": tags, "distortion": distortion,
            "bad_frames": {int(np.cumsum(keep)[i] - 1): p for i, p in bad.items() if keep[i]}}
    return _MkvSequence(path, camera, frames, ts[keep], 0.001, meta)


class _MkvSequence(RecordedSequence):
    """A decoded .mkv; frames whose block was damaged raise FrameError ("truncated")."""

    def depth(self, index: int):
        from ..input_checks import FrameError

        i = self._index(int(index))
        problem = self.metadata["bad_frames"].get(i)
        if problem is not None:
            raise FrameError(self.source, f"frame {i}: {problem}", "truncated", i)
        return super().depth(i)

"""Intel RealSense recordings through pyrealsense2's playback (extra ``realsense``).

Current librealsense (2.56+) records ROS2 ``.db3`` files; older versions wrote ROS1
``.bag`` files, which playback also opens where the installed librealsense still reads them.
The depth stream's intrinsics (fx, fy, ppx, ppy; librealsense's pixel convention is
OpenCV's) and the depth sensor's depth units come from the recording; timestamps are the
frames' device timestamps in seconds. Frames are decoded once, in order, without real-time
pacing (nothing is dropped), into a temporary file (:class:`~._common.FrameStore`).

:func:`write_realsense_recording` writes depth frames into a recording through
``rs.software_device`` and ``rs.recorder`` (what the tests use; any librealsense tool opens it).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from ...errors import DataFileError, TorchtrackError
from ..camera import PinholeCamera
from ._common import FrameStore, RecordedSequence, clean_scale, increasing, require

__all__ = ["RECORDING_SUFFIXES", "read_realsense_recording", "write_realsense_recording", "camera_from_intrinsics"]

log = logging.getLogger(__name__)

RECORDING_SUFFIXES = (".bag", ".db3")
_WHAT = "reading RealSense recordings"


def camera_from_intrinsics(intr, name: str = "RealSense") -> PinholeCamera:
    """An ``rs.intrinsics`` -> PinholeCamera (no extrinsics: the pose comes from the depth)."""
    return PinholeCamera(fx=intr.fx, fy=intr.fy, cx=intr.ppx, cy=intr.ppy, width=intr.width,
                         height=intr.height, name=name)


def _check_file(path: Path) -> None:
    if not path.exists():
        raise DataFileError(path, "RealSense recording not found")
    if path.is_dir():
        raise DataFileError(path, "is a folder, expected a RealSense .bag/.db3 recording")
    if path.stat().st_size == 0:
        raise DataFileError(path, "RealSense recording is empty (0 bytes)")
    if path.suffix == ".db3":
        with open(path, "rb") as f:
            if f.read(16) != b"SQLite format 3\x00":
                raise DataFileError(path, "not a RealSense ROS2 recording (a .db3 file is an SQLite database; "
                                          "this one has no SQLite header: corrupt or another format)")


def _depth_sensor(rs, device, path: Path):
    for sensor in device.query_sensors():
        profiles = [p for p in sensor.get_stream_profiles() if p.stream_type() == rs.stream.depth]
        if profiles:
            return sensor, profiles[0].as_video_stream_profile()
    raise DataFileError(path, "the recording has no depth stream")


def read_realsense_recording(path: str | Path, timeout_s: float | None = None) -> RecordedSequence:
    """A RealSense .db3/.bag recording -> :class:`RecordedSequence` (depth metres, intrinsics,
    device timestamps). A file that is not a readable recording raises :class:`DataFileError`
    naming it."""
    rs = require("pyrealsense2", _WHAT)
    path = Path(path)
    _check_file(path)
    try:
        device = rs.context().load_device(str(path))
        playback = device.as_playback()
        playback.set_real_time(False)
        duration = playback.get_duration().total_seconds()
        sensor, profile = _depth_sensor(rs, device, path)
    except RuntimeError as exc:
        raise DataFileError(path, f"not a readable RealSense recording ({exc})") from None
    intr = profile.get_intrinsics()
    try:
        scale = clean_scale(sensor.as_depth_sensor().get_depth_scale())
    except RuntimeError:
        scale = 0.001
        log.warning("%s: no depth units in the recording; assuming millimetres", path)
    frames, stamps, numbers = FrameStore((intr.height, intr.width)), [], []
    errors: list[str] = []
    done = threading.Event()

    def on_frame(f) -> None:
        try:
            frames.append(np.asanyarray(f.get_data()))
            stamps.append(f.get_timestamp() / 1000.0)
            numbers.append(f.get_frame_number())
        except Exception as exc:  # noqa: BLE001 - reported after playback, naming the file
            errors.append(str(exc))

    playback.set_status_changed_callback(lambda st: done.set() if st == rs.playback_status.stopped else None)
    try:
        sensor.open(profile)
        sensor.start(on_frame)
        if not done.wait(timeout_s or max(60.0, 10 * duration + 30)):
            raise DataFileError(path, "playback did not finish (the recording may be damaged)")
        time.sleep(0.01)
    except RuntimeError as exc:
        raise DataFileError(path, f"RealSense playback failed ({exc})") from None
    finally:
        _stop(sensor)
    if errors:
        raise DataFileError(path, f"{len(errors)} depth frames could not be decoded ({errors[0]})")
    if not stamps:
        raise DataFileError(path, "the recording holds no depth frames")
    ts = np.asarray(stamps)
    keep = increasing(ts)
    if not keep.all():
        log.warning("%s: %d frames with a repeated or earlier timestamp dropped", path, int((~keep).sum()))
        frames.keep(keep)
    meta = {"device": "RealSense", "frame_numbers": np.asarray(numbers)[keep].tolist(),
            "depth_units_m": scale, "duration_s": duration, "distortion": str(intr.model),
            "distortion_coeffs": list(intr.coeffs)}
    return RecordedSequence(path, camera_from_intrinsics(intr), frames, ts[keep], scale, meta)


def _stop(sensor) -> None:
    for call in (sensor.stop, sensor.close):
        try:
            call()
        except RuntimeError:
            pass


def write_realsense_recording(path: str | Path, depth_units, camera: PinholeCamera, timestamps_s,
                              depth_scale: float = 0.001, fps: int = 30) -> Path:
    """Record depth units (T, H, W) uint16 (0 = no reading; metres = units * depth_scale) with
    ``camera``'s intrinsics and timestamps (T,) seconds into a RealSense recording at ``path``
    (.db3 for librealsense >= 2.56) through ``rs.software_device`` and ``rs.recorder``."""
    rs = require("pyrealsense2", "writing RealSense recordings")
    frames = np.asarray(depth_units)
    if frames.ndim != 3 or frames.dtype != np.uint16 or frames.shape[1:] != camera.shape:
        raise TorchtrackError(f"expected uint16 depth units (T, {camera.height}, {camera.width}), got "
                              f"{frames.dtype} {frames.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    device = rs.software_device()
    sensor = device.add_sensor("Depth")
    profile = sensor.add_video_stream(_video_stream(rs, camera, fps)).as_video_stream_profile()
    sensor.add_read_only_option(rs.option.depth_units, float(depth_scale))
    recorder = rs.recorder(str(path), device)
    sensor.open(profile)
    sensor.start(lambda f: None)
    for i, (d, t) in enumerate(zip(frames, np.asarray(timestamps_s, dtype=np.float64))):
        sensor.on_video_frame(_software_frame(rs, np.ascontiguousarray(d), t, i, profile, depth_scale))
        time.sleep(0.002)  # the recorder writes on its own thread; let it keep up
    sensor.stop()
    sensor.close()
    del recorder  # closing the recorder finishes the file
    return path


def _video_stream(rs, camera: PinholeCamera, fps: int):
    intr = rs.intrinsics()
    intr.width, intr.height = camera.width, camera.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = camera.fx, camera.fy, camera.cx, camera.cy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.fps, vs.bpp, vs.fmt = rs.stream.depth, 0, 0, fps, 2, rs.format.z16
    vs.width, vs.height, vs.intrinsics = camera.width, camera.height, intr
    return vs


def _software_frame(rs, depth: np.ndarray, t: float, number: int, profile, depth_scale: float):
    f = rs.software_video_frame()
    f.pixels, f.stride, f.bpp = depth, 2 * depth.shape[1], 2
    f.timestamp, f.domain, f.frame_number = t * 1000.0, rs.timestamp_domain.hardware_clock, number
    f.profile, f.depth_units = profile, float(depth_scale)
    return f

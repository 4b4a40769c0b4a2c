"""Live capture from a plugged-in camera: ``realsense:`` / ``realsense:SERIAL`` (pyrealsense2,
extra ``realsense``) and ``k4a:`` / ``k4a:N`` (pyk4a over the Azure Kinect Sensor SDK, or
Orbbec's K4A wrapper for a Femto camera).

:class:`LiveSequence` is a :class:`~torchtrack.sensor.depth_io.DepthSequence` of a fixed
number of frames (``max_frames``) that are captured as they are asked for, in order: reading
frame ``i`` waits for the camera's next frame(s). Captured frames are kept in a temporary
file, so the overlay pictures drawn after tracking can read them again. ``timestamps`` holds
the device timestamps of the frames captured so far (NaN for frames still to come).
"""

from __future__ import annotations

import logging
from typing import Callable, NamedTuple

import numpy as np
import torch

from ...errors import TorchtrackError
from ..camera import PinholeCamera
from ..depth_io import DepthSequence, Frame
from ._common import FrameStore, clean_scale, require

__all__ = ["LIVE_PREFIXES", "LiveSequence", "Grabber", "open_live", "parse_live_spec"]

log = logging.getLogger(__name__)

LIVE_PREFIXES = ("realsense:", "k4a:")
DEFAULT_LIVE_FRAMES = 300


class Grabber(NamedTuple):
    """A started camera: ``grab() -> (depth units (H, W) uint16, device timestamp seconds)``,
    ``close()``, its camera (intrinsics) and depth_scale (metres per unit)."""

    grab: Callable[[], tuple[np.ndarray, float]]
    close: Callable[[], None]
    camera: PinholeCamera
    depth_scale: float


class LiveSequence(DepthSequence):
    """``max_frames`` frames of a live camera, captured in order as they are read."""

    def __init__(self, grabber: Grabber, max_frames: int = DEFAULT_LIVE_FRAMES, source: str = "live camera"):
        if max_frames < 1:
            raise TorchtrackError(f"a live capture needs max_frames >= 1, got {max_frames}")
        self.grabber, self.camera, self.source = grabber, grabber.camera, source
        self.depth_scale, self.max_frames = float(grabber.depth_scale), int(max_frames)
        self._frames = FrameStore(self.camera.shape)
        self._stamps = np.full(self.max_frames, np.nan)
        self.metadata = {"device": source}

    def __len__(self) -> int:
        return self.max_frames

    @property
    def timestamps(self) -> np.ndarray:
        return self._stamps

    def _capture_until(self, i: int) -> None:
        while len(self._frames) <= i:
            units, t = self.grabber.grab()
            n = len(self._frames)
            self._frames.append(units)
            self._stamps[n] = t
            if n + 1 == self.max_frames:
                self.close()

    def depth(self, index: int) -> torch.Tensor:
        i = self._index(int(index))
        self._capture_until(i)
        return torch.from_numpy(np.asarray(self._frames[i]).astype(np.float32) * np.float32(self.depth_scale))

    def __getitem__(self, index: int) -> Frame:
        i = self._index(int(index))
        d = self.depth(i)  # capture first: the timestamp is known after
        return Frame(i, float(self._stamps[i]), d)

    def close(self) -> None:
        """Stop the camera (frames captured so far stay readable)."""
        if self.grabber is not None:
            self.grabber.close()
            self.grabber = self.grabber._replace(grab=_closed)

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass


def _closed():
    raise TorchtrackError("the live camera is closed (all max_frames frames were captured)")


def parse_live_spec(spec: str) -> tuple[str, str]:
    """"realsense:" -> ("realsense", ""); "k4a:0" -> ("k4a", "0")."""
    kind, _, which = str(spec).partition(":")
    if f"{kind}:" not in LIVE_PREFIXES:
        raise TorchtrackError(f"unknown live source {spec!r}; use realsense:[SERIAL] or k4a:[INDEX]")
    return kind, which


def open_live(spec: str, max_frames: int | None = None) -> LiveSequence:
    """Start the camera named by ``spec`` (see the module doc) for ``max_frames`` frames."""
    kind, which = parse_live_spec(spec)
    grabber = _realsense(which) if kind == "realsense" else _k4a(which)
    return LiveSequence(grabber, max_frames or DEFAULT_LIVE_FRAMES, source=spec)


def _realsense(serial: str) -> Grabber:
    rs = require("pyrealsense2", "live RealSense capture")
    from .realsense import camera_from_intrinsics

    pipeline, config = rs.pipeline(), rs.config()
    if serial:
        config.enable_device(serial)
    config.enable_stream(rs.stream.depth)
    try:
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise TorchtrackError(f"no RealSense camera could be started for 'realsense:{serial}' ({exc}); is one "
                              "plugged in (USB 3) and is libusb-1.0 installed?") from None
    stream = profile.get_stream(rs.stream.depth).as_video_stream_profile()
    scale = clean_scale(profile.get_device().first_depth_sensor().get_depth_scale())

    def grab():
        f = pipeline.wait_for_frames().get_depth_frame()
        return np.asanyarray(f.get_data()).copy(), f.get_timestamp() / 1000.0

    return Grabber(grab, pipeline.stop, camera_from_intrinsics(stream.get_intrinsics(), "RealSense live"), scale)


def _k4a(index: str) -> Grabber:
    pyk4a = require("pyk4a", "live Azure Kinect capture")
    try:
        device = pyk4a.PyK4A(pyk4a.Config(color_resolution=pyk4a.ColorResolution.OFF,
                                          depth_mode=pyk4a.DepthMode.NFOV_UNBINNED,
                                          synchronized_images_only=False), device_id=int(index or 0))
        device.start()
    except Exception as exc:  # noqa: BLE001 - pyk4a raises its own K4AException types
        raise TorchtrackError(f"no Azure Kinect / Femto camera could be started for 'k4a:{index}' ({exc})") from None
    K = device.calibration.get_camera_matrix(pyk4a.CalibrationType.DEPTH)
    H, W = 576, 640
    camera = PinholeCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=W, height=H, name="Azure Kinect live")

    def grab():
        while True:
            cap = device.get_capture()
            if cap.depth is not None:
                return np.asarray(cap.depth, np.uint16), cap.depth_timestamp_usec / 1e6

    return Grabber(grab, device.stop, camera, 0.001)

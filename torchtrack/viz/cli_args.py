"""The ``--rerun`` / ``--rerun-spawn`` options of the commands that track (``track``, ``demo``)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

log = logging.getLogger(__name__)

#: {"frames", "seconds"} of the last closed StreamLogger: the logging's own cost (benchmarks).
LAST_RUN: dict = {}


def add_rerun_arguments(p) -> None:
    p.add_argument("--rerun", type=Path, default=None, metavar="OUT.rrd",
                   help="also write a Rerun recording (depth, point cloud, skeleton, mesh, confidence on the "
                        "recording's timeline); open it with `rerun OUT.rrd` (extra: torchtrack[viewer])")
    p.add_argument("--rerun-spawn", action="store_true", help="open the Rerun viewer and stream to it live")
    p.add_argument("--rerun-mesh-every", type=int, default=10, metavar="N",
                   help="log the tracked mesh every N frames in the Rerun output (0: never; default 10)")


def open_rerun(args, seq, model, bones):
    """A :class:`~torchtrack.viz.RerunLogger` for the options in ``args``; None without them."""
    path, spawn = getattr(args, "rerun", None), getattr(args, "rerun_spawn", False)
    if path is None and not spawn:
        return None
    from ..errors import TorchtrackError
    from .rerun_log import RerunConfig

    every = getattr(args, "rerun_mesh_every", 10)
    if every < 0:
        raise TorchtrackError(f"--rerun-mesh-every must be >= 0, got {every}")
    return StreamLogger(seq.camera, model.faces, bones, path, spawn, RerunConfig(mesh_every=every))


class StreamLogger:
    """A RerunLogger fed with the rows of ``torchtrack track`` (re-reading the frame's depth)."""

    def __init__(self, camera, faces, bones, path, spawn, config):
        from .rerun_log import RerunLogger

        self.logger = RerunLogger(camera, faces, bones, path=path, spawn=spawn, config=config)
        self.seconds, self.frames = 0.0, 0

    def log_row(self, seq, row, result) -> None:
        from ..sensor.depth_io import FrameError

        t0 = time.perf_counter()
        try:
            depth = seq[row.frame].depth
        except FrameError:
            depth = None
        self.logger.log_frame(row.frame, row.time, depth, result, row.lost_reason)
        self.seconds += time.perf_counter() - t0
        self.frames += 1

    def close(self) -> None:
        t0 = time.perf_counter()
        path = self.logger.close()
        self.seconds += time.perf_counter() - t0
        LAST_RUN.update(frames=self.frames, seconds=self.seconds)
        log.info("rerun: %d frames logged, %.1f ms per frame", self.frames, 1000 * self.seconds / max(self.frames, 1))
        if path is not None:
            log.info("wrote %s (open it with: rerun %s)", path, path)

"""3D viewing of tracking results: Rerun recordings (extra ``viewer``: rerun-sdk, Python >= 3.11).

:class:`RerunLogger` logs, per frame, the depth image (under a pinhole camera placed at the
camera pose), the foreground point cloud, the skeleton (joints and bones), the tracked mesh
every N frames, and the confidence and lost state, on the timelines ``frame`` and ``time``
(the recording's timestamps, seconds). It writes an .rrd file (open it with ``rerun out.rrd``)
or streams to a viewer it spawns.
"""

from .rerun_log import RerunConfig, RerunLogger, foreground_points

__all__ = ["RerunConfig", "RerunLogger", "foreground_points"]

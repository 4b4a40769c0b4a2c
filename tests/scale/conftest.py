"""Fixtures for the scale-out tests: a local Ray with two CPUs, started once and shut down after."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command name) of the live child processes of ``pid`` (from /proc; [] elsewhere)."""
    out = []
    for d in Path("/proc").glob("[0-9]*"):
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        name, rest = stat[stat.index("(") + 1:stat.rindex(")")], stat[stat.rindex(")") + 2:].split()
        if int(rest[1]) == pid and rest[0] != "Z":
            out.append((int(d.name), name))
    return out


@pytest.fixture(scope="session")
def local_ray():
    """Ray on this machine with num_cpus=2 and no dashboard; shut down at the end of the session,
    checking that none of the processes it started is left behind."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'torchtrack[ray]'; CI installs it)")
    if ray.is_initialized():
        ray.shutdown()
    before = {p for p, _ in _children(os.getpid())}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()
        deadline = time.monotonic() + 20.0
        while (left := [c for c in _children(os.getpid()) if c[0] not in before]) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not left, f"Ray left processes behind: {left}"

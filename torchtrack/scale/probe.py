"""Trivial tasks: an executor's per-task overhead (``scripts/bench_scale.py``) and its failure handling
(tests). They live in the package so that every Ray worker can import them."""

from __future__ import annotations

import os
import time
from pathlib import Path

from ..errors import TorchtrackError
from ..io_utils import atomic_write_text
from .executor import Task

FUNCTION = "torchtrack.scale.probe:probe_task"


def probe_task(out: str, value: int, seconds: float = 0.0, fail: bool = False, crash: bool = False,
               progress: bool = False) -> dict:
    """Sleep ``seconds``, then write ``value`` squared into ``out`` and return it with the process id
    and the torch threads the task ran on; ``fail`` raises (a bad input), ``crash`` kills the
    worker process (as an out-of-memory kill would)."""
    if crash:
        os._exit(3)
    if fail:
        raise TorchtrackError(f"probe input {value} is bad (asked to fail)")
    import torch

    time.sleep(seconds)
    atomic_write_text(out, f"{value * value}\n")
    return {"value": value, "square": value * value, "pid": os.getpid(), "torch_threads": torch.get_num_threads(),
            "outputs": [out]}


def probe_tasks(folder: str | Path, values, seconds: float = 0.0, fail=(), crash=()) -> list[Task]:
    """One probe task per value, writing ``folder/probe_<value>.txt``."""
    folder = Path(folder)
    return [Task(f"probe_{v}", FUNCTION, {"out": str(folder / f"probe_{v}.txt"), "value": v, "seconds": seconds,
                                          "fail": v in fail, "crash": v in crash},
                 str(folder / f"probe_{v}.json"), f"probe value {v}") for v in values]

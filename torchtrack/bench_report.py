"""Shared helpers for ``scripts/bench_*.py``: timing, machine info, table and JSON output."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import torch

from .io_utils import atomic_write_text
from .runtime import keep_freed_memory

# Benchmarks measure steady-state speed: keep freed memory for reuse (see torchtrack.runtime).
keep_freed_memory()

BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"


def machine_info() -> dict:
    """Platform, CPU count, torch version and threads, CUDA device if any."""
    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "load_average_1min": os.getloadavg()[0]}
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def time_ms(fn: Callable[[], object], repeats: int = 20, warmup: int = 3, device: str = "cpu") -> float:
    """Median wall time of ``fn`` in milliseconds (synchronising CUDA when used)."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2]


def print_table(rows: Sequence[dict], columns: Sequence[str]) -> None:
    """Print rows as an aligned plain-text table."""
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))


def write_json(stage: str, results: dict, out: str | os.PathLike | None = None) -> Path:
    """Write ``bench/<stage>.json`` (atomically) with the results, machine and command."""
    path = Path(out) if out else BENCH_DIR / f"{stage}.json"
    doc = {"stage": stage, "command": " ".join([Path(sys.executable).name, *sys.argv]),
           "machine": machine_info(), "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "results": results}
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")
    return path


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)

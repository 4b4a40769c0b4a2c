"""Process-level settings for speed on the CPU.

glibc hands every freed block above ``M_MMAP_THRESHOLD`` (128 KiB by default, adapted
upwards to at most 32 MiB) back to the kernel, so the large temporaries of
batched tensor code are page-faulted in afresh on every call. Raising the
thresholds keeps freed memory in the process for reuse. The CLI and benchmark
scripts call :func:`keep_freed_memory`; a library import changes nothing.

:func:`torch_threads` runs a block with a given number of torch intra-op threads:
the fit and the tracker are many small tensor operations, and on a shared 2-core
machine a second OpenMP thread mostly waits for the first (measured 5-20x slower
under load), so they default to one thread.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import torch

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Ask glibc malloc to keep freed blocks up to ``threshold_bytes``; False where not glibc."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(threshold_bytes)) == 1
        ok &= libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2 * threshold_bytes - 1)) == 1
    except (OSError, AttributeError):
        return False
    log.debug("malloc keeps freed blocks up to %d bytes: %s", threshold_bytes, ok)
    return bool(ok)


@contextmanager
def torch_threads(num: int | None) -> Iterator[None]:
    """Run a block with ``num`` torch intra-op threads and as many OpenCV threads (when OpenCV is
    loaded), then restore the settings (None: no change)."""
    cv2 = sys.modules.get("cv2")
    before = torch.get_num_threads()
    cv_before = cv2.getNumThreads() if cv2 is not None else None
    if num is None or (num == before and cv_before in (None, num)):
        yield
        return
    torch.set_num_threads(num)
    if cv2 is not None:
        cv2.setNumThreads(num)
    try:
        yield
    finally:
        torch.set_num_threads(before)
        if cv2 is not None:
            cv2.setNumThreads(cv_before)

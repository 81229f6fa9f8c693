"""Keep freed tensor memory in the process instead of handing it back to the kernel.

glibc serves every allocation above its mmap threshold (128 KiB, raised dynamically up to
32 MiB) with a fresh ``mmap`` and returns it with ``munmap`` on free, so a CPU training step
that allocates and frees the same activation buffers each step page-faults them in again
every time: on the 2-core development machine a third of a stage-1 step was kernel time.
Raising the mmap threshold and the trim threshold once, at the start of a run, keeps those
buffers in the heap: the stage-1 model step went from 86 to 120 samples/s and the stage-2 one
from 46 to 57 (``benchmarks/learn_throughput.py --allocator default|keep``). Only speed changes; every computed number is the same.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

logger = logging.getLogger(__name__)

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
#: glibc's largest mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 1 << 30
TOP_PAD = 64 << 20

_done: dict | None = None


def keep_freed_memory() -> dict:
    """Set glibc's mmap and trim thresholds (once per process); returns what was set, or why
    nothing was (not Linux, not glibc)."""
    global _done
    if _done is not None:
        return _done
    if not sys.platform.startswith("linux"):
        _done = {"applied": False, "reason": f"platform {sys.platform}"}
        return _done
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError) as exc:  # musl and others have no mallopt
        _done = {"applied": False, "reason": f"no glibc mallopt ({exc})"}
        return _done
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = {"mmap_threshold": mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1,
          "trim_threshold": mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1,
          "top_pad": mallopt(_M_TOP_PAD, TOP_PAD) == 1}
    _done = {"applied": all(ok.values()), "set": ok, "mmap_threshold": MMAP_THRESHOLD,
             "trim_threshold": TRIM_THRESHOLD, "top_pad": TOP_PAD}
    logger.debug("allocator: %s", _done)
    return _done

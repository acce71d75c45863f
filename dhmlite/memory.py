"""Keep the memory that large temporaries free inside the process.

A training step makes and drops hundreds of MB of temporaries (ray buffers, dense depth
maps, their gradients). glibc serves every block over its mmap threshold (at most 32 MB)
with a fresh ``mmap`` and returns it on ``free``, so the next step pays a page fault per
4 KiB again: on the 2-core test machine that was 0.8 s of the 5.0 s L_DM step
(``bench/losses.py --allocator glibc`` against the default). :func:`keep_freed_memory`
tells glibc to serve large blocks from its heap and never trim it, so freed memory is
reused. The process's peak memory is then held until it exits (about 1.6x the peak of
the same step without it), which suits the commands that train and evaluate, not a
library imported into someone else's program: the CLI calls it for those commands only,
and ``DHMLITE_KEEP_MEMORY=0`` turns it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_done: bool | None = None


def keep_freed_memory() -> bool:
    """Serve large allocations from the heap and never give it back (glibc only).

    Returns True when it took effect (now or before), False where it does not apply (not
    glibc on Linux, or ``DHMLITE_KEEP_MEMORY=0``). Safe to call more than once.
    """
    global _done
    if _done is not None:
        return _done
    _done = False
    if os.environ.get("DHMLITE_KEEP_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mmap off: blocks come from the heap, which grows by sbrk; trimming off: it never shrinks
    _done = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    return _done

"""Heap settings for processes that move large messages (glibc `mallopt`).

By default glibc serves allocations above a (dynamic) threshold with fresh `mmap`s and
gives freed memory at the top of the heap back to the kernel. A service that receives a
900 KB image 30 times a second then page-faults through ~225 new pages per message, in
its Python `bytes` and in zenoh's Rust buffers alike: measured here, that made the
bus's 900 KB round trip 1.6x the raw one when the two paths alternated message by
message (their allocation patterns differ by one buffer alive at a time). Realtime stacks
do the same thing for the same reason (ROS 2's realtime guidance, PREEMPT_RT apps): keep
the heap, serve large blocks from it, and the steady state allocates no new pages.

`configure()` runs once per process, before the zenoh session opens (`ZenohBus`). It is a
no-op where the C library has no `mallopt` (musl, macOS). The cost: a process keeps its
peak heap instead of returning it to the kernel.
"""

from __future__ import annotations

import ctypes
import logging
import sys

log = logging.getLogger("htd.rtmem")

M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's maximum on 64-bit; larger blocks still mmap
TRIM_THRESHOLD = 512 * 1024 * 1024
TOP_PAD = 16 * 1024 * 1024

_done: bool | None = None


def configure() -> bool:
    """Apply the heap settings (once); True if the C library took them all."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        log.debug("no mallopt in this C library; heap settings left alone")
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    took = [
        mallopt(param, value) == 1
        for param, value in (
            (M_MMAP_THRESHOLD, MMAP_THRESHOLD),
            (M_TRIM_THRESHOLD, TRIM_THRESHOLD),
            (M_TOP_PAD, TOP_PAD),
        )
    ]
    if not all(took):
        log.warning("mallopt refused a heap setting; large messages may page-fault")
    _done = all(took)
    return _done

"""What a slipgrip process arranges for itself, whatever it runs (a service, the router).

- ``enable_stack_dumps()``: ``kill -USR2 PID`` writes every thread's stack.
- ``libc_malloc_trim()``: the C library's ``malloc_trim``, to hand freed memory back.
- ``pin_malloc_thresholds()``: keep glibc from raising the thresholds past which it
  keeps freed memory (the recorder calls it).

Both the runtime (every service) and the transport's router use them, so they
live below both: this module imports nothing of the project.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import faulthandler
import os
import signal
import time
from collections.abc import Callable

STACK_DUMP_SIGNAL = signal.SIGUSR2


def enable_stack_dumps() -> None:
    """From now on ``kill -USR2 PID`` writes the Python stack of every thread to
    stderr (a service's log), even when the interpreter is stuck: how a process
    that does not stop is diagnosed (``slipgrip up`` and the tests send it before
    they escalate). Safe to call more than once."""
    faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True)


def _libc() -> ctypes.CDLL:
    """The C library (raises OSError where it cannot be loaded)."""
    return ctypes.CDLL(ctypes.util.find_library("c"))


def libc_malloc_trim() -> Callable[[int], int] | None:
    """The C library's ``malloc_trim(pad)`` (glibc), or None where there is none.
    ``malloc_trim(0)`` returns the free pages of every malloc arena to the system."""
    try:
        trim = _libc().malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


# mallopt(3) parameters (glibc's malloc.h) and the value both thresholds start at
# (malloc.c: DEFAULT_TRIM_THRESHOLD, DEFAULT_MMAP_THRESHOLD_MIN)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
GLIBC_DEFAULT_THRESHOLD_BYTES = 128 * 1024


def pin_malloc_thresholds() -> bool:
    """Keep glibc's trim and mmap thresholds at the values they start at (128 KiB)
    for the rest of the process, instead of letting glibc raise them; False (nothing
    done) where the C library has no ``mallopt`` (not glibc).

    Why (issue 14, docs/faults.md "Soak"): glibc raises its mmap
    threshold to the size of any mmap'd block that is freed (up to 32 MiB) and its
    trim threshold to twice that. The recorder's chunk buffers (about 1 MiB at 0.5 s
    chunks, up to the 4 MiB bound after a stall) are such blocks; after one is freed, blocks up to that size come from the
    arenas, and a thread arena keeps up to the trim threshold free at its top.
    ``malloc_trim(0)`` (``libc_malloc_trim``, the runtime's ``trim_memory_when_idle``) gives back the main arena's top
    and the free pages of every arena's bins, but never a thread arena's top
    (glibc's ``mtrim``): the recorder's RSS went up in steps, a larger chunk each
    time, and stayed. Setting either threshold turns the raising off (mallopt(3));
    then a block over 128 KiB is mmap'd on its own and unmapped when freed, and a
    thread arena gives back its top beyond 128 KiB at the free that grows it. The
    cost is an mmap and a munmap per such block: a few a second at the soak's rates
    (a chunk buffer or two, the compressed chunk), one per frame for frames over
    128 KiB.
    """
    try:
        mallopt = _libc().mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(
        mallopt(_M_MMAP_THRESHOLD, GLIBC_DEFAULT_THRESHOLD_BYTES)
        and mallopt(_M_TRIM_THRESHOLD, GLIBC_DEFAULT_THRESHOLD_BYTES)
    )


__all__ = ["STACK_DUMP_SIGNAL", "enable_stack_dumps", "libc_malloc_trim", "pin_malloc_thresholds"]


def process_age_s() -> float | None:
    """Seconds since this process started (Linux: /proc/self/stat's start time, in clock
    ticks of the boot clock), or None where that cannot be read."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, the start time
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None

"""What a slipgrip process arranges for itself, whatever it runs (a service, the router).

- ``enable_stack_dumps()``: ``kill -USR2 PID`` writes every thread's stack.
- ``libc_malloc_trim()``: the C library's ``malloc_trim``, to hand freed memory back.

Both the runtime (every service) and the transport's router use them, so they
live below both: this module imports nothing of the project.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import faulthandler
import signal
from collections.abc import Callable

STACK_DUMP_SIGNAL = signal.SIGUSR2


def enable_stack_dumps() -> None:
    """From now on ``kill -USR2 PID`` writes the Python stack of every thread to
    stderr (a service's log), even when the interpreter is stuck: how a process
    that does not stop is diagnosed (``slipgrip up`` and the tests send it before
    they escalate). Safe to call more than once."""
    faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True)


def libc_malloc_trim() -> Callable[[int], int] | None:
    """The C library's ``malloc_trim(pad)`` (glibc), or None where there is none.
    ``malloc_trim(0)`` returns the free pages of every malloc arena to the system."""
    try:
        trim = ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


__all__ = ["STACK_DUMP_SIGNAL", "enable_stack_dumps", "libc_malloc_trim"]

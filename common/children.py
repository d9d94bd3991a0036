"""Child processes that do not outlive their parent, and a stop flag for signal handlers.

``die_with_parent()`` is the ``preexec_fn`` for ``subprocess.Popen``: on Linux the
child gets SIGTERM when the thread that started it dies, however it dies (SIGKILL
included), so a launcher or a test killed hard leaves no service or CAN bus behind.
It is None where that cannot be arranged safely: off Linux, and off the main
thread (PDEATHSIG follows the parent *thread*, and a short-lived thread would take
the child with it).
"""

from __future__ import annotations

import ctypes
import signal
import threading
import time
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


def _find_prctl() -> Callable[..., int] | None:
    try:
        prctl: Callable[..., int] = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux
        return None
    return prctl


# Looked up here, in the parent: the child of a threaded process (zenoh's threads)
# must not load libraries between fork and exec.
_PRCTL = _find_prctl()


def _set_pdeathsig() -> None:
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def die_with_parent() -> Callable[[], None] | None:
    """The ``preexec_fn`` that makes a child get SIGTERM when this thread dies, or None."""
    if _PRCTL is None or threading.current_thread() is not threading.main_thread():
        return None
    return _set_pdeathsig


class StopRequest:
    """A stop flag a signal handler may set: ``set()`` takes no lock.

    ``threading.Event.set()`` does, the lock of the Event's condition; a handler runs
    on the main thread between two bytecodes, and when that thread was inside the
    same Event's ``wait()`` holding that lock, the handler waits for itself for ever
    (seen in the test wrench publisher's SIGINT handler, by its stack dump; the
    router had the same handler and once did not stop).
    ``wait`` polls the flag every ``poll_s``: a stop is seen that much later.
    """

    def __init__(self, poll_s: float = 0.05) -> None:
        self._requested = False
        self._poll_s = poll_s

    def set(self) -> None:
        self._requested = True

    def is_set(self) -> bool:
        return self._requested

    def wait(self, timeout_s: float) -> bool:
        """True once set, False after ``timeout_s`` without it."""
        deadline = time.monotonic() + timeout_s
        while not self._requested:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            time.sleep(min(self._poll_s, remaining))
        return True

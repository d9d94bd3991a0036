"""Child processes that do not outlive their parent.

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

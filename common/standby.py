"""``python -m common.standby MODULE [ARG ...]``: a process started ahead of need, its
imports done, that becomes ``python -m MODULE ARG ...`` when told to.

Why: a restarted service spends most of its start-up importing (the estimator: numpy,
OpenCV, numba and its cached kernels, about 1 s of CPU of the 1.2-1.6 s to its first
valid estimate). On a machine the rest of the rig keeps busy it gets that CPU at 15-25 %
of a core, so its estimates came back 5-9 s after a kill instead of within 2 s
(docs/faults.md, the estimator's restart). A standby pays the imports while nothing is
wrong; the restart then costs only what ``main`` does.

The protocol, with the launcher (``services.launcher.ProcessGroup.start_standby``):

1. The standby imports ``MODULE`` the way ``-m`` would find it (a package's
   ``__main__``) without running it: every ``__main__`` of ours guards its ``main()``
   with ``if __name__ == "__main__"``. It writes ``STANDBY_READY`` and a newline to its
   stdout (the service's log) and waits on its stdin.
2. A line ``go`` on stdin: the standby runs ``MODULE`` as ``__main__`` with
   ``sys.argv = [MODULE, *ARGS]`` (``runpy``, as ``-m`` does), in this process, so the pid
   the launcher holds is the service's. Its stdin becomes ``/dev/null``, as a service's
   is. ``SLIPGRIP_STANDBY_WOKEN`` in its environment holds the boot-clock time and the
   CPU time of the wake-up (``woken_since``), so a service can tell its start-up time
   from its time in standby.
3. End of file on stdin (the launcher closed it or died) or any other line: it exits 0
   without running anything. SIGTERM ends it as it ends any process (nothing to clean).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import runpy
import sys
import time

STANDBY_READY = "standby: imports done, waiting"
WOKEN_ENV = "SLIPGRIP_STANDBY_WOKEN"
GO = b"go"


def _module_to_import(module: str) -> str:
    """What ``python -m module`` executes: ``module.__main__`` for a package."""
    try:
        spec = importlib.util.find_spec(module)
    except ModuleNotFoundError:  # a parent package missing
        spec = None
    if spec is None:
        raise SystemExit(f"standby: no module named {module!r}")
    return f"{module}.__main__" if spec.submodule_search_locations is not None else module


def woken_since() -> tuple[float, float] | None:
    """``(seconds, CPU seconds)`` since this process was woken from standby, or None
    if it was not started as a standby."""
    value = os.environ.get(WOKEN_ENV)
    if not value:
        return None
    try:
        boot_s, cpu_s = (float(part) for part in value.split(","))
    except ValueError:
        return None
    return time.clock_gettime(time.CLOCK_BOOTTIME) - boot_s, time.process_time() - cpu_s


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: python -m common.standby MODULE [ARG ...]", file=sys.stderr)
        return 2
    module, args = argv[0], argv[1:]
    imported = _module_to_import(module)
    importlib.import_module(imported)
    # what it imported stays; the module itself runs afresh as __main__, as -m runs it
    # (runpy warns of a __main__ module already imported)
    del sys.modules[imported]
    print(STANDBY_READY, flush=True)
    line = sys.stdin.buffer.readline()
    if line.strip() != GO:
        return 0  # the launcher let it go unused
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    os.environ[WOKEN_ENV] = f"{time.clock_gettime(time.CLOCK_BOOTTIME)!r},{time.process_time()!r}"
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

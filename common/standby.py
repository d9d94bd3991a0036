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

A standby holds the code it imported. If a source file of those imports, outside the
interpreter's own prefixes (so the project's code, not the installed libraries), has
changed on disk by the time of the ``go``, the standby says so and execs
``python -m MODULE ARG ...`` instead: a cold start with the new code, in the same
process (the pid the launcher holds stays the service's), rather than the old modules
under a new ``__main__``.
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


def _own_sources() -> dict[str, int]:
    """``st_mtime_ns`` of the source of every imported module outside the interpreter's
    prefixes (its standard library and the installed packages)."""
    prefixes = tuple({os.path.join(os.path.realpath(p), "") for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)})
    sources = {}
    for mod in list(sys.modules.values()):
        path = getattr(mod, "__file__", None)
        if not isinstance(path, str):
            continue
        path = os.path.realpath(path)
        if path.startswith(prefixes):
            continue
        try:
            sources[path] = os.stat(path).st_mtime_ns
        except OSError:
            continue
    return sources


def _changed(sources: dict[str, int]) -> str | None:
    """The first of ``sources`` that is no longer as it was (changed or gone), or None."""
    for path, mtime_ns in sources.items():
        try:
            if os.stat(path).st_mtime_ns != mtime_ns:
                return path
        except OSError:
            return path
    return None


def _cold_command(module: str, args: list[str]) -> list[str]:
    """This interpreter with its own flags (``-u``, ``-X``...), running ``-m module args``."""
    orig = list(getattr(sys, "orig_argv", None) or [sys.executable])
    flags = orig[1:orig.index("-m")] if "-m" in orig else []
    return [sys.executable, *flags, "-m", module, *args]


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
    sources = _own_sources()
    print(STANDBY_READY, flush=True)
    line = sys.stdin.buffer.readline()
    if line.strip() != GO:
        return 0  # the launcher let it go unused
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    os.environ[WOKEN_ENV] = f"{time.clock_gettime(time.CLOCK_BOOTTIME)!r},{time.process_time()!r}"
    stale = _changed(sources)
    if stale is not None:
        print(f"standby: {stale} changed on disk since the standby's imports: starting {module} afresh",
              flush=True)
        os.execv(sys.executable, _cold_command(module, args))
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

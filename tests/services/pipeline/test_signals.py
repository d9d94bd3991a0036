"""SIGINT and SIGTERM stop the estimator, the controller and the camera cleanly.

All three run on one rig with frames flowing (the camera loops a few rendered frames,
the estimator estimates them, the controller commands), then each gets the signal at
once: each must exit 0 within STOP_BOUND_S (the acceptance bound; a hang detector, the
measured times are printed).
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.runtime import STACK_DUMP_SIGNAL
from tests.conftest import ProcessManager, wait_until
from tests.services.pipeline import case
from tests.services.pipeline.test_processes import AliveWatcher, service_args

STOP_BOUND_S = 2.0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_each_service_exits_0_on_the_signal(
    sig: signal.Signals, processes: ProcessManager, zenoh_router: str,
    open_session: Callable[..., zenoh.Session], rig_name: str, tmp_path: Path,
) -> None:
    case.write_frames(tmp_path / "frames", 12)
    session = open_session(connect=[zenoh_router])
    watcher = AliveWatcher(session, rig_name)
    slips: list[bytes] = []
    session.declare_subscriber(keys.full_key(rig_name, keys.SLIP), lambda s: slips.append(s.payload.to_bytes()))
    procs = {
        "estimator": processes.python(*service_args("services.estimator", rig_name, zenoh_router),
                                      name="estimator"),
        "controller": processes.python(*service_args("services.controller", rig_name, zenoh_router),
                                       name="controller"),
    }
    watcher.wait(procs, procs.values())
    procs["camera"] = processes.python(
        *service_args("services.camera", rig_name, zenoh_router, "--source", "file", "--loop",
                      "--path", str(tmp_path / "frames"), "--fps", "30"), name="camera")
    watcher.wait(procs, procs.values())
    wait_until(lambda: len(slips) > 12, 10.0, what="estimates flowing")  # past the template

    sent_ns = time.monotonic_ns()
    for proc in procs.values():
        proc.popen.send_signal(sig)
    took_s: dict[str, float] = {}
    codes: dict[str, int | None] = {}
    for name, proc in procs.items():
        remaining_s = STOP_BOUND_S - (time.monotonic_ns() - sent_ns) / 1e9
        try:
            codes[name] = proc.wait(max(remaining_s, 0.0))
            took_s[name] = (time.monotonic_ns() - sent_ns) / 1e9
        except subprocess.TimeoutExpired:
            codes[name] = None
    print(f"{sig.name}: exit within {took_s}")
    hung = {n: procs[n].output()[-2000:] for n, c in codes.items() if c is None}
    for name in hung:
        procs[name].kill()
    assert not hung, f"still running {STOP_BOUND_S} s after {sig.name}: {hung}"
    assert codes == dict.fromkeys(procs, 0), {n: procs[n].output()[-2000:] for n in procs}
    for name, proc in procs.items():
        assert "Traceback" not in proc.output(), (name, proc.output())


def test_sigusr2_writes_every_threads_stack_to_the_log_and_the_service_runs_on(
    processes: ProcessManager, zenoh_router: str, open_session: Callable[..., zenoh.Session], rig_name: str,
) -> None:
    """How a service that does not stop is diagnosed (slipgrip up and the tests send it)."""
    watcher = AliveWatcher(open_session(connect=[zenoh_router]), rig_name)
    proc = processes.python(*service_args("services.controller", rig_name, zenoh_router), name="controller")
    watcher.wait(["controller"], [proc])
    proc.popen.send_signal(STACK_DUMP_SIGNAL)
    wait_until(lambda: "Current thread" in proc.output() or "Thread 0x" in proc.output(), 5.0,
               what="the stack dump in the log")
    out = proc.output()
    assert "in run" in out and "common/runtime/zenoh.py" in out, out  # the service thread, in its loop
    assert proc.alive
    assert proc.stop(signal.SIGINT) == 0, proc.output()

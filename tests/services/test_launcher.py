"""ProcessGroup and ``slipgrip up``: real processes, a real router, real liveliness tokens.

Run as a module (``python -m tests.services.test_launcher --stubborn``) this file is
also a program that ignores SIGINT, for the escalation test.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from common.messages import Status, decode
from services.launcher import ProcessGroup, ServiceStartError

SELF_MODULE = "tests.services.test_launcher"


def _pids_gone(group_codes: dict[str, int | None], group: ProcessGroup) -> None:
    for name in group_codes:
        assert group.process(name).poll() is not None, f"{name} still running"


def test_group_starts_services_waits_for_tokens_and_stops_them_cleanly(
    tmp_path: Path, rig_name: str
) -> None:
    with ProcessGroup(rig=rig_name, log_dir=tmp_path) as group:
        endpoint = group.start_router()
        assert endpoint.startswith("tcp/127.0.0.1:")
        group.start("estimator", "services.estimator", [])
        group.start("controller", "services.controller", [])
        group.wait_alive(["estimator", "controller"], timeout_s=30)
        assert {"estimator", "controller"} <= group.alive()

        statuses: list[Status] = []
        got = threading.Event()

        def on_status(sample: object) -> None:
            statuses.append(decode(sample.payload.to_bytes(), Status))  # type: ignore[attr-defined]
            got.set()

        sub = group.session.declare_subscriber(f"slipgrip/{rig_name}/estimator/status", on_status)
        assert got.wait(10), "no Status of the estimator through the group's session"
        sub.undeclare()
        assert statuses[0].service == "estimator"

        codes = group.stop_all()
        assert codes == {"router": 0, "estimator": 0, "controller": 0}
        _pids_gone(codes, group)
        assert (tmp_path / "estimator.log").read_text()  # its output went to its log


def test_a_service_dying_at_start_up_is_named_with_its_exit_code_and_log(
    tmp_path: Path, rig_name: str
) -> None:
    with ProcessGroup(rig=rig_name, log_dir=tmp_path) as group:
        group.start("estimator", "services.estimator", ["--no-such-flag"])
        with pytest.raises(ServiceStartError) as info:
            group.wait_alive(["estimator"], timeout_s=30)
    text = str(info.value)
    assert "estimator" in text
    assert "exited with code 2" in text
    assert "--no-such-flag" in text  # argparse's complaint, from the log tail


def test_wait_alive_times_out_naming_the_missing_service_and_its_log(
    tmp_path: Path, rig_name: str
) -> None:
    with ProcessGroup(rig=rig_name, log_dir=tmp_path) as group:
        can = group.can_server("can0")
        group.start("board", "services.force.simulated", can.args, zenoh=False)
        group.wait_log("board", "simulated Net CAN OEM board", timeout_s=30)
        with pytest.raises(ServiceStartError) as info:
            group.wait_alive(["board"], timeout_s=1.0)  # a CAN simulator has no token
        assert group.process("board").poll() is None
    text = str(info.value)
    assert "not alive after 1.0 s: board" in text
    assert "simulated Net CAN OEM board" in text  # the tail of its log
    assert group.process("board").poll() == 0  # SIGINT at the end of the with


def test_an_exception_in_the_with_leaves_no_process(tmp_path: Path, rig_name: str) -> None:
    with pytest.raises(KeyError), ProcessGroup(rig=rig_name, log_dir=tmp_path) as group:
        group.start("controller", "services.controller", [])
        router = group.process("router")
        controller = group.process("controller")
        raise KeyError("boom")
    assert router.poll() is not None
    assert controller.poll() is not None


def test_a_process_ignoring_sigint_is_terminated(tmp_path: Path, rig_name: str) -> None:
    with ProcessGroup(rig=rig_name, log_dir=tmp_path) as group:
        group.start("stubborn", SELF_MODULE, ["--stubborn"], zenoh=False)
        group.wait_log("stubborn", "ignoring SIGINT", timeout_s=30)
        codes = group.stop_all(timeout_s=0.5)
    assert codes == {"stubborn": -signal.SIGTERM}


def test_temporary_log_dir_is_removed_on_close(rig_name: str) -> None:
    group = ProcessGroup(rig=rig_name)
    log_dir = group.log_dir
    with group:
        group.start("stubborn", SELF_MODULE, ["--stubborn"], zenoh=False)
        group.wait_log("stubborn", "ignoring SIGINT", timeout_s=30)
        assert (log_dir / "stubborn.log").exists()
        group.stop_all(timeout_s=0.5)
    assert not log_dir.exists()


def test_names_must_be_unique(tmp_path: Path, rig_name: str) -> None:
    with ProcessGroup(rig=rig_name, log_dir=tmp_path) as group:
        group.can_server("bus")
        with pytest.raises(ValueError, match="not used yet"):
            group.can_server("bus")
        with pytest.raises(KeyError, match="started: bus"):
            group.process("nothing")


def _stubborn() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    print("ignoring SIGINT", flush=True)
    while True:
        time.sleep(1.0)


if __name__ == "__main__" and "--stubborn" in sys.argv:
    raise SystemExit(_stubborn())

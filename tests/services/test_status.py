"""``slipgrip status`` against real services on a real router, and its table."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.messages import Status
from services.launcher import ProcessGroup
from services.status import RigView, ServiceView, format_table
from tests.conftest import REPO, ProcessManager, find_free_port, wait_until


@pytest.fixture
def running_rig(tmp_path: Path, rig_name: str) -> Iterator[ProcessGroup]:
    """A router with the controller on ``rig_name`` (it publishes with no input)."""
    with ProcessGroup(rig=rig_name, log_dir=tmp_path / "logs") as group:
        group.start("controller", "services.controller", [])
        group.wait_alive(["controller"], timeout_s=30)
        yield group


def _status(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "status", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_status_lists_a_live_service_with_its_rates(running_rig: ProcessGroup) -> None:
    assert running_rig.router is not None
    router = running_rig.router
    # the controller first waits for motor/state before it commands anything (hearing
    # nothing on the bus, 5 x --resume-wait-ms: 5 s), so its rates show after that
    result = wait_until(
        lambda: (r := _status("--rig", running_rig.rig, "--connect", router)).returncode == 0
        and "out:controller/grip" in r.stdout and r,
        30.0, 0.5, "a status with the controller's rates",
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == f"rig {running_rig.rig}: 1 service alive (via {running_rig.router})"
    assert lines[1].split() == ["SERVICE", "ALIVE", "AGE_S", "REJECTED", "RATES_HZ", "LAST_ERROR"]
    row = lines[2].split()
    assert row[:2] == ["controller", "yes"]
    assert row[3] == "0"  # nothing rejected
    assert "out:controller/grip" in result.stdout
    assert "out:motor/current_cmd" in result.stdout
    rate = re.search(r"out:controller/grip ([0-9.]+)", result.stdout)
    assert rate is not None and float(rate.group(1)) > 0


def test_status_of_an_empty_rig_exits_0(running_rig: ProcessGroup) -> None:
    assert running_rig.router is not None
    result = _status("--rig", "nobodyhere", "--connect", running_rig.router, "--wait-s", "0.5")
    assert result.returncode == 0, result.stderr
    assert "rig nobodyhere: 0 services alive" in result.stdout
    assert "no services seen" in result.stdout


def test_status_without_a_router_says_so() -> None:
    result = _status("--connect", f"tcp/127.0.0.1:{find_free_port()}")
    assert result.returncode == 1
    assert "cannot reach" in result.stderr and "router" in result.stderr


def test_status_watch_refreshes_until_sigint(running_rig: ProcessGroup, processes: ProcessManager) -> None:
    assert running_rig.router is not None
    proc = processes.python(
        "-m", "services.cli", "status", "--watch", "--interval-s", "0.2",
        "--rig", running_rig.rig, "--connect", running_rig.router, name="watch",
    )
    wait_until(lambda: proc.output().count(f"rig {running_rig.rig}: 1 service alive") >= 2,
               timeout_s=30, what="two refreshed tables")
    assert proc.stop(signal.SIGINT, timeout_s=10) == 0


def test_table_shows_errors_services_without_status_and_dead_ones() -> None:
    now_ns = 10_000_000_000
    view = RigView(
        "rig0",
        {
            "force": ServiceView(
                "force", True,
                Status(service="force", rates_hz={"out:force/wrench": 500.0}, rejected=2,
                       last_error="F/T sensor timeout"),
                now_ns - 300_000_000, {"out:force/wrench": 500.0},
            ),
            "camera": ServiceView("camera", True),
            "old": ServiceView("old", False, Status(service="old"), now_ns - 5_000_000_000),
        },
    )
    lines = format_table(view, now_ns=now_ns).splitlines()
    assert lines[0] == "rig rig0: 2 services alive"
    assert [line.split()[0] for line in lines[2:]] == ["camera", "force", "old"]
    assert lines[2].split() == ["camera", "yes", "-", "-", "-", "(no", "status", "yet)"]
    assert lines[3].split() == ["force", "yes", "0.3", "2", "out:force/wrench", "500.0", "F/T",
                                "sensor", "timeout"]
    assert lines[4].split() == ["old", "no", "5.0", "0", "-", "-"]

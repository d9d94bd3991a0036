"""A standby (``common.standby``, ``ProcessGroup.start_standby``): real processes. A
restart wakes the standby, which runs the module as ``python -m`` would, with the same
arguments, in the standby's process, its imports not done again; a standby that died is
replaced by a fresh start; stopping the group stops a waiting standby."""

from __future__ import annotations

import os
import signal
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.standby import STANDBY_READY, woken_since
from services.launcher import ProcessGroup
from services.launcher.group import REPO
from tests.conftest import wait_until

_LIB = """\
import os
print(f"lib imported in {os.getpid()}", flush=True)
"""
_MAIN = """\
import os
import signal
import sys

import standby_probe_lib  # noqa: F401  (its import is what a standby does ahead)

from common.standby import woken_since


def main() -> int:
    woken = woken_since()
    print(f"main in {os.getpid()} argv {sys.argv[1:]} stdin {os.readlink('/proc/self/fd/0')} "
          f"standby {woken is not None}", flush=True)
    signal.sigwait({signal.SIGTERM, signal.SIGINT})
    return 0


if __name__ == "__main__":
    sys.exit(main())
"""


@pytest.fixture
def group(tmp_path: Path) -> Iterator[ProcessGroup]:
    (tmp_path / "standby_probe_lib.py").write_text(_LIB)
    (tmp_path / "standby_probe.py").write_text(textwrap.dedent(_MAIN))
    g = ProcessGroup(log_dir=tmp_path / "logs")
    env = {"PYTHONPATH": os.pathsep.join([str(REPO), str(tmp_path)])}
    g.start("probe", "standby_probe", ["--x", "1"], zenoh=False, env=env)
    g.wait_log("probe", "main in")
    yield g
    g.close()


def _log(group: ProcessGroup) -> str:
    return group.log_path("probe").read_text()


def _kill(group: ProcessGroup) -> None:
    group.process("probe").send_signal(signal.SIGKILL)
    wait_until(lambda: group.returncode("probe") is not None, timeout_s=10)


def test_a_restart_wakes_the_standby_which_runs_the_module_without_importing_again(
    group: ProcessGroup,
) -> None:
    standby_pid = group.start_standby("probe")
    assert standby_pid is not None
    assert group.start_standby("probe") is None  # one standby at a time
    wait_until(lambda: STANDBY_READY in _log(group), timeout_s=20)
    assert f"lib imported in {standby_pid}" in _log(group)
    _kill(group)

    assert group.restart("probe", "test") == standby_pid
    expected = f"main in {standby_pid} argv ['--x', '1'] stdin /dev/null standby True"
    wait_until(lambda: expected in _log(group), timeout_s=20)
    log = _log(group)
    assert log.count(f"lib imported in {standby_pid}") == 1  # not imported again
    assert "--- restarted by slipgrip up: test, its standby ---" in log
    assert group.standby("probe") is None  # used up
    assert group.returncode("probe") is None


def test_a_standby_whose_code_changed_on_disk_starts_afresh_in_its_own_process(
    group: ProcessGroup, tmp_path: Path
) -> None:
    standby_pid = group.start_standby("probe")
    assert standby_pid is not None
    wait_until(lambda: STANDBY_READY in _log(group), timeout_s=20)
    lib = tmp_path / "standby_probe_lib.py"
    lib.write_text(_LIB.replace("lib imported", "lib v2 imported"))
    os.utime(lib, ns=(lib.stat().st_atime_ns, lib.stat().st_mtime_ns + 10**9))  # a coarse clock
    _kill(group)

    assert group.restart("probe", "test") == standby_pid
    expected = f"main in {standby_pid} argv ['--x', '1'] stdin /dev/null standby True"
    wait_until(lambda: expected in _log(group), timeout_s=20)
    log = _log(group)
    assert f"standby: {lib} changed on disk since the standby's imports" in log
    assert f"lib v2 imported in {standby_pid}" in log  # the new code, imported afresh
    assert group.returncode("probe") is None


def test_a_dead_standby_gives_way_to_a_fresh_start(group: ProcessGroup) -> None:
    standby_pid = group.start_standby("probe")
    assert standby_pid is not None
    wait_until(lambda: STANDBY_READY in _log(group), timeout_s=20)
    os.kill(standby_pid, signal.SIGKILL)
    _kill(group)

    pid = group.restart("probe", "test")
    assert pid != standby_pid
    wait_until(
        lambda: f"main in {pid} argv ['--x', '1'] stdin /dev/null standby False" in _log(group),
        timeout_s=20,
    )
    assert f"lib imported in {pid}" in _log(group)


def test_stopping_the_group_stops_a_waiting_standby(group: ProcessGroup) -> None:
    assert group.start_standby("probe") is not None
    standby = group.standby("probe")
    assert standby is not None
    wait_until(lambda: STANDBY_READY in _log(group), timeout_s=20)
    codes = group.stop_all()
    assert standby.poll() == 0  # let go by the end of its stdin, nothing run
    assert set(codes) == {"probe"}
    assert "main in" not in _log(group).split(STANDBY_READY, 1)[1]


def test_woken_since_is_none_outside_a_standby() -> None:
    assert woken_since() is None


_BROKEN = """\
import signal
import sys

if sys.argv[0].endswith("standby.py"):  # a standby's import fails; the service itself runs
    raise ImportError("broken in a standby")

if __name__ == "__main__":
    print("main", flush=True)
    signal.sigwait({signal.SIGTERM, signal.SIGINT})
"""


def test_up_gives_up_on_standbys_that_keep_failing_and_says_so_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.launcher import up

    (tmp_path / "broken_probe.py").write_text(_BROKEN)
    monkeypatch.setattr(up, "STANDBY_SETTLE_S", 0.0)
    with ProcessGroup(log_dir=tmp_path / "logs") as g:
        env = {"PYTHONPATH": os.pathsep.join([str(REPO), str(tmp_path)])}
        g.start("probe", "broken_probe", zenoh=False, env=env)
        g.wait_log("probe", "main")
        standbys = up._Standbys(g, ["probe"], {"probe"})
        started: set[int] = set()

        def poll() -> bool:
            standbys.poll({"probe"})
            sb = g.standby("probe")
            if sb is not None:
                started.add(sb.pid)
            return "no more standbys" in capsys.readouterr().out

        wait_until(poll, timeout_s=60, interval_s=0.05)
        for _ in range(20):  # given up: no standby started again, nothing said again
            standbys.poll({"probe"})
        assert "no more standbys" not in capsys.readouterr().out
        assert len(started) == up.STANDBY_MAX_FAILURES
        assert g.returncode("probe") is None  # the service itself runs on

"""ProcessGroup and ``slipgrip up``: real processes, a real router, real liveliness tokens.

Run as a module (``python -m tests.services.test_launcher --stubborn``) this file is
also a program that ignores SIGINT, for the escalation test, and one that exits at
once with a given code (``--exit N``), for the restart policies.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.messages import Status, decode
from common.runtime import enable_stack_dumps
from services import launcher
from services.launcher import (
    ComposeError,
    ComposeService,
    ProcessGroup,
    ServiceStartError,
    compose_services,
    load_compose,
    select_services,
)
from services.supervision import BackOff, RestartPolicy, RestartPolicyError, Supervisor
from tests.conftest import ProcessManager, wait_until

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

        def on_status(sample: zenoh.Sample) -> None:
            statuses.append(decode(sample.payload.to_bytes(), Status))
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


def test_the_router_does_not_take_a_port_someone_else_listens_on(
    tmp_path: Path, rig_name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        taken = squatter.getsockname()[1]
        ports = iter([taken, taken, taken])
        # services.launcher.group is where start_router looks it up
        monkeypatch.setattr(launcher.group, "free_loopback_port", lambda: next(ports))
        with ProcessGroup(rig=rig_name, log_dir=tmp_path) as group, pytest.raises(ServiceStartError) as info:
            group.start_router()
        assert group.names == []  # the failed routers are stopped and forgotten
    assert str(info.value).count(f"tcp/127.0.0.1:{taken}: --- router (exited with code") == 3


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
        log_text = group.log_path("stubborn").read_text()
    assert codes == {"stubborn": -signal.SIGTERM}
    assert "in _stubborn" in log_text, log_text  # its stack, dumped before the SIGTERM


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


def _gone_or_zombie(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def test_services_die_with_a_launcher_killed_by_sigkill(
    processes: ProcessManager, rig_name: str, tmp_path: Path
) -> None:
    script = (
        "import sys, time\n"
        "from services.launcher import ProcessGroup\n"
        f"group = ProcessGroup(rig={rig_name!r}, log_dir={str(tmp_path / 'logs')!r})\n"
        "bus = group.can_server('bus')\n"
        "group.start('controller', 'services.controller', [])\n"
        "group.wait_alive(['controller'], 30)\n"
        "print('pids', group.process('router').pid, group.process('controller').pid, bus.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    launcher_proc = processes.python("-c", script, name="launcher")
    launcher_proc.wait_for_output("pids ", timeout_s=60)
    pids = [int(p) for p in launcher_proc.output().split("pids ")[1].split()[:3]]
    launcher_proc.kill()  # SIGKILL: no stop_all; PR_SET_PDEATHSIG must end them
    try:
        wait_until(lambda: all(_gone_or_zombie(pid) for pid in pids), timeout_s=15,
                   what="router, CAN bus and controller to exit after their launcher was killed")
    finally:
        for pid in pids:  # a failed test must not leave them behind
            if not _gone_or_zombie(pid):
                os.kill(pid, signal.SIGKILL)


# ---------------------------------------------------------------- the YAML subset


def _services(tmp_path: Path, text: str) -> list[ComposeService]:
    path = tmp_path / "compose.yaml"
    path.write_text(text)
    return compose_services(load_compose(path, {}), str(path))


def test_up_reads_what_pyyaml_reads_folded_commands_flow_lists_and_comments(tmp_path: Path) -> None:
    """compose.yaml is PyYAML's: what YAML 1.1 makes of plain scalars (0x7f, 1e3, yes)
    inside a folded command is text, and ``slipgrip up`` passes it on as written."""
    (a, b) = _services(tmp_path, """
# a comment
services:
  a:
    command: >-
      python -m x --base-id 0x7f --rate 1e3 --flag 'a b'
      --on yes
    # a comment: between entries (inside a folded scalar, "#" is text)
    profiles: [sim, real]
    restart: "no"
    labels:
      slipgrip.role: service   # trailing comment
      slipgrip.name: alpha
    depends_on:
      - b
  b:
    command: ["python", "-m", "y", "--base-id", "0x7f"]
    restart: on-failure:2
    labels: ["slipgrip.role=service"]
""")
    assert a == ComposeService("a", "alpha", "service", "x",
                               ("--base-id", "0x7f", "--rate", "1e3", "--flag", "a b", "--on", "yes"),
                               ("sim", "real"), ("b",), restart=RestartPolicy("no"))
    assert (b.module, b.args, b.restart) == ("y", ("--base-id", "0x7f"), RestartPolicy("on-failure", 2))


def test_a_bare_no_is_false_to_yaml_and_still_restart_no(tmp_path: Path) -> None:
    (a,) = _services(tmp_path, "services:\n  a:\n    command: python -m x\n    restart: no\n")
    assert a.restart == RestartPolicy("no")


@pytest.mark.parametrize("item", ["0x7f", "1e3.5", "yes", "12"])
def test_a_command_list_item_yaml_reads_as_no_string_is_refused(tmp_path: Path, item: str) -> None:
    """Unquoted in a list, YAML 1.1 reads 0x7f as 127, yes as true, 12 as an int: a
    command of them is refused with the advice to quote it (docker-compose refuses it
    too), not run with 127 or True in place of what was written. 1e3.5 stays a string."""
    text = f"services:\n  a:\n    command: [python, -m, x, --v, {item}]\n"
    if item == "1e3.5":
        (a,) = _services(tmp_path, text)
        assert a.args == ("--v", "1e3.5")
        return
    with pytest.raises(ComposeError, match=r"service a: command item .* not a string: quote it"):
        _services(tmp_path, text)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("services:\n  a: {command: python -m x\n", "not valid YAML"),
        ("- a\n- b\n", "expected a top-level 'services:' mapping"),
        ("services:\n  a:\n    command: python -m x\n    labels: {slipgrip.role: yes}\n",
         "slipgrip.role 'True'"),
    ],
)
def test_what_up_cannot_run_is_a_compose_error_naming_the_file(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ComposeError, match=message) as err:
        _services(tmp_path, text)
    assert "compose.yaml" in str(err.value)


def test_variables_are_substituted_like_compose(tmp_path: Path) -> None:
    path = tmp_path / "compose.yaml"
    path.write_text(
        "services:\n  a:\n    command: python -m m --rig ${RIG:-rig0} -o ${OUT} --x ${EMPTY-keep} $$HOME $NAME\n"
    )
    data = load_compose(path, {"OUT": "f.mcap", "EMPTY": "", "NAME": "n"})
    assert data["services"] == {"a": {"command": "python -m m --rig rig0 -o f.mcap --x  $HOME n"}}
    services = load_compose(path, {"RIG": "r7"})["services"]
    assert isinstance(services, dict) and "--rig r7 -o  --x keep" in services["a"]["command"]


# ---------------------------------------------------------------- compose.yaml -> a plan


def _plan(profile: str, *wanted: str) -> list[ComposeService]:
    return select_services(compose_services(load_compose(env={})), profile, wanted)


def test_the_sim_profile_starts_router_and_buses_first_and_every_service() -> None:
    plan = _plan("sim")
    names = [s.name for s in plan]
    assert names[0] == "router"
    assert {"can-force", "can-motor"} <= set(names)
    assert set(names) >= {"sim", "camera", "force", "motor", "estimator", "controller", "recorder"}
    assert names.index("sim") < names.index("force") and names.index("sim") < names.index("camera")
    by_name = {s.name: s for s in plan}
    assert by_name["camera"].args[:2] == ("--source", "sim")
    assert "--rig" not in by_name["force"].args and "--connect" not in by_name["force"].args
    assert "ws://127.0.0.1:54701/" in by_name["force"].args


def test_the_real_profile_has_no_rig_and_uses_can0_and_opencv() -> None:
    by_name = {s.name: s for s in _plan("real")}
    assert "sim" not in by_name and "can-force" not in by_name
    assert by_name["camera"].args[:2] == ("--source", "opencv")
    for name in ("force", "motor"):
        assert by_name[name].args[:4] == ("--can-interface", "socketcan", "--can-channel", "can0")


def test_a_subset_pulls_in_what_it_depends_on() -> None:
    assert [s.key for s in _plan("sim", "estimator")] == ["router", "estimator"]
    assert [s.key for s in _plan("sim", "force")] == ["router", "can-force", "can-motor", "sim", "force-sim"]
    assert [s.key for s in _plan("real", "camera")] == ["router", "camera-real"]
    assert [s.key for s in _plan("real", "motor")] == ["router", "force-real", "motor-real"]
    sim_motor = [s.key for s in _plan("sim", "motor")]
    assert sim_motor == ["router", "can-force", "can-motor", "sim", "force-sim", "motor-sim"]


def test_an_unknown_service_or_a_cycle_is_a_compose_error(tmp_path: Path) -> None:
    with pytest.raises(ComposeError, match="no service 'nope' in profile real"):
        _plan("real", "nope")
    with pytest.raises(ComposeError, match="not in profile real"):
        select_services(
            [
                ComposeService("a", "a", "service", "m", (), (), ("b",)),
                ComposeService("b", "b", "service", "m", (), ("sim",), ()),
            ],
            "real",
        )
    path = tmp_path / "c.yaml"
    path.write_text(
        "services:\n  a:\n    command: python -m m\n    depends_on: [b]\n"
        "  b:\n    command: python -m m\n    depends_on: [a]\n"
    )
    with pytest.raises(ComposeError, match="cycle: a -> b -> a"):
        select_services(compose_services(load_compose(path, {})), "sim")
    path.write_text("services:\n  a:\n    command: bash -c true\n")
    with pytest.raises(ComposeError, match="python -m MODULE"):
        compose_services(load_compose(path, {}))


def test_up_list_prints_the_plan(capsys: pytest.CaptureFixture[str]) -> None:
    assert launcher.main(["--list", "--profile", "real", "force"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in out] == ["router", "force-real"]
    assert "python -m services.force --can-interface socketcan --can-channel can0" in out[1]
    assert launcher.main(["--list", "bogus"]) == 2


# ---------------------------------------------------------------- slipgrip up, for real


def _pids(output: str) -> list[int]:
    return [int(pid) for pid in re.findall(r"alive \(pid (\d+)\)", output)]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _run_up(
    processes: ProcessManager,
    tmp_path: Path,
    rig: str,
    *services: str,
    sig: int = signal.SIGINT,
    whole_group: bool = False,
) -> str:
    # the force service's tare store in the test's directory, not ~/.local/state
    env = {"SLIPGRIP_RECORDING": str(tmp_path / "up.mcap"), "XDG_STATE_HOME": str(tmp_path / "state")}
    proc = processes.python(
        "-m", "services.cli", "up", "--profile", "sim", "--rig", rig,
        "--log-dir", str(tmp_path / "logs"), *services, name="up", env=env,
    )
    proc.wait_for_output("all alive", timeout_s=120)
    if whole_group:  # what Ctrl-C at a terminal does: SIGINT to the foreground group
        os.killpg(proc.pid, sig)
    code = proc.stop(sig, timeout_s=60)
    output = proc.output()
    assert code == 0, output
    return output


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_up_runs_a_subset_until_a_signal_then_stops_everything_cleanly(
    processes: ProcessManager, tmp_path: Path, rig_name: str, sig: int
) -> None:
    output = _run_up(processes, tmp_path, rig_name, "estimator", "controller", "recorder", sig=sig)
    for name in ("estimator", "controller", "recorder"):
        assert re.search(rf"^  {name} +alive \(pid \d+\)$", output, re.M), output
        assert re.search(rf"^  {name} +exit 0$", output, re.M), output
    assert re.search(r"^  router +exit 0$", output, re.M)
    assert re.search(r"^  router +tcp/127\.0\.0\.1:\d+$", output, re.M)
    pids = _pids(output)
    assert len(pids) == 3
    assert all(_gone(pid) for pid in pids), "a service outlived slipgrip up"
    assert (tmp_path / "up.mcap").stat().st_size > 0  # the recorder ran with the substituted -o
    assert (tmp_path / "logs" / "controller.log").read_text()


def test_up_the_whole_sim_profile_stops_cleanly_on_ctrl_c(processes: ProcessManager, tmp_path: Path, rig_name: str) -> None:
    output = _run_up(processes, tmp_path, rig_name, whole_group=True)
    for name in ("sim", "camera", "force", "motor", "estimator", "controller", "recorder"):
        assert re.search(rf"^  {name} +exit 0$", output, re.M), output
    assert re.search(r"^  can-force +CAN bus ws://127\.0\.0\.1:\d+/$", output, re.M)
    assert all(_gone(pid) for pid in _pids(output))
    # the load is started only once the demo's start-up grip (5 N) has settled
    assert re.search(r"^  sim +start-up grip settled at (4\.9\d|5\.0\d) N$", output, re.M), output
    assert output.index("start-up grip settled") < output.index("scenario started (sim/start)")
    assert (tmp_path / "state" / "slipgrip" / rig_name / "force-tare.json").is_file()


def test_up_reports_a_service_that_cannot_start(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    compose = tmp_path / "compose.yaml"
    compose.write_text(
        "services:\n"
        "  router:\n    command: python -m common.transport\n    labels:\n      slipgrip.role: router\n"
        "  estimator:\n    command: python -m services.estimator --no-such-flag\n"
        "    depends_on: [router]\n"
    )
    proc = processes.python(
        "-m", "services.cli", "up", "-f", str(compose), "--rig", rig_name,
        "--log-dir", str(tmp_path / "logs"), name="up",
    )
    code = proc.wait(timeout_s=60)
    output = proc.output()
    assert code == 1, output
    assert "estimator (exited with code 2" in output
    assert "--no-such-flag" in output
    assert re.search(r"^  router +exit 0$", output, re.M)


def _stubborn() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    enable_stack_dumps()  # as every slipgrip program does
    print("ignoring SIGINT", flush=True)
    while True:
        time.sleep(1.0)


# ---------------------------------------------------------------- restart policies


def test_restart_policies_read_as_compose_writes_them() -> None:
    assert RestartPolicy.parse(None) == RestartPolicy("no")
    assert RestartPolicy.parse(False) == RestartPolicy("no")  # PyYAML reads a bare no as false
    assert RestartPolicy.parse("no") == RestartPolicy("no")
    assert RestartPolicy.parse("always") == RestartPolicy("always", None)
    assert RestartPolicy.parse("unless-stopped") == RestartPolicy("unless-stopped", None)
    assert RestartPolicy.parse("on-failure") == RestartPolicy("on-failure", 5)
    assert RestartPolicy.parse("on-failure:2") == RestartPolicy("on-failure", 2)
    for bad in ("sometimes", "on-failure:x", "on-failure:-1", "always:3"):
        with pytest.raises(RestartPolicyError, match="restart"):
            RestartPolicy.parse(bad)
    on_failure = RestartPolicy.parse("on-failure")
    assert on_failure.restarts(1) and on_failure.restarts(-9) and not on_failure.restarts(0)
    assert RestartPolicy.parse("always").restarts(0) and not RestartPolicy("no").restarts(1)
    assert [BackOff().delay_s(n) for n in range(1, 9)] == [0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4, 8.0]


class _FakeGroup:
    """Processes that exit when told, on a clock the test turns (no processes)."""

    def __init__(self) -> None:
        self.codes: dict[str, int | None] = {}
        self.restarted: list[str] = []

    def returncode(self, name: str) -> int | None:
        return self.codes[name]

    def restart(self, name: str, note: str = "") -> int:
        self.codes[name] = None
        self.restarted.append(name)
        return 1000 + len(self.restarted)

    def log_path(self, name: str) -> Path:
        return Path(f"/logs/{name}.log")


def test_the_back_off_restarts_after_a_good_run_and_the_limit_is_per_window() -> None:
    now = [0.0]
    group = _FakeGroup()
    group.codes = {"svc": None}
    lines: list[str] = []
    backoff = BackOff(first_s=0.5, max_s=8.0, window_s=60.0, reset_after_s=10.0)
    sup = Supervisor(group, {"svc": RestartPolicy.parse("on-failure:3")}, lines.append, backoff, lambda: now[0])

    def fail_after(ran_s: float) -> float:
        """Let it run ran_s, exit 1; the delay the supervisor chose (then it restarts)."""
        now[0] += ran_s
        group.codes["svc"] = 1
        sup.poll()
        due = float(re.findall(r" in ([\d.]+) s ", lines[-1])[0])
        now[0] += due - 1e-3
        sup.poll()
        assert group.codes["svc"] == 1, "restarted before its back-off was over"
        now[0] += 1e-3
        sup.poll()
        assert group.codes["svc"] is None and "restarted (pid" in lines[-1]
        return due

    assert fail_after(1.0) == 0.5
    assert fail_after(1.0) == 1.0  # doubling while it fails at once
    assert fail_after(30.0) == 0.5  # it ran 30 s: a good start, the back-off starts again
    now[0] += 1.0
    group.codes["svc"] = 1
    sup.poll()  # the fourth failure within 60 s of the first restart
    assert "giving up: restarted 3 times within 60 s (restart: on-failure:3, limit 3)" in lines[-1]
    assert sup.failed == {"svc"} and group.restarted == ["svc"] * 3


def test_on_failure_restarts_with_back_off_gives_up_at_the_limit_and_leaves_exit_0_down(
    tmp_path: Path, rig_name: str
) -> None:
    lines: list[str] = []
    with ProcessGroup(rig=rig_name, log_dir=tmp_path) as group:
        group.start("failing", SELF_MODULE, ["--exit", "1"], zenoh=False)
        group.start("done", SELF_MODULE, ["--exit", "0"], zenoh=False)
        group.start("killed", SELF_MODULE, ["--exit", "1"], zenoh=False)
        policies = {
            "failing": RestartPolicy.parse("on-failure:3"),
            "done": RestartPolicy.parse("on-failure"),
            "killed": RestartPolicy.parse("no"),
        }
        sup = Supervisor(group, policies, lines.append, BackOff(first_s=0.05, max_s=0.1))
        wait_until(
            lambda: sup.poll() >= 0 and sup.down == set(policies), 60.0, 0.02, "every process down"
        )
    text = "\n".join(lines)
    assert sup.restart_counts == {"failing": 3, "done": 0, "killed": 0}
    assert sup.failed == {"failing", "killed"}
    delays = re.findall(r"failing +exited with code 1 after [\d.]+ s; restart (\d) of 3 within 60 s in ([\d.]+) s", text)
    assert delays == [("1", "0.05"), ("2", "0.1"), ("3", "0.1")], text
    assert re.search(r"failing +exited with code 1 .*; giving up: restarted 3 times within 60 s "
                     r"\(restart: on-failure:3, limit 3\); see .*failing\.log", text), text
    assert re.search(r"done +exited with code 0 .*; not restarted \(restart: on-failure\)", text), text
    assert re.search(r"killed +exited with code 1 .*; not restarted \(restart: no\)", text), text
    log_text = (tmp_path / "failing.log").read_text()
    assert log_text.count("exiting with code 1") == 4  # the first run and 3 restarts, one log
    assert "--- restarted by slipgrip up: restart 3 after exit code 1 ---" in log_text


def test_up_restarts_a_killed_service_under_on_failure_and_not_under_no(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    compose = tmp_path / "compose.yaml"
    compose.write_text(
        "services:\n"
        "  router:\n    command: python -m common.transport\n    restart: on-failure\n"
        "    labels:\n      slipgrip.role: router\n"
        "  estimator:\n    command: python -m services.estimator\n    restart: on-failure\n"
        "    depends_on: [router]\n"
        "  controller:\n    command: python -m services.controller\n    depends_on: [router]\n"
    )
    proc = processes.python(
        "-m", "services.cli", "up", "-f", str(compose), "--rig", rig_name,
        "--log-dir", str(tmp_path / "logs"), name="up",
    )
    proc.wait_for_output("all alive", timeout_s=120)
    pids = dict(re.findall(r"^  (\w+) +alive \(pid (\d+)\)$", proc.output(), re.M))
    os.kill(int(pids["estimator"]), signal.SIGKILL)
    proc.wait_for_output("estimator    alive again", timeout_s=60)
    os.kill(int(pids["controller"]), signal.SIGKILL)
    proc.wait_for_output("controller   exited with code -9", timeout_s=30)
    code = proc.stop(signal.SIGINT, timeout_s=60)
    output = proc.output()
    assert code == 1, output  # the controller was left down after a failure
    assert re.search(r"estimator +exited with code -9 after [\d.]+ s; restart 1 of 5 within 60 s "
                     r"in 0\.1 s \(restart: on-failure\)", output), output
    assert re.search(r"^  estimator +restarted \(pid \d+, restart 1 after exit code -9\)$", output, re.M)
    assert re.search(r"controller +exited with code -9 .*; not restarted \(restart: no\)", output)
    assert re.search(r"^  estimator +exit 0$", output, re.M), output  # the restarted one stops cleanly
    assert "--- restarted by slipgrip up" in (tmp_path / "logs" / "estimator.log").read_text()


def _thread_niceness(pid: int) -> dict[int, int]:
    """The niceness of each thread of ``pid`` (field 19 of /proc/PID/task/TID/stat)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        out[int(task.name)] = int(fields[16])  # field 19 counted from pid; fields[0] is 3
    return out


def _threads_ready(group: ProcessGroup, name: str) -> bool:
    return "threads ready" in (group.log_dir / f"{name}.log").read_text()


@pytest.mark.skipif(os.geteuid() != 0, reason="raising a priority needs root (CAP_SYS_NICE) here")
def test_the_group_runs_its_processes_and_their_threads_at_its_niceness(tmp_path: Path) -> None:
    with ProcessGroup(log_dir=tmp_path, nice=-7) as group:
        group.start("rig", SELF_MODULE, ["--threads"], zenoh=False)
        wait_until(lambda: _threads_ready(group, "rig"), 30, what="the program's threads")
        rig = _thread_niceness(group.process("rig").pid)
        assert len(rig) >= 2 and set(rig.values()) == {-7}, rig  # threads it started too
        group.process("rig").kill()
        group.process("rig").wait()
        group.restart("rig", "test")
        wait_until(lambda: group.process("rig").poll() is None
                   and len(_thread_niceness(group.process("rig").pid)) >= 2, 30, what="the restarted one")
        assert set(_thread_niceness(group.process("rig").pid).values()) == {-7}


def test_a_refused_niceness_runs_the_process_at_normal_priority_and_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    """Without CAP_SYS_NICE the child's setpriority fails (here made to: the child runs
    the preexec function with this process's os module, before its exec)."""
    def refused(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "setpriority", refused)
    with caplog.at_level("WARNING"), ProcessGroup(log_dir=tmp_path, nice=-5) as group:
        proc = group.start("rig", SELF_MODULE, ["--threads"], zenoh=False)
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) == 0
        group.start("rig2", SELF_MODULE, ["--threads"], zenoh=False)
        wait_until(lambda: _threads_ready(group, "rig") and _threads_ready(group, "rig2"), 30,
                   what="both programs up (a SIGINT before its handler would be lost)")
    warnings = [r.getMessage() for r in caplog.records if " runs at niceness " in r.getMessage()]
    assert warnings == ["rig runs at niceness 0, not -5: raising a priority needs CAP_SYS_NICE or "
                        "RLIMIT_NICE (ulimit -e); on a loaded machine its watchdogs may trip "
                        '(docs/faults.md, "Priority"); --nice 0 silences this']  # once a group


def test_up_refuses_a_niceness_out_of_range() -> None:
    result = subprocess.run([sys.executable, "-m", "services.cli", "up", "--nice", "-21", "--list"],
                            capture_output=True, text=True, timeout=60,
                            cwd=Path(__file__).resolve().parents[2])
    assert result.returncode == 2 and "a niceness is -20..19" in result.stderr


def _with_a_thread() -> int:
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, daemon=True)
    worker.start()
    print("threads ready", flush=True)
    try:
        while True:
            time.sleep(0.1)
    except KeyboardInterrupt:
        return 0


def _exit_with(code: int) -> int:
    print(f"exiting with code {code}", flush=True)
    return code


if __name__ == "__main__" and "--stubborn" in sys.argv:
    raise SystemExit(_stubborn())
if __name__ == "__main__" and "--threads" in sys.argv:
    raise SystemExit(_with_a_thread())
if __name__ == "__main__" and "--exit" in sys.argv:
    raise SystemExit(_exit_with(int(sys.argv[sys.argv.index("--exit") + 1])))

"""Access control with real processes: a router and a motor service (its own listening
port too) authenticated with a credentials file, the simulated drive on a loopback CAN
bus, and sessions of known and unknown identities on tcp/127.0.0.1.

How a message that must be dropped is shown dropped, without waiting a fixed time:
each forbidden put is a malformed payload, which the motor counts in its Status
``rejected`` the moment it arrives (on zenoh's thread). A known identity's malformed
put that may pass is counted (the control); after the forbidden ones the same
session makes a round trip on the same link (a liveliness query), so anything it
sent before has been handled, and the next Status shows the count unchanged.
Through the router, a watcher subscribed to the rig's keys also sees the sender's
own key (its marker) and none of the forbidden ones before it.
"""

from __future__ import annotations

import json
import os
import re
import stat
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import canopen
import pytest
import zenoh

from common import access, keys
from common.canbus import LoopbackCanServer, open_bus
from common.errors import ConfigError
from common.messages import CurrentCommand, Estop, MotorState, Status, decode, encode
from common.transport import zenoh_config
from services.motor import objects as obj
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
from tests.conftest import ProcessManager, ServiceProcess, find_free_port, wait_until

BAD_PAYLOAD = b"\xc1 not msgpack"  # 0xc1 is never used by msgpack


def test_credentials_are_made_once_readable_by_their_owner_only(tmp_path: Path) -> None:
    path = access.default_credentials_path("rig9", {"XDG_STATE_HOME": str(tmp_path)})
    assert path == tmp_path / "slipgrip" / "rig9" / "zenoh-credentials"
    made = access.ensure_credentials(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert made.users == sorted(access.IDENTITIES)
    assert len(set(made.passwords.values())) == len(access.IDENTITIES)  # one each, random
    assert access.ensure_credentials(path).passwords == made.passwords  # read, not made again
    os.chmod(path, 0o640)
    with pytest.raises(ConfigError, match="chmod 600"):
        access.ensure_credentials(path)


def test_an_identity_missing_from_the_file_is_added_and_an_unknown_user_refused(tmp_path: Path) -> None:
    path = tmp_path / "creds"
    access.ensure_credentials(path, ["router", "operator"])
    assert access.ensure_credentials(path).users == sorted(access.IDENTITIES)
    with pytest.raises(ConfigError, match="'intruder': not in"):
        zenoh_config(mode="client", connect=["tcp/127.0.0.1:7447"], credentials=path, user="intruder")


# ------------------------------------------------------------------ the secured rig


@dataclass
class SecuredRig:
    rig: str
    credentials: Path
    router: str  # the router's endpoint
    motor_port: str  # the motor service's own listening endpoint
    motor: ServiceProcess
    drive: SimulatedEpos4
    statuses: list[Status]
    lock: threading.Lock

    def session(
        self, user: str | None, endpoint: str, credentials: Path | None = None, timeout_ms: int = 5000
    ) -> zenoh.Session:
        """A client session of ``user`` (None: anonymous) straight to ``endpoint``."""
        conf = zenoh_config(mode="client", connect=[endpoint],
                            credentials=(credentials or self.credentials) if user else None,
                            user=user or access.OPERATOR)
        # a refused session: an error after the timeout, not a retry forever
        conf.insert_json5("connect/timeout_ms", str(timeout_ms))
        return zenoh.open(conf)

    def key(self, relative: str) -> str:
        return keys.full_key(self.rig, relative)

    def status_after(self, mark_ns: int) -> Status:
        """The motor's first Status stamped after ``mark_ns``."""
        def newer() -> Status | None:
            with self.lock:
                return next((s for s in self.statuses if s.stamp_ns > mark_ns), None)
        return wait_until(newer, 10.0, what="a motor Status after the mark")

    def rejected_now(self) -> int:
        return self.status_after(time.time_ns()).rejected

    def round_trip(self, session: zenoh.Session) -> None:
        """A liveliness query on ``session``'s one link: what it sent before has been
        handled by the node at the other end when the reply is back."""
        def answered() -> bool:
            return bool(list(session.liveliness().get(f"{keys.prefix(self.rig)}/{keys.ALIVE}/**", timeout=2.0)))
        wait_until(answered, 20.0, what="a reply to the liveliness query")


@pytest.fixture
def secured_rig(processes: ProcessManager, tmp_path: Path, rig_name: str) -> Iterator[SecuredRig]:
    creds = access.ensure_credentials(tmp_path / "state" / "zenoh-credentials").path
    router = f"tcp/127.0.0.1:{find_free_port()}"
    router_proc = processes.python("-m", "common.transport", "--listen", router,
                                   "--credentials", str(creds), name="router")
    router_proc.wait_for_output("zenoh router up", timeout_s=20.0)
    with LoopbackCanServer() as can_server:
        network = canopen.Network(open_bus(can_server.settings))
        network.NOTIFIER_CYCLE = 0.05
        network.connect()
        drive = SimulatedEpos4(network, SimulatedDriveConfig(node_id=2))
        drive.start()
        motor_port = f"tcp/127.0.0.1:{find_free_port()}"
        motor = processes.python(
            "-m", "services.motor", "--rig", rig_name, "--connect", router, "--listen", motor_port,
            "--credentials", str(creds), *can_server.args, "--node-id", "2", "--max-current-a", "1.5",
            name="motor")
        statuses: list[Status] = []
        lock = threading.Lock()

        def on_status(sample: zenoh.Sample) -> None:
            if str(sample.key_expr) == rig.key(keys.status_key("motor")):  # not a wildcard put
                with lock:
                    statuses.append(decode(sample.payload.to_bytes(), Status))

        rig = SecuredRig(rig_name, creds, router, motor_port, motor, drive, statuses, lock)
        try:
            wait_until(lambda: drive.state == obj.State.OPERATION_ENABLED or not motor.alive,
                       30.0, what="operation enabled")
            assert motor.alive, motor.output()
            with rig.session(access.OPERATOR, router) as watcher:
                watcher.declare_subscriber(rig.key(keys.status_key("motor")), on_status)
                rig.status_after(0)
                yield rig
            assert motor.stop(timeout_s=10.0) == 0, motor.output()
        finally:
            drive.stop()
            network.disconnect()
            assert router_proc.stop(timeout_s=10.0) == 0, router_proc.output()


def _refused(rig: SecuredRig, user: str | None, endpoint: str, credentials: Path | None = None) -> bool:
    try:
        rig.session(user, endpoint, credentials, timeout_ms=1000).close()
    except zenoh.ZError:
        return True
    return False


def test_anonymous_and_wrong_password_sessions_are_refused(secured_rig: SecuredRig, tmp_path: Path) -> None:
    rig = secured_rig
    wrong = tmp_path / "wrong"
    wrong.write_text(rig.credentials.read_text().replace("controller:", "controller:x", 1))
    wrong.chmod(0o600)
    for endpoint in (rig.router, rig.motor_port):
        assert _refused(rig, None, endpoint), f"an anonymous session was let in on {endpoint}"
        assert _refused(rig, "controller", endpoint, wrong), f"a wrong password was let in on {endpoint}"
        rig.session("estimator", endpoint).close()  # a known identity is let in


def test_only_the_controller_puts_current_and_only_the_operator_estops_and_resets(
    secured_rig: SecuredRig,
) -> None:
    rig = secured_rig
    cmd_key, estop_key, reset_key = rig.key(keys.CURRENT_CMD), rig.key(keys.ESTOP), rig.key("motor/fault_reset")

    # the controls: a malformed put that may pass is counted, by both paths
    base = rig.rejected_now()
    for endpoint in (rig.router, rig.motor_port):
        with rig.session("controller", endpoint) as controller:
            controller.put(cmd_key, BAD_PAYLOAD)
            base += 1

            def counted(n: int = base) -> bool:  # a def: mypy infers no lambda with a default
                return rig.rejected_now() >= n

            wait_until(counted, 15.0, what=f"the controller's put via {endpoint} counted")

    # through the router: a watcher sees the sender's marker and nothing forbidden before it
    # (the devices' keys too: only the device's own service may put them)
    wildcard = f"{keys.prefix(rig.rig)}/**"  # a put on a wildcard key is no way round
    seen: list[str] = []
    with rig.session(access.OPERATOR, rig.router) as watcher:
        watcher.declare_subscriber(wildcard, lambda s: seen.append(str(s.key_expr)))
        # (not motor/state: the motor service here puts it, as it may)
        devices = [rig.key(k) for k in (keys.WRENCH, keys.FRAME, keys.SIM_TRUTH)]
        for user, forbidden in (("estimator", [cmd_key, estop_key, *devices]),
                                ("controller", [estop_key, *devices]), ("operator", [cmd_key, *devices])):
            marker = rig.key(f"{user}/marker")  # its own key: it may put it; the motor ignores it
            with rig.session(user, rig.router) as s:
                for key in [*forbidden, wildcard]:
                    for _ in range(5):
                        s.put(key, BAD_PAYLOAD)
                s.put(marker, BAD_PAYLOAD)

                def marked(m: str = marker) -> bool:  # a def: mypy infers no lambda with a default
                    return m in seen

                wait_until(marked, 10.0, what=f"{user}'s marker at the watcher")
                before = seen[: seen.index(marker)]
                assert not [k for k in before if k in forbidden or "*" in k], (user, before)
                seen.clear()

    # straight to the motor's own port
    for user, forbidden in (("estimator", [cmd_key, estop_key]), ("controller", [estop_key]),
                            ("operator", [cmd_key])):
        with rig.session(user, rig.motor_port) as s:
            for key in [*forbidden, wildcard]:
                for _ in range(5):
                    s.put(key, BAD_PAYLOAD)
            rig.round_trip(s)
    assert rig.rejected_now() == base, "a forbidden put reached the motor"

    # fault_reset: only the operator's query is answered, by either path
    for endpoint in (rig.router, rig.motor_port):
        for user, key in (("controller", reset_key), ("estimator", reset_key), ("estimator", wildcard)):
            with rig.session(user, endpoint) as s:  # no reply within the query's timeout
                assert not [r for r in s.get(key, timeout=1.0) if r.ok is not None], (user, key, endpoint)
    assert rig.motor.output().count("fault reset requested") == 0
    with rig.session(access.OPERATOR, rig.motor_port) as operator:
        replies = [r.ok for r in operator.get(reset_key, timeout=10.0) if r.ok is not None]
        assert replies and json.loads(replies[0].payload.to_bytes())["ok"], replies
    assert rig.motor.output().count("fault reset requested") == 1


def test_the_controllers_commands_move_the_motor_and_the_operators_estop_stops_it(
    secured_rig: SecuredRig,
) -> None:
    rig = secured_rig
    states: list[MotorState] = []
    with rig.session("controller", rig.router) as controller, rig.session(access.OPERATOR, rig.router) as operator:
        operator.declare_subscriber(rig.key(keys.MOTOR_STATE),
                                    lambda s: states.append(decode(s.payload.to_bytes(), MotorState)))

        def held(current_a: float) -> bool:
            msg = CurrentCommand(stamp_ns=time.time_ns(), current_a=current_a, grip_force_n=2.0,
                                 cause_stamp_ns=time.time_ns())
            controller.put(rig.key(keys.CURRENT_CMD), encode(msg))
            return abs(rig.drive.actual_current_a - current_a) < 0.01

        wait_until(lambda: held(0.8), 20.0, 0.02, what="0.8 A on the drive")
        wait_until(lambda: held(0.4), 20.0, 0.02, what="0.4 A on the drive")
        operator.put(rig.key(keys.ESTOP), encode(Estop(stamp_ns=time.time_ns(), reason="operator's test stop")))
        wait_until(lambda: states and not states[-1].enabled, 10.0, what="the drive disabled by the estop")
    assert "ESTOP (operator's test stop)" in rig.motor.output()
    # the drive's current loop (1 ms) runs out the last fraction after the state changed
    wait_until(lambda: abs(rig.drive.actual_current_a) < 1e-3, 2.0, what="0 A on the drive")


def test_slipgrip_up_makes_the_credentials_and_its_router_refuses_strangers(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    env = {"XDG_STATE_HOME": str(tmp_path / "state"), "SLIPGRIP_RECORDING": str(tmp_path / "up.mcap")}
    up = processes.python("-m", "services.cli", "up", "--rig", rig_name, "--log-dir", str(tmp_path / "logs"),
                          "estimator", name="up", env=env)
    up.wait_for_output("all alive", timeout_s=120)
    path = access.default_credentials_path(rig_name, env)
    assert f"access control on, credentials {path}" in up.output()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    router = re.search(r"^  router +(tcp/127\.0\.0\.1:\d+)$", up.output(), re.M)
    assert router, up.output()
    conf = zenoh_config(mode="client", connect=[router.group(1)])
    conf.insert_json5("connect/timeout_ms", "3000")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    conf = zenoh_config(mode="client", connect=[router.group(1)], credentials=path)
    with zenoh.open(conf) as operator:  # the file's operator is let in, and sees the estimator
        token = f"{keys.prefix(rig_name)}/{keys.ALIVE}/estimator"
        wait_until(lambda: [r.ok for r in operator.liveliness().get(token, timeout=2.0) if r.ok is not None],
                   20.0, what="the estimator's token")
    assert up.stop(timeout_s=60) == 0, up.output()


def test_a_zenoh_config_file_stays_the_base_and_credentials_override_its_auth(tmp_path: Path) -> None:
    creds = access.ensure_credentials(tmp_path / "creds")
    conf_file = tmp_path / "zenoh.json5"
    conf_file.write_text(json.dumps({
        "mode": "peer",
        "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "transport": {"auth": {"usrpwd": {"user": "someone", "password": "else"}},
                      "link": {"tx": {"lease": 4321}}},
    }))
    conf = zenoh_config(mode="peer", config_file=str(conf_file), credentials=creds.path, user="motor")

    def get(key: str) -> object:
        return json.loads(conf.get_json(key))

    assert get("transport/link/tx/lease") == 4321  # the file's own settings are kept
    assert get("transport/auth/usrpwd/user") == "motor"
    assert get("transport/auth/usrpwd/dictionary_file") == str(creds.path)
    acl = get("access_control")
    assert isinstance(acl, dict) and acl["enabled"] and acl["default_permission"] == "deny"
    assert [s["zids"] for s in acl["subjects"] if s["id"] == "router-link"] == [[creds.router_zid]]
    router = zenoh_config(mode="router", listen=["tcp/127.0.0.1:0"], credentials=creds.path, user="router")
    assert json.loads(router.get_json("id")) == creds.router_zid
    client = zenoh_config(connect=["tcp/127.0.0.1:7447"], credentials=creds.path)  # a peer without --listen
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("access_control/enabled")) is False  # it accepts no links

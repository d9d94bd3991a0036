"""The simulated rig across three network namespaces, with TLS between them (issue 15).

Three namespaces made for the test, joined by veth pairs (addresses of 10.213.0.0/16,
inside those namespaces only; the host's interfaces are never touched)::

    NS d (devices)              NS r (router)              NS c (compute)
    sim, camera, force,  d-r ---- r-d  zenoh   r-c ---- c-r  estimator, controller,
    motor, CAN buses     .1.2     .1.1 router  .2.1     .2.2 recorder

Every service is a zenoh client of the router over ``tls/ADDR:7447`` (``--mode
client --connect``; the router ``--listen``), with certificates the test makes
(openssl): a CA, and the router's certificate for its two addresses, handed to zenoh
with ``--zenoh-config FILE`` (json5); a client that does not know the CA is refused.
Access control is on (``--credentials``, each service its own ``--zenoh-user``, as
``slipgrip up`` gives them). The loop holds a
load across them; the c-r link is then taken down (``ip link set c-r down``): the
motor's command watchdog engages and holds the current, the object stays held; once
the link is up the loop is back within 2 s (a fresh valid estimate and a command
caused by a fresh stamp reach the devices' namespace), and the recording read back
with the mcap library has no seq gap but across the outage.

Needs root (``ip netns``) and openssl; skipped otherwise. Slow (a minute on two
shared cores): ``make test-all``. Run as a script (``python -m tests.test_netns``),
this file is the observer the test starts in the devices' namespace: it prints
what it sees as JSON lines and starts the scenario's clock as ``slipgrip up`` does.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from common.access import ensure_credentials
from tests.conftest import PYTHON, ProcessManager, ServiceProcess, wait_until

ROUTER_PORT = 7447
NET = "10.213"  # private (RFC 1918), only inside the namespaces of the test
ADDR = {"r-d": f"{NET}.1.1", "d-r": f"{NET}.1.2", "r-c": f"{NET}.2.1", "c-r": f"{NET}.2.2"}
CAN_PORTS = (54701, 54702)  # on the devices' namespace's own loopback
HOLD_N = 2.74
LOAD_PROFILE = f"0:0,1:0,1.2:1.37,3:1.37,3.2:{HOLD_N},3600:{HOLD_N}"
SERVICES = ("recorder", "sim", "camera", "force", "motor", "estimator", "controller")
RECOVERY_S = 2.0
TIMEOUT_LINE = "no current command for 500 ms: holding"  # services/motor/service.py, --on-timeout hold
RESUMED_LINE = "commands again after a timeout"  # issue 15's bound on the loop's return after the link is up


# ----------------------------------------------------------------------- the observer


def _observe(argv: list[str]) -> int:
    """The observer: a zenoh client printing JSON lines (``k`` the kind, ``t`` the
    monotonic arrival time) of liveliness, sim/truth (every 10th, and every gross slip),
    estimator/slip, motor/current_cmd (the first after 0.1 s of silence, then one each
    50 ms) and motor/state (every 10th); with ``--start``, starts the scenario clock as
    ``slipgrip up`` does once the start-up grip has settled and a new template is in."""
    import zenoh

    from common import keys
    from common.messages import CurrentCommand, MotorState, SimTruth, SlipEstimate, decode
    from common.runtime import query
    from common.transport import zenoh_config

    parser = argparse.ArgumentParser(prog="python -m tests.test_netns")
    parser.add_argument("--rig", required=True)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--zenoh-config", required=True)
    parser.add_argument("--credentials", required=True)
    parser.add_argument("--start", action="store_true")
    args = parser.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.set())
    lock = threading.Lock()
    state: dict[str, Any] = {"truths": 0, "states": 0, "cmd_t": -1.0, "cmd_printed": -1.0, "grips": []}

    def emit(**fields: Any) -> None:
        with lock:
            sys.stdout.write(json.dumps(fields) + "\n")
            sys.stdout.flush()

    def on_truth(sample: zenoh.Sample) -> None:
        t = time.monotonic()
        m = decode(sample.payload.to_bytes(), SimTruth)
        with lock:
            state["truths"] += 1
            state["grips"].append((t, m.grip_force_n))
            del state["grips"][:-1000]
            due = state["truths"] % 10 == 0
        if due or m.gross_slip:
            emit(k="truth", t=t, grip=m.grip_force_n, load=m.load_force_n, phi=m.phi,
                 gross_slip=m.gross_slip, stamp=m.stamp_ns)

    def on_slip(sample: zenoh.Sample) -> None:
        t = time.monotonic()
        m = decode(sample.payload.to_bytes(), SlipEstimate)
        emit(k="slip", t=t, valid=m.valid, reason=m.reason, phi=m.phi, stamp=m.stamp_ns,
             seq=m.seq, now=time.time_ns())

    def on_cmd(sample: zenoh.Sample) -> None:
        t = time.monotonic()
        m = decode(sample.payload.to_bytes(), CurrentCommand)
        with lock:
            first = t - state["cmd_t"] >= 0.1
            due = first or t - state["cmd_printed"] >= 0.05
            state["cmd_t"] = t
            if due:
                state["cmd_printed"] = t
        if due:
            emit(k="cmd", t=t, first=first, current_a=m.current_a, grip=m.grip_force_n,
                 cause=m.cause_stamp_ns)

    def on_state(sample: zenoh.Sample) -> None:
        m = decode(sample.payload.to_bytes(), MotorState)
        with lock:
            state["states"] += 1
            due = state["states"] % 10 == 0
        if due:
            emit(k="motor", t=time.monotonic(), current_a=m.current_a, enabled=m.enabled, fault=m.fault)

    def on_alive(sample: zenoh.Sample) -> None:
        emit(k="alive", t=time.monotonic(), name=str(sample.key_expr).rsplit("/", 1)[-1],
             live=sample.kind == zenoh.SampleKind.PUT)

    def settled() -> float | None:
        now = time.monotonic()
        with lock:
            recent = [g for t, g in state["grips"] if now - t <= 0.3]
            span = now - state["grips"][0][0] if state["grips"] else 0.0
        if len(recent) < 10 or span < 0.3:
            return None
        mean = sum(recent) / len(recent)
        return mean if mean > 0.5 and all(abs(g - mean) <= 0.01 * mean for g in recent) else None

    rig = args.rig
    conf = zenoh_config(mode="client", connect=[args.connect], config_file=args.zenoh_config,
                        credentials=args.credentials, user="operator")
    with zenoh.open(conf) as session:
        subs = [
            session.declare_subscriber(keys.full_key(rig, keys.SIM_TRUTH), on_truth),
            session.declare_subscriber(keys.full_key(rig, keys.SLIP), on_slip),
            session.declare_subscriber(keys.full_key(rig, keys.CURRENT_CMD), on_cmd),
            session.declare_subscriber(keys.full_key(rig, keys.MOTOR_STATE), on_state),
            session.liveliness().declare_subscriber(keys.full_key(rig, "alive/*"), on_alive, history=True),
        ]
        emit(k="up", t=time.monotonic())
        if args.start:
            while not stop.is_set() and settled() is None:
                stop.wait(0.05)
            emit(k="settled", t=time.monotonic(), grip=settled())
            asked = time.monotonic()
            query(session, keys.full_key(rig, "estimator/template"), timeout_s=10.0)
            # the new template is in once estimator/stats says so, registered since the
            # query (an estimate's reason would not do: under load the estimates of
            # frames taken before the query come 0.3 s late)
            while not stop.is_set():
                stats = json.loads(query(session, keys.full_key(rig, "estimator/stats"), timeout_s=10.0))
                template = stats["template"]
                age_s = template.get("age_s")
                if template["state"] == "registered" and age_s is not None and age_s < time.monotonic() - asked:
                    break
                stop.wait(0.1)
            query(session, keys.full_key(rig, "sim/start"), timeout_s=10.0)
            emit(k="started", t=time.monotonic())
        stop.wait()
        for sub in subs:
            sub.undeclare()
    return 0


# ------------------------------------------------------------------ the namespaces


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@dataclass
class Namespaces:
    """The three namespaces' names: ``r`` (router), ``d`` (devices), ``c`` (compute)."""

    r: str
    d: str
    c: str

    def link(self, up: bool) -> None:
        """The c-r link (the compute namespace's end of the veth) up or down."""
        _ip("-n", self.c, "link", "set", "c-r", "up" if up else "down")


def _can_run_netns() -> str | None:
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    if shutil.which("openssl") is None:
        return "needs the openssl command line (the test's certificates)"
    return None


@pytest.fixture
def namespaces() -> Iterator[Namespaces]:
    """Three fresh namespaces joined by veth pairs r-d/d-r and r-c/c-r; deleted after
    (also on a failure: the veths go with them)."""
    tag = uuid.uuid4().hex[:8]
    ns = Namespaces(r=f"sg{tag}r", d=f"sg{tag}d", c=f"sg{tag}c")
    made: list[str] = []
    try:
        for name in (ns.r, ns.d, ns.c):
            _ip("netns", "add", name)
            made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        for here, there, peer_ns in (("r-d", "d-r", ns.d), ("r-c", "c-r", ns.c)):
            # made inside the router's namespace, the peer end moved straight to its own
            _ip("-n", ns.r, "link", "add", here, "type", "veth", "peer", "name", there, "netns", peer_ns)
            for name, dev in ((ns.r, here), (peer_ns, there)):
                _ip("-n", name, "addr", "add", f"{ADDR[dev]}/24", "dev", dev)
                _ip("-n", name, "link", "set", dev, "up")
        yield ns
    finally:
        for name in made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


# ------------------------------------------------------------------ certificates, configs


def _certificates(directory: Path) -> dict[str, Path]:
    """A CA and the router's certificate for its two addresses (openssl, EC P-256)."""
    directory.mkdir()
    ca_key, ca, key, csr, cert = (directory / n for n in ("ca.key", "ca.pem", "router.key", "router.csr", "router.pem"))
    ext = directory / "router.ext"
    ext.write_text(
        f"subjectAltName = IP:{ADDR['r-d']}, IP:{ADDR['r-c']}\n"
        "basicConstraints = critical, CA:FALSE\n"
        "keyUsage = critical, digitalSignature\n"
        "extendedKeyUsage = serverAuth\n"
    )
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for cmd in (
        ["req", "-x509", *ec, "-keyout", ca_key, "-out", ca, "-days", "2", "-subj", "/CN=slipgrip test CA"],
        ["req", *ec, "-keyout", key, "-out", csr, "-subj", "/CN=slipgrip router"],
        ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-out", cert,
         "-days", "2", "-extfile", ext],
    ):
        subprocess.run(["openssl", *map(str, cmd)], check=True, capture_output=True, timeout=30)
    return {"ca": ca, "cert": cert, "key": key}


def _zenoh_configs(directory: Path, certs: dict[str, Path]) -> dict[str, Path]:
    """json5 files for ``--zenoh-config``: the router's (its certificate and key) and
    the clients' (the CA to check it by); the endpoints are given by ``--listen`` and
    ``--connect``, as docs/deployment.md does."""
    common: dict[str, Any] = {
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    link: dict[str, Any] = {"tls": {"root_ca_certificate": str(certs["ca"])}}
    router_link = {**link, "tls": {**link["tls"], "listen_certificate": str(certs["cert"]),
                                   "listen_private_key": str(certs["key"])}}
    files = {
        "router": {**common, "mode": "router", "transport": {"link": router_link}},
        "client": {**common, "mode": "client", "transport": {"link": link}},
    }
    out = {}
    for name, conf in files.items():
        out[name] = directory / f"zenoh-{name}.json5"
        out[name].write_text(json.dumps(conf, indent=2))  # JSON is json5
    return out


# ------------------------------------------------------------------ the test


class _Lines:
    """The observer's JSON lines, read on as the file grows."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.items: list[dict[str, Any]] = []
        self._offset = 0

    def read(self) -> list[dict[str, Any]]:
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            chunk = f.read()
        end = chunk.rfind(b"\n") + 1
        self._offset += end
        for line in chunk[:end].splitlines():
            with contextlib.suppress(ValueError):
                item = json.loads(line)
                if isinstance(item, dict) and "k" in item:
                    self.items.append(item)
        return self.items

    def of(self, kind: str, since: float = float("-inf")) -> list[dict[str, Any]]:
        return [i for i in self.read() if i["k"] == kind and i["t"] >= since]


def _seq_gaps(path: Path) -> dict[str, list[tuple[int, int, int, int]]]:
    """Per topic, the seq gaps of the recording as (seq before, seq after, stamp_ns
    before, stamp_ns after), read with the mcap library (publish time = stamp_ns)."""
    from mcap.reader import make_reader

    last: dict[str, tuple[int, int]] = {}
    gaps: dict[str, list[tuple[int, int, int, int]]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topic = channel.topic
            gaps.setdefault(topic, [])
            prev = last.get(topic)
            if prev is not None and message.sequence > prev[0] + 1:
                gaps[topic].append((prev[0], message.sequence, prev[1], message.publish_time))
            last[topic] = (message.sequence, message.publish_time)
    return gaps


@pytest.mark.slow
@pytest.mark.skipif(_can_run_netns() is not None, reason=_can_run_netns() or "")
def test_the_loop_holds_across_three_namespaces_with_tls_and_recovers_from_a_link_cut(
    namespaces: Namespaces, processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    ns = namespaces
    configs = _zenoh_configs(tmp_path, _certificates(tmp_path / "certs"))
    credentials = str(ensure_credentials(tmp_path / "zenoh-credentials").path)
    env = {"XDG_STATE_HOME": str(tmp_path / "state")}
    started: dict[str, ServiceProcess] = {}

    def run(where: str, name: str, *args: str) -> ServiceProcess:
        started[name] = processes.start(["ip", "netns", "exec", where, PYTHON, *args], name=name, env=env)
        return started[name]

    def service(where: str, name: str, module: str, *args: str) -> ServiceProcess:
        router_addr = ADDR["r-d"] if where == ns.d else ADDR["r-c"]
        return run(where, name, "-m", module, "--rig", rig_name, "--mode", "client",
                   "--connect", f"tls/{router_addr}:{ROUTER_PORT}", "--zenoh-config", str(configs["client"]),
                   "--credentials", credentials, "--zenoh-user", name, *args)

    def listens(pid: int, port: int) -> bool:
        # the process's own namespace's table (/proc/PID/net is per network namespace)
        rows = Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]
        return any(r.split()[1] == f"0100007F:{port:04X}" and r.split()[3] == "0A" for r in rows)

    recording = tmp_path / "netns.mcap"
    try:
        router = run(ns.r, "router", "-m", "common.transport", "--zenoh-config", str(configs["router"]),
                     "--listen", f"tls/{ADDR['r-d']}:{ROUTER_PORT}", "--listen", f"tls/{ADDR['r-c']}:{ROUTER_PORT}",
                     "--credentials", credentials)
        router.wait_for_output("zenoh router up", timeout_s=30)
        # a client that does not know the test's CA is refused (the router's certificate
        # is checked, not merely offered)
        untrusted = json.loads(configs["client"].read_text())
        del untrusted["transport"]
        untrusted["connect"] = {"endpoints": [f"tls/{ADDR['r-d']}:{ROUTER_PORT}"]}
        (tmp_path / "zenoh-untrusted.json5").write_text(json.dumps(untrusted))
        refused = subprocess.run(
            ["ip", "netns", "exec", ns.d, PYTHON, "-c", "import sys, zenoh; zenoh.open(zenoh.Config.from_file(sys.argv[1]))",
             str(tmp_path / "zenoh-untrusted.json5")], capture_output=True, text=True, timeout=60)
        assert refused.returncode != 0, refused
        observer = run(ns.d, "observer", "-m", "tests.test_netns", "--rig", rig_name,
                       "--connect", f"tls/{ADDR['r-d']}:{ROUTER_PORT}", "--zenoh-config", str(configs["client"]),
                       "--credentials", credentials, "--start")
        seen = _Lines(observer.log_path)
        wait_until(lambda: seen.of("up"), 30, 0.05, "the observer's session (TLS to the router)")
        cans = [run(ns.d, f"can-{port}", "-m", "can_remote", "-i", "virtual", "-c", "0",
                    "-H", "127.0.0.1", "-p", str(port)) for port in CAN_PORTS]
        for can, port in zip(cans, CAN_PORTS, strict=True):
            wait_until(functools.partial(listens, can.pid, port), 30, 0.05, f"the CAN bus on port {port}")
        channel = [f"ws://127.0.0.1:{port}/" for port in CAN_PORTS]
        service(ns.c, "recorder", "services.recorder", "-o", str(recording))
        service(ns.d, "sim", "services.sim", "--scenario", "demo", "--devices", "can", "--start-on-query",
                "--load-profile", LOAD_PROFILE, "--duration", "3600",
                "--force-can-interface", "remote", "--force-can-channel", channel[0],
                "--motor-can-interface", "remote", "--motor-can-channel", channel[1])

        def alive(*names: str) -> bool:
            up = {i["name"] for i in seen.of("alive") if i["live"]}
            for name in names:
                if not started[name].alive:
                    raise AssertionError(f"{name} exited:\n{started[name].output()[-3000:]}")
            return set(names) <= up

        wait_until(lambda: alive("recorder", "sim"), 90, 0.1, "recorder and sim alive")
        service(ns.d, "camera", "services.camera", "--source", "sim")
        service(ns.d, "force", "services.force", "--can-interface", "remote", "--can-channel", channel[0])
        service(ns.c, "estimator", "services.estimator")
        service(ns.c, "controller", "services.controller", "--law", "feedforward", "--gain", "0.5",
                "--phi-target", "0.2", "--initial-grip-force-n", "5.0", "--load-lead-ms", "30")
        wait_until(lambda: alive("force"), 90, 0.1, "force alive (the tare before the gripper moves)")
        service(ns.d, "motor", "services.motor", "--can-interface", "remote", "--can-channel", channel[1])
        wait_until(lambda: alive(*SERVICES), 120, 0.1, "every service alive")
        wait_until(lambda: seen.of("started"), 120, 0.1, "the scenario started (sim/start)")

        # --- the loop holds the load across the namespaces
        def held_for(seconds: float) -> list[dict[str, Any]]:
            since = time.monotonic() - seconds
            truths = seen.of("truth", since)
            first = seen.of("truth")[0]["t"] if seen.of("truth") else time.monotonic()
            ok = since > first and truths and all(t["load"] >= HOLD_N - 0.01 for t in truths)
            return truths if ok else []

        def loop_holds() -> bool:
            """2 s of the hold with valid estimates and commands flowing (how many
            estimates are valid is the machine's load: a starved force service leaves
            gaps in the wrench stream, answered wrench_skew_exceeded)."""
            since = time.monotonic() - 2.0
            return bool(held_for(2.0)) and sum(e["valid"] for e in seen.of("slip", since)) >= 10 \
                and len(seen.of("cmd", since)) >= 20

        wait_until(loop_holds, 180, 0.1, f"the {HOLD_N} N hold, valid estimates and commands for 2 s")
        t_hold = time.monotonic() - 2.0
        before = held_for(2.0)
        estimates = seen.of("slip", t_hold)
        valid_before = sum(e["valid"] for e in estimates) / max(len(estimates), 1)
        assert not any(t["gross_slip"] for t in seen.of("truth")), "gross slip before the cut"
        # the grip at the cut (the feed-forward law may still be taking up mu)
        at_cut = [t["grip"] for t in before if t["t"] >= before[-1]["t"] - 0.3]
        grip_before = sum(at_cut) / len(at_cut)

        # --- the link down: the motor's watchdog holds, the object stays held
        motor_log = started["motor"]
        # the motor's watchdog may have tripped before, on a starved machine: count
        timeouts, resumed = (motor_log.output().count(t) for t in (TIMEOUT_LINE, RESUMED_LINE))
        down_t, down_ns = time.monotonic(), time.time_ns()
        last_before = seen.of("cmd")[-1]
        ns.link(up=False)
        wait_until(lambda: motor_log.output().count(TIMEOUT_LINE) > timeouts, 10, 0.02,
                   "the motor's command timeout (hold)")
        timeout_t = time.monotonic()
        # a second of the rig's truth after the watchdog engaged (the outage's length)
        wait_until(lambda: seen.of("truth", timeout_t + 1.0), 10, 0.02, "1 s of truth after the timeout")
        up_t, up_ns = time.monotonic(), time.time_ns()
        ns.link(up=True)
        during = seen.of("truth", down_t)
        assert not seen.of("slip", down_t + 0.3), "estimates through a link that is down"

        # --- back: a fresh valid estimate, a command caused by a fresh stamp
        fresh_estimate = wait_until(
            lambda: [e for e in seen.of("slip", up_t) if e["valid"] and e["stamp"] > up_ns], 30, 0.02,
            "a valid estimate of a frame taken after the link came up")[0]
        fresh_command = wait_until(
            lambda: [c for c in seen.of("cmd", up_t) if c["cause"] > up_ns], 30, 0.02,
            "a command caused by a stamp after the link came up")[0]
        wait_until(lambda: motor_log.output().count(RESUMED_LINE) > resumed, 30, 0.02,
                   "the motor's commands again after the timeout")
        wait_until(lambda: seen.of("truth", fresh_command["t"] + 2.0), 30, 0.05, "2 s of the loop since")
        after = seen.of("truth", up_t)
        after_estimates = seen.of("slip", fresh_estimate["t"])
        # the controller held across the outage: its first command after it is its last before
        first_after = seen.of("cmd", up_t)[0]
    finally:
        for name in reversed(list(started)):
            if started[name].alive:
                started[name].stop(signal.SIGINT, timeout_s=30)

    recovery_s = max(fresh_estimate["t"], fresh_command["t"]) - up_t
    grips_during = [t["grip"] for t in during]
    valid_after = sum(e["valid"] for e in after_estimates) / max(len(after_estimates), 1)
    gaps = _seq_gaps(recording)
    # seq gaps only across the outage: what a gap lost was measured around it (the
    # stamps on either side of the gap straddle the cut), one gap a topic at most
    bound_ns = up_ns - down_ns + int((RECOVERY_S + 2.0) * 1e9)  # + the 1 Hz statuses' period
    outside = {topic: [g for g in found if not (g[2] <= up_ns and g[3] >= down_ns and g[3] - g[2] <= bound_ns)]
               for topic, found in gaps.items() if found}
    outside = {topic: found for topic, found in outside.items() if found}
    print(
        f"\nlink c-r down {up_t - down_t:.2f} s (the motor's timeout {timeout_t - down_t:.2f} s after the cut); after it "
        f"was up: a fresh valid estimate at the devices {fresh_estimate['t'] - up_t:.2f} s, a command of "
        f"a fresh stamp {fresh_command['t'] - up_t:.2f} s (recovery {recovery_s:.2f} s); grip {grip_before:.2f} N "
        f"before, {min(grips_during):.2f}-{max(grips_during):.2f} N during, commanded {last_before['grip']:.2f} N last before the cut "
        f"and {first_after['grip']:.2f} N first after; "
        f"valid estimates {100 * valid_before:.0f} % in the 2 s before the cut, {100 * valid_after:.0f} % since; true phi at most {max(t['phi'] for t in during + after):.3f}; "
        "messages lost in the recording: "
        + ", ".join(f"{topic.split('/', 2)[-1]} {sum(b - a - 1 for a, b, _, _ in found)}"
                    for topic, found in gaps.items() if found)
    )
    assert not any(t["gross_slip"] for t in during + after)
    assert max(abs(g / grip_before - 1.0) for g in grips_during) <= 0.05
    assert first_after["grip"] == pytest.approx(last_before["grip"], rel=0.05)
    assert recovery_s < RECOVERY_S
    assert all(started[name].popen.returncode == 0 for name in SERVICES), {
        name: started[name].popen.returncode for name in SERVICES}
    for topic in ("sim/truth", "force/wrench", "motor/state", "camera/frame", "estimator/slip",
                  "controller/grip", "motor/current_cmd"):
        assert f"slipgrip/{rig_name}/{topic}" in gaps, f"{topic} not recorded"
    assert not outside, (outside, down_ns, up_ns)
    assert all(len(found) <= 1 for found in gaps.values()), gaps


if __name__ == "__main__":
    raise SystemExit(_observe(sys.argv[1:]))

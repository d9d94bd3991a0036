"""The common flags and the zenoh.Config they make."""

from __future__ import annotations

import argparse
import json
import signal
import threading
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from common.errors import ConfigError
from common.transport import add_common_args, zenoh_config_from_args
from tests.conftest import ProcessManager, wait_until


def parse(*argv: str) -> argparse.Namespace:
    return add_common_args(argparse.ArgumentParser()).parse_args(list(argv))


def get(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def test_defaults() -> None:
    args = parse()
    assert (args.rig, args.mode, args.connect, args.listen) == ("rig0", "peer", [], [])
    assert args.zenoh_config is None and args.config is None and args.log_level == "INFO"
    conf = zenoh_config_from_args(args)
    assert get(conf, "mode") == "peer"
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/gossip/enabled") is True
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(conf, "connect/endpoints") == []


def test_flags() -> None:
    args = parse(
        "--rig", "bench2", "--mode", "router", "--connect", "tcp/127.0.0.1:7001",
        "--connect", "tcp/127.0.0.1:7002", "--listen", "tcp/127.0.0.1:7003", "--config", "rig.toml",
    )
    assert args.rig == "bench2" and args.config == "rig.toml"
    conf = zenoh_config_from_args(args)
    assert get(conf, "mode") == "router"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7003"]


def test_client_listens_nowhere_and_needs_connect() -> None:
    conf = zenoh_config_from_args(parse("--mode", "client", "--connect", "tcp/127.0.0.1:7001"))
    assert get(conf, "mode") == "client" and get(conf, "listen/endpoints") == []
    with pytest.raises(ConfigError, match="--connect"):
        zenoh_config_from_args(parse("--mode", "client"))


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--connect", "127.0.0.1:7447"], "--connect '127.0.0.1:7447'"),
        (["--listen", "tcp/"], "--listen 'tcp/'"),
        (["--rig", "a/b"], "--rig"),
    ],
)
def test_bad_flags(argv: list[str], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        zenoh_config_from_args(parse(*argv))


def test_bad_mode_is_refused_by_argparse() -> None:
    with pytest.raises(SystemExit):
        parse("--mode", "satellite")


def test_zenoh_config_file_is_the_base_and_flags_override(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text(
        '{ mode: "peer", // a comment, json5 style\n'
        '  listen: { endpoints: ["tcp/127.0.0.1:7101"] },\n'
        "  scouting: { multicast: { enabled: false } } }\n"
    )
    conf = zenoh_config_from_args(parse("--zenoh-config", str(path)))
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7101"]
    assert get(conf, "scouting/multicast/enabled") is False
    conf = zenoh_config_from_args(parse("--zenoh-config", str(path), "--connect", "tcp/127.0.0.1:7102"))
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7102"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7101"]


def test_missing_zenoh_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--zenoh-config"):
        zenoh_config_from_args(parse("--zenoh-config", str(tmp_path / "absent.json5")))


def test_two_sessions_from_flags_talk_on_loopback(free_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port}"
    got: list[bytes] = []
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(sample.payload.to_bytes())
        done.set()

    with (
        zenoh.open(zenoh_config_from_args(parse("--listen", endpoint))) as a,
        zenoh.open(zenoh_config_from_args(parse("--connect", endpoint))) as b,
    ):
        a.declare_subscriber("slipgrip/t/x", on_sample)

        def delivered() -> bool:
            b.put("slipgrip/t/x", b"ping")
            return done.wait(0.05)

        wait_until(delivered, timeout_s=10, what="a put from the connecting peer")
    assert got[0] == b"ping"


def test_router_process_relays_between_clients(
    processes: ProcessManager, open_session: Callable[..., zenoh.Session], free_port: int
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port}"
    router = processes.python("-m", "common.transport", "--listen", endpoint, name="router")
    router.wait_for_output("zenoh router up", timeout_s=20)
    a = open_session(connect=[endpoint], mode="client")
    b = open_session(connect=[endpoint], mode="client")
    done = threading.Event()
    a.declare_subscriber("slipgrip/t/r", lambda sample: done.set())

    def delivered() -> bool:
        b.put("slipgrip/t/r", b"via router")
        return done.wait(0.05)

    wait_until(delivered, timeout_s=10, what="a put relayed by the router")
    # what slipgrip up sends before it escalates: a stack dump, not the end of the router
    router.popen.send_signal(signal.SIGUSR2)
    router.wait_for_output("most recent call first", timeout_s=10)
    assert router.alive
    assert router.stop(signal.SIGTERM) == 0
    assert "zenoh router stopped" in router.output()

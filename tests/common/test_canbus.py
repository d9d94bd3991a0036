"""common/canbus: ID bookkeeping (pure), bus flags, the loopback server (a real subprocess)."""

from __future__ import annotations

import argparse
import os
import socket
import uuid

import can
import pytest

from common.canbus import (
    CANOPEN_BROADCAST_IDS,
    CanSettings,
    LoopbackCanServer,
    add_can_args,
    canopen_cob_ids,
    check_id_collisions,
    netcanoem_ids,
    open_bus,
)
from common.errors import ConfigError, DeviceError
from services.force.netcanoem import DEFAULT_BASE_ID


def test_canopen_cob_ids_of_node_1() -> None:
    ids = canopen_cob_ids(1)
    assert ids == {
        "NMT": 0x000,
        "SYNC": 0x080,
        "EMCY": 0x081,
        "TPDO1": 0x181,
        "RPDO1": 0x201,
        "TPDO2": 0x281,
        "RPDO2": 0x301,
        "TPDO3": 0x381,
        "RPDO3": 0x401,
        "TPDO4": 0x481,
        "RPDO4": 0x501,
        "SDO tx": 0x581,
        "SDO rx": 0x601,
        "heartbeat": 0x701,
    }


def test_canopen_cob_ids_add_the_node_id() -> None:
    ids = canopen_cob_ids(0x7F)
    assert ids["heartbeat"] == 0x77F
    assert ids["SDO rx"] == 0x67F
    assert ids["NMT"] == 0x000


@pytest.mark.parametrize("node_id", [0, 128, -1])
def test_canopen_node_id_out_of_range(node_id: int) -> None:
    with pytest.raises(ValueError, match="node ID"):
        canopen_cob_ids(node_id)


def test_netcanoem_ids_are_base_shifted_or_opcode() -> None:
    ids = netcanoem_ids(0x12)
    assert len(ids) == 16
    assert ids["opcode 0"] == 0x120
    assert ids["opcode 15"] == 0x12F
    assert sorted(ids.values()) == list(range(0x120, 0x130))


@pytest.mark.parametrize("base_id", [-1, 0x80])
def test_netcanoem_base_out_of_range(base_id: int) -> None:
    with pytest.raises(ValueError, match="base ID"):
        netcanoem_ids(base_id)


def test_collision_names_both_devices_and_objects() -> None:
    with pytest.raises(ConfigError) as info:
        check_id_collisions(
            {"force sensor (base 0x20)": netcanoem_ids(0x20), "drive node 1": canopen_cob_ids(1)}
        )
    text = str(info.value)
    assert "0x201" in text
    assert "force sensor (base 0x20) (opcode 1)" in text
    assert "drive node 1 (RPDO1)" in text


def test_no_collision_passes_silently() -> None:
    check_id_collisions({"force": netcanoem_ids(0x12), "drive": canopen_cob_ids(1)})


def test_repeats_inside_one_device_are_allowed() -> None:
    check_id_collisions({"a": {"x": 0x10, "y": 0x10}, "b": {"z": 0x11}})


def test_id_outside_11_bits_is_rejected() -> None:
    with pytest.raises(ValueError, match="11-bit"):
        check_id_collisions({"a": {"x": 0x800}})


def test_factory_base_id_collides_with_rpdo1_of_nodes_1_to_15_only() -> None:
    # The factory base 0x20 (ATI manual, docs/devices.md) puts the board on
    # 0x200..0x20F: RPDO1 (0x200 + node) of nodes 1..15, and nothing of nodes 16..127.
    assert DEFAULT_BASE_ID == 0x20
    for node_id in range(1, 16):
        with pytest.raises(ConfigError, match=f"CAN ID {0x200 + node_id:#05x} .*RPDO1"):
            check_id_collisions(
                {"force": netcanoem_ids(DEFAULT_BASE_ID), "drive": canopen_cob_ids(node_id)}
            )
    for node_id in range(16, 128):
        check_id_collisions(
            {"force": netcanoem_ids(DEFAULT_BASE_ID), f"node {node_id}": canopen_cob_ids(node_id)}
        )
    # 0x7F (IDs 0x7F0..0x7FF, above node 127's heartbeat 0x77F) collides with no node
    for node_id in range(1, 128):
        check_id_collisions({"force": netcanoem_ids(0x7F), "drive": canopen_cob_ids(node_id)})


def test_every_collision_is_listed() -> None:
    # base 0x08 covers 0x080..0x08F: SYNC and the EMCY of node 1 (and of node 2 below).
    with pytest.raises(ConfigError) as info:
        check_id_collisions({"force": netcanoem_ids(0x08), "drive": canopen_cob_ids(1)})
    assert "SYNC" in str(info.value) and "EMCY" in str(info.value)


def test_can_args_default_to_none_and_parse() -> None:
    parser = argparse.ArgumentParser()
    add_can_args(parser)
    defaults = parser.parse_args([])
    assert CanSettings.from_args(defaults) == CanSettings(None, None, None)
    args = parser.parse_args(
        ["--can-interface", "socketcan", "--can-channel", "can0", "--can-bitrate", "1000000"]
    )
    assert CanSettings.from_args(args) == CanSettings("socketcan", "can0", 1_000_000)


def test_open_bus_from_settings_and_namespace() -> None:
    channel = f"test-{uuid.uuid4().hex}"
    parser = argparse.ArgumentParser()
    add_can_args(parser)
    args = parser.parse_args(["--can-interface", "virtual", "--can-channel", channel])
    with open_bus(args) as a, open_bus(CanSettings("virtual", channel)) as b:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        msg = b.recv(1.0)
    assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\x01\x02"


def test_open_bus_falls_back_to_python_can_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    channel = f"env-{uuid.uuid4().hex}"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    with open_bus(CanSettings()) as a, can.Bus(interface="virtual", channel=channel) as b:
        a.send(can.Message(arbitration_id=0x7F0, is_extended_id=False))
        msg = b.recv(1.0)
    assert msg is not None and msg.arbitration_id == 0x7F0


def test_open_bus_unknown_interface_is_a_device_error() -> None:
    with pytest.raises(DeviceError, match="--can-interface"):
        open_bus(CanSettings(interface="no-such-interface", channel="x"))


def _accepts(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def test_loopback_server_relays_frames_between_clients() -> None:
    with LoopbackCanServer() as server:
        assert server.interface == "remote"
        assert server.channel == f"ws://127.0.0.1:{server.port}/"
        assert server.args == ["--can-interface", "remote", "--can-channel", server.channel]
        port = server.port
        assert port is not None
        with open_bus(server.settings) as a, open_bus(server.settings) as b:
            a.send(can.Message(arbitration_id=0x7F5, data=b"\xaa" * 8, is_extended_id=False))
            got = b.recv(5.0)
            own = a.recv(0.2)
            b.send(can.Message(arbitration_id=0x7F1, is_error_frame=True, is_extended_id=False))
            error = a.recv(5.0)
    assert got is not None and got.arbitration_id == 0x7F5 and bytes(got.data) == b"\xaa" * 8
    assert own is None  # a client does not see its own frames
    assert error is not None and error.is_error_frame
    assert not server.is_running
    assert not _accepts(port)


def test_loopback_server_reports_a_failed_start() -> None:
    # A port already bound by someone else: the server exits and says why.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen(1)
        port = blocker.getsockname()[1]
        server = LoopbackCanServer(port=port, start_timeout_s=5.0)
        # The blocker accepts connections, so the server must be judged by its exit.
        with pytest.raises(DeviceError, match="did not start"):
            server.start()
            server.stop()  # only reached if the check is wrong; leave nothing running
    assert not server.is_running


@pytest.mark.vcan
@pytest.mark.skipif(
    not os.path.exists("/sys/class/net/vcan0"),
    reason="no vcan0 interface (this kernel has no vcan module)",
)
def test_socketcan_vcan0_round_trip() -> None:
    with (
        open_bus(CanSettings("socketcan", "vcan0")) as a,
        open_bus(CanSettings("socketcan", "vcan0")) as b,
    ):
        a.send(can.Message(arbitration_id=0x7F0, is_extended_id=False))
        msg = b.recv(1.0)
    assert msg is not None and msg.arbitration_id == 0x7F0


def test_two_canopen_nodes_share_only_the_broadcast_ids() -> None:
    nodes = {"drive 1": canopen_cob_ids(1), "drive 2": canopen_cob_ids(2)}
    with pytest.raises(ConfigError, match="NMT"):
        check_id_collisions(nodes)
    check_id_collisions(nodes, shared=CANOPEN_BROADCAST_IDS)
    with pytest.raises(ConfigError, match="heartbeat"):
        check_id_collisions(
            {"drive 1": canopen_cob_ids(1), "other": {"x": 0x701}}, shared=CANOPEN_BROADCAST_IDS
        )

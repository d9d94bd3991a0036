"""The loopback UDP CAN bus (common.canbus.LoopbackCanBus / LoopbackUdpBus): frames
between processes' buses, never its own, and its sockets on the loopback interface only."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import can
import pytest

from common.canbus import (
    LOOPBACK_UDP_GROUP,
    LOOPBACK_UDP_INTERFACE,
    CanSettings,
    LoopbackCanBus,
    LoopbackUdpBus,
    _LoopbackMulticast,
    open_bus,
    parse_loopback_channel,
)
from common.errors import DeviceError


def test_frames_reach_the_other_members_not_the_sender() -> None:
    with LoopbackCanBus() as bus:
        assert bus.interface == LOOPBACK_UDP_INTERFACE
        assert bus.channel == f"{LOOPBACK_UDP_GROUP}:{bus.port}"
        assert bus.args == ["--can-interface", LOOPBACK_UDP_INTERFACE, "--can-channel", bus.channel]
        with open_bus(bus.settings) as a, open_bus(bus.settings) as b, open_bus(bus.settings) as c:
            a.send(can.Message(arbitration_id=0x201, data=b"\x01\x02\x03", is_extended_id=False))
            got_b, got_c = b.recv(5.0), c.recv(5.0)
            b.send(can.Message(arbitration_id=0x7F1, is_error_frame=True, is_extended_id=False))
            error = a.recv(5.0)
            own = b.recv(0.2)  # b's own error frame must not come back to b
            from_c = c.recv(5.0)
    for got in (got_b, got_c):
        assert got is not None and got.arbitration_id == 0x201 and bytes(got.data) == b"\x01\x02\x03"
        assert not got.is_extended_id and got.timestamp > 0
    assert error is not None and error.is_error_frame
    assert from_c is not None and from_c.is_error_frame  # c hears b too
    assert own is None
    assert not bus.is_running


def test_two_buses_on_different_ports_are_apart() -> None:
    with LoopbackCanBus() as one, LoopbackCanBus() as two:
        assert one.port != two.port
        with open_bus(one.settings) as a, open_bus(two.settings) as b, open_bus(one.settings) as c:
            a.send(can.Message(arbitration_id=0x10, data=b"\x00", is_extended_id=False))
            assert c.recv(5.0) is not None
            assert b.recv(0.2) is None


def test_a_process_on_the_bus_answers() -> None:
    # a separate process (as the simulated devices are) echoes one frame back with ID + 1
    script = (
        "import sys\nfrom common.canbus import CanSettings, open_bus\nimport can\n"
        "with open_bus(CanSettings('udp_loopback', sys.argv[1])) as bus:\n"
        "    print('ready', flush=True)\n"
        "    msg = bus.recv(10.0)\n"
        "    bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data, "
        "is_extended_id=False))\n"
    )
    root = Path(__file__).resolve().parents[2]
    with LoopbackCanBus() as bus, open_bus(bus.settings) as mine:
        proc = subprocess.Popen(
            [sys.executable, "-c", script, bus.channel], cwd=root, stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
            mine.send(can.Message(arbitration_id=0x600, data=b"\x40", is_extended_id=False))
            reply = mine.recv(10.0)
        finally:
            proc.wait(10.0)
    assert proc.returncode == 0
    assert reply is not None and reply.arbitration_id == 0x601 and bytes(reply.data) == b"\x40"


def test_sockets_stay_on_the_loopback_interface() -> None:
    with LoopbackCanBus() as bus, open_bus(bus.settings) as can_bus:
        assert isinstance(can_bus, LoopbackUdpBus)
        multicast = can_bus._multicast
        assert isinstance(multicast, _LoopbackMulticast)
        send, recv = multicast._send_socket, multicast._socket
        assert send.getsockname()[0] == "127.0.0.1"
        assert send.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        interface = send.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
        assert socket.inet_ntoa(interface) == "127.0.0.1"
        assert recv.getsockname() == (LOOPBACK_UDP_GROUP, bus.port)
        rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
        # the kernel doubles what it grants (bookkeeping); a starved reader loses nothing soon
        assert recv.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= min(rmem_max, 4 << 20)
        # the group is joined on lo and nowhere else (/proc/net/igmp, groups in host order hex)
        group_hex = socket.inet_aton(LOOPBACK_UDP_GROUP)[::-1].hex().upper()
        devices = []
        for line in Path("/proc/net/igmp").read_text().splitlines()[1:]:
            if not line.startswith(("\t", " ")):
                device = line.split()[1]
            elif line.split()[0] == group_hex:
                devices.append(device)
        assert devices == ["lo"]


@pytest.mark.parametrize("channel", ["", "239.255.74.16", "127.0.0.1:5000", "239.1.1.1:0", "x:1"])
def test_a_bad_channel_is_refused(channel: str) -> None:
    with pytest.raises(ValueError, match="GROUP:PORT"):
        parse_loopback_channel(channel)
    with pytest.raises(DeviceError, match="udp_loopback"):
        open_bus(CanSettings(LOOPBACK_UDP_INTERFACE, channel or None))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the socket filter is Linux's")
def test_own_frames_are_dropped_in_the_kernel() -> None:
    # read the receiving socket itself, past recv()'s own check: the filter dropped them
    with LoopbackCanBus() as bus, open_bus(bus.settings) as a, open_bus(bus.settings) as b:
        b.send(can.Message(arbitration_id=0x2, data=b"\x02", is_extended_id=False))
        assert b.recv(0.0) is None
        a.send(can.Message(arbitration_id=0x1, data=b"\x01", is_extended_id=False))
        got = a.recv(5.0)
        assert got is not None and got.arbitration_id == 0x2  # b's frame, queued first
        assert isinstance(a, LoopbackUdpBus)
        raw = a._multicast._socket
        raw.setblocking(False)
        with pytest.raises(BlockingIOError):
            raw.recv(4096)  # a's own frame never reached its socket

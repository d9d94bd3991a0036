"""CAN bus helpers shared by the CAN services (force sensor, motor drive).

Three parts:

- pure CAN-ID bookkeeping: the COB-IDs of a CANopen node
  (:func:`canopen_cob_ids`), the 16 IDs of an ATI Net CAN OEM board
  (:func:`netcanoem_ids`) and a generic overlap check
  (:func:`check_id_collisions`); no I/O;
- opening a python-can bus from the command line (:func:`add_can_args`,
  :func:`open_bus`): a flag left out means python-can's own configuration
  (its config file and the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` /
  ``CAN_BITRATE`` environment variables), so SocketCAN ``can0``/``vcan0``
  works unchanged;
- the CAN bus shared by separate processes on a machine without vcan:
  :class:`LoopbackCanBus`, python-can's ``udp_multicast`` wire format kept to the
  loopback interface (:class:`LoopbackUdpBus`; no server process, each frame one
  datagram), and :class:`LoopbackCanServer`, a python-can-remote server on
  127.0.0.1 (a process that relays each frame over WebSockets).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import http.client
import logging
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import IO, Any, Self

import can
from can.interfaces.udp_multicast.bus import (
    SO_TIMESTAMPNS,
    GeneralPurposeUdpMulticastBus,
    UdpMulticastBus,
)

from common.children import die_with_parent
from common.errors import ConfigError, DeviceError
from common.settings import Flag, add_args, nested
from common.transport import free_loopback_port

log = logging.getLogger(__name__)

#: Largest 11-bit (standard) CAN identifier.
CAN_STD_ID_MAX = 0x7FF
#: Largest CANopen node ID.
CANOPEN_NODE_ID_MAX = 127
#: Largest Net CAN OEM base ID (7 bits; the board's IDs are ``base << 4 | opcode``).
NETCANOEM_BASE_ID_MAX = 0x7F

# (name, COB-ID base, adds the node ID) of the CANopen predefined connection set
# (CiA 301); NMT and SYNC are broadcast and do not add the node ID.
_CANOPEN_OBJECTS: tuple[tuple[str, int, bool], ...] = (
    ("NMT", 0x000, False),
    ("SYNC", 0x080, False),
    ("EMCY", 0x080, True),
    ("TPDO1", 0x180, True),
    ("RPDO1", 0x200, True),
    ("TPDO2", 0x280, True),
    ("RPDO2", 0x300, True),
    ("TPDO3", 0x380, True),
    ("RPDO3", 0x400, True),
    ("TPDO4", 0x480, True),
    ("RPDO4", 0x500, True),
    ("SDO tx", 0x580, True),
    ("SDO rx", 0x600, True),
    ("heartbeat", 0x700, True),
)


#: The CANopen IDs every node shares (NMT, SYNC): not a collision between two nodes.
CANOPEN_BROADCAST_IDS = frozenset({0x000, 0x080})


def canopen_cob_ids(node_id: int) -> dict[str, int]:
    """The COB-IDs a CANopen node uses in the predefined connection set.

    Returns ``{object name: COB-ID}`` for NMT (0x000), SYNC (0x080),
    EMCY (0x080+node), TPDO1-4 (0x180/0x280/0x380/0x480+node),
    RPDO1-4 (0x200/0x300/0x400/0x500+node), SDO tx/rx (0x580/0x600+node) and
    heartbeat (0x700+node). Raises ``ValueError`` unless 1 <= node_id <= 127.
    """
    if not 1 <= node_id <= CANOPEN_NODE_ID_MAX:
        raise ValueError(f"CANopen node ID {node_id} out of range 1..{CANOPEN_NODE_ID_MAX}")
    return {name: base + (node_id if per_node else 0) for name, base, per_node in _CANOPEN_OBJECTS}


def netcanoem_ids(base_id: int) -> dict[str, int]:
    """The 16 CAN IDs of an ATI Net CAN OEM board: ``base_id << 4 | opcode``.

    Returns ``{"opcode N": CAN ID}`` for N = 0..15 (requests and replies use
    the same IDs). Raises ``ValueError`` unless 0 <= base_id <= 0x7F.
    """
    if not 0 <= base_id <= NETCANOEM_BASE_ID_MAX:
        raise ValueError(
            f"Net CAN OEM base ID {base_id:#x} out of range 0x00..{NETCANOEM_BASE_ID_MAX:#x}"
        )
    return {f"opcode {opcode}": (base_id << 4) | opcode for opcode in range(16)}


def check_id_collisions(
    named_id_sets: Mapping[str, Mapping[str, int]], *, shared: Iterable[int] = ()
) -> None:
    """Check that no CAN ID is used by two devices.

    ``named_id_sets`` maps a device name (``"force sensor base 0x7f"``) to
    ``{what: CAN ID}`` as returned by :func:`canopen_cob_ids` or
    :func:`netcanoem_ids`. IDs repeated inside one device are allowed (a
    device may share an ID between two of its own objects), and so are the IDs
    in ``shared`` (pass ``CANOPEN_BROADCAST_IDS`` when checking two CANopen
    nodes against each other: every node listens to NMT and SYNC).

    Raises :class:`~common.errors.ConfigError` naming every collision, each
    with both devices and both objects; ``ValueError`` for an ID outside
    0..0x7FF.
    """
    allowed = frozenset(shared)
    owner: dict[int, tuple[str, str]] = {}
    collisions: list[str] = []
    for device, ids in named_id_sets.items():
        for what, can_id in ids.items():
            if not 0 <= can_id <= CAN_STD_ID_MAX:
                raise ValueError(f"{device} {what}: CAN ID {can_id:#x} is not an 11-bit ID")
            if can_id in allowed:
                continue
            previous = owner.get(can_id)
            if previous is None:
                owner[can_id] = (device, what)
            elif previous[0] != device:
                collisions.append(
                    f"CAN ID {can_id:#05x} is used by {previous[0]} ({previous[1]}) "
                    f"and by {device} ({what})"
                )
    if collisions:
        raise ConfigError(
            "CAN ID collision: " + "; ".join(collisions) + " (change the sensor base ID "
            "or the drive node ID)"
        )


# --- opening a bus -----------------------------------------------------------------


@dataclass(frozen=True)
class CanSettings:
    """Which python-can bus to open; ``None`` leaves the value to python-can's
    own configuration (config file, ``CAN_*`` environment variables)."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> CanSettings:
        """The settings from flags added by :func:`add_can_args`."""
        return cls(
            interface=getattr(args, "can_interface", None),
            channel=getattr(args, "can_channel", None),
            bitrate=getattr(args, "can_bitrate", None),
        )


CAN_GROUP = "CAN bus (python-can; unset = python-can's own config)"
#: the flags of CanSettings' fields; a rig.toml table keys them can_interface, can_channel,
#: can_bitrate (a service's settings hold CanSettings with ``nested(..., flags=CAN_FLAGS)``)
CAN_FLAGS = {
    "interface": Flag("python-can interface: socketcan, virtual, remote, pcan, ...; unset: "
                      "CAN_INTERFACE or the python-can config file", name="can-interface",
                      key="can_interface", show="python-can's config"),
    "channel": Flag("channel: can0, vcan0, ws://127.0.0.1:PORT/ for remote; unset: CAN_CHANNEL",
                    name="can-channel", key="can_channel", show="python-can's config"),
    "bitrate": Flag("bit rate in bit/s, e.g. 1000000; unset: CAN_BITRATE or the interface's",
                    name="can-bitrate", key="can_bitrate", show="python-can's config"),
}


@dataclass(frozen=True)
class _CanFlags:
    can: CanSettings = nested(CanSettings, title=CAN_GROUP, flags=CAN_FLAGS)


def add_can_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--can-interface``, ``--can-channel`` and ``--can-bitrate`` (defaults
    None: python-can's own configuration decides)."""
    add_args(parser, _CanFlags)


def open_bus(settings: CanSettings | argparse.Namespace, **kwargs: Any) -> can.BusABC:
    """Open the python-can bus the settings (or parsed flags) describe.

    Extra keyword arguments go to ``can.Bus`` (``receive_own_messages=...``,
    ``can_filters=...``). Raises :class:`~common.errors.DeviceError` (with the
    python-can error as cause) when the bus cannot be opened, with a hint on
    which flag or variable to set.
    """
    if isinstance(settings, argparse.Namespace):
        settings = CanSettings.from_args(settings)
    config: dict[str, Any] = dict(kwargs)
    if settings.interface is not None:
        config["interface"] = settings.interface
    if settings.channel is not None:
        config["channel"] = settings.channel
    if settings.bitrate is not None:
        config["bitrate"] = settings.bitrate
    try:
        if settings.interface == LOOPBACK_UDP_INTERFACE:
            if settings.channel is None:
                raise ValueError(f"interface {LOOPBACK_UDP_INTERFACE} needs a channel GROUP:PORT")
            config.pop("interface")
            config.pop("bitrate", None)  # a datagram has no bit rate
            bus: can.BusABC = LoopbackUdpBus(**config)
        else:
            bus = can.Bus(**config)
    except (can.CanError, ValueError, OSError, ImportError) as err:
        raise DeviceError(
            f"cannot open CAN bus (interface={settings.interface!r}, "
            f"channel={settings.channel!r}): {err}; give --can-interface and --can-channel "
            "or set CAN_INTERFACE / CAN_CHANNEL"
        ) from err
    log.info("CAN bus open: %s", bus.channel_info)
    return bus


# --- the loopback bus ----------------------------------------------------------------

#: The ``--can-interface`` of :class:`LoopbackUdpBus` (``open_bus`` knows it; python-can does not).
LOOPBACK_UDP_INTERFACE = "udp_loopback"
#: The multicast group of the loopback buses: organisation-local scope (239.255/16), and
#: never sent beyond this host anyway (TTL 0, loopback interface only). Buses differ by port.
LOOPBACK_UDP_GROUP = "239.255.74.16"
_LOOPBACK_ADDRESS = "127.0.0.1"
#: receive buffer asked of each member's socket: a CAN frame is one datagram that holds
#: about 1 kB of socket memory, so the default 208 kB overflows (and drops frames, where
#: a TCP relay would only delay them) after some 200 frames that a starved process did
#: not read; 4 MiB (the kernel caps it at net.core.rmem_max) holds seconds of the rig's
#: busiest bus (1500 frames a second)
LOOPBACK_RCVBUF_BYTES = 4 * 1024 * 1024
# IP_MULTICAST_ALL (linux/in.h), absent from Python's socket module: 0 = deliver to this
# socket only the groups it joined itself, on the interface it joined them on
_IP_MULTICAST_ALL = 49
# SO_ATTACH_FILTER (asm-generic/socket.h), also absent: a classic BPF socket filter
_SO_ATTACH_FILTER = 26


def _drop_source_port_filter(port: int) -> bytes:
    """A classic BPF program for a UDP socket (its data starts at the UDP header):
    drop a datagram whose source port is ``port``, accept the rest."""
    program = (
        (0x28, 0, 0, 0),  # ldh [0]: the source port
        (0x15, 0, 1, port),  # jeq #port: next, else skip one
        (0x06, 0, 0, 0),  # ret #0: drop
        (0x06, 0, 0, 0xFFFFFFFF),  # ret #-1: the whole datagram
    )
    return b"".join(struct.pack("HBBI", *insn) for insn in program)


def parse_loopback_channel(channel: str) -> tuple[str, int]:
    """``"GROUP:PORT"`` -> (group, port). Raises ``ValueError`` unless GROUP is an IPv4
    multicast address (224.0.0.0/4) and 1 <= PORT <= 65535."""
    group, sep, port_text = channel.rpartition(":")
    try:
        port = int(port_text)
        packed = socket.inet_aton(group) if sep else b""
    except (ValueError, OSError):
        packed, port = b"", 0
    if len(packed) != 4 or not 224 <= packed[0] <= 239 or not 1 <= port <= 65535:
        raise ValueError(
            f"{LOOPBACK_UDP_INTERFACE} channel {channel!r}: expected GROUP:PORT with an IPv4 "
            f"multicast group, e.g. {LOOPBACK_UDP_GROUP}:43113"
        )
    return group, port


class _LoopbackMulticast(GeneralPurposeUdpMulticastBus):
    """python-can's multicast socket handler with its sockets on the loopback interface only.

    Receiving: bound to ``(group, port)``, the group joined on 127.0.0.1 only, with
    ``IP_MULTICAST_ALL`` off (no datagram of a group joined elsewhere on the host) and,
    where the kernel allows it, ``SO_BINDTODEVICE lo``. Sending: a second socket bound to
    127.0.0.1, multicast out of 127.0.0.1 with TTL 0 (a datagram with TTL 0 leaves no
    host) and multicast loopback on. Every member receives its own datagrams as well
    (the kernel loops them back to every socket of the group); they carry the sending
    socket's address and are dropped, so a bus, as on CAN, does not hear itself: in
    the kernel by a socket filter on their source port where it can be attached
    (Linux), so they wake nobody, else in ``recv``.
    """

    def __init__(self, group: str, port: int) -> None:
        self._send_socket = self._create_send_socket()
        self._own_address = self._send_socket.getsockname()
        try:
            super().__init__(group, port, hop_limit=0)
        except can.CanInitializationError:
            self._send_socket.close()
            raise

    @staticmethod
    def _bind_to_loopback_device(sock: socket.socket) -> bool:
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BINDTODEVICE, b"lo")
        except (OSError, AttributeError):  # needs CAP_NET_RAW on older kernels; not on macOS
            return False
        return True

    def _create_send_socket(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            sock.setsockopt(
                socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(_LOOPBACK_ADDRESS)
            )
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            self._bind_to_loopback_device(sock)
            sock.bind((_LOOPBACK_ADDRESS, 0))
        except OSError as err:
            sock.close()
            raise can.CanInitializationError("could not open the loopback send socket") from err
        return sock

    def _create_socket(self, address_family: socket.AddressFamily) -> socket.socket:
        # called by GeneralPurposeUdpMulticastBus.__init__: the receiving socket
        if address_family != socket.AF_INET:
            raise OSError(f"the loopback bus is IPv4 only, not {address_family!r}")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            self._bind_to_loopback_device(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, LOOPBACK_RCVBUF_BYTES)
            if sys.platform.startswith("linux"):
                sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
            try:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.timestamp_nanosecond = True
            except OSError:
                self.timestamp_nanosecond = False
            if sys.platform.startswith("linux"):
                program = ctypes.create_string_buffer(_drop_source_port_filter(self._own_address[1]))
                fprog = struct.pack("HL", 4, ctypes.addressof(program))  # struct sock_fprog
                with contextlib.suppress(OSError):  # recv drops them then
                    sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)
            sock.bind((self.group, self.port))  # this group's datagrams only
            membership = socket.inet_aton(self.group) + socket.inet_aton(_LOOPBACK_ADDRESS)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        except OSError:
            sock.close()
            raise
        return sock

    def send(self, data: bytes, timeout: float | None = None) -> None:
        try:
            sent = self._send_socket.sendto(data, (self.group, self.port))
        except OSError as err:
            raise can.CanOperationError("failed to send on the loopback bus") from err
        if sent < len(data):
            raise can.CanOperationError(f"sent {sent} of {len(data)} bytes on the loopback bus")

    def recv(self, timeout: float | None = None) -> tuple[bytes, Any, float] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            result = super().recv(timeout)
            if result is None or result[1] != self._own_address:
                return result
            if deadline is not None:  # our own datagram: wait on for the rest of the time
                timeout = max(0.0, deadline - time.monotonic())

    def shutdown(self) -> None:
        super().shutdown()
        with contextlib.suppress(OSError):
            self._send_socket.close()


class LoopbackUdpBus(UdpMulticastBus):
    """A CAN bus between processes of one host: python-can's ``udp_multicast`` bus
    (its msgpack frames, kernel receive stamps, filters in Python) with its sockets
    kept to the loopback interface (:class:`_LoopbackMulticast`).

    ``channel`` is ``"GROUP:PORT"`` (:func:`parse_loopback_channel`). Every bus on
    the same group and port sees the frames the others send, not its own; nothing
    reaches another host. ``fd`` (default False) allows CAN FD frames. Raises
    ``ValueError`` for a bad channel, ``can.CanInitializationError`` when the
    sockets cannot be opened.
    """

    def __init__(
        self,
        channel: str,
        can_filters: can.typechecking.CanFilters | None = None,
        fd: bool = False,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        group, port = parse_loopback_channel(channel)
        if receive_own_messages:
            raise can.CanInterfaceNotImplementedError("the loopback bus does not receive its own frames")
        # UdpMulticastBus.__init__ is left out on purpose: it binds every interface and
        # joins the group on the default one (a real network); its send, receive and
        # unpacking are kept
        can.BusABC.__init__(self, channel, can_filters=can_filters, **kwargs)
        self._multicast = _LoopbackMulticast(group, port)
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self.channel_info = f"{LOOPBACK_UDP_INTERFACE} {group}:{port} (loopback only, TTL 0)"


def free_loopback_udp_port() -> int:
    """A UDP port free on 127.0.0.1 now (the kernel's choice; free until someone takes it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((_LOOPBACK_ADDRESS, 0))
        return int(sock.getsockname()[1])


class _SharedBus:
    """What :class:`LoopbackCanBus` and :class:`LoopbackCanServer` offer alike: the
    flags and settings to join a bus by its ``interface`` and ``channel``, and a
    context manager around ``start`` and ``stop``."""

    interface: str

    @property
    def channel(self) -> str:
        raise NotImplementedError

    @property
    def settings(self) -> CanSettings:
        """:class:`CanSettings` for :func:`open_bus`."""
        return CanSettings(interface=self.interface, channel=self.channel)

    @property
    def args(self) -> list[str]:
        """The flags a service takes to join this bus."""
        return ["--can-interface", self.interface, "--can-channel", self.channel]

    def start(self) -> Self:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class LoopbackCanBus(_SharedBus):
    """A CAN bus for separate processes of this host, with no process behind it:
    :class:`LoopbackUdpBus` on ``LOOPBACK_UDP_GROUP`` and a free port.

    The same surface as :class:`LoopbackCanServer` (``start``, ``stop``, ``channel``,
    ``settings``, ``args``, a context manager), so a caller can take either::

        with LoopbackCanBus() as bus:
            can_bus = open_bus(bus.settings)

    ``start()`` only chooses the port (buses of concurrent runs differ by port);
    there is nothing to stop but the name.
    """

    interface = LOOPBACK_UDP_INTERFACE
    pid = None  # no process

    def __init__(self, port: int | None = None, *, group: str = LOOPBACK_UDP_GROUP) -> None:
        parse_loopback_channel(f"{group}:{port or 1}")  # raises ValueError when bad
        self._requested_port = port
        self.group = group
        self.port: int | None = None

    @property
    def channel(self) -> str:
        """The channel of the bus, ``GROUP:PORT``."""
        if self.port is None:
            raise RuntimeError("LoopbackCanBus is not started; call start() first")
        return f"{self.group}:{self.port}"

    @property
    def is_running(self) -> bool:
        return self.port is not None

    def start(self) -> LoopbackCanBus:
        """Choose the port; returns self."""
        if self.port is not None:
            raise RuntimeError("LoopbackCanBus already started")
        self.port = self._requested_port or free_loopback_udp_port()
        log.info("loopback CAN bus on udp %s:%s (loopback only)", self.group, self.port)
        return self

    def stop(self) -> None:
        """Forget the port (idempotent)."""
        self.port = None



def _is_can_remote_server(port: int) -> bool:
    """Whether a python-can-remote server answers HTTP on 127.0.0.1:port (its
    ``Server`` header names python-can), so a stranger on the port does not count."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=0.5)
    try:
        conn.request("GET", "/slipgrip-probe")
        response = conn.getresponse()
        response.read()
        return "python-can" in (response.getheader("Server") or "")
    except (OSError, http.client.HTTPException):
        return False
    finally:
        conn.close()


class LoopbackCanServer(_SharedBus):
    """A python-can-remote server on 127.0.0.1: a CAN bus for separate processes.

    Runs ``python -m can_remote -i virtual -c 0 -H 127.0.0.1 -p PORT`` as a
    subprocess on a free port; every client that opens interface ``remote``
    with channel ``ws://127.0.0.1:PORT/`` sees the frames the other clients
    send (not its own). Use as a context manager::

        with LoopbackCanServer() as server:
            bus = open_bus(server.settings)

    ``start()`` returns once the server answers on its port (polled, with
    ``start_timeout_s``); it raises :class:`~common.errors.DeviceError` when
    the server exits or does not listen in time (after ``attempts`` tries on
    fresh ports). ``stop()`` terminates it (then kills it after 5 s).
    """

    interface = "remote"

    def __init__(
        self,
        port: int | None = None,
        *,
        python: str | None = None,
        start_timeout_s: float = 15.0,
        attempts: int = 3,
    ) -> None:
        if start_timeout_s <= 0:
            raise ValueError(f"start_timeout_s must be > 0, got {start_timeout_s}")
        self._requested_port = port
        self._python = python or sys.executable
        self._start_timeout_s = start_timeout_s
        self._attempts = max(1, attempts)
        self._proc: subprocess.Popen[bytes] | None = None
        self._log_file: IO[bytes] | None = None
        self.port: int | None = None

    @property
    def channel(self) -> str:
        """The python-can channel of the running server, ``ws://127.0.0.1:PORT/``."""
        if self.port is None:
            raise RuntimeError("LoopbackCanServer is not running; call start() first")
        return f"ws://127.0.0.1:{self.port}/"

    @property
    def is_running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> LoopbackCanServer:
        """Start the server and wait until it accepts connections; returns self."""
        if self._proc is not None:
            raise RuntimeError("LoopbackCanServer already started")
        last_error = ""
        for _ in range(self._attempts if self._requested_port is None else 1):
            port = self._requested_port or free_loopback_port()
            error = self._try_start(port)
            if error is None:
                self.port = port
                log.info("loopback CAN server on ws://127.0.0.1:%s/ (pid %s)", port, self.pid)
                return self
            last_error = error
        raise DeviceError(f"loopback CAN server (python -m can_remote) did not start: {last_error}")

    @property
    def pid(self) -> int | None:
        """The server process's pid while it runs (None before ``start()``)."""
        return self._proc.pid if self._proc is not None else None

    def _try_start(self, port: int) -> str | None:
        # The server logs at DEBUG and cannot be made quieter; keep that out of the
        # test output but at hand for the error message.
        log_file = tempfile.TemporaryFile()  # noqa: SIM115 (kept open while the server runs)
        proc = subprocess.Popen(
            [
                self._python,
                "-m",
                "can_remote",
                "-i",
                "virtual",
                "-c",
                "0",
                "-H",
                "127.0.0.1",
                "-p",
                str(port),
            ],
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            # its own session: a Ctrl-C or a signal to the caller's process group must
            # not take the bus away before the services on it have stopped; stop() ends it,
            # and the caller's death, however it dies
            start_new_session=True,
            preexec_fn=die_with_parent(),
        )
        deadline = time.monotonic() + self._start_timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                error = f"exited with code {proc.returncode}: {self._tail(log_file)}"
                log_file.close()
                return error
            if not _is_can_remote_server(port):
                time.sleep(0.02)  # poll interval of the condition, not a wait for the peer
                continue
            if proc.poll() is not None:  # someone else answered on that port
                continue
            self._proc, self._log_file = proc, log_file
            return None
        self._terminate(proc)
        error = f"not listening on 127.0.0.1:{port} after {self._start_timeout_s} s: " + self._tail(
            log_file
        )
        log_file.close()
        return error

    @staticmethod
    def _tail(log_file: IO[bytes], n_bytes: int = 2000) -> str:
        log_file.seek(0, os.SEEK_END)
        size = log_file.tell()
        log_file.seek(max(0, size - n_bytes))
        return log_file.read().decode(errors="replace").strip()

    @staticmethod
    def _terminate(proc: subprocess.Popen[bytes]) -> None:
        if proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)

    def stop(self) -> None:
        """Stop the server (idempotent)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            self._terminate(proc)
        if self._log_file is not None:
            with contextlib.suppress(OSError):
                self._log_file.close()
            self._log_file = None
        self.port = None


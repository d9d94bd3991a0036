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
- :class:`LoopbackCanServer`: a python-can-remote server on 127.0.0.1, the
  CAN bus shared by separate processes on a machine without vcan.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import logging
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import IO, Any

import can

from common.children import die_with_parent
from common.errors import ConfigError, DeviceError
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


def add_can_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--can-interface``, ``--can-channel`` and ``--can-bitrate`` (defaults
    None: python-can's own configuration decides)."""
    group = parser.add_argument_group("CAN bus (python-can; unset = python-can's own config)")
    group.add_argument(
        "--can-interface",
        default=None,
        help="python-can interface: socketcan, virtual, remote, pcan, ... "
        "(default: CAN_INTERFACE or the python-can config file)",
    )
    group.add_argument(
        "--can-channel",
        default=None,
        help="channel: can0, vcan0, ws://127.0.0.1:PORT/ for remote (default: CAN_CHANNEL)",
    )
    group.add_argument(
        "--can-bitrate",
        type=int,
        default=None,
        help="bit rate in bit/s, e.g. 1000000 (default: CAN_BITRATE or the interface's)",
    )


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


class LoopbackCanServer:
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
    def settings(self) -> CanSettings:
        """:class:`CanSettings` for :func:`open_bus`."""
        return CanSettings(interface=self.interface, channel=self.channel)

    @property
    def args(self) -> list[str]:
        """The flags a service takes to join this bus."""
        return ["--can-interface", self.interface, "--can-channel", self.channel]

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

    def __enter__(self) -> LoopbackCanServer:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

"""The simulated board and the driver against the ATI manual's byte layouts.

Every expected frame is written out as literal bytes from the layouts in
docs/devices.md (ATI manual 9610-05-1030-04, 2019, sections
7.1-7.3 and 8): identifier ``base << 4 | opcode``, big-endian data. Nothing
here is derived from our own tables (services/force/netcanoem.py), so a wrong
table fails these tests instead of agreeing with itself. The frames are real
CAN frames: on python-can's ``virtual`` bus and, for the extra-byte check, on
the loopback server that joins separate clients (common.canbus.LoopbackCanServer).
"""

from __future__ import annotations

import struct
import time
import uuid
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest

from common.canbus import LoopbackCanServer, open_bus
from common.errors import DeviceError, DeviceTimeoutError
from services.force.device import NetCanOemSensor
from services.force.protocol import FirmwareVersion
from services.force.simulated import SimulatedBoardConfig, SimulatedNetCanOem, constant
from tests.conftest import wait_until

#: An identity matrix but for row Fz = (0.25, -2.0, 1.5, 0, 0, 0): float32
#: 0x3E800000, 0xC0000000, 0x3FC00000, 0.
MATRIX = tuple(
    (0.25, -2.0, 1.5, 0.0, 0.0, 0.0) if i == 2 else tuple(1.0 if j == i else 0.0 for j in range(6))
    for i in range(6)
)
#: Unloaded gauges SG0..SG5, chosen so that each reads differently in hex.
OFFSETS = (0x0102, 0x0304, 0x0506, -2, 0x0708, -32768)


def _config(firmware: tuple[int, int, int], **extra: Any) -> SimulatedBoardConfig:
    return SimulatedBoardConfig(
        firmware=FirmwareVersion(*firmware),
        matrix=MATRIX,
        offset_counts=OFFSETS,
        counts_per_torque=0x01020304,
        serial="FT24117",
        **extra,
    )


#: (request ID, request data) -> the reply frames, as (ID, data), of a board at
#: the factory base 0x20, firmware 3.8.0, _config() otherwise, status 0x8040.
MANUAL_EXCHANGES: tuple[tuple[int, bytes, tuple[tuple[int, bytes], ...]], ...] = (
    # 0x0 read SG data: status u16, sg0, sg2, sg4 on 0x200; sg1, sg3, sg5 on 0x201
    (
        0x200,
        b"",
        ((0x200, b"\x80\x40\x01\x02\x05\x06\x07\x08"), (0x201, b"\x03\x04\xff\xfe\x80\x00")),
    ),
    # 0x2 read matrix row, axis 2 (Fz): two f32 each on 0x202, 0x203, 0x204
    (
        0x202,
        b"\x02",
        (
            (0x202, b"\x3e\x80\x00\x00\xc0\x00\x00\x00"),
            (0x203, b"\x3f\xc0\x00\x00\x00\x00\x00\x00"),
            (0x204, b"\x00" * 8),
        ),
    ),
    # 0x5 read serial number: 8 bytes ASCII
    (0x205, b"", ((0x205, b"FT24117\x00"),)),
    # 0x6 set active calibration 0: 1 byte echo
    (0x206, b"\x00", ((0x206, b"\x00"),)),
    # 0x7 read counts per unit: u32 force (1,000,000), u32 torque
    (0x207, b"", ((0x207, b"\x00\x0f\x42\x40\x01\x02\x03\x04"),)),
    # 0x8 read unit codes: force code, torque code (the board's configured N, N-m)
    (0x208, b"", ((0x208, b"\x02\x03"),)),
    # 0xF read firmware version: major u8, minor u8, build u16
    (0x20F, b"", ((0x20F, b"\x03\x08\x00\x00"),)),
)


@pytest.fixture
def virtual_channel() -> str:
    return f"manual-{uuid.uuid4().hex}"


@pytest.fixture
def client(virtual_channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=virtual_channel)
    yield bus
    bus.shutdown()


@pytest.fixture
def board_bus(virtual_channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=virtual_channel)
    yield bus
    bus.shutdown()


def _exchange(bus: can.BusABC, can_id: int, data: bytes, n_replies: int) -> list[tuple[int, bytes]]:
    bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    got: list[tuple[int, bytes]] = []
    deadline = time.monotonic() + 5.0
    while len(got) < n_replies:
        msg = bus.recv(max(0.0, deadline - time.monotonic()))
        assert msg is not None, (
            f"request {can_id:#05x} {data.hex()}: {len(got)} of {n_replies} replies"
        )
        got.append((msg.arbitration_id, bytes(msg.data)))
    return got


def test_the_board_answers_the_manual_layouts_with_or_without_an_extra_zero_byte() -> None:
    """On the loopback server (separate python-can clients, as separate processes
    would be): each request, sent as the manual says and again with one zero byte
    more (the public Mini45 driver), gets the same literal reply."""
    with (
        LoopbackCanServer() as server,
        open_bus(server.settings) as board_bus,
        open_bus(server.settings) as bus,
    ):
        board = SimulatedNetCanOem(board_bus, _config((3, 8, 0)), constant((0.0,) * 6))
        board.status = 0x8040
        with board:
            for can_id, data, replies in MANUAL_EXCHANGES:
                plain = _exchange(bus, can_id, data, len(replies))
                padded = _exchange(bus, can_id, data + b"\x00", len(replies))
                assert plain == list(replies), f"{can_id:#05x}"
                assert padded == plain, f"{can_id:#05x} with an extra zero byte"
        stats = board.stats()
    assert stats["extra_byte_requests"] == len(MANUAL_EXCHANGES)
    assert stats["requests"] == 2 * len(MANUAL_EXCHANGES)
    assert stats["unsupported_requests"] == 0 and stats["ignored_frames"] == 0


def _no_reply_then_firmware(
    bus: can.BusABC, board: SimulatedNetCanOem, requests: list[int]
) -> None:
    """Send ``requests`` (DLC 0), wait until the board has counted them as
    unsupported, then ask for the firmware: the next frame on the bus must be
    the firmware reply, so none of the requests was answered."""
    before = board.unsupported_requests
    for can_id in requests:
        bus.send(can.Message(arbitration_id=can_id, data=b"", is_extended_id=False))
    wait_until(
        lambda: board.unsupported_requests == before + len(requests),
        5.0,
        what="the board to see the unsupported requests",
    )
    ((reply_id, _),) = _exchange(bus, 0x20F, b"", 1)
    assert reply_id == 0x20F


@pytest.mark.parametrize(
    ("firmware", "answered", "silent"),
    [
        # before 3.7: no counts per unit (0x7), no unit codes (0x8), no diagnostic ADC (0x9)
        ((3, 2, 7), [], [0x207, 0x208, 0x209]),
        # 3.7: counts and units; the diagnostic ADC only from 3.8.x
        ((3, 7, 0), [0x207, 0x208], [0x209]),
        ((3, 8, 0), [0x207, 0x208, 0x209], []),
    ],
)
def test_the_board_gates_commands_by_firmware(
    client: can.BusABC,
    board_bus: can.BusABC,
    firmware: tuple[int, int, int],
    answered: list[int],
    silent: list[int],
) -> None:
    with SimulatedNetCanOem(board_bus, _config(firmware)) as board:
        ((_, version),) = _exchange(client, 0x20F, b"", 1)
        assert version == bytes([firmware[0], firmware[1]]) + struct.pack(">H", firmware[2])
        for can_id in answered:
            ((reply_id, _),) = _exchange(client, can_id, b"\x00" if can_id == 0x209 else b"", 1)
            assert reply_id == can_id
        if silent:
            _no_reply_then_firmware(client, board, silent)
        assert board.unsupported_requests == len(silent)


def test_an_old_board_scales_for_a_million_counts(
    client: can.BusABC, board_bus: can.BusABC
) -> None:
    """Firmware 3.2.7 ignores the configured 0x01020304 counts per N*m: its
    matrix is scaled for 1,000,000, so Tx = 1 mN*m (an identity row) reads 1000
    counts on SG3, not 16,909."""
    with SimulatedNetCanOem(board_bus, _config((3, 2, 7)), constant((0.0, 0.0, 0.0, 1e-3, 0, 0))):
        (_first, second) = _exchange(client, 0x200, b"", 2)
    # sg1, sg3, sg5: SG3 = -2 + 1000 = 998 = 0x03E6
    assert second == (0x201, b"\x03\x04\x03\xe6\x80\x00")


def test_a_public_style_client_with_zero_byte_requests_reads_the_load(
    client: can.BusABC, board_bus: can.BusABC
) -> None:
    """A client written from the manual alone, as the public python-can Mini45
    driver is: every request with one zero byte; decoded with struct here."""
    load = (0.005, -0.0025, 0.01, 0.001, -0.0015, 0.0005)  # within 16-bit gauges
    with SimulatedNetCanOem(board_bus, _config((3, 8, 0)), constant(load)):

        def ask(opcode: int, n: int, data: bytes = b"\x00") -> list[bytes]:
            return [d for _, d in _exchange(client, 0x200 | opcode, data, n)]

        (serial,) = ask(0x5, 1)
        (version,) = ask(0xF, 1)
        (counts,) = ask(0x7, 1)
        (units,) = ask(0x8, 1)
        matrix = np.array(
            [
                struct.unpack(">ff", a) + struct.unpack(">ff", b) + struct.unpack(">ff", c)
                for a, b, c in (ask(0x2, 3, bytes([axis, 0])) for axis in range(6))
            ]
        )
        raw_1, raw_2 = ask(0x0, 2)
    assert serial.rstrip(b"\x00") == b"FT24117" and version[:2] == b"\x03\x08"
    assert units == b"\x02\x03"  # N and N-m: no conversion below
    per_force, per_torque = struct.unpack(">II", counts)
    status, sg0, sg2, sg4 = struct.unpack(">Hhhh", raw_1)
    sg1, sg3, sg5 = struct.unpack(">hhh", raw_2)
    gauges = np.array([sg0, sg1, sg2, sg3, sg4, sg5]) - np.array(OFFSETS)
    wrench = matrix @ gauges / np.array([per_force] * 3 + [per_torque] * 3)
    assert status == 0
    # one count of rounding on each gauge: at most sum |row| / 2 / counts per unit
    bound = np.abs(matrix).sum(axis=1) * 0.5 / np.array([per_force] * 3 + [per_torque] * 3)
    assert np.all(np.abs(wrench - np.array(load)) <= bound + 1e-12), (wrench, load)


@pytest.mark.parametrize("firmware", [(3, 2, 7), (3, 8, 0)])
def test_the_driver_asks_firmware_first_and_an_old_board_nothing_it_lacks(
    client: can.BusABC, board_bus: can.BusABC, firmware: tuple[int, int, int]
) -> None:
    """The driver's requests as the board received them: the manual's data (none,
    or the one byte of an axis or index), firmware first, and on a board before
    3.7 no 0x7 or 0x8 (the board would count them as unsupported and not answer:
    the driver would wait for a reply that never comes)."""
    seen: list[tuple[int, bytes]] = []

    def record(request: can.Message, replies: list[can.Message]) -> list[can.Message]:
        seen.append((request.arbitration_id, bytes(request.data)))
        return replies

    with SimulatedNetCanOem(board_bus, _config(firmware), reply_filter=record) as board:
        info = NetCanOemSensor(client, timeout_s=2.0).connect()
    old = firmware < (3, 7, 0)
    assert seen == [
        (0x20F, b""),
        (0x205, b""),
        (0x206, b"\x00"),
        *((0x202, bytes([axis])) for axis in range(6)),
        *(() if old else ((0x207, b""), (0x208, b""))),
    ]
    assert board.unsupported_requests == 0 and board.extra_byte_requests == 0
    assert info.counts_reported is (not old) and info.units_reported is (not old)
    assert info.calibration.counts_per_force == 1_000_000
    assert info.calibration.counts_per_torque == (1_000_000 if old else 0x01020304)
    assert (info.calibration.force_unit, info.calibration.torque_unit) == (2, 3)


def test_the_driver_refuses_a_command_the_firmware_lacks_at_once(
    client: can.BusABC, board_bus: can.BusABC
) -> None:
    with SimulatedNetCanOem(board_bus, _config((3, 2, 7))) as board:
        sensor = NetCanOemSensor(client, timeout_s=30.0)  # a wait would be noticed
        sensor.connect()
        with pytest.raises(DeviceError, match="read counts per unit needs firmware 3.7 or later"):
            sensor.read_counts_per_unit()
        with pytest.raises(DeviceError, match="read unit codes needs firmware 3.7"):
            sensor.read_unit_codes()
        assert board.unsupported_requests == 0  # nothing was sent


def test_every_request_times_out_naming_itself(client: can.BusABC, board_bus: can.BusABC) -> None:
    def drop_serial(request: can.Message, replies: list[can.Message]) -> list[can.Message]:
        return [] if request.arbitration_id == 0x205 else replies

    with SimulatedNetCanOem(board_bus, _config((3, 8, 0)), reply_filter=drop_serial):
        sensor = NetCanOemSensor(client)
        with pytest.raises(
            DeviceTimeoutError,
            match=r"base ID 0x20\): read serial number: 0 of 1 replies within 50\.0 ms; "
            r"check the base ID \(--base-id; factory 0x20\), the bus bit rate \(factory 250",
        ):
            sensor.connect(timeout_s=0.05)

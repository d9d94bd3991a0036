"""The driver against the simulated board on python-can's virtual bus (real frames)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from common.canbus import CanSettings, open_bus
from common.errors import DeviceFaultError, DeviceTimeoutError
from services.force import netcanoem as table
from services.force import protocol
from services.force.device import NetCanOemSensor, realtime_stamp_ns
from services.force.protocol import FirmwareVersion, ProtocolError
from services.force.simulated import (
    DEFAULT_MATRIX,
    SimulatedBoardConfig,
    SimulatedNetCanOem,
    constant,
    scripted,
)
from tests.conftest import wait_until


@pytest.fixture
def board(bus_pair: tuple[can.BusABC, can.BusABC]) -> Iterator[SimulatedNetCanOem]:
    sim = SimulatedNetCanOem(bus_pair[1])
    with sim:
        yield sim


@pytest.fixture
def sensor(bus_pair: tuple[can.BusABC, can.BusABC], board: SimulatedNetCanOem) -> NetCanOemSensor:
    return NetCanOemSensor(bus_pair[0], timeout_s=2.0)


def test_connect_reads_identity_and_calibration(
    sensor: NetCanOemSensor, board: SimulatedNetCanOem
) -> None:
    info = sensor.connect()
    assert sensor.is_connected
    assert info.serial == "FT24117"
    assert info.firmware == FirmwareVersion(3, 8, 0)
    assert info.calibration_index == 0
    assert info.counts_reported
    assert info.calibration.counts_per_force == 1_000_000
    assert info.calibration.counts_per_torque == 1_000_000
    assert (info.calibration.force_unit, info.calibration.torque_unit) == (2, 3)
    # The matrix arrives as float32, row by row.
    assert np.array_equal(
        info.calibration.matrix, np.asarray(DEFAULT_MATRIX, dtype=np.float32).astype(float)
    )
    assert sensor.counters.timeouts == 0


@pytest.mark.parametrize(
    ("force_unit", "torque_unit", "counts_force", "counts_torque"),
    [(2, 3, 1_000_000, 1_000_000), (1, 1, 250_000, 4_000_000), (4, 4, 900_000_000, 20_000)],
)
def test_wrench_recovered_within_one_count(
    bus_pair: tuple[can.BusABC, can.BusABC],
    force_unit: int,
    torque_unit: int,
    counts_force: int,
    counts_torque: int,
) -> None:
    config = SimulatedBoardConfig(
        force_unit=force_unit,
        torque_unit=torque_unit,
        counts_per_force=counts_force,
        counts_per_torque=counts_torque,
    )
    wrenches = [(1.0, -2.0, -10.0, 0.02, -0.03, 0.01), (0.0, 0.5, 4.0, -0.01, 0.0, 0.002)]
    source = scripted([(1, wrenches[0]), (1, wrenches[1])])
    with SimulatedNetCanOem(bus_pair[1], config, source) as sim:
        sensor = NetCanOemSensor(bus_pair[0], timeout_s=2.0)
        cal = sensor.connect().calibration
        offset = np.asarray(config.offset_counts)
        for wrench in wrenches:
            sample = sensor.read_gauges()
            got = cal.wrench_si(sample.gauges, offset)
            assert np.all(np.abs(got - np.asarray(wrench)) <= cal.one_count_si() + 1e-12), (
                got,
                wrench,
            )
        assert sim.sg_requests == 2


def test_old_firmware_assumes_a_million_counts(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    config = SimulatedBoardConfig(firmware=FirmwareVersion(3, 2, 7), counts_per_force=5)
    with SimulatedNetCanOem(bus_pair[1], config) as sim:
        sensor = NetCanOemSensor(bus_pair[0], timeout_s=2.0)
        info = sensor.connect()
        assert not info.counts_reported
        assert info.calibration.counts_per_force == table.DEFAULT_COUNTS_PER_UNIT
        assert info.calibration.counts_per_torque == table.DEFAULT_COUNTS_PER_UNIT
        assert not info.units_reported
        # the driver never asked for counts or units: firmware, serial, calibration, 6 rows
        assert sim.requests == 9
        assert sim.unsupported_requests == 0


def test_calibration_echo_mismatch_is_a_fault(sensor: NetCanOemSensor) -> None:
    with pytest.raises(DeviceFaultError, match="echoed 0"):
        sensor.connect(calibration_index=3)
    assert not sensor.is_connected
    with pytest.raises(ValueError):
        sensor.set_calibration(16)


def test_stamp_is_the_receive_time_of_the_second_reply(sensor: NetCanOemSensor) -> None:
    sensor.connect()
    before = time.time_ns()
    sample = sensor.read_gauges()
    after = time.time_ns()
    assert before <= sample.stamp_ns <= after
    assert sensor.counters.clock_fallbacks == 0


def test_status_word_comes_through(sensor: NetCanOemSensor, board: SimulatedNetCanOem) -> None:
    sensor.connect()
    board.status = protocol.status_word("any_error", "temperature_too_high")
    sample = sensor.read_gauges()
    assert sample.status == 0x8800
    assert protocol.status_names(sample.status) == ("temperature_too_high", "any_error")


def _drop_second_sg_reply(request: can.Message, replies: list[can.Message]) -> list[can.Message]:
    return replies[:1] if request.arbitration_id & 0xF == 0 else replies


def test_missing_reply_times_out_and_is_counted(
    sensor: NetCanOemSensor, board: SimulatedNetCanOem
) -> None:
    sensor.connect()
    sensor.timeout_s = 0.02
    board.reply_filter = _drop_second_sg_reply
    with pytest.raises(DeviceTimeoutError, match="1 of 2 replies"):
        sensor.read_gauges()
    assert sensor.counters.timeouts == 1
    board.reply_filter = None
    assert len(sensor.read_gauges().gauges) == 6  # the driver recovers


def test_a_reply_queued_in_time_counts_though_it_is_read_after_the_deadline(
    bus_pair: tuple[can.BusABC, can.BusABC], sensor: NetCanOemSensor, board: SimulatedNetCanOem,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The poller descheduled between the two replies of a gauge read (a loaded
    machine): the second waits in the queue past the timeout; it is the answer, not a
    miss (before: a timeout, and the reply counted as a stray by the next request)."""
    sensor.connect()
    driver = bus_pair[0]
    assert isinstance(driver, VirtualBus)  # its queue is what the board's replies wait in
    recv = driver.recv
    stalls: list[can.Message] = []

    def recv_then_stall(timeout: float | None = None) -> can.Message | None:
        msg = recv(timeout)
        if msg is not None and not stalls:
            wait_until(lambda: driver.queue.qsize() >= 1, 2.0, what="the second reply queued")
            stalls.append(msg)
            time.sleep(0.03)  # past the 10 ms timeout, the second reply already there
        return msg

    monkeypatch.setattr(driver, "recv", recv_then_stall)
    sensor.timeout_s = 0.01
    assert len(sensor.read_gauges().gauges) == 6
    assert stalls and sensor.counters.timeouts == 0 and sensor.counters.unexpected_frames == 0


def test_late_reply_is_not_taken_for_the_next_one(
    bus_pair: tuple[can.BusABC, can.BusABC], sensor: NetCanOemSensor, board: SimulatedNetCanOem
) -> None:
    sensor.connect()
    stale = protocol.encode_sg(board.config.base_id, 0xFFFF, [9] * 6)
    for frame in stale:  # a reply nobody asked for, queued before the next request
        bus_pair[1].send(frame)
    deadline = time.monotonic() + 2.0
    sample = sensor.read_gauges()
    while sensor.counters.unexpected_frames < 2 and time.monotonic() < deadline:
        sample = sensor.read_gauges()
    assert sample.status == 0
    assert sensor.counters.unexpected_frames == 2


def test_wrong_length_reply_is_a_protocol_error(
    sensor: NetCanOemSensor, board: SimulatedNetCanOem
) -> None:
    sensor.connect()

    def truncate(request: can.Message, replies: list[can.Message]) -> list[can.Message]:
        if request.arbitration_id & 0xF == 0:
            first = replies[0]
            replies[0] = can.Message(
                arbitration_id=first.arbitration_id,
                data=bytes(first.data)[:7],
                is_extended_id=False,
            )
        return replies

    board.reply_filter = truncate
    with pytest.raises(ProtocolError, match="7 data bytes, expected 8"):
        sensor.read_gauges()
    assert sensor.counters.bad_replies == 1


def test_error_frames_and_foreign_ids_are_counted_not_fatal(
    sensor: NetCanOemSensor, board: SimulatedNetCanOem
) -> None:
    sensor.connect()

    def noisy(request: can.Message, replies: list[can.Message]) -> list[can.Message]:
        extra = [
            can.Message(arbitration_id=0x181, data=b"\x00" * 8, is_extended_id=False),
            can.Message(arbitration_id=0x7F0, is_error_frame=True, is_extended_id=False),
            can.Message(arbitration_id=0x1FFFF7F0, data=b"", is_extended_id=True),
        ]
        return [replies[0], *extra, *replies[1:]]

    board.reply_filter = noisy
    sample = sensor.read_gauges()
    assert len(sample.gauges) == 6
    assert sensor.counters.error_frames == 1
    assert sensor.counters.foreign_frames == 2
    assert sensor.counters.timeouts == 0


def test_reset_forgets_the_calibration(sensor: NetCanOemSensor, board: SimulatedNetCanOem) -> None:
    sensor.connect()
    sensor.reset()
    assert not sensor.is_connected
    wait_until(lambda: board.resets > 0, 2.0, what="the board to see the reset")
    assert board.resets == 1


def test_no_board_times_out(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    sensor = NetCanOemSensor(bus_pair[0], base_id=0x33)
    with pytest.raises(DeviceTimeoutError, match="base ID 0x33"):
        sensor.connect(timeout_s=0.02)


def test_board_saturates_gauges_to_int16(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    with SimulatedNetCanOem(bus_pair[1], source=constant((0.0, 0.0, 1e6))) as sim:
        assert max(sim.gauges_for((0.0, 0.0, 1e6))) == 32767


def test_realtime_stamp_checks_the_clock() -> None:
    now_ns = time.time_ns()
    assert realtime_stamp_ns(now_ns / 1e9, now_ns) == pytest.approx(now_ns, abs=1000)
    assert realtime_stamp_ns(0.0, now_ns) is None
    assert realtime_stamp_ns(time.monotonic(), now_ns) is None  # boot-relative clock
    assert realtime_stamp_ns(now_ns / 1e9 + 10.0, now_ns) is None


HARDWARE = os.environ.get("SLIPGRIP_FT_CAN")  # e.g. "socketcan:can0" or "pcan:PCAN_USBBUS1"


@pytest.mark.skipif(
    not HARDWARE, reason="no real F/T board: set SLIPGRIP_FT_CAN=interface:channel to run"
)
def test_real_board_connects_and_reads() -> None:
    """The same driver against a real Net CAN OEM board (base ID from SLIPGRIP_FT_BASE_ID)."""
    assert HARDWARE is not None
    interface, _, channel = HARDWARE.partition(":")
    base_id = int(os.environ.get("SLIPGRIP_FT_BASE_ID", hex(table.DEFAULT_BASE_ID)), 0)
    with open_bus(CanSettings(interface, channel)) as bus:
        sensor = NetCanOemSensor(bus, base_id, timeout_s=0.05)
        info = sensor.connect()
        assert info.serial
        sample = sensor.read_gauges()
        assert len(sample.gauges) == 6
        assert abs(sample.stamp_ns - time.time_ns()) < 1e9

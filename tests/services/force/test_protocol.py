"""The Net CAN OEM codec: every opcode's layout and byte order, status bits, units, fuzz."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from services.force import netcanoem as table
from services.force import protocol
from services.force.netcanoem import Opcode
from services.force.protocol import Calibration, FirmwareVersion, ProtocolError

BASE = 0x12


def test_ids_are_base_shifted_or_opcode() -> None:
    assert protocol.can_id(0x7F, Opcode.READ_FIRMWARE) == 0x7FF
    assert protocol.can_id(BASE, Opcode.READ_SG) == 0x120
    assert protocol.split_id(0x12F) == (BASE, 0xF)
    assert protocol.sensor_ids(BASE) == frozenset(range(0x120, 0x130))
    with pytest.raises(ValueError):
        protocol.can_id(0x80, 0)
    with pytest.raises(ValueError):
        protocol.can_id(0, 16)


def test_opcode_numbers_match_the_manual() -> None:
    assert {op.name: int(op) for op in Opcode} == {
        "READ_SG": 0,
        "READ_SG_B": 1,
        "READ_MATRIX": 2,
        "READ_MATRIX_B": 3,
        "READ_MATRIX_C": 4,
        "READ_SERIAL": 5,
        "SET_CALIBRATION": 6,
        "READ_COUNTS_PER_UNIT": 7,
        "READ_UNIT_CODES": 8,
        "READ_DIAGNOSTIC_ADC": 9,
        "RESET": 12,
        "SET_BASE_ID": 13,
        "SET_BAUD_RATE": 14,
        "READ_FIRMWARE": 15,
    }


@pytest.mark.parametrize(
    ("command", "values", "data"),
    [
        (table.READ_SG, (), b""),
        (table.READ_MATRIX, (3,), b"\x03"),
        (table.READ_SERIAL, (), b""),
        (table.SET_CALIBRATION, (7,), b"\x07"),
        (table.READ_COUNTS_PER_UNIT, (), b""),
        (table.READ_UNIT_CODES, (), b""),
        (table.READ_DIAGNOSTIC_ADC, (2,), b"\x02"),
        (table.RESET, (), b""),
        (table.READ_FIRMWARE, (), b""),
    ],
)
def test_request_layouts(command: table.Command, values: tuple[int, ...], data: bytes) -> None:
    msg = protocol.encode_request(BASE, command, *values)
    assert msg.arbitration_id == (BASE << 4) | command.opcode
    assert not msg.is_extended_id
    assert bytes(msg.data) == data
    assert protocol.decode_request(command, data) == values


def test_request_with_the_wrong_length_is_rejected() -> None:
    with pytest.raises(ProtocolError, match="expected 1"):
        protocol.decode_request(table.READ_MATRIX, b"")
    with pytest.raises(ValueError):
        protocol.encode_request(BASE, table.SET_CALIBRATION, 300)


def test_strain_gauge_replies_big_endian_and_interleaved() -> None:
    status = 0x8040
    gauges = (1, -2, 0x0304, -32768, 32767, 0x0506)
    first, second = protocol.encode_sg(BASE, status, gauges)
    assert first.arbitration_id == (BASE << 4) | 0
    assert second.arbitration_id == (BASE << 4) | 1
    # reply 1: status, SG0, SG2, SG4; reply 2: SG1, SG3, SG5 -- all big-endian
    assert bytes(first.data) == b"\x80\x40" + b"\x00\x01" + b"\x03\x04" + b"\x7f\xff"
    assert bytes(second.data) == b"\xff\xfe" + b"\x80\x00" + b"\x05\x06"
    assert protocol.decode_sg(bytes(first.data), bytes(second.data)) == (status, gauges)


@pytest.mark.parametrize(("len_1", "len_2"), [(7, 6), (8, 5), (8, 8), (0, 6), (6, 8)])
def test_strain_gauge_wrong_lengths(len_1: int, len_2: int) -> None:
    with pytest.raises(ProtocolError, match="read strain gauges"):
        protocol.decode_sg(bytes(len_1), bytes(len_2))


def test_matrix_row_replies_are_float_pairs_big_endian() -> None:
    row = (1.5, -2.25, 1641.3, 0.0, -1e-3, 3.0e6)
    replies = protocol.encode_matrix_row(BASE, row)
    assert [m.arbitration_id & 0xF for m in replies] == [2, 3, 4]
    assert bytes(replies[0].data) == struct.pack(">ff", 1.5, -2.25)
    assert bytes(replies[0].data)[:4] == b"\x3f\xc0\x00\x00"  # 1.5, IEEE-754 single, big-endian
    decoded = protocol.decode_matrix_row([bytes(m.data) for m in replies])
    assert decoded == tuple(float(np.float32(v)) for v in row)
    with pytest.raises(ProtocolError, match="reply 2"):
        protocol.decode_matrix_row([bytes(8), bytes(4), bytes(8)])
    with pytest.raises(ValueError):
        protocol.decode_matrix_row([bytes(8), bytes(8)])


def test_serial_number_ascii_padded() -> None:
    msg = protocol.encode_serial(BASE, "FT2411")
    assert msg.arbitration_id == (BASE << 4) | 5
    assert bytes(msg.data) == b"FT2411\x00\x00"
    assert protocol.decode_serial(bytes(msg.data)) == "FT2411"
    assert protocol.decode_serial(b"FT123   ") == "FT123"
    with pytest.raises(ProtocolError):
        protocol.decode_serial(b"FT1")
    with pytest.raises(ValueError):
        protocol.encode_serial(BASE, "TOO-LONG-SERIAL")


def test_calibration_echo() -> None:
    msg = protocol.encode_reply(BASE, table.SET_CALIBRATION, 0, 9)
    assert (msg.arbitration_id, bytes(msg.data)) == ((BASE << 4) | 6, b"\x09")
    assert protocol.decode_calibration_echo(b"\x09") == 9
    with pytest.raises(ProtocolError):
        protocol.decode_calibration_echo(b"\x09\x00")


def test_counts_per_unit_two_uint32_big_endian() -> None:
    data = b"\x00\x0f\x42\x40" + b"\x00\x00\x03\xe8"
    assert protocol.decode_counts_per_unit(data) == (1_000_000, 1000)
    msg = protocol.encode_reply(BASE, table.READ_COUNTS_PER_UNIT, 0, 1_000_000, 1000)
    assert (msg.arbitration_id, bytes(msg.data)) == ((BASE << 4) | 7, data)
    with pytest.raises(ProtocolError):
        protocol.decode_counts_per_unit(data[:7])


def test_unit_codes() -> None:
    assert protocol.decode_unit_codes(b"\x02\x03") == (2, 3)
    msg = protocol.encode_reply(BASE, table.READ_UNIT_CODES, 0, 1, 1)
    assert (msg.arbitration_id, bytes(msg.data)) == ((BASE << 4) | 8, b"\x01\x01")
    with pytest.raises(ProtocolError, match="force unit code 7"):
        protocol.decode_unit_codes(b"\x07\x03")
    with pytest.raises(ProtocolError, match="torque unit code 0"):
        protocol.decode_unit_codes(b"\x02\x00")
    with pytest.raises(ProtocolError):
        protocol.decode_unit_codes(b"\x02")


@pytest.mark.parametrize(
    ("force_code", "n_per_unit"),
    [
        (1, 4.4482216152605),
        (2, 1.0),
        (3, 4448.2216152605),
        (4, 1000.0),
        (5, 9.80665),
        (6, 0.00980665),
    ],
)
def test_force_units_to_newtons(force_code: int, n_per_unit: float) -> None:
    assert protocol.unit_scale(force_code, 3)[0] == pytest.approx(n_per_unit, rel=1e-12)


@pytest.mark.parametrize(
    ("torque_code", "nm_per_unit"),
    [(1, 0.112984829), (2, 1.355817948), (3, 1.0), (4, 0.001), (5, 0.0980665), (6, 1000.0)],
)
def test_torque_units_to_newton_metres(torque_code: int, nm_per_unit: float) -> None:
    assert protocol.unit_scale(2, torque_code)[1] == pytest.approx(nm_per_unit, rel=1e-8)


def test_firmware_version_layout() -> None:
    msg = protocol.encode_firmware(BASE, FirmwareVersion(3, 2, 0x0107))
    assert (msg.arbitration_id, bytes(msg.data)) == ((BASE << 4) | 15, b"\x03\x02\x01\x07")
    version = protocol.decode_firmware(b"\x03\x02\x01\x07")
    assert version == FirmwareVersion(3, 2, 263) and str(version) == "3.2.263"
    # counts per unit and unit codes from 3.7 (docs/devices.md): 3.2 has neither
    assert not version.reports_counts_per_unit and not version.reports_unit_codes
    assert FirmwareVersion(3, 7, 0).reports_counts_per_unit
    assert FirmwareVersion(3, 7, 0).reports_unit_codes
    with pytest.raises(ProtocolError):
        protocol.decode_firmware(b"\x03\x02\x01")


def test_diagnostic_adc_reply() -> None:
    msg = protocol.encode_reply(BASE, table.READ_DIAGNOSTIC_ADC, 0, 0x0A0B)
    assert (msg.arbitration_id, bytes(msg.data)) == ((BASE << 4) | 9, b"\x0a\x0b")
    assert protocol.decode_reply(table.READ_DIAGNOSTIC_ADC, 0, b"\x0a\x0b") == (0x0A0B,)


def test_reset_has_no_reply() -> None:
    assert table.RESET.reply_opcodes == ()
    assert bytes(protocol.encode_request(BASE, table.RESET).data) == b""


EXPECTED_BITS = {
    0: "watchdog_reset",
    1: "dac_adc_too_high",
    2: "dac_adc_too_low",
    3: "analog_ground_out_of_range",
    4: "supply_too_high",
    5: "supply_too_low",
    6: "bad_active_calibration",
    7: "eeprom_failure",
    8: "configuration_invalid",
    11: "temperature_too_high",
    12: "temperature_too_low",
    14: "can_bus_error",
    15: "any_error",
}


@pytest.mark.parametrize(("bit", "name"), sorted(EXPECTED_BITS.items()))
def test_each_status_bit_is_named_and_invalidates(bit: int, name: str) -> None:
    word = 1 << bit
    assert protocol.status_names(word) == (name,)
    assert not protocol.status_ok(word)
    assert protocol.status_word(name) == word


def test_status_word_of_several_bits_and_reserved_bits() -> None:
    word = protocol.status_word("any_error", "supply_too_low")
    assert word == 0x8020
    assert protocol.status_names(word) == ("supply_too_low", "any_error")
    assert protocol.status_names(1 << 9) == ("reserved_9",)
    assert not protocol.status_ok(1 << 13)
    assert protocol.status_ok(0) and protocol.status_names(0) == ()
    critical = {b.name for b in table.STATUS_BITS if b.critical}
    assert critical == {
        "dac_adc_too_high",
        "dac_adc_too_low",
        "analog_ground_out_of_range",
        "supply_too_high",
        "supply_too_low",
        "bad_active_calibration",
        "eeprom_failure",
        "temperature_too_high",
        "temperature_too_low",
    }


MATRIX = np.array(
    [
        [12.4, -35.7, -6.1, 1641.3, -21.8, -1622.9],
        [-27.5, 1889.2, 14.3, -948.6, 8.9, -957.1],
        [2231.8, -18.6, 2254.2, -29.4, 2219.7, -33.8],
        [-1.9, 26.4, -41.7, -12.6, 43.5, -11.8],
        [48.9, -1.2, -24.6, 21.3, -25.8, -20.7],
        [0.8, 26.1, 1.3, 25.4, 0.6, 26.3],
    ]
)


def test_calibration_matrix_times_gauges_minus_bias_over_counts_in_si() -> None:
    cal = Calibration(MATRIX, 500_000, 2_000_000, force_unit=1, torque_unit=1)  # lbf, lbf-in
    gauges = np.array([100, -50, 300, 20, -10, 5])
    bias = np.array([10, 10, 10, 10, 10, 10])
    expected_units = MATRIX @ (gauges - bias) / np.array([5e5] * 3 + [2e6] * 3)
    expected = expected_units * np.array([4.4482216152605] * 3 + [0.1129848290276167] * 3)
    assert np.allclose(cal.wrench_si(gauges, bias), expected, rtol=1e-12)
    assert np.allclose(cal.wrench_si(bias + cal.gauges_for(expected), bias), expected)


def test_calibration_rejects_bad_values() -> None:
    with pytest.raises(ProtocolError):
        Calibration(np.eye(5), 1, 1)
    with pytest.raises(ProtocolError):
        Calibration(np.eye(6), 0, 1)
    with pytest.raises(ProtocolError):
        Calibration(np.full((6, 6), np.nan), 1, 1)
    with pytest.raises(ProtocolError):
        Calibration(np.eye(6), 1, 1, force_unit=9)


# --- fuzz ------------------------------------------------------------------------------

int16 = st.integers(-32768, 32767)


@given(status=st.integers(0, 0xFFFF), gauges=st.tuples(*[int16] * 6))
def test_fuzz_sg_round_trip(status: int, gauges: tuple[int, ...]) -> None:
    first, second = protocol.encode_sg(BASE, status, gauges)
    assert (len(first.data), len(second.data)) == (8, 6)
    assert protocol.decode_sg(bytes(first.data), bytes(second.data)) == (status, gauges)


@given(row=st.tuples(*[st.floats(width=32, allow_nan=False)] * 6))
def test_fuzz_matrix_row_round_trip(row: tuple[float, ...]) -> None:
    replies = protocol.encode_matrix_row(BASE, row)
    assert protocol.decode_matrix_row([bytes(m.data) for m in replies]) == row


def _nan_or(value: object) -> object:
    return "nan" if isinstance(value, float) and math.isnan(value) else value


@given(data=st.binary(max_size=8), index=st.sampled_from(list(table.COMMANDS)))
@example(data=b"\x7f\x80\x00\x01\x00\x00\x00\x00", index=Opcode.READ_MATRIX)  # a signalling NaN
def test_fuzz_decoders_raise_only_protocol_error(data: bytes, index: int) -> None:
    command = table.COMMANDS[index]
    for reply in range(len(command.reply_formats)):
        expected = struct.calcsize(command.reply_formats[reply])
        if len(data) == expected:
            values = protocol.decode_reply(command, reply, data)
            repacked = struct.pack(command.reply_formats[reply], *values)
            if any(isinstance(v, float) and math.isnan(v) for v in values):
                # a signalling float32 NaN comes back quiet (Python's floats are doubles):
                # the same values, NaN where NaN was, not the same bytes
                again = protocol.decode_reply(command, reply, repacked)
                assert [_nan_or(v) for v in again] == [_nan_or(v) for v in values]
            else:
                assert repacked == data
        else:
            with pytest.raises(ProtocolError):
                protocol.decode_reply(command, reply, data)


@given(data_1=st.binary(max_size=8), data_2=st.binary(max_size=8))
def test_fuzz_sg_decoder_accepts_exactly_8_and_6_bytes(data_1: bytes, data_2: bytes) -> None:
    if (len(data_1), len(data_2)) == (8, 6):
        status, gauges = protocol.decode_sg(data_1, data_2)
        assert 0 <= status <= 0xFFFF and len(gauges) == 6
    else:
        with pytest.raises(ProtocolError):
            protocol.decode_sg(data_1, data_2)


@given(data=st.binary(min_size=2, max_size=2))
def test_fuzz_unit_codes_known_or_protocol_error(data: bytes) -> None:
    force, torque = data
    if force in table.FORCE_UNITS and torque in table.TORQUE_UNITS:
        assert protocol.decode_unit_codes(data) == (force, torque)
    else:
        with pytest.raises(ProtocolError):
            protocol.decode_unit_codes(data)


@given(word=st.integers(0, 0xFFFF))
def test_fuzz_status_names_cover_every_set_bit(word: int) -> None:
    names = protocol.status_names(word)
    assert protocol.status_word(*names) == word
    assert protocol.status_ok(word) == (word == 0)


def test_wrench_si_is_the_plain_expression_for_any_bias() -> None:
    cal = Calibration(MATRIX, 500_000, 2_000_000, force_unit=1, torque_unit=1)
    gauges = (100, -50, 300, 20, -10, 5)
    plain = (MATRIX @ (np.asarray(gauges, dtype=np.float64) - np.array([10.5, 10, 10, 10, 10, -3]))
             ) * cal.si_per_count
    for bias in (np.array([10.5, 10, 10, 10, 10, -3]), [10.5, 10, 10, 10, 10, -3],
                 np.array([10.5, 10, 10, 10, 10, -3], dtype=np.float32)):
        assert np.array_equal(cal.wrench_si(gauges, bias), plain)


def test_gauges_for_is_the_inverse_map_and_a_singular_matrix_fails_only_there() -> None:
    cal = Calibration(MATRIX, 500_000, 2_000_000, force_unit=1, torque_unit=1)
    wrench = np.array([0.5, -2.0, 14.0, 0.01, -0.02, 0.003])
    solved = np.linalg.solve(cal.matrix, wrench / cal.si_per_count)
    assert np.allclose(cal.gauges_for(wrench), solved, rtol=1e-12, atol=0.0)
    assert np.array_equal(cal.gauges_for(wrench), cal.gauges_for(tuple(wrench)))
    singular = Calibration(np.ones((6, 6)), 1, 1)  # a readout that cannot be inverted
    assert np.array_equal(singular.wrench_si([1] * 6, [0] * 6), np.full(6, 6.0))
    with pytest.raises(np.linalg.LinAlgError):
        singular.gauges_for(wrench)

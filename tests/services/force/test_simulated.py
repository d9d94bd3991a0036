"""The simulated board's gauges and replies against the plain numpy expressions they
replace (f45c1a6): the same counts and frames for the same seed."""

from __future__ import annotations

import numpy as np

from services.force import netcanoem as table
from services.force import protocol
from services.force.simulated import SimulatedBoardConfig, SimulatedNetCanOem


def _plain_gauges(board: SimulatedNetCanOem, rng: np.random.Generator, wrench: tuple[float, ...]
                  ) -> tuple[int, ...]:
    """``offset + solve(matrix, wrench / SI per count) + normal(0, noise, 6)``, rounded
    half to even and saturated: the board's arithmetic in numpy on 6-vectors."""
    cal = board.calibration
    six = np.zeros(6)
    six[: len(wrench)] = wrench
    raw = np.asarray(board.config.offset_counts, dtype=np.float64) + np.linalg.solve(
        cal.matrix, six / cal.si_per_count)
    if board.config.noise_counts > 0:
        raw = raw + rng.normal(0.0, board.config.noise_counts, 6)
    return tuple(int(v) for v in np.clip(np.rint(raw), -32768, 32767))


def test_gauges_equal_the_numpy_expression_noise_and_saturation_included() -> None:
    board = SimulatedNetCanOem(None, SimulatedBoardConfig(noise_counts=2.0, seed=7))  # type: ignore[arg-type]
    reference = np.random.default_rng(7)  # the board's generator, drawn as it was: 6 a request
    wrenches = np.random.default_rng(3)
    saturated = 0
    for i in range(20_000):  # past the batch of normals (1000 requests)
        if i == 9_000:
            board.config.noise_counts = 0.0  # no draw while off, the stream goes on after
        if i == 9_500:
            board.config.noise_counts = 0.7
        if i % 3:
            wrench = tuple((wrenches.normal(0.0, 5.0, 6) * [1, 1, 3, 0.05, 0.05, 0.05]).tolist())
        else:  # up to some 8 times the range: saturates
            wrench = tuple(wrenches.uniform(-80.0, 80.0, 3 if i % 2 else 6).tolist())
        got = board.gauges_for(wrench)
        assert got == _plain_gauges(board, reference, wrench), i
        saturated += 32767 in got or -32768 in got
    assert saturated > 100


def test_read_sg_frames_are_encode_sg() -> None:
    for base_id in (table.DEFAULT_BASE_ID, 0x7F):
        board = SimulatedNetCanOem(None, SimulatedBoardConfig(base_id=base_id))  # type: ignore[arg-type]
        for status, gauges in ((0, (1, 2, 3, 4, 5, 6)), (0x8040, (-32768, 32767, 0, -1, 123, -456))):
            fast = board._encode_sg(status, gauges)
            plain = protocol.encode_sg(base_id, status, gauges)
            assert [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.dlc) for m in fast] == [
                (m.arbitration_id, bytes(m.data), m.is_extended_id, m.dlc) for m in plain]

"""Fixtures: a pair of python-can ``virtual`` buses on a fresh channel, a simulated board."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import can
import pytest


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two buses on one fresh virtual channel: (driver side, board side)."""
    channel = f"force-{uuid.uuid4().hex}"
    driver = can.Bus(interface="virtual", channel=channel)
    board = can.Bus(interface="virtual", channel=channel)
    try:
        yield driver, board
    finally:
        driver.shutdown()
        board.shutdown()

"""Fixtures of the motor tests: an in-process CAN bus (python-can ``virtual``, one
channel per test) with canopen networks on it, the simulated drive and the master.

Everything runs through real CAN frames: the drive and the master each have their
own python-can bus on the shared channel."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import can
import canopen
import pytest

from services.motor.master import Epos4Master, MasterConfig
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4


class FrameLog(can.Listener):
    """Every frame seen on the bus by a separate, passive bus client."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self._frames.append(msg)

    def frames(self, can_id: int | None = None) -> list[can.Message]:
        with self._lock:
            return [m for m in self._frames if can_id is None or m.arbitration_id == can_id]

    def clear(self) -> None:
        with self._lock:
            self._frames.clear()


@pytest.fixture
def can_channel() -> str:
    """A virtual CAN channel of this test alone."""
    return f"motor-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def networks(can_channel: str) -> Iterator[Callable[[], canopen.Network]]:
    """Factory of connected canopen networks on ``can_channel``; all disconnected after."""
    created: list[canopen.Network] = []

    def make() -> canopen.Network:
        network = canopen.Network(can.Bus(interface="virtual", channel=can_channel))
        network.NOTIFIER_CYCLE = 0.05  # the notifier stops within this at disconnect()
        network.connect()
        created.append(network)
        return network

    yield make
    for network in reversed(created):
        network.disconnect()


@pytest.fixture
def frame_log(can_channel: str) -> Iterator[FrameLog]:
    """A passive listener on the test's bus."""
    bus = can.Bus(interface="virtual", channel=can_channel)
    log = FrameLog()
    notifier = can.Notifier(bus, [log], timeout=0.1)
    yield log
    notifier.stop()
    bus.shutdown()


DRIVE_TAU_S = 0.002


@pytest.fixture
def drive(networks: Callable[[], canopen.Network]) -> Iterator[SimulatedEpos4]:
    """A started simulated EPOS4, node 1, 2 ms current loop."""
    sim = SimulatedEpos4(networks(), SimulatedDriveConfig(current_time_constant_s=DRIVE_TAU_S))
    sim.start()
    yield sim
    sim.stop()


@pytest.fixture
def make_master(networks: Callable[[], canopen.Network]) -> Iterator[Callable[..., Epos4Master]]:
    """Factory ``make_master(**MasterConfig fields)`` of masters (not started); closed after."""
    masters: list[Epos4Master] = []

    def make(**fields: Any) -> Epos4Master:
        fields.setdefault("max_current_a", 2.0)
        master = Epos4Master(networks(), MasterConfig(**fields))
        masters.append(master)
        return master

    yield make
    for master in masters:
        master.close()


@pytest.fixture
def master(drive: SimulatedEpos4, make_master: Callable[..., Epos4Master]) -> Epos4Master:
    """A master that brought ``drive`` to operation enabled."""
    m = make_master()
    m.start()
    return m

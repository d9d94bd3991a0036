"""The poll thread handles each result itself, under the service's lock; a handler's
bug is reported and the polling goes on (services/force/service.py, _Poller)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import cast

import can
import pytest

from services.force.device import GaugeSample, NetCanOemSensor
from services.force.service import ForceService, _Poller
from services.force.simulated import SimulatedNetCanOem
from tests.conftest import wait_until


class Handlers:
    """What _Poller calls of a ForceService; the first sample's handler raises."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.samples: list[GaugeSample] = []
        self.threads: set[str] = set()
        self.locked: list[bool] = []
        self.errors: list[str] = []
        self.missed = 0

    def _on_sample(self, sample: GaugeSample, late_ns: int) -> None:
        self.threads.add(threading.current_thread().name)
        self.locked.append(self._lock.locked())
        self.samples.append(sample)
        if len(self.samples) == 1:
            raise RuntimeError("a bug in the handler")

    def _on_missed(self) -> None:
        self.missed += 1

    def _on_skipped(self, slots: int) -> None:
        pass

    def report_error(self, text: str) -> None:
        self.errors.append(text)


@pytest.fixture
def sensor(bus_pair: tuple[can.BusABC, can.BusABC]) -> Iterator[NetCanOemSensor]:
    with SimulatedNetCanOem(bus_pair[1]):
        sensor = NetCanOemSensor(bus_pair[0], timeout_s=2.0)
        sensor.connect()
        yield sensor


def test_samples_are_handled_on_the_poll_thread_and_a_handler_bug_does_not_stop_it(
    sensor: NetCanOemSensor,
) -> None:
    handlers = Handlers()
    poller = _Poller(sensor, 2_000_000, handlers.report_error, cast(ForceService, handlers))
    poller.start()
    try:
        wait_until(lambda: len(handlers.samples) >= 5, 10.0, what="five samples handled")
    finally:
        poller.stop()
        poller.join(5.0)
    assert not poller.is_alive()
    assert handlers.threads == {"force-poll"}
    assert all(handlers.locked)
    assert handlers.errors[0] == "handler _on_sample failed: RuntimeError('a bug in the handler')"
    assert len(handlers.errors) == 1  # the later samples were handled

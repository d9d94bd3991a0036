"""The services' Runtime on a dora-rs node: the same service classes, dora's transport.

``DoraRuntime(node, service, rig, inputs=..., outputs=...)`` gives a slipgrip service
(``EstimatorService``, ``ControllerService``) the Runtime interface of common.runtime
over a dora ``Node``, so the dora chain of ``bench/test_pipeline_latency.py`` runs the
very code the zenoh services run and only the transport differs:

- ``inputs`` maps a dora input id to the rig-relative key it stands for (``"frame":
  keys.FRAME``); ``outputs`` maps a key to a dora output id. A publication on a key
  with no output (status, anything the dataflow does not wire) goes nowhere, as a put
  with no subscriber does.
- A Frame travels as dora users send images: the pixels as a ``pyarrow`` uint8 array,
  ``stamp_ns``, ``seq``, ``width`` and ``height`` in the metadata. dora puts an output
  this large in shared memory and the receiver maps it: the handler's ``Frame.data`` is
  a read-only view of dora's buffer, no copy and no msgpack. The other messages are
  their msgpack bytes in a uint8 array, decoded as the zenoh runtime decodes them.
- Timers run on the node's thread between events (``node.next`` waits at most until
  the next one is due); queryables are not served (nothing queries in the bench).
- Python's garbage collector is frozen after start-up and collects between events, as
  ``ZenohRuntime.collect_garbage_when_idle`` does between work items.
- ``probe_key``: each put on that key notes ``(CLOCK_REALTIME ns, payload)`` after the
  send, written by ``write_probe`` as ``bench/publish_probe.py`` writes its file.

Runs inside the dora node's Python (bench/dora/.venv, which ``make bench`` makes).
"""

from __future__ import annotations

import gc
import heapq
import itertools
import logging
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from common import keys
from common.messages import Frame, M
from common.runtime import Timer, _BaseRuntime

log = logging.getLogger(__name__)

MAX_WAIT_S = 0.2  # longest node.next() waits with no timer due, s (a stop is seen this soon)


def frame_metadata(frame_seq: int, stamp_ns: int, width: int, height: int) -> dict[str, int]:
    """The metadata a frame output carries (its pixels are the array)."""
    return {"seq": frame_seq, "stamp_ns": stamp_ns, "width": width, "height": height}


def as_array(payload: bytes) -> pa.Array:
    """``payload`` as a pyarrow uint8 array without a copy."""
    return pa.array(np.frombuffer(payload, dtype=np.uint8))


class DoraRuntime(_BaseRuntime):
    """A Runtime on a dora node; see the module docstring. ``run()`` until all inputs close."""

    def __init__(
        self,
        node: Any,  # dora.Node (typed loosely: dora is only in the bench's own venv)
        service: str,
        rig: str,
        *,
        inputs: Mapping[str, str],
        outputs: Mapping[str, str],
        probe_key: str | None = None,
        status_period_s: float | None = 1.0,
    ) -> None:
        super().__init__(service, rig, status_period_s=status_period_s, raise_errors=False)
        self._node = node
        self._input_keys = dict(inputs)  # dora input id -> rig-relative key
        self._outputs = {keys.full_key(rig, k): out for k, out in outputs.items()}
        self._probe = keys.full_key(rig, probe_key) if probe_key else None
        self.probed: list[tuple[int, bytes]] = []
        self._handlers: dict[str, Callable[[Any, dict[str, Any]], None]] = {}  # by dora input id
        self._timers: list[tuple[int, int, Timer]] = []
        self._order = itertools.count()
        self._soon: deque[Callable[[], None]] = deque()
        self._start_status()

    def now_ns(self) -> int:
        return time.time_ns()

    def _input_id(self, full_key: str) -> str | None:
        for input_id, key in self._input_keys.items():
            if keys.full_key(self.rig, key) == full_key:
                return input_id
        return None

    # -- raw operations

    def _send(self, full_key: str, payload: bytes) -> None:
        out = self._outputs.get(full_key)
        if out is None:
            return
        self._node.send_output(out, as_array(payload))
        if full_key == self._probe:
            self.probed.append((time.time_ns(), payload))

    def subscribe(self, key: str, cls: type[M], handler: Callable[[M], None]) -> None:
        if cls is not Frame:
            super().subscribe(key, cls, handler)
            return
        input_id = self._input_id(keys.full_key(self.rig, key))
        if input_id is None:
            return

        def on_frame(value: pa.Array, metadata: dict[str, Any]) -> None:
            self._count(self._in, key)
            pixels = value.to_numpy(zero_copy_only=True)  # a view of dora's shared memory
            frame = Frame(seq=int(metadata["seq"]), stamp_ns=int(metadata["stamp_ns"]),
                          width=int(metadata["width"]), height=int(metadata["height"]), data=pixels)
            self._guard(key, handler, frame)

        self._handlers[input_id] = on_frame

    def _add_subscription(self, key_expr: str, deliver: Callable[[str, bytes, int], None]) -> None:
        input_id = self._input_id(key_expr)
        if input_id is None:
            return  # not wired in this dataflow (motor/state in the bench): never arrives

        def on_input(value: pa.Array, metadata: dict[str, Any]) -> None:
            deliver(key_expr, value.to_numpy(zero_copy_only=True).tobytes(), time.time_ns())

        self._handlers[input_id] = on_input

    def _add_timer(self, timer: Timer, first_delay_ns: int) -> None:
        heapq.heappush(self._timers, (time.monotonic_ns() + first_delay_ns, next(self._order), timer))

    def _add_queryable(self, full_key: str, handler: Callable[[bytes | None], bytes]) -> None:
        pass  # nothing queries in the bench

    def call_soon(self, fn: Callable[[], None]) -> None:
        self._soon.append(fn)

    # -- the node's thread

    def _run_due(self) -> None:
        while self._soon:
            self._guard("call_soon", self._soon.popleft())
        now = time.monotonic_ns()
        while self._timers and self._timers[0][0] <= now:
            due, _, timer = heapq.heappop(self._timers)
            if timer.cancelled:
                continue
            if timer.period_ns is not None:
                nxt = due + timer.period_ns
                heapq.heappush(self._timers, (nxt if nxt > now else now + timer.period_ns, next(self._order), timer))
            self._run_timer(timer)

    def run(self) -> int:
        """Handle events and timers until every input has closed (or ``request_stop``)."""
        gc.collect()
        gc.freeze()
        thresholds = gc.get_threshold()
        gc.disable()
        try:
            while not self._stop_requested:
                self._run_due()
                wait_s = MAX_WAIT_S
                if self._timers:
                    wait_s = min(wait_s, max((self._timers[0][0] - time.monotonic_ns()) / 1e9, 1e-5))
                event = self._node.next(timeout=wait_s)
                if event is None or event["type"] == "STOP":
                    break
                if event["type"] == "INPUT":
                    handler = self._handlers.get(event["id"])
                    if handler is not None:
                        handler(event["value"], event["metadata"])
                if gc.get_count()[0] > thresholds[0]:
                    gc.collect(0 if gc.get_count()[1] <= thresholds[1] else 1)
        finally:
            gc.enable()
            gc.unfreeze()
        return self._exit_code

    def write_probe(self, path: str | Path) -> None:
        """Write the noted publications, ``<publish_ns> <payload hex>`` a line."""
        with open(path, "w") as f:
            f.writelines(f"{t} {p.hex()}\n" for t, p in self.probed)

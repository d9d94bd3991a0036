"""The force service: the F/T sensor on CAN -> ``Wrench`` on ``force/wrench``.

Settings (:class:`ForceSettings`) are validated once, before anything opens,
including the check that the sensor's 16 CAN IDs miss the drive's CANopen
COB-IDs. Start-up (``attach``): open the bus, read the board's identity and
calibration (:meth:`NetCanOemSensor.connect`, retried while the board is
silent), then start the poll thread.

The poll thread owns the bus. It polls the strain gauges at ``rate_hz`` on
absolute ``time.monotonic_ns`` deadlines (a late poll is followed at once by
the next until it is back on schedule; beyond ``MAX_LAG_S`` behind, the missed
slots are skipped and counted) and hands every result to the service thread
with ``rt.call_soon``. The service thread tares, converts, publishes and keeps
the counters, so nothing is shared but the hand-over queue.

Tare: the mean gauges of the first ``tare_samples`` good samples; nothing is
published before it. The queryable ``force/tare`` starts a new one (the old
bias stays in use until it completes). ``force/stats`` answers the counters as
JSON. See README.md for keys, flags and failure behaviour.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any

import can
import numpy as np

from common import keys
from common.canbus import (
    CanSettings,
    add_can_args,
    canopen_cob_ids,
    check_id_collisions,
    netcanoem_ids,
    open_bus,
)
from common.config import load_rig_toml
from common.errors import ConfigError, DeviceError, DeviceTimeoutError
from common.messages import Wrench
from common.runtime import Runtime
from services.force import netcanoem as table
from services.force import protocol
from services.force.device import GaugeSample, NetCanOemSensor, SensorInfo
from services.force.protocol import ProtocolError

log = logging.getLogger(__name__)

TARE_KEY = "force/tare"
STATS_KEY = "force/stats"
#: Up to this far behind its deadlines (s), the poll thread catches up by polling
#: back to back (a short stall of the machine costs no samples); further behind,
#: it skips the missed slots (counted) instead of a long burst.
MAX_LAG_S = 0.05
#: Samples of a tare asked for on ``force/tare`` when start-up took none.
DEFAULT_TARE_SAMPLES = 100


@dataclass(frozen=True)
class ForceSettings:
    """The force service's settings (flags of :func:`add_force_args`)."""

    can: CanSettings = field(default_factory=CanSettings)
    base_id: int = table.DEFAULT_BASE_ID
    calibration: int = 0
    rate_hz: float = 500.0
    timeout_ms: float = 10.0
    startup_timeout_ms: float = 200.0
    #: How long start-up keeps asking a silent board (it may be powering up, or a
    #: simulated board may start after this service), in s.
    connect_wait_s: float = 5.0
    tare_samples: int = 100
    fault_after: int = 10
    #: CANopen node ID of the drive sharing the bus (0: no drive on this bus).
    drive_node_id: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.base_id <= 0x7F:
            raise ConfigError(f"--base-id {self.base_id:#x}: must be in 0x00..0x7f")
        if not 0 <= self.calibration <= table.CALIBRATION_MAX:
            raise ConfigError(f"--calibration {self.calibration}: must be in 0..15")
        if not 1.0 <= self.rate_hz <= 2000.0:
            raise ConfigError(f"--rate-hz {self.rate_hz}: must be in [1, 2000]")
        if not 0.1 <= self.timeout_ms <= 1000.0:
            raise ConfigError(f"--timeout-ms {self.timeout_ms}: must be in [0.1, 1000]")
        if not 1.0 <= self.startup_timeout_ms <= 10_000.0:
            raise ConfigError(
                f"--startup-timeout-ms {self.startup_timeout_ms}: must be in [1, 10000]"
            )
        if not 0.0 <= self.connect_wait_s <= 600.0:
            raise ConfigError(f"--connect-wait-s {self.connect_wait_s}: must be in [0, 600]")
        if not 0 <= self.tare_samples <= 100_000:
            raise ConfigError(f"--tare-samples {self.tare_samples}: must be in [0, 100000]")
        if not 1 <= self.fault_after <= 100_000:
            raise ConfigError(f"--fault-after {self.fault_after}: must be in [1, 100000]")
        if not 0 <= self.drive_node_id <= 127:
            raise ConfigError(f"--drive-node-id {self.drive_node_id}: must be in 0..127 (0: none)")
        self.check_ids()

    def check_ids(self) -> None:
        """Raise ConfigError if the sensor's IDs overlap the drive's COB-IDs."""
        if self.drive_node_id == 0:
            return
        check_id_collisions(
            {
                f"the F/T sensor (--base-id {self.base_id:#x})": netcanoem_ids(self.base_id),
                f"the drive (--drive-node-id {self.drive_node_id})": canopen_cob_ids(
                    self.drive_node_id
                ),
            }
        )


def _int_auto(text: str) -> int:
    try:
        return int(text, 0)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected an integer such as 0x7f, got {text!r}") from err


# (setting, flag type, help); the default comes from ForceSettings, %(default)s in help.
_FLAGS: tuple[tuple[str, Callable[[str], Any], str], ...] = (
    ("base_id", _int_auto, "the board's base CAN ID, 0x00..0x7f (default 0x7f: IDs 0x7f0..0x7ff)"),
    ("calibration", int, "active calibration index 0..15 (default %(default)s)"),
    ("rate_hz", float, "poll rate (default %(default)s)"),
    ("timeout_ms", float, "reply timeout of one poll (default %(default)s)"),
    ("startup_timeout_ms", float, "reply timeout of each start-up request (default %(default)s)"),
    (
        "connect_wait_s",
        float,
        "how long start-up retries a silent board before giving up (default %(default)s)",
    ),
    ("tare_samples", int, "samples averaged for the tare; 0: no tare (default %(default)s)"),
    ("fault_after", int, "consecutive missed polls that make a fault (default %(default)s)"),
    (
        "drive_node_id",
        int,
        "CANopen node ID of the drive on the same bus, checked for ID collisions; "
        "0: none (default %(default)s)",
    ),
)
_CAN_KEYS = ("can_interface", "can_channel", "can_bitrate")


def add_force_args(parser: argparse.ArgumentParser) -> None:
    """The force service's flags (CAN flags included). Each defaults to None, so
    :func:`force_settings` can tell a flag from the rig.toml value under it."""
    add_can_args(parser)
    group = parser.add_argument_group("force sensor (flags override rig.toml [force])")
    for name, kind, text in _FLAGS:
        default = ForceSettings.__dataclass_fields__[name].default
        group.add_argument(
            "--" + name.replace("_", "-"), type=kind, default=None, help=text % {"default": default}
        )


def force_settings(args: argparse.Namespace, toml: dict[str, Any] | None = None) -> ForceSettings:
    """ForceSettings from the defaults, then rig.toml ``[force]`` (``args.config``
    or ``toml``), then the flags. ``[force]`` takes the settings' names
    (``base_id = 0x7f``, ``rate_hz = 500.0``, ...) and ``can_interface``,
    ``can_channel``, ``can_bitrate``. Raises ConfigError on a bad or unknown value."""
    if toml is None:
        path = getattr(args, "config", None)
        toml = load_rig_toml(path) if path else {}
    table_ = toml.get("force", {})
    if not isinstance(table_, dict):
        raise ConfigError("rig.toml [force] must be a table")
    known = {name for name, _, _ in _FLAGS} | set(_CAN_KEYS)
    unknown = sorted(set(table_) - known)
    if unknown:
        raise ConfigError(f"rig.toml [force]: unknown keys {unknown}; known: {sorted(known)}")
    a = vars(args)
    values: dict[str, Any] = {}
    for name, kind, _ in _FLAGS:
        flag = a.get(name)
        if flag is not None:
            values[name] = flag
        elif name in table_:
            try:
                values[name] = int(table_[name]) if kind is not float else float(table_[name])
            except (TypeError, ValueError) as err:
                raise ConfigError(f"rig.toml [force] {name} = {table_[name]!r}: {err}") from err
    can_settings = CanSettings(
        interface=a.get("can_interface") or table_.get("can_interface"),
        channel=a.get("can_channel") or table_.get("can_channel"),
        bitrate=a.get("can_bitrate") or table_.get("can_bitrate"),
    )
    return ForceSettings(can=can_settings, **values)


@dataclass
class ForceStats:
    """Counters of the service (``force/stats``)."""

    polls: int = 0
    published: int = 0
    invalid: int = 0
    missed: int = 0
    bad_replies: int = 0
    bus_errors: int = 0
    skipped_slots: int = 0
    faults: int = 0
    tares: int = 0
    late_max_us: float = 0.0


class _Poller(threading.Thread):
    """The poll thread: reads the gauges on absolute deadlines, hands results over."""

    def __init__(
        self,
        sensor: NetCanOemSensor,
        period_ns: int,
        deliver: Callable[[Callable[[], None]], None],
        service: ForceService,
    ) -> None:
        super().__init__(name="force-poll", daemon=True)
        self._sensor = sensor
        self._period_ns = period_ns
        self._deliver = deliver
        self._service = service
        self._stop_event = threading.Event()
        self.skipped_slots = 0
        self.logged_bug = False

    def stop(self) -> None:
        self._stop_event.set()

    def run(self) -> None:
        service, sensor, period = self._service, self._sensor, self._period_ns
        max_lag_ns = max(round(MAX_LAG_S * 1e9), 2 * period)
        deadline = time.monotonic_ns()
        while not self._stop_event.is_set():
            now = time.monotonic_ns()
            if now < deadline:
                time.sleep((deadline - now) / 1e9)
                now = time.monotonic_ns()
            late_ns = now - deadline
            try:
                sample = sensor.read_gauges()
            except DeviceTimeoutError:
                self._deliver(service._on_missed)
            except ProtocolError as err:
                self._deliver(partial(service._on_bad_reply, str(err)))
            except DeviceError as err:
                self._deliver(partial(service._on_bus_error, str(err)))
                self._stop_event.wait(0.1)  # a broken bus: do not spin
            except Exception as err:  # a bug must not stop the polling silently
                if not self.logged_bug:
                    self.logged_bug = True
                    log.exception("F/T poll failed")
                self._deliver(partial(service._on_bus_error, f"poll failed: {err!r}"))
                self._stop_event.wait(0.1)
            else:
                self._deliver(partial(service._on_sample, sample, late_ns))
            deadline += period
            behind = time.monotonic_ns() - deadline
            if behind > max_lag_ns:
                slots = behind // period
                deadline += slots * period
                self.skipped_slots += slots
                self._deliver(partial(service._on_skipped, slots))


class ForceService:
    """The force service; ``bus`` may be given (tests), else it is opened from settings."""

    name = "force"

    def __init__(self, settings: ForceSettings, bus: can.BusABC | None = None) -> None:
        self.settings = settings
        self._bus = bus
        self._own_bus = bus is None
        self._rt: Runtime | None = None
        self._poller: _Poller | None = None
        self.sensor: NetCanOemSensor | None = None
        self.info: SensorInfo | None = None
        self.stats = ForceStats()
        self.bias_counts: np.ndarray | None = None if settings.tare_samples else np.zeros(6)
        self._tare_sum = np.zeros(6)
        self._tare_count = 0
        self._taring = settings.tare_samples > 0
        self._tare_target = settings.tare_samples or DEFAULT_TARE_SAMPLES
        self._missed_run = 0
        self._in_fault = False

    # --- lifecycle ----------------------------------------------------------------

    def attach(self, rt: Runtime) -> None:
        """Open the bus, connect to the sensor, start polling. Raises DeviceError
        (no reply, bad echo, malformed reply) so the process exits non-zero."""
        s = self.settings
        self._rt = rt
        if self._bus is None:
            self._bus = open_bus(s.can)
        self.sensor = NetCanOemSensor(self._bus, s.base_id, timeout_s=s.timeout_ms / 1e3)
        self.info = self._connect(self.sensor)
        if not self.info.counts_reported:
            log.warning(
                "firmware %s does not report counts per unit: assuming %s",
                self.info.firmware,
                table.DEFAULT_COUNTS_PER_UNIT,
            )
        rt.queryable(TARE_KEY, self._on_tare_query)
        rt.queryable(STATS_KEY, self._on_stats_query)
        self._poller = _Poller(self.sensor, round(1e9 / s.rate_hz), rt.call_soon, self)
        self._poller.start()
        log.info(
            "polling the F/T sensor at %s Hz (base ID %#x, timeout %s ms); taring over %s samples",
            s.rate_hz,
            s.base_id,
            s.timeout_ms,
            s.tare_samples,
        )

    def _connect(self, sensor: NetCanOemSensor) -> SensorInfo:
        """connect(), retried while the board is silent, for ``connect_wait_s``."""
        s = self.settings
        deadline = time.monotonic() + s.connect_wait_s
        while True:
            try:
                return sensor.connect(s.calibration, timeout_s=s.startup_timeout_ms / 1e3)
            except DeviceTimeoutError as err:
                if time.monotonic() >= deadline:
                    raise
                log.info("F/T sensor silent, retrying until %.1f s: %s", s.connect_wait_s, err)

    def close(self) -> None:
        """Stop the poll thread and release the bus (the sensor is passive)."""
        if self._poller is not None:
            self._poller.stop()
            self._poller.join(timeout=2.0)
            self._poller = None
        if self.sensor is not None:
            self.sensor.close()
        if self._own_bus and self._bus is not None:
            bus, self._bus = self._bus, None
            try:
                bus.shutdown()
            except Exception as err:  # a dead connection cannot be closed cleanly
                log.warning("closing the CAN bus failed: %r", err)

    # --- on the service thread ----------------------------------------------------

    def _on_sample(self, sample: GaugeSample, late_ns: int) -> None:
        rt, info = self._rt, self.info
        assert rt is not None and info is not None
        st = self.stats
        st.polls += 1
        st.late_max_us = max(st.late_max_us, late_ns / 1e3)
        if self._in_fault:
            self._in_fault = False
            log.info("F/T sensor answers again after %s missed polls", self._missed_run)
        self._missed_run = 0
        ok = protocol.status_ok(sample.status)
        if self._taring and ok:
            self._tare_sum += sample.gauges
            self._tare_count += 1
            if self._tare_count >= self._tare_target:
                self.bias_counts = self._tare_sum / self._tare_count
                self._taring = False
                st.tares += 1
                log.info(
                    "tare done over %s samples: bias %s counts",
                    self._tare_count,
                    np.round(self.bias_counts, 1).tolist(),
                )
        if not ok:
            st.invalid += 1
            rt.report_error(
                f"F/T sensor status {sample.status:#06x}: "
                + ", ".join(protocol.status_names(sample.status))
            )
        if self.bias_counts is None:
            return  # first tare not complete: nothing meaningful to publish yet
        wrench = info.calibration.wrench_si(sample.gauges, self.bias_counts)
        rt.publish(
            keys.WRENCH,
            Wrench(
                stamp_ns=sample.stamp_ns,
                force_n=(float(wrench[0]), float(wrench[1]), float(wrench[2])),
                torque_nm=(float(wrench[3]), float(wrench[4]), float(wrench[5])),
                status=sample.status,
                valid=ok,
            ),
        )
        st.published += 1

    def _enter_fault(self, text: str) -> None:
        assert self._rt is not None
        if not self._in_fault:
            self._in_fault = True
            self.stats.faults += 1
        self._rt.report_error(text)

    def _on_missed(self) -> None:
        self.stats.polls += 1
        self.stats.missed += 1
        self._missed_run += 1
        if self._missed_run >= self.settings.fault_after and not self._in_fault:
            self._enter_fault(
                f"F/T sensor fault: no reply to {self._missed_run} polls in a row "
                f"(timeout {self.settings.timeout_ms} ms, base ID {self.settings.base_id:#x})"
            )

    def _on_bad_reply(self, text: str) -> None:
        assert self._rt is not None
        self.stats.polls += 1
        self.stats.bad_replies += 1
        self._rt.report_error(f"F/T sensor: {text}")

    def _on_bus_error(self, text: str) -> None:
        # The bus itself failed (send/receive raised): a fault at once, retried.
        self.stats.bus_errors += 1
        self._enter_fault(text)

    def _on_skipped(self, slots: int) -> None:
        self.stats.skipped_slots += slots

    def _on_tare_query(self, payload: bytes | None) -> bytes:
        n = self._tare_target
        self._tare_sum = np.zeros(6)
        self._tare_count = 0
        self._taring = True
        log.info("tare requested: averaging the next %s samples", n)
        return json.dumps({"tare": "started", "samples": n}).encode()

    def stats_dict(self) -> dict[str, object]:
        """The counters, the driver's bus counters, the bias and the sensor identity."""
        out: dict[str, object] = asdict(self.stats)
        if self.sensor is not None:
            out["bus"] = self.sensor.counters.as_dict()
        out["bias_counts"] = None if self.bias_counts is None else self.bias_counts.tolist()
        out["taring"] = self._taring
        out["in_fault"] = self._in_fault
        if self.info is not None:
            out["serial"] = self.info.serial
            out["firmware"] = str(self.info.firmware)
        return out

    def _on_stats_query(self, payload: bytes | None) -> bytes:
        return json.dumps(self.stats_dict()).encode()

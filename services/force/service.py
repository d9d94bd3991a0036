"""The force service: the F/T sensor on CAN -> ``Wrench`` on ``force/wrench``.

Settings (:class:`ForceSettings`) are validated once, before anything opens,
including the check that the sensor's 16 CAN IDs miss the drive's CANopen
COB-IDs. Start-up (``attach``): open the bus, read the board's identity and
calibration (:meth:`NetCanOemSensor.connect`, retried while the board is
silent), then start the poll thread.

The poll thread owns the bus. It polls the strain gauges at ``rate_hz`` on
absolute ``time.monotonic_ns`` deadlines (a late poll is followed at once by
the next until it is back on schedule; beyond ``MAX_LAG_S`` behind, the missed
slots are skipped and counted) and handles every result itself: it tares,
converts, publishes (``rt.publish`` is safe from any thread) and keeps the
counters, under the service's lock, which the queryables (on the service
thread) take too. Handing each result to the service thread instead cost a
wake-up of that thread and two passes of the GIL a sample, at 500 Hz the larger
part of the service's CPU (docs/cpu.md); only the tare's file write, which may
wait on the disk, is handed over (``rt.call_soon``).

Tare: the mean gauges of ``tare_samples`` good samples. It is written to the
tare store (``--tare-store``, :mod:`services.force.tare_store`) and read back at
start-up: a service restarted while the gripper holds an object restores the
bias instead of taring the load away. Only a first start-up (no stored tare, or
one of another sensor) tares on its first samples; nothing is published before
that completes. The queryable ``force/tare`` starts a new tare (the old bias
stays in use until it completes) unless the sensor reads a load against the
bias in use (above ``tare_max_tangential_n`` or ``tare_max_normal_n``): then it
is refused, checked on the recent samples when asked and on the new bias when
complete, unless the query says ``{"force": true}``. ``force/stats`` answers the
counters as JSON. See README.md for keys, flags and failure behaviour.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import can
import numpy as np

from common import keys
from common.canbus import (
    CAN_FLAGS,
    CAN_GROUP,
    CanSettings,
    canopen_cob_ids,
    check_id_collisions,
    netcanoem_ids,
    open_bus,
)
from common.config import config_of
from common.errors import ConfigError, DeviceError, DeviceTimeoutError
from common.messages import Wrench
from common.runtime import Runtime
from common.settings import (
    add_args,
    from_args,
    int_auto,
    nested,
    setting,
    settings_given,
    table_of,
)
from services.force import netcanoem as table
from services.force import protocol
from services.force import tare_store as store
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
#: Good samples kept to judge, when a tare is asked for, whether the sensor reads a
#: load (0.1 s at 500 Hz; the gauge noise of the mean is a seventh of one sample's).
RECENT_SAMPLES = 50
#: the force service's table in rig.toml
SECTION = "force"


@dataclass(frozen=True)
class ForceSettings:
    """The force service's settings (flags of :func:`add_force_args`)."""

    can: CanSettings = nested(CanSettings, title=CAN_GROUP, flags=CAN_FLAGS)
    base_id: int = setting(
        table.DEFAULT_BASE_ID, "the board's base CAN ID, 0x00..0x7f (the factory setting: IDs "
        "0x200..0x20f)", parse=int_auto, show=f"{table.DEFAULT_BASE_ID:#x}")
    calibration: int = setting(0, "active calibration index 0..15")
    rate_hz: float = setting(500.0, "poll rate, Hz")
    timeout_ms: float = setting(10.0, "reply timeout of one poll, ms")
    startup_timeout_ms: float = setting(200.0, "reply timeout of each start-up request, ms")
    #: How long start-up keeps asking a silent board (it may be powering up, or a
    #: simulated board may start after this service), in s.
    connect_wait_s: float = setting(5.0, "how long start-up retries a silent board before giving up, s")
    tare_samples: int = setting(100, "samples averaged for the tare; 0: no tare")
    fault_after: int = setting(10, "consecutive missed polls that make a fault")
    #: CANopen node ID of the drive sharing the bus (0: no drive on this bus). 0 by
    #: default: the factory board (base 0x20, IDs 0x200..0x20F) collides with
    #: nodes 1..15 (RPDO1) and runs at 250 kbit/s, so it has a bus of its own.
    drive_node_id: int = setting(
        0, "CANopen node ID of the drive on the same bus, checked for ID collisions; 0: none")
    #: Where the tare is kept across restarts (None: not kept). The command line's
    #: default is :func:`services.force.tare_store.default_path` of the rig.
    tare_store: Path | None = setting(
        None, "file the tare is kept in across restarts; 'none': not kept (XDG_STATE_HOME "
        "defaulting to ~/.local/state when unset or not absolute)", parse=str, metavar="PATH|none",
        show="$XDG_STATE_HOME/slipgrip/<rig>/force-tare.json")
    #: A tare that would move the zero by more than this, tangentially (hypot of fx,
    #: fy) or along the normal (|fz|), in N, is taken for a load and refused unless
    #: forced. A raw sensor drifts by less; a held object shows well above.
    tare_max_tangential_n: float = setting(
        0.1, "a tare moving the zero by more than this tangentially (N) is a load: refused "
        "unless forced")
    tare_max_normal_n: float = setting(2.0, "the same along the normal, |fz| (N)")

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
        for name in ("tare_max_tangential_n", "tare_max_normal_n"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= 1000.0):
                raise ConfigError(f"--{name.replace('_', '-')} {value}: must be in (0, 1000] N")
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


def add_force_args(parser: argparse.ArgumentParser) -> None:
    """The force service's flags (CAN flags included); a flag given wins over
    rig.toml ``[force]``."""
    add_args(parser, ForceSettings, title="force sensor (flags override rig.toml [force])")


def force_settings(args: argparse.Namespace, toml: dict[str, Any] | None = None) -> ForceSettings:
    """ForceSettings from the defaults, then rig.toml ``[force]`` (``args.config``
    or ``toml``), then the flags. ``[force]`` takes the settings' names
    (``base_id = 0x7f``, ``rate_hz = 500.0``, ...) and ``can_interface``,
    ``can_channel``, ``can_bitrate``, ``tare_store``; the tare store defaults to
    :func:`services.force.tare_store.default_path` of ``args.rig``. Raises
    ConfigError on a bad or unknown value."""
    config = config_of(args) if toml is None else toml
    tare_path = getattr(args, "tare_store", None)
    if not settings_given(args, "tare_store"):
        tare_path = table_of(config, SECTION).get("tare_store")
    if tare_path is None:
        tare: Path | None = store.default_path(getattr(args, "rig", None) or keys.DEFAULT_RIG)
    elif not isinstance(tare_path, str) or not tare_path:
        raise ConfigError(f"tare_store {tare_path!r}: a path, or 'none'")
    else:
        tare = None if tare_path.lower() == store.NONE else Path(tare_path)
    return from_args(ForceSettings, args, config, section=SECTION, tare_store=tare)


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
    tares_refused: int = 0
    late_max_us: float = 0.0


class _Poller(threading.Thread):
    """The poll thread: reads the gauges on absolute deadlines and hands each result
    to the service's handler, on this thread, under the service's lock."""

    def __init__(
        self,
        sensor: NetCanOemSensor,
        period_ns: int,
        report_error: Callable[[str], None],
        service: ForceService,
    ) -> None:
        super().__init__(name="force-poll", daemon=True)
        self._sensor = sensor
        self._period_ns = period_ns
        self._report_error = report_error
        self._service = service
        self._stop_event = threading.Event()
        self.skipped_slots = 0
        self.logged_bug = False
        self._logged_handler_bug = False

    def stop(self) -> None:
        self._stop_event.set()

    def _deliver(self, handler: Callable[..., None], *args: Any) -> None:
        """``handler(*args)`` under the service's lock; an exception is a bug of the
        handler: logged once with its traceback, kept as the last error, never the end
        of the polling."""
        try:
            with self._service._lock:
                handler(*args)
        except Exception as err:
            if not self._logged_handler_bug:
                self._logged_handler_bug = True
                log.exception("F/T sample handler failed")
            self._report_error(f"handler {handler.__name__} failed: {err!r}")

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
                self._deliver(service._on_bad_reply, str(err))
            except DeviceError as err:
                self._deliver(service._on_bus_error, str(err))
                self._stop_event.wait(0.1)  # a broken bus: do not spin
            except Exception as err:  # a bug must not stop the polling silently
                if not self.logged_bug:
                    self.logged_bug = True
                    log.exception("F/T poll failed")
                self._deliver(service._on_bus_error, f"poll failed: {err!r}")
                self._stop_event.wait(0.1)
            else:
                self._deliver(service._on_sample, sample, late_ns)
            deadline += period
            behind = time.monotonic_ns() - deadline
            if behind > max_lag_ns:
                slots = behind // period
                deadline += slots * period
                self.skipped_slots += slots
                self._deliver(service._on_skipped, slots)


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
        self._tare_forced = False
        #: the tare in use as stored (None: none yet, or --tare-samples 0)
        self.tare_record: store.TareRecord | None = None
        #: where the bias in use came from: none, start-up, stored, query, forced
        self.tare_source = "none" if settings.tare_samples else "disabled"
        self._recent: deque[tuple[int, ...]] = deque(maxlen=RECENT_SAMPLES)  # good gauges
        self._check_stored = False
        self._missed_run = 0
        self._in_fault = False
        #: held by the poll thread's handlers (``_on_*``) and the queryables: all the
        #: state above is theirs
        self._lock = threading.Lock()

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
        if s.tare_samples:
            self._restore_tare(self.info)
        rt.queryable(TARE_KEY, self._on_tare_query)
        rt.queryable(STATS_KEY, self._on_stats_query)
        self._poller = _Poller(self.sensor, round(1e9 / s.rate_hz), rt.report_error, self)
        self._poller.start()
        log.info(
            "polling the F/T sensor at %s Hz (base ID %#x, timeout %s ms); %s",
            s.rate_hz,
            s.base_id,
            s.timeout_ms,
            f"taring over {s.tare_samples} samples"
            if self._taring
            else f"tare: {self.tare_text()}",
        )

    def _restore_tare(self, info: SensorInfo) -> None:
        """Take the stored tare, if there is one of this sensor: then no tare at
        start-up. A missing, unreadable or foreign record leaves the start-up tare on."""
        path = self.settings.tare_store
        if path is None:
            log.info("no tare store (--tare-store none): taring at start-up")
            return
        try:
            record = store.load(path)
        except store.TareStoreError as err:
            log.warning("%s: taring at start-up and replacing it", err)
            return
        if record is None:
            log.info("no stored tare in %s (first use): taring at start-up", path)
            return
        if record.serial != info.serial:
            log.warning(
                "the tare in %s is of sensor %r, this is %r: taring at start-up and replacing it",
                path,
                record.serial,
                info.serial,
            )
            return
        self.bias_counts = np.asarray(record.bias_counts, dtype=np.float64)
        self.tare_record = record
        self.tare_source = "stored"
        self._taring = False
        self._check_stored = True
        log.info(
            "tare: stored, age %s (%s, %s samples%s, from %s): no tare at start-up",
            store.format_age(record.age_s()),
            time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(record.stamp_ns / 1e9)),
            record.samples,
            ", forced" if record.forced else "",
            path,
        )

    def tare_text(self) -> str:
        """The tare in use for a person: ``stored, age 3.2 min``, ``start-up, age 5 s``..."""
        if self.tare_record is None:
            return "taring" if self._taring else self.tare_source
        forced = ", forced" if self.tare_record.forced else ""
        return f"{self.tare_source}, age {store.format_age(self.tare_record.age_s())}{forced}"

    def _load_n(self, gauges: np.ndarray) -> tuple[np.ndarray, float, float]:
        """The force ``gauges`` read against the bias in use: (force_n, tangential,
        |normal|) in N, what a tare at ``gauges`` would remove."""
        assert self.info is not None and self.bias_counts is not None
        force = self.info.calibration.wrench_si(gauges, self.bias_counts)[:3]
        return force, math.hypot(force[0], force[1]), abs(float(force[2]))

    def _is_load(self, tangential_n: float, normal_n: float) -> bool:
        s = self.settings
        return tangential_n > s.tare_max_tangential_n or normal_n > s.tare_max_normal_n

    def _load_text(self, force: np.ndarray, tangential_n: float, normal_n: float) -> str:
        s = self.settings
        return (
            f"the sensor reads {tangential_n:.3f} N tangential, {normal_n:.3f} N normal "
            f"(force {np.round(force, 3).tolist()} N) against the tare in use; "
            f"limits {s.tare_max_tangential_n} N, {s.tare_max_normal_n} N"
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

    # --- on the poll thread, under the lock -----------------------------------------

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
        if ok:
            self._recent.append(sample.gauges)  # np.mean of them is what a tare would take
            if self._check_stored and len(self._recent) == RECENT_SAMPLES:
                self._check_stored = False
                self._log_stored_check()
        if self._taring and ok:
            self._tare_sum += sample.gauges
            self._tare_count += 1
            if self._tare_count >= self._tare_target:
                self._finish_tare(self._tare_sum / self._tare_count, self._tare_count)
        if not ok:
            st.invalid += 1
            rt.report_error(
                f"F/T sensor status {sample.status:#06x}: "
                + ", ".join(protocol.status_names(sample.status))
            )
        if self.bias_counts is None:
            return  # first tare not complete: nothing meaningful to publish yet
        w = info.calibration.wrench_si(sample.gauges, self.bias_counts).tolist()  # Python floats
        rt.publish(
            keys.WRENCH,
            Wrench(
                stamp_ns=sample.stamp_ns,
                force_n=(w[0], w[1], w[2]),
                torque_nm=(w[3], w[4], w[5]),
                status=sample.status,
                valid=ok,
            ),
        )
        st.published += 1

    def _finish_tare(self, bias: np.ndarray, samples: int) -> None:
        """A tare's mean is in: take it (and store it), or refuse it if it would tare
        a load away (unless forced)."""
        assert self._rt is not None and self.info is not None
        self._taring = False
        forced, self._tare_forced = self._tare_forced, False
        first = self.bias_counts is None
        if not first and not forced:
            force, tangential, normal = self._load_n(bias)
            if self._is_load(tangential, normal):
                self.stats.tares_refused += 1
                text = (
                    f"tare refused: {self._load_text(force, tangential, normal)}; "
                    'a load is on it: unload it, or ask force/tare with {"force": true}'
                )
                log.warning("%s", text)
                self._rt.report_error(text)
                return
        self.bias_counts = bias
        self.stats.tares += 1
        self.tare_source = "start-up" if first else ("forced" if forced else "query")
        self.tare_record = store.TareRecord(
            bias_counts=tuple(float(v) for v in bias),
            serial=self.info.serial,
            firmware=str(self.info.firmware),
            base_id=self.settings.base_id,
            stamp_ns=time.time_ns(),
            samples=samples,
            forced=forced,
        )
        log.info(
            "tare done over %s samples%s: bias %s counts",
            samples,
            " (forced)" if forced else "",
            np.round(bias, 1).tolist(),
        )
        path = self.settings.tare_store
        if path is not None:  # the file, written and synced, on the service thread
            self._rt.call_soon(partial(self._store_tare, path, self.tare_record))

    def _store_tare(self, path: Path, record: store.TareRecord) -> None:
        """On the service thread: write ``record`` to the tare store (the poll thread
        does not wait on the disk)."""
        assert self._rt is not None
        try:
            store.save(path, record)
        except OSError as err:
            text = f"the tare could not be stored in {path}: {err}; a restart would tare again"
            log.warning("%s", text)
            self._rt.report_error(text)
        else:
            log.info("tare stored in %s", path)

    def _log_stored_check(self) -> None:
        """Once, after a restored tare: what the sensor reads against it (a load held
        across the restart, or a stale tare; either way not tared away)."""
        force, tangential, normal = self._load_n(np.mean(self._recent, axis=0))
        if self._is_load(tangential, normal):
            log.warning(
                "%s: a load held across the restart, or a stale tare "
                '(unloaded, force/tare with {"force": true} takes a new one)',
                self._load_text(force, tangential, normal),
            )
        else:
            log.info("%s", self._load_text(force, tangential, normal))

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

    # --- on the service thread: the queryables ---------------------------------------

    def _on_tare_query(self, payload: bytes | None) -> bytes:
        """``force/tare``: start a tare, or refuse at once if the recent samples
        read a load against the bias in use. Payload: none, or JSON
        ``{"force": true}`` to tare whatever is on the sensor. Raises ValueError on
        another payload (an error reply)."""
        forced = False
        if payload:
            try:
                request = json.loads(payload)
            except ValueError as err:
                raise ValueError(
                    f'payload {payload[:80]!r}: expected JSON such as {{"force": true}}'
                ) from err
            if not isinstance(request, dict) or not isinstance(request.get("force", False), bool):
                raise ValueError(
                    f'payload {payload[:80]!r}: expected {{"force": true}} or {{"force": false}}'
                )
            forced = request.get("force", False)
        with self._lock:  # the poll thread's state
            return self._start_tare(forced)

    def _start_tare(self, forced: bool) -> bytes:
        """Under the lock: refuse at once (a load against the bias in use, unless
        ``forced``) or start a tare; the reply."""
        n = self._tare_target
        if not forced and self.bias_counts is not None and len(self._recent) >= RECENT_SAMPLES // 5:
            force, tangential, normal = self._load_n(np.mean(self._recent, axis=0))
            if self._is_load(tangential, normal):
                self.stats.tares_refused += 1
                text = self._load_text(force, tangential, normal)
                log.warning("tare refused: %s", text)
                return json.dumps(
                    {
                        "tare": "refused",
                        "reason": f'{text}: a load is on it; unload it, or send {{"force": true}}',
                        "force_n": [round(float(v), 4) for v in force],
                        "tangential_n": round(tangential, 4),
                        "normal_n": round(normal, 4),
                    }
                ).encode()
        self._tare_sum = np.zeros(6)
        self._tare_count = 0
        self._taring = True
        self._tare_forced = forced
        log.info(
            "tare requested%s: averaging the next %s samples", " (forced)" if forced else "", n
        )
        reply: dict[str, object] = {"tare": "started", "samples": n}
        if forced:
            reply["forced"] = True
        return json.dumps(reply).encode()

    def stats_dict(self) -> dict[str, object]:
        """The counters, the driver's bus counters, the bias and the sensor identity."""
        out: dict[str, object] = asdict(self.stats)
        if self.sensor is not None:
            out["bus"] = self.sensor.counters.as_dict()
        out["bias_counts"] = None if self.bias_counts is None else self.bias_counts.tolist()
        out["taring"] = self._taring
        out["tare"] = self.tare_text()
        out["tare_source"] = self.tare_source
        out["tare_stamp_ns"] = None if self.tare_record is None else self.tare_record.stamp_ns
        out["tare_store"] = (
            None if self.settings.tare_store is None else str(self.settings.tare_store)
        )
        out["in_fault"] = self._in_fault
        if self.info is not None:
            out["serial"] = self.info.serial
            out["firmware"] = str(self.info.firmware)
        return out

    def _on_stats_query(self, payload: bytes | None) -> bytes:
        with self._lock:  # the poll thread's counters, as one snapshot
            return json.dumps(self.stats_dict()).encode()

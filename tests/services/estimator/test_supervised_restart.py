"""The estimator SIGKILLed under supervision (``services.supervision.Supervisor``, as
``slipgrip up`` runs it) during a loaded hold: restarted by its ``on-failure`` policy,
the new process takes up the stored template and its estimates are valid again.

``RestartRig`` is also the bench's (``bench/test_estimator_restart.py``): a router and
the estimator in a ``ProcessGroup``, the supervisor's loop on a thread of its own, and
a camera and a force sensor played from this process (a rendered frame and a wrench at
the frame's stamp, 30 a second). Each kill returns the times of its restart, printed
here and never asserted (issue 13: valid estimates within 2 s of the kill; the figure
of the whole rig is ``tests/services/test_up_faults.py``'s and docs/faults.md's).
"""

from __future__ import annotations

import contextlib
import datetime
import itertools
import json
import os
import re
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh

from bench.proc_cpu import read_stat
from common import keys
from common.messages import Frame, SlipEstimate, Wrench, decode, encode
from common.physics import Finger, contact_radius_m, displacement_m
from common.render import render_contact
from common.runtime import query
from services.launcher import ProcessGroup
from services.supervision import BackOff, RestartPolicy, Supervisor
from tests.conftest import loopback_config, wait_until

GRIP_N, MU, PPM = 8.0, 0.5, 3500.0
LOAD_N = 1.0  # phi 0.25
FPS = 30.0
NAME = "estimator"
#: the restart marker ``ProcessGroup.restart`` writes into the log
RESTART_MARK = "--- restarted by slipgrip up:"


@dataclass(frozen=True)
class Restart:
    """One kill and what followed, in s after the kill (CLOCK_REALTIME throughout; the
    estimator's log lines have ms resolution)."""

    exit_seen_s: float  # the supervisor reported the exit
    spawned_s: float  # ... and the restart (the new process exists)
    session_s: float  # the new process's session is open ("up on rig" in its log)
    template_s: float  # it took up the stored template ("template taken up" in its log)
    alive_s: float  # its liveliness token reached this session
    first_estimate_s: float  # its first estimate reached this session
    valid_s: float  # ... and its first valid one
    template_source: str  # estimator/stats' template source after the restart
    #: the new process's own account when it attached (its log): s since it started, s of CPU
    attach_age_s: float
    attach_cpu_s: float
    cpu_at_valid_s: float  # its CPU time (/proc) when its first valid estimate was seen

    def line(self) -> str:
        return (f"exit seen {self.exit_seen_s:.2f} s, spawned {self.spawned_s:.2f}, session open "
                f"{self.session_s:.2f}, template {self.template_s:.2f}, alive {self.alive_s:.2f}, "
                f"first estimate {self.first_estimate_s:.2f}, first valid {self.valid_s:.2f} "
                f"(template {self.template_source}); the new process attached {self.attach_age_s:.2f} s "
                f"after it started, with {self.attach_cpu_s:.2f} s of CPU, {self.cpu_at_valid_s:.2f} s "
                f"at its first valid estimate")


def _log_time_s(line: str) -> float:
    """CLOCK_REALTIME of a log line of ``common.runtime``'s format (local time, ms)."""
    stamp = datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
    return stamp.timestamp()  # naive: read as local time, as logging wrote it


class RestartRig:
    """The estimator under supervision with a played camera and force sensor (see the
    module docstring); use ``open()`` as a context manager."""

    def __init__(self, rig: str, log_dir: Path, *, nice: int = 0, backoff: BackOff | None = None) -> None:
        self.rig = rig
        self.log_dir = log_dir
        self.nice = nice
        self.backoff = backoff
        self.store = log_dir / "estimator-template.npz"
        self.load_n = 0.0  # the load the feed plays now
        self.lock = threading.Lock()
        self.slips: list[tuple[float, SlipEstimate]] = []
        self.tokens: list[float] = []  # when the estimator's token was put
        self.reports: list[tuple[float, str]] = []  # the supervisor's lines
        a_px = contact_radius_m(GRIP_N, Finger()) * PPM
        d_px = displacement_m(LOAD_N / (MU * GRIP_N), MU, GRIP_N, Finger()) * PPM
        self._unloaded = render_contact(radius_px=a_px, noise_sigma=2.0, rng=1)
        self._loaded = render_contact(radius_px=a_px, offset_px=(0.0, d_px), noise_sigma=2.0, rng=2)
        self.group: ProcessGroup | None = None
        self.session: zenoh.Session | None = None
        self.codes: dict[str, int | None] = {}  # the group's exit codes, once stopped

    # -- the played devices and the observers (zenoh callbacks only append)

    def _on_slip(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), SlipEstimate)
        with self.lock:
            self.slips.append((time.time(), msg))

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr).endswith(f"/{NAME}"):
            with self.lock:
                self.tokens.append(time.time())

    def _report(self, line: str) -> None:
        with self.lock:
            self.reports.append((time.time(), line))

    def _feed(self, session: zenoh.Session, stop: threading.Event) -> None:
        """A frame and its wrench every 1/FPS s (the wrench at the frame's stamp)."""
        wrench_key, frame_key = keys.full_key(self.rig, keys.WRENCH), keys.full_key(self.rig, keys.FRAME)
        for seq in itertools.count():
            if stop.wait(1.0 / FPS):
                return
            load = self.load_n
            stamp = time.time_ns()
            session.put(wrench_key, encode(Wrench(
                seq=seq, stamp_ns=stamp, force_n=(0.0, load, -GRIP_N), torque_nm=(0.0, 0.0, 0.0), status=0,
                valid=True)))
            image = self._loaded if load else self._unloaded
            session.put(frame_key, encode(Frame.from_image(image, stamp, seq=seq)))

    def _supervise(self, sup: Supervisor, stop: threading.Event) -> None:
        """``slipgrip up``'s loop (services.launcher.up._supervise)."""
        wait_s = 0.0
        while not stop.wait(wait_s):
            wait_s = sup.poll()

    @contextlib.contextmanager
    def open(self) -> Iterator[RestartRig]:
        """The router, the estimator (its template registered from unloaded frames and
        stored, then the load played and a valid estimate seen), the feed and the
        supervisor; everything stopped after."""
        stop = threading.Event()
        threads: list[threading.Thread] = []
        with ProcessGroup(rig=self.rig, log_dir=self.log_dir, nice=self.nice) as group:
            router = group.start_router()
            with zenoh.open(loopback_config(connect=[router])) as session:
                self.group, self.session = group, session
                subs = [
                    session.declare_subscriber(keys.full_key(self.rig, keys.SLIP), self._on_slip),
                    session.liveliness().declare_subscriber(f"{keys.prefix(self.rig)}/{keys.ALIVE}/*",
                                                            self._on_token),
                ]
                try:
                    group.start(NAME, "services.estimator", ["--template-store", str(self.store)])
                    group.wait_alive([NAME], timeout_s=120)
                    sup = Supervisor(group, {NAME: RestartPolicy.parse("on-failure")}, self._report,
                                     backoff=self.backoff)
                    threads = [threading.Thread(target=self._feed, args=(session, stop), daemon=True),
                               threading.Thread(target=self._supervise, args=(sup, stop), daemon=True)]
                    for t in threads:
                        t.start()
                    wait_until(lambda: self.template()["state"] == "registered", 60.0, 0.1,
                               "a template from the unloaded frames")
                    self.load_n = LOAD_N
                    self.wait_valid(time.time(), 60.0)
                    yield self
                finally:
                    stop.set()
                    for t in threads:
                        t.join(timeout=10.0)
                    for sub in subs:
                        sub.undeclare()
                    self.session = None
            self.codes = group.stop_all()  # the restarted process's exit code, as the group stops it

    # -- queries

    def template(self) -> dict[str, object]:
        assert self.session is not None
        reply = query(self.session, keys.full_key(self.rig, "estimator/stats"), timeout_s=10.0)
        template: dict[str, object] = json.loads(reply)["template"]
        return template

    def wait_valid(self, since: float, timeout_s: float) -> tuple[float, SlipEstimate]:
        """The first valid estimate received after ``since`` (CLOCK_REALTIME)."""
        def valid() -> tuple[float, SlipEstimate] | None:
            with self.lock:
                return next(((t, e) for t, e in self.slips if t > since and e.valid), None)
        return wait_until(valid, timeout_s, 0.02, "a valid estimate")

    def _log_line(self, text: str, after: int) -> str:
        """The ``after``-th restart's first log line that says ``text``."""
        log = (self.log_dir / f"{NAME}.log").read_text(errors="replace")
        tail = log.split(RESTART_MARK)[after] if log.count(RESTART_MARK) >= after else ""
        line = next((ln for ln in tail.splitlines() if text in ln), None)
        assert line is not None, f"no {text!r} in the estimator's log after restart {after}:\n{tail}"
        return line

    def _log_line_s(self, text: str, after: int) -> float:
        return _log_time_s(self._log_line(text, after))

    def kill(self, timeout_s: float = 120.0) -> Restart:
        """SIGKILL the estimator, wait for the restarted one's first valid estimate and
        its template source; the times of the restart."""
        assert self.group is not None
        restarts = sum(1 for _, line in self.reports if " restarted (pid " in line)
        killed = time.time()
        os.kill(self.group.process(NAME).pid, signal.SIGKILL)
        valid_t, _ = self.wait_valid(killed + 0.3, timeout_s)  # none in flight from the killed one
        stat = read_stat(self.group.process(NAME).pid)
        assert stat is not None, "the restarted estimator is gone"
        cpu_at_valid = stat.cpu_s
        wait_until(lambda: len(self.tokens) and self.tokens[-1] > killed, timeout_s, 0.02, "the token")
        with self.lock:
            reports = [(t, line) for t, line in self.reports if t >= killed]
            firsts = [t for t, _ in self.slips if t > killed + 0.3]
            token = next(t for t in self.tokens if t > killed)
        exit_t = next(t for t, line in reports if " exited with code -9" in line)
        spawn_t = next(t for t, line in reports if " restarted (pid " in line)
        n = restarts + 1
        attach = re.search(r"attaching ([\d.]+) s after the process started, ([\d.]+) s of CPU",
                           self._log_line("attaching", n))
        assert attach is not None
        return Restart(
            exit_seen_s=exit_t - killed, spawned_s=spawn_t - killed,
            session_s=self._log_line_s(f"{NAME} up on rig", n) - killed,
            template_s=self._log_line_s("template taken up from", n) - killed,
            alive_s=token - killed, first_estimate_s=firsts[0] - killed, valid_s=valid_t - killed,
            template_source=str(self.template()["source"]),
            attach_age_s=float(attach.group(1)), attach_cpu_s=float(attach.group(2)), cpu_at_valid_s=cpu_at_valid,
        )


def test_a_supervised_estimator_killed_under_load_is_restarted_and_its_estimates_are_valid_again(
    tmp_path: Path, rig_name: str
) -> None:
    rig = RestartRig(rig_name, tmp_path)
    with rig.open():
        restart = rig.kill()
    print(f"\nestimator SIGKILLed under supervision, times after the kill: {restart.line()}")
    assert restart.template_source == "stored"  # taken up, not registered under the load
    assert any(" exited with code -9" in line and "restart 1 of 5" in line for _, line in rig.reports), rig.reports
    assert rig.codes.get(NAME) == 0, rig.codes  # the restarted process stopped cleanly with the group
    assert "template taken up from" in (tmp_path / f"{NAME}.log").read_text().split(RESTART_MARK)[1]

"""More faults on the whole simulated rig under ``slipgrip up --profile sim`` (every process real).

Each test brings the rig to the demo's 2.74 N hold (``test_up_faults._held``), does one
thing of issue 14's table to it, and checks what the table's acceptance asks: no gross
slip and true phi below 0.5 throughout (``sim/truth``), the loop back (valid estimates
and commands flowing) within 2 s of a restarted process being alive again, the
recorder alive. The figures are printed (``-s``); docs/faults.md has them.

- the motor service SIGKILLed: the drive holds the last torque (0x1016), ``slipgrip up``
  restarts the service, which takes over the enabled drive without a step (slow);
- the controller SIGKILLed: restarted, it resumes from ``motor/state``; the grip stays
  within 5 % (slow);
- one well-formed frame stamped an hour ahead and one an hour behind: rejected and
  counted, every later frame estimated;
- a second publisher on ``camera/frame`` at 10x the camera's rate for 20 s: the real
  frames answered, the others dropped and counted in the estimator's Status, memory
  bounded, no seq gap in the recorder (slow);
- the poison header ``{"v": 1, "seq": 0, "stamp_ns": -1}`` on every rig key: the
  recorder alive and the recording whole.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader

from common import keys
from common.messages import Frame, SlipEstimate, Status, decode, encode
from common.runtime import DEFAULT_QUEUE_BYTES, query
from services.recorder.mcapio import read_metadata
from services.recorder.recorder import RecorderConfig
from tests.conftest import ProcessManager, ServiceProcess, children, rss_mb, wait_until
from tests.services.test_up_faults import HOLD_N, _held, _kill, _Rig, _standby_ready

POISON = msgpack.packb({"v": 1, "seq": 0, "stamp_ns": -1})
#: the rig's keys and who puts each (common.access: the zenoh user it may be put as)
RIG_KEYS = {keys.FRAME: "camera", keys.WRENCH: "force", keys.SLIP: "estimator", keys.GRIP: "controller",
            keys.CURRENT_CMD: "controller", keys.MOTOR_STATE: "motor", keys.SIM_TRUTH: "sim",
            keys.ESTOP: "operator"}  # fmt: skip


T = TypeVar("T")


def _wait_for(condition: Callable[[], T | None], timeout_s: float, interval_s: float, what: str) -> T:
    """``wait_until`` of a condition that is None (or empty) until it holds."""
    found = wait_until(condition, timeout_s, interval_s, what)
    assert found is not None
    return found


def _alive_again(up: ServiceProcess, service: str) -> float:
    """Wait for ``slipgrip up`` to print ``service`` alive again; when (monotonic)."""
    up.wait_for_output(f"{service:<12} alive again", timeout_s=60)
    return time.monotonic()


def _first_new(items: Sequence[tuple[float, Any]], seq_before: int) -> float | None:
    """When the first message of a restarted publisher came: its seq starts again at 0,
    below the last one of the killed process (whose messages still in flight are not it)."""
    return next((ts for ts, m in items if m.seq < seq_before), None)


def _newest_seq(items: Sequence[tuple[float, Any]]) -> int:
    assert items, "nothing received yet"
    seq: int = items[-1][1].seq
    return seq


def _recorder_pid(up: ServiceProcess) -> int:
    found = re.search(r"recorder +alive \(pid (\d+)\)", up.output())
    assert found is not None, up.output()
    return int(found.group(1))


def _recorder_stats(rig: _Rig, rig_name: str) -> dict[str, Any]:
    reply: dict[str, Any] = json.loads(query(rig.session, keys.full_key(rig_name, "recorder/stats"),
                                             timeout_s=10.0))  # fmt: skip
    return reply


def _assert_recorder_alive(up: ServiceProcess, rig: _Rig, rig_name: str, pid: int) -> dict[str, Any]:
    """The recorder ``up`` started is the one running (never restarted) and answers."""
    assert Path(f"/proc/{pid}").exists(), up.output()
    assert children(up.pid).get("recorder") == pid, up.output()
    assert "recorder     alive again" not in up.output()
    stats = _recorder_stats(rig, rig_name)
    assert stats["error"] is None, stats
    return stats


def _held_truths(truths: Sequence[tuple[float, Any]]) -> tuple[float, float]:
    """Checks the rig's own truth: no gross slip, true phi below 0.5; (phi max, grip min)."""
    assert truths
    assert not any(t.gross_slip for _, t in truths), [t for _, t in truths if t.gross_slip][:3]
    phi_max = max(t.phi for _, t in truths)
    assert phi_max < 0.5, phi_max
    return phi_max, min(t.grip_force_n for _, t in truths)


def _loop_back(rig: _Rig, since: float, what: str) -> float:
    """Wait for a valid estimate and a command after ``since``; when the later came."""

    def both() -> float | None:
        est = next((ts for ts, e in rig.since(rig.estimates, since) if e.valid), None)
        cmd = next((ts for ts, _ in rig.since(rig.commands, since)), None)
        return None if est is None or cmd is None else max(est, cmd)

    return _wait_for(both, 30.0, 0.02, f"valid estimates and commands {what}")


# ---------------------------------------------------------------------------- kills


@pytest.mark.slow
def test_the_motor_service_killed_in_a_hold_is_restarted_and_takes_over_the_holding_drive(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    """The drive keeps the last torque for 0x1016's time (5 s) while ``slipgrip up``
    restarts the service; the new master takes over the enabled drive without a step."""
    with _held(processes, tmp_path, rig_name) as (up, rig):
        recorder = _recorder_pid(up)
        _standby_ready(up, tmp_path, "motor")
        with rig.lock:
            held = rig.truths[-1][1].grip_force_n  # the grip at the kill (it may still be rising)
        with rig.lock:
            state_seq = _newest_seq(rig.states)
        killed = _kill(up, "motor")
        up.wait_for_output("motor        woke its standby", timeout_s=60)
        alive_again = _alive_again(up, "motor")
        state_back = _wait_for(lambda: _first_new(rig.since(rig.states, killed), state_seq), 30.0, 0.02,
                                "motor/state from the restarted motor service")  # fmt: skip
        back = _loop_back(rig, state_back, "after the take-over")
        wait_until(lambda: rig.since(rig.truths, back + 3.0), 30.0, 0.05, "3 s of the rig since")
        truths = rig.since(rig.truths, killed - 1.0)
        stats = _assert_recorder_alive(up, rig, rig_name, recorder)
    log = (tmp_path / "logs" / "motor.log").read_text()
    reference = held
    phi_max, _ = _held_truths(truths)
    grips = [t.grip_force_n for ts, t in truths if ts >= killed]
    dip = max(0.0, 1.0 - min(grips) / reference)
    print(
        f"\nmotor SIGKILLed in the {HOLD_N} N hold: alive again {alive_again - killed:.2f} s after the kill, "
        f"motor/state from the new process {state_back - killed:.2f} s after the kill, the loop (valid estimate "
        f"and command) {back - alive_again:.2f} s after alive again; grip {min(grips):.2f}-{max(grips):.2f} N "
        f"against {reference:.2f} N at the kill (dip {100 * dip:.1f} %, rise {100 * (max(grips) / reference - 1):.1f} "
        f"%); true phi at most {phi_max:.3f}; recorder alive, {stats['written']} written"
    )
    assert "took over the enabled drive" in log, log[-3000:]
    assert back - alive_again < 2.0
    assert dip <= 0.05  # taken over without a step down (the grip may still be rising to the hold)


@pytest.mark.slow
def test_the_controller_killed_in_a_hold_resumes_from_the_grip_the_drive_holds(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    """While the controller is down the motor holds its last command (``--command-timeout-ms``
    with ``hold``); the restarted one starts from ``motor/state``: the grip within 5 %."""
    with _held(processes, tmp_path, rig_name) as (up, rig):
        recorder = _recorder_pid(up)
        _standby_ready(up, tmp_path, "controller")
        with rig.lock:
            held = rig.truths[-1][1].grip_force_n  # the grip at the kill (it may still be rising)
        with rig.lock:
            command_seq = _newest_seq(rig.commands)
        killed = _kill(up, "controller")
        up.wait_for_output("controller   woke its standby", timeout_s=60)
        alive_again = _alive_again(up, "controller")
        command_back = _wait_for(lambda: _first_new(rig.since(rig.commands, killed), command_seq), 30.0,
                                  0.02, "a command from the restarted controller")  # fmt: skip
        back = _loop_back(rig, command_back, "from the restarted controller")
        wait_until(lambda: rig.since(rig.truths, back + 3.0), 30.0, 0.05, "3 s of the rig since")
        truths = rig.since(rig.truths, killed - 1.0)
        first = next(c for ts, c in rig.since(rig.commands, command_back))
        _assert_recorder_alive(up, rig, rig_name, recorder)
    log = (tmp_path / "logs" / "controller.log").read_text()
    reference = held
    phi_max, _ = _held_truths(truths)
    grips = [t.grip_force_n for ts, t in truths if ts >= killed]
    dip = max(0.0, 1.0 - min(grips) / reference)
    print(
        f"\ncontroller SIGKILLed in the {HOLD_N} N hold: alive again {alive_again - killed:.2f} s after the "
        f"kill, its first command {command_back - alive_again:.2f} s after that ({first.grip_force_n:.2f} N), "
        f"the loop {back - alive_again:.2f} s after alive again; grip {min(grips):.2f}-{max(grips):.2f} N "
        f"against {reference:.2f} N at the kill (dip {100 * dip:.1f} %, rise {100 * (max(grips) / reference - 1):.1f} %); "
        f"true phi at most {phi_max:.3f}"
    )
    assert "(motor/state)" in log, log[-3000:]
    assert back - alive_again < 2.0
    # the grip does not dip: a restarted feed-forward law starts its mu from the prior,
    # which may grip harder for a while (no slip that way)
    assert dip <= 0.05


# ---------------------------------------------------------------------------- bad input


def _newest_frame(rig: _Rig, rig_name: str) -> Frame:
    """One frame of the rig's camera (a subscriber of its own, for as long as it takes)."""
    got: list[Frame] = []
    sub = rig.session.declare_subscriber(
        keys.full_key(rig_name, keys.FRAME), lambda s: got.append(decode(s.payload.to_bytes(), Frame))
    )
    try:
        wait_until(lambda: got, 10.0, 0.02, "a camera frame")
    finally:
        sub.undeclare()
    return got[0]


def _estimator_stats(rig: _Rig, rig_name: str) -> dict[str, Any]:
    reply: dict[str, Any] = json.loads(query(rig.session, keys.full_key(rig_name, "estimator/stats"),
                                             timeout_s=10.0))  # fmt: skip
    return reply


def test_frames_stamped_an_hour_ahead_and_behind_are_rejected_and_later_frames_estimated(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    """Issue 14: one frame an hour ahead stopped every later estimate until a restart."""
    hour_ns = 3600 * 10**9
    with _held(processes, tmp_path, rig_name) as (up, rig):
        recorder = _recorder_pid(up)
        before = _estimator_stats(rig, rig_name)["rejected_stamps"]
        frame = _newest_frame(rig, rig_name)
        key = keys.full_key(rig_name, keys.FRAME)
        camera = rig.open_as("camera")  # under access control only the camera puts frames
        sent: dict[str, float] = {}
        for name, offset_ns in (("ahead", hour_ns), ("behind", -hour_ns)):
            bad = Frame(seq=frame.seq + 1, stamp_ns=time.time_ns() + offset_ns, width=frame.width,
                        height=frame.height, encoding=frame.encoding, data=frame.data)  # fmt: skip
            camera.put(key, encode(bad))
            sent[name] = time.monotonic()
            # each one counted before the next is sent
            wait_until(lambda: sum(_estimator_stats(rig, rig_name)["rejected_stamps"].values())  # noqa: B023
                       >= sum(before.values()) + len(sent), 10.0, 0.05, f"the frame {name} counted")  # fmt: skip
        after = _estimator_stats(rig, rig_name)
        # every later frame answered, and valid estimates among them (10, from 50 frames on)
        def later_frames() -> list[SlipEstimate] | None:
            e = [m for _, m in rig.since(rig.estimates, sent["behind"]) if m.stamp_ns > frame.stamp_ns]
            return e if len(e) >= 50 and sum(m.valid for m in e) >= 10 else None

        later = _wait_for(later_frames, 60.0, 0.05, "50 estimates of later frames, 10 of them valid")
        earlier = [m for _, m in rig.since(rig.estimates, sent["ahead"] - 2.0) if m.stamp_ns <= frame.stamp_ns]
        truths = rig.since(rig.truths, sent["ahead"] - 1.0)
        status = _estimator_status(rig, rig_name)
        _assert_recorder_alive(up, rig, rig_name, recorder)
    rejected = {k: n - before.get(k, 0) for k, n in after["rejected_stamps"].items() if n != before.get(k, 0)}
    phi_max, _ = _held_truths(truths)
    seqs = [e.frame_seq for e in later]
    reasons = Counter(e.reason for e in later)
    print(f"\na frame an hour ahead and one behind in the {HOLD_N} N hold: rejected "
          f"{rejected}; {len(later)} later frames answered, seq {seqs[0]}-{seqs[-1]}, "
          f"{sum(e.valid for e in later)} valid (reasons {dict(reasons)}; "
          f"{sum(e.valid for e in earlier)} of the {len(earlier)} in the 2 s before valid); "
          f"the estimator's last_error: {status.last_error!r}; true phi at most {phi_max:.3f}")  # fmt: skip
    assert sum(rejected.values()) == 2 and len(rejected) == 2, rejected  # one each, each its reason
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a later frame went unanswered"


def _estimator_status(rig: _Rig, rig_name: str, until: Callable[[Status], bool] = lambda st: True) -> Status:
    """The estimator's first Status from now that satisfies ``until``."""
    got: list[Status] = []
    sub = rig.session.declare_subscriber(
        keys.full_key(rig_name, keys.status_key("estimator")),
        lambda s: got.append(decode(s.payload.to_bytes(), Status)),
    )
    try:
        return _wait_for(lambda: next((st for st in got if until(st)), None), 15.0, 0.05,
                         "a status of the estimator")  # fmt: skip
    finally:
        sub.undeclare()


def test_a_poison_header_on_every_rig_key_leaves_the_recorder_alive_and_the_recording_whole(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    """Issue 14: the recorder exited 1 (``struct.error``) 0.12 s after one such message."""
    with _held(processes, tmp_path, rig_name) as (up, rig):
        recorder = _recorder_pid(up)
        before = _recorder_stats(rig, rig_name)
        poisoned_ns = time.time_ns()
        for key in RIG_KEYS:  # each from the identity that may put it under access control
            rig.open_as(RIG_KEYS[key]).put(keys.full_key(rig_name, key), POISON)
        stats = wait_until(
            lambda: (st := _recorder_stats(rig, rig_name))["rejected_headers"] >= before["rejected_headers"]
            + len(RIG_KEYS) and st, 10.0, 0.05, "the poison payloads counted by the recorder")  # fmt: skip
        poisoned = time.monotonic()
        # the rig goes on: a second of wrenches and the hold's truth after them
        wait_until(lambda: len(rig.since(rig.wrenches, poisoned)) > 100 and rig.since(rig.truths, poisoned + 1.0),
                   30.0, 0.05, "a second of the rig after the poison")  # fmt: skip
        truths = rig.since(rig.truths, poisoned - 1.0)
        stats = _assert_recorder_alive(up, rig, rig_name, recorder)
    phi_max, _ = _held_truths(truths)
    # The recording after slipgrip up stopped: every key's poison in it, and the rig's
    # messages after it, up to the end.
    path = tmp_path / "up.mcap"
    counts: dict[str, int] = {}
    poison_in: set[str] = set()
    last_ns = 0
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if message.data == POISON:
                poison_in.add(channel.topic)
            last_ns = max(last_ns, message.log_time)
    prefix = keys.prefix(rig_name) + "/"
    rejected = {k: n - before["rejected_by_key"].get(k, 0) for k, n in stats["rejected_by_key"].items()}
    print(f"\nthe poison header on {len(RIG_KEYS)} keys in the {HOLD_N} N hold: the recorder counted {rejected}, "
          f"recorded {sum(counts.values())} messages ({path.stat().st_size / 1e6:.1f} MB), the last "
          f"{(last_ns - poisoned_ns) / 1e9:.1f} s after the poison; true phi at most {phi_max:.3f}")  # fmt: skip
    assert poison_in == {prefix + k for k in RIG_KEYS}, poison_in
    assert all(rejected.get(prefix + k) == 1 for k in RIG_KEYS), rejected
    assert (last_ns - poisoned_ns) / 1e9 > 1.0  # the rig's messages after the poison are in the file
    assert counts[prefix + keys.WRENCH] >= stats["messages"][prefix + keys.WRENCH]


# ---------------------------------------------------------------------------- flood

FLOOD_S = 20.0
FLOOD_FACTOR = 10  # the camera's rate, times
FLOOD_SEQ0 = 1_000_000_000  # a run of seq of its own, as a second camera's
#: the estimator's counts of frames not answered (estimator/stats)
DROPS = ("dropped_other_publisher", "dropped_duplicate", "dropped_too_old", "queue_dropped")


def _status_drops(status: Status) -> int:
    """The frames dropped the estimator's Status says (its last_error), -1 if it says none."""
    found = re.search(r"frames dropped: (\d+) ", status.last_error or "")
    return int(found.group(1)) if found else -1


class _Flood(threading.Thread):
    """A second publisher on ``camera/frame``: ``image`` at ``rate_hz`` for ``duration_s``,
    stamped at publication, seq from FLOOD_SEQ0 (its frames are told apart by that)."""

    def __init__(self, session: zenoh.Session, key: str, frame: Frame, rate_hz: float, duration_s: float) -> None:
        super().__init__(daemon=True)
        self.publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.frame, self.rate_hz, self.duration_s = frame, rate_hz, duration_s
        self.sent = 0
        self.started_s = self.ended_s = 0.0

    def run(self) -> None:
        f, period_s = self.frame, 1.0 / self.rate_hz
        self.started_s = time.monotonic()
        due = self.started_s
        try:
            while due < self.started_s + self.duration_s:
                msg = Frame(seq=FLOOD_SEQ0 + self.sent, stamp_ns=time.time_ns(), width=f.width, height=f.height,
                            encoding=f.encoding, data=f.data)  # fmt: skip
                self.publisher.put(encode(msg))
                self.sent += 1
                due += period_s
                time.sleep(max(0.0, due - time.monotonic()))  # pacing the publisher, not waiting for a reply
        finally:
            self.ended_s = time.monotonic()
            self.publisher.undeclare()


@pytest.mark.slow
def test_a_second_camera_at_ten_times_the_rate_is_dropped_counted_and_the_real_frames_answered(
    processes: ProcessManager, tmp_path: Path, rig_name: str
) -> None:
    """Issue 14: the estimator answered 4.6 of the 25 real frames a second, its drops in no
    status, and the recorder reported seq gaps."""
    wall_minus_mono_ns = time.time_ns() - time.monotonic_ns()
    with _held(processes, tmp_path, rig_name) as (up, rig):
        recorder = _recorder_pid(up)
        procs = children(up.pid)
        rss_before = {name: rss_mb(procs[name]) or 0.0 for name in ("estimator", "router", "recorder")}
        stats_before = _estimator_stats(rig, rig_name)
        rec_before = _recorder_stats(rig, rig_name)
        frame = _newest_frame(rig, rig_name)
        fps = 25.0  # scenarios/demo.toml [camera]
        flood = _Flood(rig.open_as("camera"), keys.full_key(rig_name, keys.FRAME), frame, FLOOD_FACTOR * fps, FLOOD_S)
        rss_peak = dict(rss_before)

        def flood_done() -> bool:
            for name in rss_peak:
                rss_peak[name] = max(rss_peak[name], rss_mb(procs[name]) or 0.0)
            return not flood.is_alive()

        flood.start()
        wait_until(flood_done, FLOOD_S + 60.0, 0.5, "the end of the flood")
        flood.join()
        ended = flood.ended_s
        # every flood frame answered or counted: dropped as another publisher's (or as
        # repeated, or older than the wrench buffer), by the runtime's queue with the
        # service thread behind, or rejected for its stamp (behind by more than 5 s)
        def counted(st: dict[str, Any]) -> int:
            return sum(st[k] - stats_before[k] for k in DROPS) + sum(st["rejected_stamps"].values()) - sum(
                stats_before["rejected_stamps"].values())

        def accounted() -> dict[str, Any] | None:
            st = _estimator_stats(rig, rig_name)
            answered = sum(1 for _, e in rig.since(rig.estimates, flood.started_s) if e.frame_seq >= FLOOD_SEQ0)
            return st if counted(st) + answered >= flood.sent else None

        stats = _wait_for(accounted, 60.0, 0.2, "every flood frame answered or counted")
        total = sum(stats[k] for k in DROPS[:3])
        status = _estimator_status(rig, rig_name, lambda st: _status_drops(st) >= total)
        wait_until(lambda: rig.since(rig.truths, ended + 2.0), 30.0, 0.05, "2 s of the rig after the flood")
        during = [(ts, e) for ts, e in rig.since(rig.estimates, flood.started_s) if ts <= ended]
        truths = rig.since(rig.truths, flood.started_s - 1.0)
        rss_after = {name: rss_mb(pid) or 0.0 for name, pid in procs.items() if name in rss_before}
        rec = _assert_recorder_alive(up, rig, rig_name, recorder)
    phi_max, _ = _held_truths(truths)
    real = [(ts, e) for ts, e in during if e.frame_seq < FLOOD_SEQ0]
    seqs = sorted({e.frame_seq for _, e in real})
    expected = seqs[-1] - seqs[0] + 1
    answered = sum(1 for _, e in during if e.frame_seq >= FLOOD_SEQ0)
    dropped = {k: stats[k] - stats_before[k] for k in DROPS}
    stamps = {k: n - stats_before["rejected_stamps"].get(k, 0) for k, n in stats["rejected_stamps"].items()
              if n != stats_before["rejected_stamps"].get(k, 0)}  # fmt: skip
    latency_ms = sorted((ts * 1e9 + wall_minus_mono_ns - e.stamp_ns) / 1e6 for ts, e in real)
    key = keys.prefix(rig_name) + "/" + keys.FRAME
    new_gaps = rec["seq_gaps"].get(key, 0) - rec_before["seq_gaps"].get(key, 0)
    # what the recording really lacks: the seqs missing from each publisher's run
    runs: dict[bool, list[int]] = {False: [], True: []}
    with (tmp_path / "up.mcap").open("rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[key]):
            seq = msgpack.unpackb(message.data)["seq"]
            runs[seq >= FLOOD_SEQ0].append(seq)
    missing = {flood_run: max(seqs) - min(seqs) + 1 - len(set(seqs)) for flood_run, seqs in runs.items()}
    reported = int(read_metadata(tmp_path / "up.mcap")["recorder"][f"gaps/{key}"])  # at its close
    print(
        f"\n{flood.sent} frames of a second publisher on camera/frame in {ended - flood.started_s:.1f} s "
        f"({flood.sent / (ended - flood.started_s):.0f} Hz) in the {HOLD_N} N hold: real frames answered "
        f"{len(seqs)} of {expected} ({len(real) / (ended - flood.started_s):.1f} a second), latency median "
        f"{latency_ms[len(latency_ms) // 2]:.1f} ms, max {latency_ms[-1]:.1f} ms; the flood's answered "
        f"{answered}, dropped {dropped}, rejected for their stamps {stamps}; the estimator's last_error {status.last_error!r}; RSS MB before / "
        f"peak / after: " + ", ".join(f"{n} {rss_before[n]:.0f} / {rss_peak[n]:.0f} / {rss_after[n]:.0f}"
                                       for n in rss_before)
        + f"; recorder: seq gaps on camera/frame {new_gaps} new ({reported} in the file at its close; the "
        f"file lacks {missing[False]} of the camera's frames and {missing[True]} of the flood's), new sequences "
        f"{rec['seq_restarts'].get(key, 0) - rec_before['seq_restarts'].get(key, 0)}; true phi at most "
        f"{phi_max:.3f}"
    )  # fmt: skip
    assert len(seqs) >= 0.9 * expected, (len(seqs), expected)
    assert _status_drops(status) >= sum(dropped[k] for k in DROPS[:3]) > 0, status
    assert reported == missing[False] + missing[True], (reported, missing)  # no false gap
    # memory bounded: the estimator's growth within its hand-off queue's bound, the
    # recorder's within its writer's backlog bound (each + 32 MB of slack), the router's
    # (zenoh's buffers, no bound of ours) within its own size again
    bounds_mb = {"estimator": DEFAULT_QUEUE_BYTES / 2**20 + 32, "recorder": RecorderConfig.max_queue_bytes / 2**20 + 32,
                 "router": rss_before["router"]}  # fmt: skip
    grown = {n: rss_peak[n] - rss_before[n] for n in rss_before if rss_peak[n] - rss_before[n] > bounds_mb[n]}
    assert not grown, (grown, bounds_mb)

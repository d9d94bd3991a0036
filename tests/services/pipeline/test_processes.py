"""Camera, wrench publisher, estimator and controller as real processes on loopback zenoh.

The camera plays the rendered loading sequence (case.py) from PNG files at 30 fps; the
wrench publisher (wrench_publisher.py) follows the load at 500 Hz, T0 being the stamp of
frame 0. A test session records every payload on the rig exactly as received. Then:
one estimate per frame, phi against the rendered truth, the current command's direction
(with the estimator's default alignment and with ``--alignment extrapolate``), and, for the
default, the recorded inputs replayed through the in-process runtime give bit-identical
estimates and commands.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import signal
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import keys
from common.inprocess import InProcessBus
from common.messages import CurrentCommand, Frame, SlipEstimate, Status, Wrench, decode, encode
from services.controller.service import ControllerService, ControllerSettings
from services.estimator.service import EstimatorService, EstimatorSettings
from tests.conftest import (
    ProcessManager,
    ServiceProcess,
    find_free_port,
    loopback_config,
    wait_until,
)
from tests.services.pipeline import case

RATE_HZ = 500.0
# Generous real-time bounds: on a shared machine a process may be held up for tens of
# ms, and a frame that times out or an estimate that goes stale there would not in the
# replay. The test is about the data path; the bounds' defaults are in the READMEs.
MAX_WAIT_MS = 500.0
STALE_AFTER_MS = 2000.0


# ---------------------------------------------------------------------------- helpers


@dataclass
class Sample:
    """One payload as the recorder received it."""

    key: str  # relative to the rig
    payload: bytes
    recv_ns: int


@dataclass
class Recorder:
    """Every sample on ``slipgrip/<rig>/**``, raw, in arrival order (callback: append only)."""

    session: zenoh.Session
    rig: str
    samples: list[Sample] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self._prefix = keys.prefix(self.rig) + "/"
        self._sub = self.session.declare_subscriber(self._prefix + "**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        key = str(sample.key_expr)[len(self._prefix):]
        with self._lock:
            self.samples.append(Sample(key, sample.payload.to_bytes(), recv_ns))

    def on(self, key: str) -> list[Sample]:
        with self._lock:
            return [s for s in self.samples if s.key == key]

    def decoded(self, key: str, cls: type):
        return [decode(s.payload, cls) for s in self.on(key)]

    def count(self, key: str) -> int:
        with self._lock:
            return sum(1 for s in self.samples if s.key == key)

    def last_status(self, service: str) -> Status | None:
        got = self.on(keys.status_key(service))
        return decode(got[-1].payload, Status) if got else None

    def close(self) -> None:
        self._sub.undeclare()


class AliveWatcher:
    """The services whose liveliness token is up on a rig, from a liveliness subscriber.

    Declare it before starting the processes. A token reaches this session as a
    declaration on the same path as, and after, the subscriptions its service made
    before declaring it (the runtime declares the token once attached), so a service
    seen alive here can be published to from this session. A liveliness *query* gives
    no such guarantee: the router answers it from its own table, possibly before it
    has passed the subscriptions on.
    """

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.rig = rig
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(f"{keys.prefix(rig)}/{keys.ALIVE}/*", self._on,
                                                            history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def wait(self, names: Iterable[str], procs: Iterable[ServiceProcess], timeout_s: float = 20.0) -> None:
        """Wait until every name in ``names`` is alive; fail early with the log of a
        process that exited."""
        want = set(names)
        procs = list(procs)

        def ready() -> bool:
            for p in procs:
                if not p.alive:
                    raise AssertionError(f"{p.args} exited ({p.popen.returncode}):\n{p.output()}")
            return want <= self.alive()

        wait_until(ready, timeout_s, 0.02, what=f"{sorted(want)} alive on {self.rig}")


def service_args(module: str, rig: str, endpoint: str, *flags: str) -> list[str]:
    return ["-m", module, "--rig", rig, "--connect", endpoint, *flags]


@dataclass
class PipelineRun:
    """What one process run of the sequence produced."""

    frames: list[Sample]
    wrenches: list[Sample]
    slips: list[Sample]
    commands: list[Sample]
    logs: dict[str, str]


def stop_all(procs: Iterable[ServiceProcess], sig: int = signal.SIGINT) -> dict[str, int]:
    codes = {}
    for p in procs:
        codes[" ".join(p.args[1:3])] = p.stop(sig, timeout_s=5.0)
    return codes


# ---------------------------------------------------------------------------- the run


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> PipelineRun:
    """The processes with the estimator's default alignment (interpolate)."""
    return run_pipeline(tmp_path_factory.mktemp("pipeline"), "interpolate")


@pytest.fixture(scope="module")
def pipeline_extrapolated(tmp_path_factory: pytest.TempPathFactory) -> PipelineRun:
    """The same with ``--alignment extrapolate``, which does not wait for the wrench."""
    return run_pipeline(tmp_path_factory.mktemp("pipeline-extrapolated"), "extrapolate")


def run_pipeline(tmp: Path, alignment: str) -> PipelineRun:
    frame_paths = case.write_frames(tmp / "frames")
    rig = f"p{time.time_ns() % 10**12}"
    endpoint = f"tcp/127.0.0.1:{find_free_port()}"
    manager = ProcessManager(tmp)
    with zenoh.open(loopback_config(listen=[endpoint], mode="router")), \
            zenoh.open(loopback_config(connect=[endpoint])) as session:
        recorder = Recorder(session, rig)
        watcher = AliveWatcher(session, rig)
        try:
            est = manager.python(*service_args("services.estimator", rig, endpoint, "--alignment", alignment,
                                                "--max-wait-ms", str(MAX_WAIT_MS)), name="estimator")
            # no drive on this bus to resume from: no wait for motor/state
            ctl = manager.python(*service_args("services.controller", rig, endpoint,
                                                "--stale-after-ms", str(STALE_AFTER_MS), "--resume-wait-ms", "0"),
                                 name="controller")
            watcher.wait(["estimator", "controller"], [est, ctl])
            pub = manager.python(*service_args("tests.services.pipeline.wrench_publisher", rig, endpoint,
                                               "--rate-hz", str(RATE_HZ)), name="wrench")
            watcher.wait(["wrench_publisher"], [pub])
            wait_until(lambda: recorder.count(keys.WRENCH) > 10, 5.0, what="the first wrenches")
            cam = manager.python(*service_args("services.camera", rig, endpoint, "--source", "file",
                                               "--path", str(tmp / "frames"), "--fps", str(case.FPS)),
                                 name="camera")
            assert cam.wait(timeout_s=60) == 0, cam.output()
            n = recorder.count(keys.FRAME)
            assert n >= len(frame_paths) - 1, f"{n} of {len(frame_paths)} frames reached the test"
            # every frame answered (or as many as will be: the wait ends on a timeout)
            with contextlib.suppress(AssertionError):  # what is missing is counted by the tests
                wait_until(lambda: recorder.count(keys.SLIP) >= n, 10.0, what="an estimate per frame")
            wait_until(lambda: _commands_caught_up(recorder), 5.0, what="the command of the last estimate")
            logs = {p.args[2]: p.output() for p in (est, ctl, pub, cam)}
            codes = stop_all([pub, ctl, est])
            assert set(codes.values()) == {0}, (codes, logs)
            return PipelineRun(recorder.on(keys.FRAME), recorder.on(keys.WRENCH), recorder.on(keys.SLIP),
                               recorder.on(keys.CURRENT_CMD), logs)
        finally:
            # On success every process was stopped above (and had to exit 0); on a
            # failure there, what is left is killed here and the failure reported.
            recorder.close()
            for p in manager.started:
                p.kill()


def _commands_caught_up(recorder: Recorder) -> bool:
    slips = recorder.decoded(keys.SLIP, SlipEstimate)
    if not slips:
        return True
    causes = {c.cause_stamp_ns for c in recorder.decoded(keys.CURRENT_CMD, CurrentCommand)}
    return slips[-1].stamp_ns in causes


def truth_of(slip: SlipEstimate) -> float:
    """The phi the frame was rendered with (frame k pictures phi_at(k / fps))."""
    return case.phi_at(slip.frame_seq / case.FPS)


# ---------------------------------------------------------------------------- acceptance

BOTH_ALIGNMENTS = pytest.mark.parametrize("run", ["pipeline", "pipeline_extrapolated"],
                                          ids=["interpolate", "extrapolate"])


@BOTH_ALIGNMENTS
def test_every_frame_yields_an_estimate(run: str, request: pytest.FixtureRequest) -> None:
    pipeline: PipelineRun = request.getfixturevalue(run)
    frames = [decode(s.payload, Frame) for s in pipeline.frames]
    slips = [decode(s.payload, SlipEstimate) for s in pipeline.slips]
    answered = {s.frame_seq for s in slips}
    missing = [f.seq for f in frames if f.seq not in answered]
    assert len(missing) <= 0.01 * len(frames), (missing, pipeline.logs["services.estimator"][-3000:])
    assert [s.frame_seq for s in slips] == sorted(answered), "estimates out of frame order"
    loaded = [s for s in slips if truth_of(s) >= 0.2]
    assert len(loaded) > 60
    invalid = [(s.frame_seq, s.reason) for s in loaded if not s.valid]
    assert len(invalid) <= 0.01 * len(loaded), invalid


@BOTH_ALIGNMENTS
def test_phi_matches_the_rendered_truth(run: str, request: pytest.FixtureRequest) -> None:
    pipeline: PipelineRun = request.getfixturevalue(run)
    slips = [decode(s.payload, SlipEstimate) for s in pipeline.slips]
    loaded = [s for s in slips if truth_of(s) >= 0.2 and s.valid]
    if run == "pipeline_extrapolated":
        # Extrapolation reads the load off the line through the last samples, so it is
        # only as good as their timing: the test's publisher maps sample stamps to scene
        # time through the frames it has seen, and when a frame comes late that mapping
        # steps. A few estimates then carry a wrong load (phi is steep in it here: 3 %
        # of load, 0.13 of phi, once in a fresh clone). Phi is checked on the frames
        # whose load is right; the others must stay rare.
        off = [s for s in loaded if abs(s.tangential_force_n - case.load_n(s.frame_seq / case.FPS)) > 0.01]
        assert len(off) <= 0.03 * len(loaded), [(s.frame_seq, s.wrench_skew_ns, s.tangential_force_n) for s in off]
        loaded = [s for s in loaded if s not in off]
    err = np.array([abs(s.phi - truth_of(s)) for s in loaded])
    print(f"{run}: |phi - truth| median {np.median(err):.4f}, max {err.max():.4f} over {len(err)} frames")
    assert np.median(err) < 0.02, np.median(err)
    assert err.max() < 0.05, [(s.frame_seq, s.phi, truth_of(s), s.wrench_skew_ns, s.tangential_force_n,
                               case.load_n(s.frame_seq / case.FPS)) for s in loaded if abs(s.phi - truth_of(s)) >= 0.05]


@BOTH_ALIGNMENTS
def test_current_follows_the_load(run: str, request: pytest.FixtureRequest) -> None:
    pipeline: PipelineRun = request.getfixturevalue(run)
    slips = [decode(s.payload, SlipEstimate) for s in pipeline.slips]
    by_cause = {c.cause_stamp_ns: c.current_a for c in (decode(s.payload, CurrentCommand) for s in pipeline.commands)}
    t_s = [s.frame_seq / case.FPS - case.T_NEUTRAL_S for s in slips]
    currents = [by_cause[s.stamp_ns] for s in slips]
    rising = [c for t, c in zip(t_s, currents, strict=True) if 1.0 < t < 2.5]
    falling = [c for t, c in zip(t_s, currents, strict=True) if t > 3.8]
    assert rising[-1] > rising[0], rising
    assert falling[-1] < falling[0], falling


# ---------------------------------------------------------------------------- in-process replay


def _keep_payload(bucket: list[bytes], key: str, payload: bytes, recv_ns: int) -> None:
    bucket.append(payload)


def run_inprocess_raw(inputs: list[tuple[int, str, bytes]], until_ns: int,
                      rig: str = keys.DEFAULT_RIG) -> tuple[list[bytes], list[bytes]]:
    """Publish ``(stamp_ns, key, payload)`` raw, each at its stamp, to the estimator and the
    controller on an InProcessBus with the settings the processes ran with; the encoded SlipEstimates and CurrentCommands they publish, in order."""
    inputs = sorted(inputs, key=lambda e: (e[0], e[1] != keys.FRAME))  # a frame first at a tie
    out: dict[str, list[bytes]] = {keys.SLIP: [], keys.CURRENT_CMD: []}
    with InProcessBus(start_ns=inputs[0][0] - 1_000_000) as bus:
        bus.add(EstimatorService(EstimatorSettings(max_wait_ms=MAX_WAIT_MS)), rig=rig)
        bus.add(ControllerService(ControllerSettings(stale_after_ms=STALE_AFTER_MS, resume_wait_ms=0.0)), rig=rig)
        probe = bus.runtime("probe", rig)
        for key in out:
            probe.subscribe_raw(keys.full_key(rig, key), functools.partial(_keep_payload, out[key]))
        feeder = bus.runtime("feeder", rig)
        for stamp_ns, key, payload in inputs:
            bus.run_until(max(stamp_ns, bus.now_ns))
            feeder.publish_raw(keys.full_key(rig, key), payload)
        bus.run_until(until_ns)
    return out[keys.SLIP], out[keys.CURRENT_CMD]


def frame_caused(commands: list[bytes], frame_stamps: set[int]) -> list[CurrentCommand]:
    return [c for c in (decode(p, CurrentCommand) for p in commands) if c.cause_stamp_ns in frame_stamps]


def test_inprocess_replay_is_bit_identical(pipeline: PipelineRun) -> None:
    inputs = [(decode(s.payload, Frame).stamp_ns, keys.FRAME, s.payload) for s in pipeline.frames]
    inputs += [(decode(s.payload, Wrench).stamp_ns, keys.WRENCH, s.payload) for s in pipeline.wrenches]
    until_ns = max(t for t, _, _ in inputs) + 200_000_000
    slips, commands = run_inprocess_raw(inputs, until_ns)
    real_slips = [s.payload for s in pipeline.slips]
    if slips != real_slips:
        a = [decode(p, SlipEstimate) for p in real_slips]
        b = [decode(p, SlipEstimate) for p in slips]
        diff = [(x, y) for x, y in zip(a, b, strict=False) if encode(x) != encode(y)]
        raise AssertionError(f"{len(a)} estimates from the processes, {len(b)} in-process; "
                             f"first differences: {diff[:3]}")
    frame_stamps = {decode(s.payload, Frame).stamp_ns for s in pipeline.frames}
    real = frame_caused([s.payload for s in pipeline.commands], frame_stamps)
    replayed = frame_caused(commands, frame_stamps)
    assert len(real) == len(real_slips)
    # seq counts the start-up commands too, whose number depends on how long the
    # controller waited for its first estimate: compare the rest bit for bit, and the
    # seq as a constant offset.
    offsets = {r.seq - p.seq for r, p in zip(real, replayed, strict=True)}
    assert len(offsets) == 1, offsets
    assert [encode(dataclasses.replace(c, seq=0)) for c in real] == \
        [encode(dataclasses.replace(c, seq=0)) for c in replayed]


def test_replay_helper_sees_a_changed_input(pipeline: PipelineRun) -> None:
    """The comparison above can fail: one wrench changed changes an estimate."""
    frames = [decode(s.payload, Frame) for s in pipeline.frames[:30]]
    target = frames[20].stamp_ns
    inputs = [(f.stamp_ns, keys.FRAME, s.payload) for f, s in zip(frames, pipeline.frames, strict=False)]
    for s in pipeline.wrenches:
        w = decode(s.payload, Wrench)
        if w.stamp_ns > frames[-1].stamp_ns + 50_000_000:
            break
        payload = s.payload
        if abs(w.stamp_ns - target) < 3_000_000:
            payload = encode(dataclasses.replace(w, force_n=(0.0, w.force_n[1] + 0.5, w.force_n[2])))
        inputs.append((w.stamp_ns, keys.WRENCH, payload))
    slips, _ = run_inprocess_raw(inputs, frames[-1].stamp_ns + 200_000_000)
    real = [s.payload for s in pipeline.slips[:30]]
    assert slips[:20] == real[:20]
    assert slips[20] != real[20]



def test_a_queued_wrench_is_not_overtaken_by_the_timeout() -> None:
    """The timeout path that made the processes differ from the replay: a due timer runs
    before queued messages, so the estimator's deadline timer could time out a frame
    whose wrench was already waiting. Modelled on the in-process bus: the wrench is
    delivered at the very instant of the frame's deadline timer, which was scheduled
    long before the wrench was sent."""
    ms = 1_000_000
    with InProcessBus(latency_ns=ms, status_period_s=None) as bus:
        s = bus.now_ns
        # the template is the first frame whatever its load (template_wait_s 0)
        bus.add(EstimatorService(EstimatorSettings(template_frames=1, template_wait_s=0.0, max_wait_ms=20.0)))
        out: list[SlipEstimate] = []
        probe = bus.runtime("probe")
        probe.subscribe(keys.SLIP, SlipEstimate, out.append)

        def wrench(stamp_ns: int) -> Wrench:
            return Wrench(stamp_ns=stamp_ns, force_n=(0.0, 1.0, -8.0), torque_nm=(0.0, 0.0, 0.0), status=0,
                          valid=True)

        probe.publish(keys.WRENCH, wrench(s))
        probe.publish(keys.FRAME, Frame.from_image(case.render_frame(0), s + 1))  # the template
        probe.publish(keys.FRAME, Frame.from_image(case.render_frame(1), s + 2))
        # the frames are handled at s + 1 ms: their deadline timers fire at s + 21 ms. The
        # wrench reaching the frames' stamps is published at s + 20 ms and so delivered at
        # s + 21 ms, the timers' instant.
        bus.run_until(s + 20 * ms)
        assert out == []  # both frames (the first is also the template) wait for the wrench
        probe.publish(keys.WRENCH, wrench(s + 3))
        bus.run_until(s + 40 * ms)
    assert [e.frame_seq for e in out] == [0, 1], out
    for e in out:
        assert e.reason != "wrench_timeout" and e.wrench_skew_ns >= 0, e

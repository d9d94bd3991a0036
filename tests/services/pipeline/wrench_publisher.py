"""A test process: ``Wrench`` at a fixed rate following the rendered loading sequence.

``python -m tests.services.pipeline.wrench_publisher --connect EP --rig RIG [--rate-hz 500]``

It subscribes ``camera/frame`` to learn the scene time of the sequence (T0, the stamp
of frame seq 0, refined by the stamps of the later frames: see SceneClock) and
publishes on ``force/wrench`` a Wrench stamped with its own clock (CLOCK_REALTIME ns,
sample k at start + k / rate) whose force is ``case.wrench_force`` of the scene time at
that stamp; before the first frame, the unloaded wrench ``case.wrench_force(0)``. With
``--constant-scene-s S`` it ignores frames and publishes the wrench of scene time S
throughout (the latency benchmark).

Sample k is published once the frame captured at or after its stamp is known (so the
load at a frame's stamp is computed from that frame's own stamp), at most
``--max-hold-ms`` (100) late, and at once before the first frame and with
``--constant-scene-s``; after a stall, the samples owed go out at once, as a sensor's
buffered samples would (more than MAX_BURST owed are skipped). It declares the liveliness token
``slipgrip/<rig>/alive/wrench_publisher`` once subscribed and publishing, and stops
cleanly (exit 0) on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import bisect
import logging
import signal
import sys
import threading
import time
from types import FrameType

import zenoh

from common import keys
from common.children import StopRequest
from common.errors import ConfigError, MessageError
from common.messages import Frame, Wrench, decode, encode
from common.runtime import enable_stack_dumps
from common.transport import add_common_args, zenoh_config_from_args
from common.tuning import add_tuning_args, tuned, tuning_settings
from tests.services.pipeline import case

log = logging.getLogger("wrench_publisher")

SERVICE = "wrench_publisher"
MAX_BURST = 200  # samples owed beyond this (400 ms at 500 Hz) are skipped


class SceneClock:
    """Scene time of the rendered sequence at a CLOCK_REALTIME instant, from the frames seen.

    Frame k pictures the scene at ``k / case.FPS`` s and was captured at its ``stamp_ns``
    t_k, so the scene time at t is interpolated linearly through the points (t_k, k / fps),
    and beyond the newest frame it runs on at one second per second. Before frame 0 it is
    negative (the unloaded wrench). With frames on their grid this is t - T0, T0 the stamp
    of frame 0; a frame captured late (the camera's timer ran late) moves the load with
    it, so the image and the wrench at its stamp always show the same instant.
    ``on_frame`` runs in a zenoh callback: it decodes and appends, nothing more.
    """

    def __init__(self, wake: threading.Event, fps: float = case.FPS) -> None:
        self.fps = fps
        self._wake = wake
        self._lock = threading.Lock()
        self._stamps: list[int] = []  # t_k of seq 0, 1, ... as far as seen without a gap
        self.first_seq: int | None = None

    def on_frame(self, sample: zenoh.Sample) -> None:
        try:
            frame = decode(sample.payload.to_bytes(), Frame)
        except MessageError:
            return
        with self._lock:
            if self.first_seq is None:
                self.first_seq = frame.seq
            if frame.seq == len(self._stamps):
                self._stamps.append(frame.stamp_ns)
        self._wake.set()

    def newest_stamp_ns(self) -> int | None:
        """Capture stamp of the newest frame seen (in an unbroken run from seq 0)."""
        with self._lock:
            return self._stamps[-1] if self._stamps else None

    def scene_s(self, stamp_ns: int) -> float | None:
        """Scene time at ``stamp_ns``, s; None before frame 0 has been seen."""
        with self._lock:
            stamps = self._stamps
            if not stamps:
                return None
            i = bisect.bisect_right(stamps, stamp_ns)
            if i == 0:
                return (stamp_ns - stamps[0]) / 1e9
            k = i - 1
            if i == len(stamps):
                return k / self.fps + (stamp_ns - stamps[k]) / 1e9
            w = (stamp_ns - stamps[k]) / (stamps[i] - stamps[k])
            return (k + w) / self.fps


def run(args: argparse.Namespace, stop: StopRequest, wake: threading.Event) -> int:
    """Publish until ``stop`` is set (``wake`` is set by new frames; a stop is seen at
    the next sample, at most ``--max-hold-ms`` later); the exit code."""
    period_ns = round(1e9 / args.rate_hz)
    hold_ns = round(args.max_hold_ms * 1e6)
    clock = SceneClock(wake)
    encoding = zenoh.Encoding("application/msgpack")
    with zenoh.open(zenoh_config_from_args(args)) as session:
        sub = None
        constant = args.constant_scene_s is not None
        if not constant:
            sub = session.declare_subscriber(keys.full_key(args.rig, keys.FRAME), clock.on_frame)
        pub = session.declare_publisher(keys.full_key(args.rig, keys.WRENCH), encoding=encoding)
        token = session.liveliness().declare_token(keys.alive_key(args.rig, SERVICE))
        print("ready", flush=True)
        seq = 0
        start_mono_ns, start_rt_ns = time.monotonic_ns(), time.time_ns()
        warned = False
        while not stop.is_set():
            wake.clear()
            elapsed_ns = time.monotonic_ns() - start_mono_ns
            # Sample k stands for the instant start + k periods on this process's clock.
            # A publisher held up by the scheduler sends the samples it owes at once (up to
            # MAX_BURST), as a sensor's buffered samples arrive: no gap the estimator would
            # see as skew.
            due = elapsed_ns // period_ns
            if due - seq > MAX_BURST:
                seq = due - MAX_BURST
            newest = None if constant else clock.newest_stamp_ns()
            wait_ns = period_ns - elapsed_ns % period_ns  # to the next sample's instant
            while seq <= due:
                stamp_ns = start_rt_ns + seq * period_ns
                held_ns = start_rt_ns + elapsed_ns - stamp_ns
                if newest is not None and stamp_ns > newest + period_ns and held_ns < hold_ns:
                    # the frame around this instant is not known yet: hold the sample
                    wait_ns = min(wait_ns, hold_ns - held_ns)
                    break
                scene_s = args.constant_scene_s if constant else clock.scene_s(stamp_ns)
                force_n = case.wrench_force(0.0 if scene_s is None else max(scene_s, 0.0))
                msg = Wrench(seq=seq, stamp_ns=stamp_ns, force_n=force_n,
                             torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)
                pub.put(encode(msg))
                seq += 1
            if not warned and clock.first_seq not in (None, 0):
                log.warning("missed frame 0 (first frame seen: seq %s): the load stays at zero", clock.first_seq)
                warned = True
            wake.wait(max(wait_ns, 0) / 1e9)
        token.undeclare()
        pub.undeclare()
        if sub is not None:
            sub.undeclare()
    log.info("published %s wrenches", seq)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="wrench_publisher", description=__doc__.splitlines()[0])
    add_common_args(parser)
    add_tuning_args(parser)
    parser.add_argument("--rate-hz", type=float, default=500.0, help="publication rate, Hz (%(default)s)")
    parser.add_argument("--max-hold-ms", type=float, default=100.0,
                        help="longest a sample waits for the frame of its instant, ms (%(default)s)")
    parser.add_argument("--constant-scene-s", type=float, default=None, metavar="S",
                        help="ignore frames: the wrench of scene time S throughout (the benchmark)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not 0 < args.rate_hz <= 10_000 or not 0 <= args.max_hold_ms <= 1000:
        log.error("--rate-hz %s, --max-hold-ms %s: must be in (0, 10000] and [0, 1000]",
                  args.rate_hz, args.max_hold_ms)
        return 2
    try:
        tuning = tuning_settings(args)  # as the force service would run, tuned
    except ConfigError as err:
        log.error("%s", err)
        return 2
    enable_stack_dumps()  # a stop that hangs says where (the tests send SIGUSR2 first)
    stop, wake = StopRequest(), threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()  # not wake.set(): the main thread may be inside wake.wait()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    with tuned(tuning):
        return run(args, stop, wake)


if __name__ == "__main__":
    sys.exit(main())

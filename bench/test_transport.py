"""One-way latency of a 320x240 mono8 frame at 100 Hz on loopback, two processes.

1. bare zenoh: a publisher process puts 76,800-byte payloads (send time in the first
   8 bytes), this process's subscriber callback notes the receive time;
2. ZenohRuntime: a publisher service stamps ``Frame.from_image`` with the clock and
   publishes it (encode included); this process's runtime decodes it and runs the
   handler on its service thread, which notes the time.

Prints p50/p99 of both and their ratio. Run: ``make bench`` or
``.venv/bin/python -m pytest -s -m bench bench/test_transport.py``. This file is also
the publisher: ``python bench/test_transport.py bare|runtime ...``.
"""

from __future__ import annotations

import argparse
import os
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import keys
from common.messages import Frame
from common.runtime import Runtime, ZenohRuntime, run_service
from common.transport import add_common_args, free_loopback_port, zenoh_config

WIDTH, HEIGHT = 320, 240
RATE_HZ = 100.0
COUNT = 600
WARMUP = 100  # first messages dropped: connection set-up, first allocations
REPO = Path(__file__).resolve().parents[1]


def _percentiles_ms(latencies_ns: list[int]) -> tuple[float, float]:
    arr = np.asarray(latencies_ns[WARMUP:], dtype=np.float64) / 1e6
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


# ---------------------------------------------------------------------------- publishers


def _publish_bare(connect: str, key: str, count: int) -> None:
    payload = bytearray(np.random.default_rng(0).integers(0, 256, WIDTH * HEIGHT, dtype=np.uint8).tobytes())
    conf = zenoh_config(connect=[connect])
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(key, encoding="application/msgpack")
        period_s = 1.0 / RATE_HZ
        next_t = time.monotonic()
        for i in range(count):
            struct.pack_into("<qq", payload, 0, time.time_ns(), i)
            pub.put(bytes(payload))
            next_t += period_s
            time.sleep(max(0.0, next_t - time.monotonic()))


class FramePublisher:
    """Publishes ``count`` frames at 100 Hz, stamped when made, then stops."""

    name = "benchpub"

    def __init__(self, count: int) -> None:
        self.count = count
        self.sent = 0
        self.img = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)

    def attach(self, rt: Runtime) -> None:
        self.rt = rt
        rt.every(1.0 / RATE_HZ, self.tick)

    def tick(self) -> None:
        self.rt.publish(keys.FRAME, Frame.from_image(self.img, stamp_ns=self.rt.now_ns()))
        self.sent += 1
        if self.sent >= self.count:
            self.rt.request_stop()

    def close(self) -> None:
        pass


def main(argv: list[str]) -> int:
    parser = add_common_args(argparse.ArgumentParser())
    parser.add_argument("kind", choices=("bare", "runtime"))
    parser.add_argument("--count", type=int, default=COUNT)
    args = parser.parse_args(argv)
    if args.kind == "bare":
        _publish_bare(args.connect[0], keys.full_key(args.rig, keys.FRAME), args.count)
        return 0
    return run_service(FramePublisher(args.count), args)


# ---------------------------------------------------------------------------- the benchmark


def _start_publisher(kind: str, rig: str, endpoint: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, __file__, kind, "--rig", rig, "--connect", endpoint, "--log-level", "WARNING"],
        cwd=REPO,
        env=env,
        stdin=subprocess.DEVNULL,
    )


def _finish(proc: subprocess.Popen[bytes]) -> None:
    try:
        proc.wait(timeout=COUNT / RATE_HZ + 20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _bench_bare() -> list[int]:
    rig = f"b{uuid.uuid4().hex[:10]}"
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    latencies: list[int] = []
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        sent_ns, _ = struct.unpack_from("<qq", sample.payload.to_bytes())
        latencies.append(recv_ns - sent_ns)
        if len(latencies) >= COUNT:
            done.set()

    with zenoh.open(zenoh_config(listen=[endpoint])) as session:
        session.declare_subscriber(keys.full_key(rig, keys.FRAME), on_sample)
        proc = _start_publisher("bare", rig, endpoint)
        try:
            done.wait(COUNT / RATE_HZ + 20)
        finally:
            _finish(proc)
    return latencies


def _bench_runtime() -> list[int]:
    rig = f"b{uuid.uuid4().hex[:10]}"
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    latencies: list[int] = []
    with ZenohRuntime("benchsub", rig, zenoh_config(listen=[endpoint]), status_period_s=None) as rt:

        def on_frame(frame: Frame) -> None:
            latencies.append(rt.now_ns() - frame.stamp_ns)
            if len(latencies) >= COUNT:
                rt.request_stop()

        rt.subscribe(keys.FRAME, Frame, on_frame)
        rt.call_later(COUNT / RATE_HZ + 20, rt.request_stop)  # never hang
        proc = _start_publisher("runtime", rig, endpoint)
        try:
            rt.run()
        finally:
            _finish(proc)
        assert rt.rejected == 0
    return latencies


@pytest.mark.bench
def test_frame_latency_bare_vs_runtime() -> None:
    bare = _bench_bare()
    runtime = _bench_runtime()
    assert len(bare) > WARMUP + 100 and len(runtime) > WARMUP + 100
    b50, b99 = _percentiles_ms(bare)
    r50, r99 = _percentiles_ms(runtime)
    print()
    print(f"320x240 mono8 ({WIDTH * HEIGHT} B) at {RATE_HZ:.0f} Hz, one way, loopback, two processes")
    print(f"  bare zenoh   : n={len(bare) - WARMUP} p50 {b50:.3f} ms  p99 {b99:.3f} ms")
    print(f"  ZenohRuntime : n={len(runtime) - WARMUP} p50 {r50:.3f} ms  p99 {r99:.3f} ms (encode+decode+service thread)")
    print(f"  ratio runtime/bare: p50 {r50 / b50:.2f}x  p99 {r99 / b99:.2f}x")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

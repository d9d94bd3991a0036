"""Frames through zenoh's shared memory against TCP on loopback, at three image sizes.

Two processes of this file move mono8 frames of 320x240, 640x480 and 1280x960 at
30 fps, the send time and index in their first 16 bytes, on two routes (ROUTES):
``peer``, peer to peer (the subscriber listens on ``tcp/127.0.0.1:<port>``, the
publisher connects), and ``router``, both connected to a zenoh router process
(``python -m common.transport``, as ``slipgrip up`` runs the rig). Three ways (MODES):

- ``tcp``: ``transport/shared_memory/enabled`` false on both ends: the bytes go
  through the loopback socket.
- ``default``: zenoh 1.x's defaults (shared memory enabled, ``transport_optimization``
  on: a put of plain bytes over ``message_size_threshold``, 3 kB, may be copied into
  a shared-memory pool by zenoh itself): what the services do today, ``put(bytes)``.
- ``shm``: the publisher writes each frame into a buffer of its own
  ``zenoh.shm.ShmProvider`` (``alloc`` with ``BlockOn(GarbageCollect())``, one copy
  in, as a camera would write its image) and puts that buffer.

The router's config is the services' (shared memory on); it runs only on the
``router`` route. The subscriber's callback notes the receive time and copies the payload out
(``to_bytes()``, as ``ZenohRuntime`` does), and counts the samples that arrived as
shared memory (``payload.as_shm()``). Figures: one-way p50/p99, the share received
as shared memory, and the CPU of both processes per frame (bench/proc_cpu.py, the
steady state past WARMUP). Printed, and written to bench/results.json
(``frame_shm``). Nothing about speed is asserted.

Run: ``make bench`` or ``.venv/bin/python -m pytest -s -m bench bench/test_frame_shm.py``.
This file is also both ends: ``python bench/test_frame_shm.py pub|sub ...``.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from bench import results
from bench.pacing import paced
from bench.proc_cpu import CpuSampler
from bench.processes import start_router
from common.transport import free_loopback_port, zenoh_config
from tests.conftest import ProcessManager, has_subscribers, wait_until

SIZES = ((320, 240), (640, 480), (1280, 960))
MODES = ("tcp", "default", "shm")
ROUTES = ("peer", "router")
FPS = 30.0
COUNT = int(os.environ.get("SLIPGRIP_BENCH_SHM_COUNT", "300"))  # 10 s a run at 30 fps
WARMUP = min(30, COUNT // 4)
POOL_FRAMES = 8  # the publisher's shared-memory pool holds this many frames
HEADER = struct.Struct("<qq")  # send time (CLOCK_REALTIME ns), index


def config_for(mode: str, *, listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    """The loopback config of one end for ``mode`` (``tcp`` turns shared memory off)."""
    conf = zenoh_config(listen=[listen] if listen else None, connect=[connect] if connect else ())
    if mode == "tcp":
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


# ---------------------------------------------------------------------------- the two ends



def publish(args: argparse.Namespace) -> None:
    size = args.width * args.height
    body = np.random.default_rng(0).integers(0, 256, size - HEADER.size, dtype=np.uint8).tobytes()
    with zenoh.open(config_for(args.mode, connect=args.connect)) as session:
        pub = session.declare_publisher(args.key)
        deadline = time.monotonic() + 10.0
        while not has_subscribers(pub) and time.monotonic() < deadline:
            time.sleep(0.01)
        provider = zenoh.shm.ShmProvider.default_backend(POOL_FRAMES * size) if args.mode == "shm" else None
        policy = zenoh.shm.BlockOn(zenoh.shm.GarbageCollect())
        for i in paced(args.fps, args.count):
            header = HEADER.pack(time.time_ns(), i)
            if provider is not None:
                buf = provider.alloc(size, policy=policy)
                buf[HEADER.size:] = body  # the camera's copy of its image into the buffer
                buf[:HEADER.size] = header
                pub.put(buf)
            else:
                pub.put(header + body)  # one copy, as encode() makes
        pub.undeclare()


def subscribe(args: argparse.Namespace) -> None:
    noted: list[tuple[int, int, int, bool]] = []  # (index, sent ns, received ns, as shm)
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        payload = sample.payload
        data = payload.to_bytes()  # the copy out that ZenohRuntime makes
        sent_ns, i = HEADER.unpack_from(data)
        noted.append((i, sent_ns, recv_ns, payload.as_shm() is not None))
        if i >= args.count - 1:
            done.set()

    with zenoh.open(config_for(args.mode, listen=args.listen, connect=args.connect)) as session:
        sub = session.declare_subscriber(args.key, on_sample)
        print("ready", flush=True)
        done.wait(args.count / args.fps + 30)
        sub.undeclare()
    with open(args.out, "w") as f:
        f.writelines(f"{i} {s} {r} {int(shm)}\n" for i, s, r, shm in noted)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description="the two ends of the frame shared-memory bench")
    parser.add_argument("kind", choices=("pub", "sub"))
    parser.add_argument("--mode", choices=MODES, required=True)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--fps", type=float, default=FPS)
    parser.add_argument("--count", type=int, default=COUNT)
    parser.add_argument("--key", default="slipgrip/bench/shm")
    parser.add_argument("--listen")
    parser.add_argument("--connect")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    (publish if args.kind == "pub" else subscribe)(args)
    return 0


# ---------------------------------------------------------------------------- the benchmark


def measure(manager: ProcessManager, tmp: Path, mode: str, width: int, height: int, route: str = "peer",
            count: int = COUNT, fps: float = FPS) -> dict[str, Any]:
    """One run: the figures of ``mode`` at ``width`` x ``height`` on ``route`` (see the
    module docstring). The CPU is the publisher's and the subscriber's (and the router's)."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    key = f"slipgrip/bench/shm/{uuid.uuid4().hex[:8]}"
    out = tmp / f"shm-{mode}-{route}-{width}x{height}-{uuid.uuid4().hex[:6]}.txt"
    common = ["--mode", mode, "--width", str(width), "--height", str(height), "--fps", str(fps),
              "--count", str(count), "--key", key]
    router = start_router(manager, endpoint) if route == "router" else None
    sub_end = ["--connect", endpoint] if router else ["--listen", endpoint]
    with CpuSampler([router.pid] if router else []) as sampler:
        sub = manager.python(__file__, "sub", *common, *sub_end, "--out", str(out), name="shm-sub")
        sampler.add(sub.pid)
        sub.wait_for_output("ready", 30.0)
        pub = manager.python(__file__, "pub", *common, "--connect", endpoint, name="shm-pub")
        sampler.add(pub.pid)
        wait_until(lambda: not pub.alive, count / fps + 60, 0.1, what="the publisher done")
        assert pub.wait(5) == 0, pub.output()
        assert sub.wait(40) == 0, sub.output()
    if router is not None:
        assert router.stop() == 0, router.output()
    rows = [tuple(int(x) for x in line.split()) for line in out.read_text().splitlines()]
    steady = [r for r in rows if r[0] >= WARMUP]
    lat_ms = np.array([r[2] - r[1] for r in steady], dtype=np.float64) / 1e6
    window = (steady[0][1], steady[-1][1]) if steady else (0, 0)
    try:
        wall_s, cpu = sampler.between(*window)
    except ValueError:
        wall_s, cpu = 0.0, {}
    frames_in_window = wall_s * fps
    return {
        "mode": mode, "route": route, "width": width, "height": height, "bytes": width * height, "fps": fps,
        "sent": count, "received": len(rows), "lost": count - len(rows),
        "p50_ms": float(np.percentile(lat_ms, 50)) if len(lat_ms) else float("nan"),
        "p99_ms": float(np.percentile(lat_ms, 99)) if len(lat_ms) else float("nan"),
        "shm_share": sum(r[3] for r in rows) / len(rows) if rows else 0.0,
        "cpu_per_frame_ms": 1e3 * sum(cpu.values()) / frames_in_window if frames_in_window else float("nan"),
        "cpu_window_s": wall_s,
    }


@pytest.mark.bench
@pytest.mark.timeout(900)
def test_frame_shm_vs_tcp(tmp_path: Path) -> None:
    manager = ProcessManager(tmp_path)
    rows = []
    try:
        for width, height in SIZES:
            for route in ROUTES:
                for mode in MODES:  # the modes of one size and route back to back: the same machine state
                    rows.append(measure(manager, tmp_path, mode, width, height, route))
    finally:
        for p in manager.started:
            p.kill()
    print()
    print(f"frames one way on loopback, peer to peer or through a router process, {FPS:.0f} fps, {COUNT} frames a run ({WARMUP} warm-up);")
    print("tcp: shared memory off; default: zenoh's defaults, put(bytes); shm: the publisher's own ShmProvider;")
    print("CPU: publisher + subscriber (+ router) processes per frame")
    by = {(r["mode"], r["route"], r["width"]): r for r in rows}
    for r in rows:
        tcp = by[("tcp", r["route"], r["width"])]
        print(f"  {r['width']:4d}x{r['height']:<4d} {r['route']:6s} {r['mode']:7s}: p50 {r['p50_ms']:.3f} p99 {r['p99_ms']:.3f} ms | "
              f"as shm {100 * r['shm_share']:5.1f} % | CPU {r['cpu_per_frame_ms']:.2f} ms/frame | lost {r['lost']} | "
              f"/tcp p50 {r['p50_ms'] / tcp['p50_ms']:.2f}x p99 {r['p99_ms'] / tcp['p99_ms']:.2f}x")
        r["over_tcp_p50"], r["over_tcp_p99"] = r["p50_ms"] / tcp["p50_ms"], r["p99_ms"] / tcp["p99_ms"]
    path = results.record("frame_shm", {"fps": FPS, "count": COUNT, "warmup": WARMUP, "rows": rows})
    print(f"  written to {path}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Camera service pacing and stop time, a real process on zenoh loopback.

1. jitter: the file source on a folder of 320x240 contact images, looped at 30 fps,
   for ``DURATION_S``; this process subscribes and notes each frame's stamp and its
   receive time. Prints the frame interval (stamps and arrivals) p50 / p99 / max
   deviation from 1/fps, and frames skipped (a seq gap or a two-period step);
2. stop: SIGINT and SIGTERM to a running camera, the time to its exit (the brief
   asks for < 2 s).

Run: ``make bench`` or ``.venv/bin/python -m pytest -s -m bench bench/test_camera.py``.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from common import keys
from common.messages import Frame, decode
from common.render import render_contact
from tests.conftest import ServiceProcess, find_free_port, loopback_config, wait_until

FPS = 30.0
DURATION_S = 6.0
WARMUP = 15  # frames dropped: connection set-up


def _folder(tmp_path: Path) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(30):
        image = render_contact(320, 240, radius_px=45.0, offset_px=(i * 0.3, 0.0), noise_sigma=2.0, rng=i)
        cv2.imwrite(str(folder / f"f{i:03d}.png"), image)
    return folder


def _camera(tmp_path: Path, rig: str, endpoint: str, folder: Path, name: str) -> ServiceProcess:
    args = [
        sys.executable, "-m", "services.camera", "--rig", rig, "--connect", endpoint,
        "--source", "file", "--path", str(folder), "--loop", "--fps", str(FPS), "--log-level", "WARNING",
    ]
    return ServiceProcess(args, tmp_path / f"{name}.log")


def _stats_ms(steps_ns: np.ndarray) -> str:
    dev = np.abs(steps_ns / 1e6 - 1000.0 / FPS)
    return (
        f"p50 {np.percentile(steps_ns, 50) / 1e6:.3f} ms, |dev| p50 {np.percentile(dev, 50):.3f} "
        f"p99 {np.percentile(dev, 99):.3f} max {dev.max():.3f} ms"
    )


@pytest.mark.bench
def test_camera_frame_interval_jitter(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    rig = f"b{uuid.uuid4().hex[:10]}"
    endpoint = f"tcp/127.0.0.1:{find_free_port()}"
    got: list[tuple[int, int, int]] = []  # seq, stamp_ns, recv_ns
    lock = threading.Lock()

    def on_frame(sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        frame = decode(sample.payload.to_bytes(), Frame)
        with lock:
            got.append((frame.seq, frame.stamp_ns, recv_ns))

    with zenoh.open(loopback_config(listen=[endpoint])) as session:
        sub = session.declare_subscriber(keys.full_key(rig, keys.FRAME), on_frame)
        proc = _camera(tmp_path, rig, endpoint, folder, "jitter")
        try:
            wait_until(lambda: len(got) >= WARMUP + int(DURATION_S * FPS), DURATION_S + 30, 0.05, "frames")
        finally:
            code = proc.stop(signal.SIGINT)
        sub.undeclare()
    assert code == 0
    with lock:
        rows = np.asarray(got[WARMUP:], dtype=np.int64)
    seq, stamps, recv = rows[:, 0], rows[:, 1], rows[:, 2]
    stamp_steps, recv_steps = np.diff(stamps), np.diff(recv)
    gaps = int((np.diff(seq) != 1).sum())
    long_steps = int((stamp_steps > 1.5e9 / FPS).sum())
    print(f"\ncamera file source at {FPS:g} fps, {len(rows)} frames of 320x240 over loopback")
    print(f"  stamp interval:   {_stats_ms(stamp_steps)}")
    print(f"  arrival interval: {_stats_ms(recv_steps)}")
    print(f"  stamp-to-arrival: p50 {np.percentile(recv - stamps, 50) / 1e6:.3f} ms, "
          f"p99 {np.percentile(recv - stamps, 99) / 1e6:.3f} ms")
    print(f"  seq gaps {gaps}, skipped deadlines {long_steps}")


@pytest.mark.bench
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_camera_stop_time(tmp_path: Path, sig: int) -> None:
    folder = _folder(tmp_path)
    rig = f"b{uuid.uuid4().hex[:10]}"
    endpoint = f"tcp/127.0.0.1:{find_free_port()}"
    frames = threading.Event()
    with zenoh.open(loopback_config(listen=[endpoint])) as session:
        sub = session.declare_subscriber(keys.full_key(rig, keys.FRAME), lambda s: frames.set())
        times = []
        for run in range(3):
            frames.clear()
            proc = _camera(tmp_path, rig, endpoint, folder, f"stop{run}")
            assert frames.wait(30.0), proc.output()
            start = time.monotonic()
            code = proc.stop(sig)
            times.append(time.monotonic() - start)
            assert code == 0, proc.output()
        sub.undeclare()
    print(f"\ncamera {signal.Signals(sig).name} -> exit 0: "
          + ", ".join(f"{t * 1000:.0f} ms" for t in times))

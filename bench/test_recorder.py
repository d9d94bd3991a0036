"""Recorder and replay benchmarks (``make bench``): figures printed, nothing timed is asserted.

1. Load: ``SLIPGRIP_BENCH_S`` (default 60) seconds of 320x240 mono8 frames at 200 fps,
   wrench at 1 kHz and motor state at 1 kHz, published by a separate process to a
   ``slipgrip record`` process over loopback zenoh. Prints throughput, the
   recorder's CPU share, file size, and checks zero seq gaps and every message in
   the file (CRC-validated).
2. Replay timing: a recording of wrench at 1 kHz plus frames at 200 fps replayed
   at rate 1; prints the p50/p99/max error of the inter-arrival intervals against
   the recorded ones.

The publisher of (1) is this file run as a script: ``python bench/test_recorder.py
publish PORT SECONDS [block|drop]`` (``SLIPGRIP_BENCH_CONGESTION=drop`` to try
zenoh's default congestion control, which the runtime's publishers use).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bench.proc_cpu import cpu_s
from common.transport import free_loopback_port
from tests.conftest import has_subscribers, wait_until

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

FRAME = "slipgrip/rig0/camera/frame"
WRENCH = "slipgrip/rig0/force/wrench"
MOTOR = "slipgrip/rig0/motor/state"
RATES_HZ = {FRAME: 200.0, WRENCH: 1000.0, MOTOR: 1000.0}


def _conf(listen: int | None = None, connect: int | None = None):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen}"] if listen else []))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{connect}"]))
    return conf


def _machine_busy_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot."""
    parts = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = parts[3] + parts[4]
    total = sum(parts[:8])
    tick = os.sysconf("SC_CLK_TCK")
    return (total - idle) / tick, total / tick


def publish_load(port: int, seconds: float, congestion: str = "block") -> dict[str, int]:
    """Publish the load to tcp/127.0.0.1:port; returns the count per key.

    ``congestion`` "block" (no message lost at the publisher) or "drop" (zenoh's
    default, what the runtime's publishers use)."""
    import numpy as np
    import zenoh

    from common import messages as m
    from common.render import render_contact

    rng = np.random.default_rng(1)
    images = [
        render_contact(width=320, height=240, radius_px=40 + i, offset_px=(i * 0.5, 0.0),
                       dot_px=(160, 120), blur_sigma_px=1.0, noise_sigma=2.0, rng=rng)
        for i in range(16)
    ]
    counts = dict.fromkeys(RATES_HZ, 0)
    with zenoh.open(_conf(connect=port)) as session:
        pubs = {
            key: session.declare_publisher(
                key,
                congestion_control=(zenoh.CongestionControl.BLOCK if congestion == "block"
                                    else zenoh.CongestionControl.DROP),
                encoding=zenoh.Encoding("application/msgpack"),
            )
            for key in RATES_HZ
        }
        deadline = time.monotonic() + 30
        while not all(has_subscribers(p) for p in pubs.values()):
            if time.monotonic() > deadline:
                raise SystemExit("no recorder subscribed within 30 s")
            time.sleep(0.01)
        period_ns = {key: round(1e9 / hz) for key, hz in RATES_HZ.items()}
        start = time.monotonic_ns()
        due = dict.fromkeys(RATES_HZ, start)
        end = start + round(seconds * 1e9)
        while True:
            now = time.monotonic_ns()
            if now >= end:
                break
            for key in RATES_HZ:
                while due[key] <= now:
                    seq = counts[key]
                    stamp = time.time_ns()
                    msg: m.Message
                    if key == FRAME:
                        msg = m.Frame.from_image(images[seq % len(images)], stamp, seq=seq)
                    elif key == WRENCH:
                        msg = m.Wrench(seq=seq, stamp_ns=stamp, force_n=(0.1, 0.2, -2.0),
                                       torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)
                    else:
                        msg = m.MotorState(seq=seq, stamp_ns=stamp, current_a=0.5,
                                           position_m=0.001, velocity_m_s=0.0, enabled=True)
                    pubs[key].put(m.encode(msg))
                    counts[key] += 1
                    due[key] += period_ns[key]
            wait_ns = min(due.values()) - time.monotonic_ns()
            if wait_ns > 0:
                time.sleep(wait_ns * 1e-9)
        for p in pubs.values():
            p.undeclare()
    return counts


@pytest.mark.bench
def test_recorder_load(tmp_path):
    from services.recorder import mcapio

    seconds = float(os.environ.get("SLIPGRIP_BENCH_S", "60"))
    congestion = os.environ.get("SLIPGRIP_BENCH_CONGESTION", "block")
    port = free_loopback_port()
    path = tmp_path / "load.mcap"
    rec_log = open(tmp_path / "recorder.log", "wb")  # noqa: SIM115
    recorder = subprocess.Popen(
        [sys.executable, "-m", "services.recorder", "-o", str(path),
         "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"],
        cwd=REPO, stdout=rec_log, stderr=subprocess.STDOUT,
    )
    publisher = None
    try:
        publisher = subprocess.Popen(
            [sys.executable, "-m", "bench.test_recorder", "publish", str(port), str(seconds), congestion],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        # CPU accounting starts once the publisher is matched (its first message)
        wait_until(lambda: path.exists() and path.stat().st_size > 10_000 or publisher.poll() is not None,
                   60, what="the first chunk")
        cpu0, (busy0, total0), t0 = cpu_s(recorder.pid), _machine_busy_s(), time.monotonic()
        out, err = publisher.communicate(timeout=seconds + 120)
        assert publisher.returncode == 0, err
        counts = json.loads(out.strip().splitlines()[-1])
        cpu1, (busy1, total1), t1 = cpu_s(recorder.pid), _machine_busy_s(), time.monotonic()
        stop0 = time.monotonic()
        recorder.send_signal(signal.SIGINT)
        code = recorder.wait(timeout=120)
        stop_s = time.monotonic() - stop0
    finally:
        for proc in (publisher, recorder):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        rec_log.close()
    assert code == 0, (tmp_path / "recorder.log").read_text()
    check = mcapio.check_file(path)
    meta = mcapio.read_metadata(path)["recorder"]
    size_mb = path.stat().st_size / 1e6
    raw_mb = (counts[FRAME] * (320 * 240 + 80) + (counts[WRENCH] + counts[MOTOR]) * 110) / 1e6
    wall = t1 - t0
    cores = os.cpu_count() or 1
    print()
    print(f"recorder load, {seconds:.0f} s published (congestion control {congestion}); "
          f"measured over {wall:.1f} s")
    for key in RATES_HZ:
        print(f"  {key}: published {counts[key]}, in file {check.message_counts.get(key, 0)}, "
              f"seq gaps {meta.get('gaps/' + key)}")
    total_msgs = sum(counts.values())
    print(f"  throughput: {total_msgs / seconds:.0f} msg/s, {raw_mb / seconds:.1f} MB/s payload")
    print(f"  recorder CPU: {(cpu1 - cpu0) / wall * 100:.1f} % of one core "
          f"({(cpu1 - cpu0) / wall / cores * 100:.1f} % of the {cores}-core machine); "
          f"machine busy {(busy1 - busy0) / (total1 - total0) * 100:.0f} %")
    print(f"  file: {size_mb:.1f} MB ({raw_mb / size_mb:.2f}x compression), "
          f"finished {stop_s:.2f} s after SIGINT; dropped {meta['dropped']}, "
          f"runtime dropped {meta['dropped_by_runtime']}")
    assert meta["total_gaps"] == "0"
    for key in RATES_HZ:
        assert check.message_counts.get(key, 0) == counts[key], key


@pytest.mark.bench
def test_recorder_sigkill_under_load(tmp_path):
    """Kill the recorder mid-load; print how much recent data the file lacks."""
    from services.recorder import mcapio

    port = free_loopback_port()
    path = tmp_path / "killed.mcap"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "services.recorder", "-o", str(path),
         "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    publisher = subprocess.Popen(
        [sys.executable, "-m", "bench.test_recorder", "publish", str(port), "8"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        wait_until(lambda: path.exists() and path.stat().st_size > 10_000, 60, what="the first chunk")
        time.sleep(4.0)  # the load runs: this is the experiment, not a wait for the other side
        kill_ns = time.time_ns()
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(timeout=30)
        publisher.communicate(timeout=60)
    finally:
        for proc in (publisher, recorder):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    msgs = list(mcapio.iter_messages(path))
    newest_ns = max(msg.log_time_ns for msg in msgs)
    per_key: dict[str, list[int]] = {}
    for msg in msgs:
        per_key.setdefault(msg.key, []).append(msg.seq)
    print()
    print(f"SIGKILL under load: {len(msgs)} messages readable, newest "
          f"{(kill_ns - newest_ns) / 1e6:.0f} ms before the kill (chunk age bound 500 ms)")
    for key, seqs in sorted(per_key.items()):
        print(f"  {key}: {len(seqs)} messages, seq 0..{max(seqs)}")
        assert sorted(seqs) == list(range(len(seqs))), key


def _make_replay_recording(path: Path, seconds: float) -> None:
    import numpy as np

    from common import messages as m
    from services.recorder import mcapio

    img = np.zeros((240, 320), dtype=np.uint8)
    t0 = time.time_ns()
    with mcapio.RecordingWriter(path) as writer:
        for i in range(int(seconds * 1000)):
            t = t0 + i * 1_000_000
            w = m.Wrench(seq=i, stamp_ns=t, force_n=(0.1, 0.2, -2.0), torque_nm=(0.0, 0.0, 0.0),
                         status=0, valid=True)
            writer.write(WRENCH, m.encode(w), t + 50_000, t, i)
            if i % 5 == 0:
                f = m.Frame.from_image(img, t, seq=i // 5)
                writer.write(FRAME, m.encode(f), t + 60_000, t, i // 5)


@pytest.mark.bench
def test_replay_timing(tmp_path):
    import numpy as np
    import zenoh

    from services.recorder import mcapio

    seconds = min(20.0, float(os.environ.get("SLIPGRIP_BENCH_S", "60")) / 3)
    path = tmp_path / "replay.mcap"
    _make_replay_recording(path, seconds)
    original = [msg.log_time_ns for msg in mcapio.iter_messages(path)]
    port = free_loopback_port()
    arrivals: list[int] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:
        t = time.monotonic_ns()
        if not str(sample.key_expr).endswith("/status"):
            with lock:
                arrivals.append(t)

    with zenoh.open(_conf(listen=port)) as session:
        sub = session.declare_subscriber("slipgrip/rig0/**", on_sample)
        token = session.liveliness().declare_token("slipgrip/rig0/alive/bench")
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.recorder.replay", str(path), "--quiet",
             "--connect", f"tcp/127.0.0.1:{port}", "--wait-for", "bench", "--log-level", "INFO"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        try:
            replay_out, _ = proc.communicate(timeout=seconds + 60)
            assert proc.returncode == 0, replay_out
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        token.undeclare()
        sub.undeclare()
    assert len(arrivals) == len(original)
    want = np.diff(np.array(original, dtype=np.int64))
    got = np.diff(np.array(arrivals, dtype=np.int64))
    err_ms = np.abs(got - want) / 1e6
    print()
    print(f"replay at rate 1, {len(original)} messages over {seconds:.0f} s "
          f"(wrench 1 kHz + frames 200 fps)")
    print(f"  interval error: p50 {np.percentile(err_ms, 50):.3f} ms, "
          f"p99 {np.percentile(err_ms, 99):.3f} ms, max {err_ms.max():.3f} ms; "
          f"{(err_ms > 1.0).mean() * 100:.2f} % over 1 ms")
    for line in replay_out.splitlines():
        if "published late by" in line:
            print("  sender side:", line.split("replay: ", 1)[-1])


if __name__ == "__main__":
    if len(sys.argv) in (4, 5) and sys.argv[1] == "publish":
        result = publish_load(int(sys.argv[2]), float(sys.argv[3]), *sys.argv[4:5])
        print(json.dumps(result))
        sys.exit(0)
    print("usage: python bench/test_recorder.py publish PORT SECONDS [block|drop]", file=sys.stderr)
    sys.exit(2)

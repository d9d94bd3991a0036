"""The recorder's memory under the soak's load, in minutes instead of 30 (issue 14).

Run by hand (not a test, not in ``make bench``)::

    .venv/bin/python bench/recorder_memory.py [--seconds 240] [--busy 2] [--rate-scale 1]
        [--warm-s 30] [--sample-s 10] [--repo PATH] [--recorder-arg=--flag=value ...]
        [--json OUT.jsonl]

It starts, on tcp/127.0.0.1 only (multicast scouting off, as every slipgrip program):
a zenoh router (``python -m common.transport``), a recorder (``python -m
services.recorder``, a client of the router as in the soak, where ``--credentials``
makes every service one) and a publisher (this file run as ``publish``, also a
client) that puts the soak's keys at the soak's rates (measured in its recording:
camera/frame 25 Hz of 320x240 mono8, force/wrench 500 Hz, controller/grip and
motor/current_cmd 488 Hz, sim/truth 469 Hz, motor/state 98 Hz, estimator/slip 23
Hz, six status keys at 1 Hz), ``--rate-scale`` times faster. The frames are put by a
session of their own, as the camera's: over 3 KiB, zenoh (1.x, shared memory on by
default) copies them into that session's 16 MiB shared-memory pool, and the
recorder reads them from there. ``--busy N`` adds N busy-loop processes (at the
publisher's and the recorder's niceness) to make backlogs, as the soak's eleven
processes on two cores do.

Every ``--sample-s`` it reads the recorder's /proc/PID/status and smaps and prints
one line: VmRSS, and where it is: RssAnon, RssShmem (pages of the zenoh pools it
mapped: shared with the publisher, the router and every other reader, and counted
in the VmRSS of each), the main arena ([heap]), glibc's thread arenas (anonymous
mappings at a 64 MiB boundary), other anonymous mappings (large mmap'd blocks,
thread stacks, zenoh's buffers) and file mappings; and from its ``recorder/stats``
queryable glibc's bytes in use and free (``mallinfo2``), the writer's backlog and how
long the answer took (it waits behind the samples queued for the service thread:
a recorder falling behind shows here first). At the end: each figure at
``--warm-s`` into the load (the soak's baseline) and at its end, with the growth
(the soak's target is VmRSS growth under 10 %), the rise from the first sample (a
step before ``--warm-s`` is missed by the soak's figure, not by this one), the
recorder's last ``memory:`` log line, its CPU seconds over the load and the file's
counts; ``--json`` appends the same, with the series, as one JSON line, for several
runs side by side. The logs stay in the run's directory (printed), the recording
only with ``--keep-file``. Its figures before and after the recorder pinned glibc's
thresholds are in docs/faults.md (Soak); ``--seconds 240 --busy 2`` there.

``--repo PATH`` runs the router and the recorder from another checkout (a before
and after: ``git archive COMMIT | tar -x -C /tmp/before``); ``--recorder-arg``
passes a flag to the recorder (repeat it), e.g. ``--recorder-arg=--zenoh-config=FILE``,
``--recorder-env NAME=VALUE`` an environment variable (``MALLOC_ARENA_MAX=1``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

RIG = "rig0"
FRAME_KEY = "camera/frame"
# The soak's keys and rates (Hz), as its recording at 24903d4 holds them, and a
# payload size for the keys whose content the recorder does not look past the header of.
RATES_HZ = {
    "force/wrench": 497.0,
    "controller/grip": 488.0,
    "motor/current_cmd": 488.0,
    "sim/truth": 469.0,
    "motor/state": 98.0,
    "estimator/slip": 23.0,
    **{f"{s}/status": 1.0 for s in ("camera", "controller", "estimator", "force", "motor", "sim")},
}
PAD_BYTES = {"controller/grip": 60, "motor/current_cmd": 40, "sim/truth": 120,
             "estimator/slip": 250}  # fmt: skip
FRAME_HZ = 25.0
FRAME_SHAPE = (240, 320)  # the sim camera's, 76,800 pixels


def _client_config(port: int) -> Any:
    """A zenoh client of the router on tcp/127.0.0.1:port, multicast scouting off."""
    from common.transport import zenoh_config

    return zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])


def _wait_matched(pubs: Sequence[Any], timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in pubs):
        if time.monotonic() > deadline:
            raise SystemExit("publish: no recorder subscribed within 60 s")
        time.sleep(0.02)


def publish(port: int, seconds: float, rate_scale: float) -> dict[str, int]:
    """Put the soak's keys on the router at tcp/127.0.0.1:port for ``seconds``; the
    frames from a session of their own (the camera's). Returns the count per key."""
    import msgpack
    import numpy as np
    import zenoh

    from common import keys
    from common import messages as m
    from common.render import render_contact

    rng = np.random.default_rng(1)
    height, width = FRAME_SHAPE
    images = [
        render_contact(width=width, height=height, radius_px=40 + i, offset_px=(i * 0.5, 0.0),
                       dot_px=(width // 2, height // 2), blur_sigma_px=0.8, noise_sigma=2.0,
                       rng=rng)
        for i in range(16)
    ]  # fmt: skip
    encoding = zenoh.Encoding("application/msgpack")
    counts = dict.fromkeys([FRAME_KEY, *RATES_HZ], 0)
    with zenoh.open(_client_config(port)) as camera, zenoh.open(_client_config(port)) as devices:
        frame_pub = camera.declare_publisher(keys.full_key(RIG, FRAME_KEY), encoding=encoding)
        pubs = {key: devices.declare_publisher(keys.full_key(RIG, key), encoding=encoding)
                for key in RATES_HZ}  # fmt: skip
        _wait_matched([frame_pub, *pubs.values()])
        rates = {FRAME_KEY: FRAME_HZ * rate_scale, **{k: hz * rate_scale for k, hz in RATES_HZ.items()}}
        period_ns = {key: round(1e9 / hz) for key, hz in rates.items()}
        start = time.monotonic_ns()
        due = dict.fromkeys(rates, start)
        end = start + round(seconds * 1e9)
        while (now := time.monotonic_ns()) < end:
            for key in rates:
                while due[key] <= now:
                    seq = counts[key]
                    stamp = time.time_ns()
                    if key == FRAME_KEY:
                        frame = m.Frame.from_image(images[seq % len(images)], stamp, seq=seq)
                        frame_pub.put(m.encode(frame))
                    elif key == "force/wrench":
                        pubs[key].put(m.encode(m.Wrench(
                            seq=seq, stamp_ns=stamp, force_n=(0.1, 0.2, -2.0 - 1e-4 * (seq % 100)),
                            torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)))  # fmt: skip
                    else:
                        pad = bytes(rng.integers(0, 256, PAD_BYTES.get(key, 40), dtype=np.uint8))
                        pubs[key].put(msgpack.packb({"v": 1, "seq": seq, "stamp_ns": stamp, "pad": pad}))
                    counts[key] += 1
                    due[key] += period_ns[key]
            wait_ns = min(due.values()) - time.monotonic_ns()
            if wait_ns > 0:
                time.sleep(wait_ns * 1e-9)
        for pub in [frame_pub, *pubs.values()]:
            pub.undeclare()
    return counts


# --- sampling the recorder ----------------------------------------------------------------


ARENA_ALIGN = 64 * 1024 * 1024  # glibc's HEAP_MAX_SIZE on 64-bit: a thread arena starts here
_MAPPING = re.compile(r"^([0-9a-f]+)-([0-9a-f]+) \S+ \S+ \S+ \S+\s*(.*)$")


def memory_sample(pid: int) -> dict[str, float]:
    """The recorder's memory now, MiB: ``rss`` (VmRSS), ``anon`` (RssAnon), ``shmem``
    (RssShmem), and from smaps the Rss of ``heap``, ``arenas``, ``other_anon``,
    ``files`` and ``zenoh_shm`` (the /dev/shm/*.zenoh mappings). Raises OSError once
    the process is gone."""
    out = dict.fromkeys(("heap", "arenas", "other_anon", "files", "zenoh_shm", "other"), 0.0)
    group = "other"
    with open(f"/proc/{pid}/smaps") as smaps:
        for line in smaps:
            mapping = _MAPPING.match(line)
            if mapping:
                start, path = int(mapping.group(1), 16), mapping.group(3)
                if path == "[heap]":
                    group = "heap"
                elif path.endswith(".zenoh"):
                    group = "zenoh_shm"
                elif path.startswith("/"):
                    group = "files"
                elif path == "":
                    group = "arenas" if start % ARENA_ALIGN == 0 else "other_anon"
                else:
                    group = "other"  # [stack], [vdso]...
            elif line.startswith("Rss:"):
                out[group] += int(line.split()[1]) / 1024
    fields = {"VmRSS:": "rss", "RssAnon:": "anon", "RssShmem:": "shmem"}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name = line.split(":", 1)[0] + ":"
        if name in fields:
            out[fields[name]] = int(line.split()[1]) / 1024
    return {k: round(v, 2) for k, v in out.items()}


def cpu_s(pid: int) -> float:
    """utime + stime of a process, s (bench/proc_cpu.py's reader); 0 once it is gone."""
    from bench.proc_cpu import read_stat  # after REPO is on sys.path, like the file's others

    stat = read_stat(pid)
    return stat.cpu_s if stat is not None else 0.0


COLUMNS = ("rss", "anon", "shmem", "heap", "arenas", "other_anon", "files", "zenoh_shm")
STATS_COLUMNS = ("in_use", "free", "backlog", "reply_s")


def recorder_stats(session: Any) -> dict[str, float]:
    """From the recorder's ``recorder/stats`` (answered on its service thread, behind
    the samples queued there): glibc's ``in_use`` and ``free`` MiB, the writer's
    ``backlog`` (MiB queued for the file) and ``reply_s``, how long the answer took (the
    service thread's queue); NaN where there was no answer within 10 s."""
    from common import keys
    from services.recorder.recorder import STATS_KEY

    out = dict.fromkeys(STATS_COLUMNS, float("nan"))
    t0 = time.monotonic()
    for reply in session.get(keys.full_key(RIG, STATS_KEY), timeout=10.0):
        if reply.ok is None:
            continue
        stats = json.loads(reply.ok.payload.to_bytes())
        memory = stats.get("memory", {})
        out["reply_s"] = round(time.monotonic() - t0, 3)
        out["in_use"] = memory.get("malloc_in_use_mb") or float("nan")
        out["free"] = memory.get("malloc_free_mb") or float("nan")
        out["backlog"] = round(stats.get("queued_bytes", 0) / 2**20, 2)
    return out


def _busy_loop() -> None:
    while True:
        pass


def _start(
    args: Sequence[str], log: Path, cwd: Path, extra_env: Sequence[str] = ()
) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(cwd), PYTHONUNBUFFERED="1")
    for item in extra_env:
        name, _, value = item.partition("=")
        env[name] = value
    with open(log, "wb") as out:
        return subprocess.Popen(list(args), cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip


def _wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"the router exited ({proc.returncode})")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        if time.monotonic() > deadline:
            raise SystemExit("the router is not listening after 30 s")
        time.sleep(0.05)


def _last_memory_line(log: Path) -> str | None:
    lines = [line for line in log.read_text(errors="replace").splitlines() if "memory: " in line]
    return lines[-1].split("memory: ", 1)[1] if lines else None


def run(opts: argparse.Namespace) -> dict[str, Any]:
    """One run; returns its figures (and prints them)."""
    from common.transport import free_loopback_port
    from services.recorder.mcapio import check_file, read_metadata

    repo = Path(opts.repo).resolve()
    work = Path(tempfile.mkdtemp(prefix="recorder-memory-"))
    port = free_loopback_port()
    python = sys.executable
    procs: list[subprocess.Popen[bytes]] = []
    busy: list[subprocess.Popen[bytes]] = []
    samples: list[tuple[float, dict[str, float]]] = []
    rec_log = work / "recorder.log"
    path = work / "rec.mcap"
    try:
        router = _start([python, "-m", "common.transport", "--listen", f"tcp/127.0.0.1:{port}",
                         "--log-level", "WARNING"], work / "router.log", repo)  # fmt: skip
        procs.append(router)
        _wait_listening(port, router)
        recorder = _start([python, "-m", "services.recorder", "-o", str(path), "--mode", "client",
                           "--connect", f"tcp/127.0.0.1:{port}", *opts.recorder_arg],
                          rec_log, repo, opts.recorder_env)  # fmt: skip
        procs.append(recorder)
        publisher = _start([python, str(Path(__file__).resolve()), "publish", str(port),
                            str(opts.seconds), str(opts.rate_scale)], work / "publisher.log", REPO)  # fmt: skip
        procs.append(publisher)
        for _ in range(opts.busy):
            busy.append(_start([python, "-c", "import bench.recorder_memory as b; b._busy_loop()"],
                               work / "busy.log", REPO))  # fmt: skip
        # the load starts when the recorder has written its first chunk of it
        deadline = time.monotonic() + 60
        while not (path.exists() and path.stat().st_size > 100_000):
            if publisher.poll() is not None or recorder.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"no load reached the file: see {work}")
            time.sleep(0.1)
        t0, cpu0 = time.monotonic(), cpu_s(recorder.pid)
        next_s = 0.0
        print(f"recorder pid {recorder.pid}, logs in {work}; MiB (reply_s in s):")
        print(" t_s  " + " ".join(f"{c:>10s}" for c in COLUMNS + STATS_COLUMNS))
        import zenoh

        with zenoh.open(_client_config(port)) as session:
            while publisher.poll() is None:
                now = time.monotonic() - t0
                if now >= next_s:
                    sample = memory_sample(recorder.pid)
                    sample.update(recorder_stats(session))
                    samples.append((now, sample))
                    print(f"{now:5.0f} " + " ".join(f"{sample[c]:10.1f}" for c in COLUMNS + STATS_COLUMNS[:3])
                          + f" {sample['reply_s']:10.3f}", flush=True)  # fmt: skip
                    next_s += opts.sample_s
                time.sleep(min(0.5, max(0.0, next_s - (time.monotonic() - t0))))
            end = memory_sample(recorder.pid)
            end.update(recorder_stats(session))
        samples.append((time.monotonic() - t0, end))
        cpu = cpu_s(recorder.pid) - cpu0
        published = json.loads(Path(work / "publisher.log").read_text().strip().splitlines()[-1])
        memory_line = _last_memory_line(rec_log)
        for proc in busy:
            proc.kill()
        recorder.send_signal(signal.SIGINT)
        code = recorder.wait(timeout=300)
    finally:
        for proc in [*busy, *reversed(procs)]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    first = samples[0][1]
    warm = next(s for t, s in samples if t >= opts.warm_s)
    growth = {c: round(end[c] - warm[c], 2) for c in COLUMNS + STATS_COLUMNS[:3]}
    meta = read_metadata(path).get("recorder", {})
    check = check_file(path)
    if not opts.keep_file:
        path.unlink()  # hundreds of MB a run; the logs stay in the work directory
    result = {
        "seconds": opts.seconds, "busy": opts.busy, "rate_scale": opts.rate_scale,
        "recorder_args": opts.recorder_arg, "recorder_env": opts.recorder_env, "repo": str(repo), "exit": code,
        "warm": warm, "end": end, "growth_mb": growth,
        "rss_growth_pct": round(100 * (end["rss"] - warm["rss"]) / warm["rss"], 2),
        "first": first, "rss_rise_from_first_mb": round(end["rss"] - first["rss"], 2),
        "anon_rise_from_first_mb": round(end["anon"] - first["anon"], 2),
        "peak_rss": max(s["rss"] for _, s in samples),
        "published": sum(published.values()), "in_file": sum(check.message_counts.values()),
        "gaps": meta.get("total_gaps"), "runtime_dropped": meta.get("dropped_by_runtime"),
        "backlog_dropped": meta.get("overflow_dropped"), "last_memory_line": memory_line,
        "recorder_cpu_s": round(cpu, 2), "loadavg": os.getloadavg()[0], "series": [[round(t, 1), s] for t, s in samples],
    }  # fmt: skip
    print(f"warm ({opts.warm_s:.0f} s) -> end ({samples[-1][0]:.0f} s), MiB: " + ", ".join(
        f"{c} {warm[c]:.1f} -> {end[c]:.1f} ({growth[c]:+.1f})" for c in COLUMNS + STATS_COLUMNS[:3]))  # fmt: skip
    print(f"VmRSS growth {result['rss_growth_pct']:+.1f} % (peak {result['peak_rss']:.1f}); from the "
          f"first sample (the first chunk written) to the end: VmRSS {first['rss']:.1f} -> {end['rss']:.1f} "
          f"({result['rss_rise_from_first_mb']:+.1f}), RssAnon {result['anon_rise_from_first_mb']:+.1f}")
    print(f"published {result['published']}, in the file {result['in_file']}, gaps {result['gaps']}, "
          f"dropped by the runtime {result['runtime_dropped']}, backlog drops {result['backlog_dropped']}; "
          f"recorder CPU {cpu:.1f} s over {samples[-1][0]:.0f} s; load average {result['loadavg']:.1f}")  # fmt: skip
    print(f"recorder's last memory line: {memory_line}")
    if opts.json:
        with open(opts.json, "a") as out:
            out.write(json.dumps(result, sort_keys=True) + "\n")
    return result


def main(argv: list[str]) -> int:
    if argv[:1] == ["publish"]:
        port, seconds, scale = int(argv[1]), float(argv[2]), float(argv[3])
        print(json.dumps(publish(port, seconds, scale)), flush=True)
        return 0
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--seconds", type=float, default=240.0, help="seconds of load (default 240)")
    parser.add_argument("--busy", type=int, default=0, help="busy-loop processes beside it")
    parser.add_argument("--rate-scale", type=float, default=1.0, help="times the soak's rates")
    parser.add_argument("--warm-s", type=float, default=30.0, help="the baseline, s into the load")
    parser.add_argument("--sample-s", type=float, default=10.0, help="sample period, s")
    parser.add_argument("--repo", default=str(REPO), help="run the router and recorder from here")
    parser.add_argument("--recorder-arg", action="append", default=[], help="a flag for the recorder")
    parser.add_argument("--recorder-env", action="append", default=[], metavar="NAME=VALUE",
                        help="an environment variable for the recorder (e.g. MALLOC_ARENA_MAX=1)")
    parser.add_argument("--keep-file", action="store_true", help="keep the recording (deleted by default)")
    parser.add_argument("--json", help="append the figures as one JSON line to this file")
    run(parser.parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""A real-time soak of the whole simulated rig under a varying load (issue 14).

Every process real, as ``slipgrip scenario sine`` runs it (services.sim.realtime), for
``SLIPGRIP_SOAK_S`` seconds of load (default 1800, the 30-minute soak; e.g.
``SLIPGRIP_SOAK_S=120`` to check it works): the sine scenario's shaken object
(2 +- 1 N) with a 7 s period. Printed, with the targets of the issue:

- memory growth of each process: its RSS (/proc/PID/status VmRSS, sampled every
  2 s) at the end of the load against 30 s into it (warm), target under 10 %;
- estimates dropped: frames of the load window (camera/frame in the recording) with
  no estimator/slip naming them, target under 0.1 %;
- recorder gaps: per key, seq steps over 1 in the recording and the recorder's own
  "messages missing" lines, target none;
- watchdog trips, by kind: the motor's command timeout ("no current command"), a
  drive's lost heartbeat of its master, an EMCY, "no feedback from the drive", the
  force service's "F/T sensor fault" (no reply to 10 polls in a row), and gross slips, logged during the load (the end-of-run estop releases the object:
  its gross slip is not counted), target none;
- the recorder's own losses from the file's ``recorder`` metadata (runtime drops,
  backlog drops, seq gaps) and the MCAP summary it held (chunk indexes: the one part
  of its memory that grows with the recording, by design), per hour;
- the load average of the machine over the run (it is shared).

The figures are also written to ``bench/soak-results.json`` (``SLIPGRIP_SOAK_JSON``
names another file). Nothing is asserted (``make bench``, not a test): the figures
are the result.
Run: ``SLIPGRIP_SOAK_S=120 .venv/bin/python -m pytest -q -s -m bench bench/test_soak.py``.
"""

from __future__ import annotations

import json
import math
import os
import re
import statistics
import subprocess
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

from common import keys
from common.messages import SimTruth, SlipEstimate, decode
from services.recorder.mcapio import iter_messages, read_metadata
from services.sim.realtime import run_realtime
from services.sim.scenario_config import LoadProfile, load_scenario
from tests.conftest import children, rss_mb

SOAK_S = float(os.environ.get("SLIPGRIP_SOAK_S", "1800"))
RESULTS = Path(
    os.environ.get("SLIPGRIP_SOAK_JSON", str(Path(__file__).with_name("soak-results.json")))
)
WARM_S = 30.0  # into the load: the baseline of the memory growth
SAMPLE_S = 2.0
TRIP_KINDS = {  # kind -> the log line that says it
    "motor_command_timeout": re.compile(r"no current command for"),
    "drive_heartbeat_lost": re.compile(r"heartbeat of node \d+ lost"),
    "emcy": re.compile(r"EMCY"),
    "drive_feedback_lost": re.compile(r"no feedback from the drive"),
    "gross_slip": re.compile(r"gross slip"),
    # the force service's poll watchdog: no reply from the board to 10 polls in a row
    "force_poll_timeout": re.compile(r"F/T sensor fault"),
}
# the run, plus start-up (about a minute on a loaded machine), the read-back and the
# stop; pyproject's 300 s would end any run over about 4 minutes of load
pytestmark = [pytest.mark.bench, pytest.mark.timeout(SOAK_S + 900)]
TARGETS = {"rss_growth_pct": 10.0, "estimates_dropped_pct": 0.1, "gaps": 0, "trips": 0}


POINTS_PER_PERIOD = 20


def _sine(
    mean_n: float, amplitude_n: float, period_s: float, start_s: float, end_s: float
) -> LoadProfile:
    """scenario_config.sine_profile's load (a 0.5 s rise to the mean, then the sine) at
    20 points a period instead of 40 (a chord of 1/20 period is within 1.2 % of the
    amplitude): kept so that runs compare; the profile no longer has to fit one
    command-line argument (the runner passes a long one as ``@FILE``)."""
    rise_s = 0.5
    points = [(0.0, 0.0), (start_s, 0.0), (start_s + rise_s, mean_n)]
    t0 = start_s + rise_s
    n = int((end_s - t0) / period_s * POINTS_PER_PERIOD)
    for i in range(1, n + 1):
        t = t0 + i * period_s / POINTS_PER_PERIOD
        points.append(
            (t, round(mean_n + amplitude_n * math.sin(2 * math.pi * (t - t0) / period_s), 4))
        )
    return LoadProfile(tuple(points))


def _log_time_ns(line: str) -> int:
    """The time of a log line (run_service's format, local time), or -1."""
    try:
        return int(datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp() * 1e9)
    except ValueError:
        return -1


def _sample(stop: threading.Event, into: list[tuple[int, dict[str, float], float]]) -> None:
    while not stop.wait(SAMPLE_S):
        rss = {
            name: r for name, pid in children(os.getpid()).items() if (r := rss_mb(pid)) is not None
        }
        into.append((time.time_ns(), rss, os.getloadavg()[0]))


def _slope_mb_per_h(points: list[tuple[int, float]]) -> float:
    """Least-squares slope of (ns, MB) points, in MB an hour (0 for fewer than 2)."""
    if len(points) < 2:
        return 0.0
    n = len(points)
    mt = sum(t for t, _ in points) / n
    mv = sum(v for _, v in points) / n
    var = sum((t - mt) ** 2 for t, _ in points)
    cov = sum((t - mt) * (v - mv) for t, v in points)
    return cov / var * 3600e9 if var else 0.0


def _summary_size(path: Path) -> tuple[int, int, float]:
    """(chunks, bytes of the summary section, seconds of messages) of a finished MCAP
    file: the footer (opcode, length, summary_start, summary_offset_start, crc) before
    the end magic."""
    import struct

    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        size = f.seek(0, os.SEEK_END)
        f.seek(size - 8 - 29)
        footer = f.read(29)
    chunks = len(summary.chunk_indexes) if summary is not None else 0
    st = summary.statistics if summary is not None else None
    span_s = (st.message_end_time - st.message_start_time) / 1e9 if st is not None else 0.0
    start = struct.unpack_from("<Q", footer, 9)[0]
    return chunks, (size - 8 - 29 - start if start else 0), span_s


def _memory_lines(log: Path) -> list[dict[str, float]]:
    """The recorder's "memory:" log lines (every 60 s), as dicts with ``t_ns``."""
    out: list[dict[str, float]] = []
    if not log.exists():
        return out
    for line in log.read_text(errors="replace").splitlines():
        if "recorder: memory: " not in line:
            continue
        fields: dict[str, float] = {"t_ns": _log_time_ns(line)}
        for part in line.split("memory: ", 1)[1].split(", "):
            name, _, value = part.rpartition(" ")
            try:
                fields[name.replace(" ", "_")] = float(value.removesuffix(" KiB").split()[0])
            except ValueError:
                continue
        out.append(fields)
    return out


def _git_head() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=False).stdout.strip()  # fmt: skip
    except OSError:
        return ""


def test_soak() -> None:
    scn = load_scenario("sine")
    start_s = 2.0
    scn = replace(scn, duration_s=start_s + SOAK_S,
                  load=_sine(2.0, 1.0, 7.0, start_s, start_s + SOAK_S))  # fmt: skip
    commit = _git_head()  # at the start: the code that runs (the checkout may move on)
    samples: list[tuple[int, dict[str, float], float]] = []
    stop = threading.Event()
    with tempfile.TemporaryDirectory(prefix="slipgrip-soak-") as tmp:
        out = Path(tmp) / "soak.mcap"
        sampler = threading.Thread(target=_sample, args=(stop, samples), daemon=True)
        sampler.start()
        try:
            start_ns, wall_s = run_realtime(scn, out, progress=False)
        finally:
            stop.set()
            sampler.join()
        load_from_ns = start_ns + int(start_s * 1e9)
        load_to_ns = start_ns + int((start_s + SOAK_S) * 1e9)

        frames: set[int] = set()
        estimated: set[int] = set()
        last_seq: dict[str, int] = {}
        gaps: dict[str, int] = defaultdict(int)
        max_phi = 0.0
        for m in iter_messages(out):
            key = m.key.split("/", 2)[2]
            if key.endswith("/" + keys.STATUS_SUFFIX) or key == keys.ESTOP:
                continue
            prev = last_seq.get(key)
            if prev is not None and m.seq > prev + 1:
                gaps[key] += m.seq - prev - 1
            last_seq[key] = m.seq
            in_load = load_from_ns <= m.publish_time_ns <= load_to_ns
            if key == keys.FRAME and in_load:
                frames.add(m.seq)
            elif key == keys.SLIP:
                est = decode(m.payload, SlipEstimate)
                estimated.add(est.frame_seq)
            elif key == keys.SIM_TRUTH and in_load:
                max_phi = max(max_phi, decode(m.payload, SimTruth).phi)
        logs = Path(tmp) / "soak-logs"
        trips: dict[str, list[str]] = {kind: [] for kind in TRIP_KINDS}
        for log in sorted(logs.glob("*.log")):
            for line in log.read_text(errors="replace").splitlines():
                kind = next((k for k, rx in TRIP_KINDS.items() if rx.search(line)), None)
                if kind is not None and load_from_ns <= _log_time_ns(line) <= load_to_ns:
                    trips[kind].append(f"{log.name}: {line.strip()}")
        missing = [line for line in (logs / "recorder.log").read_text(errors="replace").splitlines()
                   if "messages missing" in line] if (logs / "recorder.log").exists() else []  # fmt: skip
        rec_meta = read_metadata(out).get("recorder", {})
        rec_memory = _memory_lines(logs / "recorder.log")
        chunks, summary_bytes, span_s = _summary_size(out)
        file_mb = out.stat().st_size / 2**20

    warm_ns = load_from_ns + int(min(WARM_S, SOAK_S / 4) * 1e9)
    warm = next((rss for t, rss, _ in samples if t >= warm_ns), {})
    end = next((rss for t, rss, _ in reversed(samples) if t <= load_to_ns), {})
    loads = [la for t, _, la in samples if load_from_ns <= t <= load_to_ns]
    dropped = len(frames - estimated)
    n_trips = sum(len(v) for v in trips.values())
    print(f"\nsoak: {SOAK_S:g} s of load (sine 2 +- 1 N, 7 s period), {wall_s:.0f} s wall, "
          f"{len(samples)} RSS samples")  # fmt: skip
    if loads:
        print(f"load average (1 min) over the load: min {min(loads):.1f}, mean {sum(loads) / len(loads):.1f}, "
              f"max {max(loads):.1f} (2 cores, shared)")  # fmt: skip
    half_ns = (warm_ns + load_to_ns) // 2
    window_ns = int(min(300.0, SOAK_S / 6) * 1e9)
    print("RSS MB (warm -> end of load, growth, target under 10 %; least-squares slope after warm "
          "and over the second half: a plateau has a second-half slope near 0; peak; medians of "
          "the first and the last 5 minutes after warm, their growth):")  # fmt: skip
    memory: dict[str, dict[str, Any]] = {}  # a JSON record: figures and a series
    for name in sorted(warm):
        if name in end:
            growth = 100 * (end[name] / warm[name] - 1)
            points = [
                (t, rss[name])
                for t, rss, _ in samples
                if warm_ns <= t <= load_to_ns and name in rss
            ]
            slope = _slope_mb_per_h(points)
            slope2 = _slope_mb_per_h([p for p in points if p[0] >= half_ns])
            peak = max(v for _, v in points) if points else end[name]
            # medians of the first and the last window after warm: a process whose RSS
            # carries a transient backlog (the recorder's writer) swings by several MB
            # from one sample to the next
            first = statistics.median(
                [v for t, v in points if t < warm_ns + window_ns] or [warm[name]]
            )
            last = statistics.median(
                [v for t, v in points if t > load_to_ns - window_ns] or [end[name]]
            )
            median_growth = 100 * (last / first - 1)
            memory[name] = {"warm_mb": round(warm[name], 2), "end_mb": round(end[name], 2), "peak_mb": round(peak, 2),
                            "growth_pct": round(growth, 2), "slope_mb_per_h": round(slope, 2),
                            "second_half_slope_mb_per_h": round(slope2, 2),
                            "median_first_mb": round(first, 2), "median_last_mb": round(last, 2),
                            "median_growth_pct": round(median_growth, 2),
                            "series_30s_mb": [round(v, 1) for t, v in points[:: max(1, round(30 / SAMPLE_S))]]}  # fmt: skip
            print(f"  {name:12s} {warm[name]:7.1f} -> {end[name]:7.1f}  {growth:+6.1f} %  "
                  f"slope {slope:+6.1f} MB/h, second half {slope2:+6.1f} MB/h, peak {peak:7.1f}; "
                  f"medians {first:7.1f} -> {last:7.1f}  {median_growth:+6.1f} %")  # fmt: skip
    print(f"estimates dropped: {dropped} of {len(frames)} frames ({100 * dropped / max(len(frames), 1):.3f} %; "
          "target under 0.1 %)")  # fmt: skip
    print(
        f"recording seq gaps: {dict(gaps) or 'none'}; recorder 'messages missing' lines: {len(missing)}"
    )
    print(
        "recorder's own counts: "
        + ", ".join(
            f"{k} {rec_meta.get(k, '?')}"
            for k in ("total_gaps", "dropped_by_runtime", "overflow_dropped", "dropped")
        )
    )
    print(f"recording: {file_mb:.0f} MB, {chunks} chunks, summary {summary_bytes / 1024:.0f} KiB "
          f"({summary_bytes / max(chunks, 1):.0f} B a chunk; "
          f"{summary_bytes / 2**20 * 3600 / max(span_s, 1):.2f} MiB an hour of recording)")  # fmt: skip
    print(f"watchdog trips and gross slips during the load: {n_trips} ("
          + ", ".join(f"{k} {len(v)}" for k, v in trips.items()) + ")"
          + "".join(f"\n  {t}" for v in trips.values() for t in v[:10]))  # fmt: skip
    rec_warm = next((m for m in rec_memory if m["t_ns"] >= warm_ns), None)
    rec_end = next((m for m in reversed(rec_memory) if m["t_ns"] <= load_to_ns), None)
    if rec_warm and rec_end:
        print("recorder memory (its log, warm -> end): " + ", ".join(
            f"{k} {rec_warm[k]:g} -> {rec_end[k]:g}" for k in rec_end if k != "t_ns" and k in rec_warm))  # fmt: skip
    print(f"true phi max over the load: {max_phi:.3f}")
    results = {
        "bench": "soak", "commit": commit, "utc": datetime.utcnow().strftime("%Y-%m-%dT%H:%M:%SZ"),
        "load_s": SOAK_S, "wall_s": round(wall_s, 1), "warm_s": min(WARM_S, SOAK_S / 4),
        "load": "sine 2 +- 1 N, 7 s period", "targets": TARGETS,
        "loadavg_1min": {"min": min(loads), "mean": round(sum(loads) / len(loads), 2), "max": max(loads)}
        if loads else None,
        "memory": memory,
        "max_rss_growth_pct": max((m["growth_pct"] for m in memory.values()), default=None),
        "estimates": {"frames": len(frames), "dropped": dropped,
                      "dropped_pct": round(100 * dropped / max(len(frames), 1), 4)},
        "recorder_gaps": {"recording_seq_gaps": dict(gaps), "messages_missing_lines": len(missing),
                          **{k: int(rec_meta[k]) for k in ("total_gaps", "dropped_by_runtime", "overflow_dropped",
                                                           "dropped") if rec_meta.get(k, "").isdigit()}},
        "recording": {"mb": round(file_mb, 1), "chunks": chunks, "span_s": round(span_s, 1),
                      "summary_bytes": summary_bytes,
                      "summary_mib_per_h": round(summary_bytes / 2**20 * 3600 / max(span_s, 1), 3)},
        "watchdog_trips": {k: len(v) for k, v in trips.items()}, "trips_total": n_trips,
        "trip_lines": [t for v in trips.values() for t in v[:20]],
        "true_phi_max": round(max_phi, 4),
        "recorder_memory_log": {"warm": rec_warm, "end": rec_end, "lines": len(rec_memory)},
    }  # fmt: skip
    RESULTS.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    print(f"figures written to {RESULTS}")

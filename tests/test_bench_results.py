"""The benchmark code checked for correctness, never for speed (issue 16).

``bench/results.py`` writes well-formed results; ``bench/proc_cpu.py`` measures the CPU
of a real child; a short run of the shared-memory bench (real processes, loopback)
and of the growth bench's analysis writes figures of the right shape; the latency
bench's bookkeeping turns noted messages into the latencies of frame-caused commands.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench import results
from bench.proc_cpu import CpuSampler
from common.messages import CurrentCommand, SlipEstimate, encode
from tests.conftest import ProcessManager, wait_until


def test_record_writes_the_machine_the_commit_and_standard_json(tmp_path: Path) -> None:
    path = tmp_path / "results.json"
    results.record("first", {"p50_ms": 1.5, "missing": float("nan"), "rows": [(1, 2.0)]}, path)
    results.record("second", {"n": 3}, path)
    data = json.loads(path.read_text())  # json.loads rejects NaN only with parse_constant: check the text too
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()
    assert set(data) == {"first", "second"}  # the second record kept the first section
    first = data["first"]
    assert first["figures"] == {"p50_ms": 1.5, "missing": None, "rows": [[1, 2.0]]}
    machine = first["machine"]
    assert machine["nproc"] >= 1 and machine["cpus_usable"] >= 1
    assert isinstance(machine["cpu_model"], str) and machine["cpu_model"]
    assert len(machine["load_average"]) == 3
    sha = first["commit"]["sha"]
    assert sha is None or (len(sha) == 40 and int(sha, 16) >= 0)
    assert first["measured_at"].endswith("+00:00")
    with pytest.raises(ValueError, match="section"):
        results.record("", {}, path)


def test_results_path_follows_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(results.ENV_PATH, str(tmp_path / "elsewhere.json"))
    assert results.record("s", {"x": 1}) == tmp_path / "elsewhere.json"
    assert results.load()["s"]["figures"] == {"x": 1}


def test_cpu_sampler_sees_a_busy_child_and_not_an_idle_one() -> None:
    busy = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.6: pass\ninput()"
    idle = "input()"
    procs = [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE) for code in (busy, idle)]
    try:
        with CpuSampler([p.pid for p in procs], period_s=0.05) as sampler:
            t0 = time.time_ns()

            def busy_done() -> bool:  # the busy child's own CPU clock passed 0.6 s
                try:
                    _, cpu = sampler.between(t0, time.time_ns())
                except ValueError:  # not two samples yet
                    return False
                return sum(cpu.values()) >= 0.5

            wait_until(busy_done, 30.0, 0.05, what="the busy child's CPU")
            wall_s, cpu = sampler.between(t0, time.time_ns())
    finally:
        for p in procs:
            p.communicate(b"\n", timeout=10)
    assert wall_s > 0
    assert 0.5 <= sum(cpu.values()) <= 0.6 + 0.1 + wall_s * 0.2  # the busy one, to the clock tick
    with pytest.raises(ValueError):
        sampler.between(0, 1)  # no samples in that window


def test_latency_bookkeeping_keeps_frame_caused_commands_past_the_warm_up() -> None:
    from bench.test_pipeline_latency import WARMUP_FRAMES, _latencies, _steady_window

    base = 1_800_000_000_000_000_000
    slips, commands, published = [], [], []
    for seq in range(WARMUP_FRAMES + 5):
        stamp = base + seq * 33_000_000
        est = SlipEstimate(seq=seq, stamp_ns=stamp, phi=0.3, gamma=0.7, alpha=0.9, contact_radius_m=0.01,
                           eccentricity=(0.0, 0.1), displacement_m=1e-4, tangential_force_n=1.0,
                           normal_force_n=8.0, valid=True, reason=None, frame_seq=seq, wrench_skew_ns=0)
        slips.append((stamp + 1_000_000, encode(est)))
        cmd = encode(CurrentCommand(seq=seq, stamp_ns=stamp, current_a=0.1, grip_force_n=8.0, cause_stamp_ns=stamp))
        commands.append((stamp + 2_000_000, cmd))
        published.append(f"{stamp + 1_500_000} {cmd.hex()}")
    wrench_caused = encode(CurrentCommand(seq=99, stamp_ns=base, current_a=0.1, grip_force_n=8.0, cause_stamp_ns=7))
    commands.append((base + 5, wrench_caused))  # not caused by a frame: left out
    run = _latencies(slips, commands, published, sent=WARMUP_FRAMES + 5)
    assert run.received == [2_000_000] * 5
    assert run.published == [1_500_000] * 5
    assert run.estimates == [1_000_000] * 5
    assert _steady_window(slips) == (base + WARMUP_FRAMES * 33_000_000, base + (WARMUP_FRAMES + 4) * 33_000_000)


def test_a_short_shm_run_writes_well_formed_figures(tmp_path: Path) -> None:
    from bench.test_frame_shm import measure

    manager = ProcessManager(tmp_path)
    try:
        rows = [measure(manager, tmp_path, mode, 320, 240, count=40, fps=60.0) for mode in ("tcp", "shm")]
    finally:
        for p in manager.started:
            p.kill()
    for row in rows:
        assert row["sent"] == 40 and 0 < row["received"] <= 40 and row["lost"] == 40 - row["received"]
        assert math.isfinite(row["p50_ms"]) and row["p50_ms"] <= row["p99_ms"]
        assert 0.0 <= row["shm_share"] <= 1.0
    assert rows[0]["shm_share"] == 0.0  # shared memory off: nothing came through it
    assert rows[1]["shm_share"] > 0.5  # the publisher's own buffers did
    path = results.record("frame_shm", {"rows": rows}, tmp_path / "r.json")
    assert json.loads(path.read_text())["frame_shm"]["figures"]["rows"][1]["mode"] == "shm"


def test_growth_renders_the_three_sizes_and_times_the_analysis() -> None:
    from bench.test_growth import SCALES, analysis_ms, render

    assert [render(10, s).shape for s in SCALES] == [(240, 320), (480, 640), (960, 1280)]
    median, p99, cpu_median = analysis_ms(1, frames=5)
    assert 0 < median <= p99 and cpu_median > 0

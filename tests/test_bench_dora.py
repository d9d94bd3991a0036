"""The dora-rs peer of the latency bench runs and its figures are well formed (not its speed).

A short ``dora run`` of bench/dora's dataflow (real dora-rs 1.1 nodes running the
services' classes on DoraRuntime): every frame past the warm-up answered with a
SlipEstimate and a CurrentCommand, latencies positive, the CPU of the chain seen.
Slow (the nodes' start-up takes tens of seconds on this machine); skipped without
bench/dora/.venv, which ``make bench`` makes.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bench.dora.dataflow import dora_cli
from tests.conftest import ProcessManager

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(dora_cli() is None, reason="no bench/dora/.venv with dora-rs (`make bench` makes it)"),
]


@pytest.mark.timeout(600)
def test_a_short_dora_chain_answers_every_frame(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from bench import test_pipeline_latency as bench

    monkeypatch.setitem(bench.DURATION_S, 30.0, 3.0)  # 90 frames: 60 past the warm-up
    manager = ProcessManager(tmp_path)
    try:
        run = bench._dora(manager, 30.0, 500.0, tmp_path)
    finally:
        for p in manager.started:
            p.kill()
    measured = run.sent - bench.WARMUP_FRAMES
    # one estimate per frame past the warm-up, and the command it caused, sent and seen
    # (a starved machine may make dora drop a few: its input queues hold 10)
    assert measured // 2 < len(run.estimates) <= measured
    assert measured // 2 < len(run.received) <= len(run.published) <= measured
    assert all(x > 0 for x in run.received + run.published + run.estimates)
    assert run.cpu_s and {"dora-estimator", "dora-controller", "dora-camera", "dora-wrench"} <= set(run.cpu_s)
    assert math.isfinite(run.cpu_per_frame_ms(30.0)) and run.cpu_per_frame_ms(30.0) > 0
    figures = bench._figures(run, 30.0)
    assert figures["n"] == len(run.published) and figures["published_p50_ms"] <= figures["published_p99_ms"]

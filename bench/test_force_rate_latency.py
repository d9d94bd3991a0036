"""The force-rate path's latency (bench/force_rate_latency.py): a wrench's stamp to the
CurrentCommand it caused under the feed-forward law, against bare zenoh's small message
in the same run. Prints the figures and writes them to bench/results.json
(``force_rate_latency``); the 3x target is printed, never asserted (it moves with the
machine's noise). ``SLIPGRIP_BENCH_DURATION_S`` shortens a run (to check the code).

Run: ``make bench`` or ``.venv/bin/python -m pytest -s -m bench bench/test_force_rate_latency.py``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from bench import results
from bench.force_rate_latency import measure

SECONDS = float(os.environ.get("SLIPGRIP_BENCH_DURATION_S", "30"))
TARGET_RATIO = 3.0  # issue 16: published p99 at most 3x bare zenoh's small-message p99


@pytest.mark.bench
@pytest.mark.timeout(600)
def test_wrench_to_command_latency(tmp_path: Path) -> None:
    figures = measure(SECONDS, tmp_path)
    row = figures.as_dict()
    print()
    print("wrench stamp -> CurrentCommand (feed-forward law, controller process, a zenoh router process on")
    print("loopback) against bare zenoh: a Wrench-sized payload, publisher -> subscriber through that router,")
    print("same rate, same run")
    print(figures.describe())
    published = row["published"]
    assert isinstance(published, dict) and published["n"] > 0.5 * SECONDS * figures.rate_hz, row
    ratio = row["published_over_bare_p99"]
    assert isinstance(ratio, float)
    print(f"  target: published p99 at most {TARGET_RATIO:g}x bare p99: {ratio:.2f}x, "
          f"{'met' if ratio <= TARGET_RATIO else 'NOT met'}")
    print(f"  written to {results.record('force_rate_latency', row)}")

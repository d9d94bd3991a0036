"""bench/force_rate_latency.py on a short run: the chain answers the wrenches, the
bookkeeping keeps only wrench-caused commands, and the figures are well formed. Never a
speed assertion."""

from __future__ import annotations

import math
from pathlib import Path

from bench.force_rate_latency import measure


def test_a_short_run_measures_wrench_caused_commands_and_the_bare_floor(tmp_path: Path) -> None:
    figures = measure(seconds=2.0, tmp=tmp_path, rate_hz=200.0, warmup_s=2.0)
    row = figures.as_dict()
    published, received, bare = row["published"], row["received"], row["bare"]
    assert isinstance(published, dict) and isinstance(received, dict) and isinstance(bare, dict)
    # one command per wrench of the last 2 s (the estimates' own commands left out)
    assert 0.5 * 2.0 * 200 <= published["n"] <= 2.0 * 200 + 1, row
    assert received["n"] <= published["n"]
    assert bare["n"] >= 2.0 * 200 - 2
    for part in (published, received, bare):
        assert 0 < part["p50_ms"] <= part["p99_ms"] < 10_000
    ratio = row["published_over_bare_p99"]
    assert isinstance(ratio, float) and math.isfinite(ratio)
    assert all(v > 0 for v in figures.published)  # a command after its cause
    assert "published/bare p99" in figures.describe()

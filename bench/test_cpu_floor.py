"""`make bench`: the CPU floor of the demo's traffic (bench/cpu_floor.py), with every
process a client of the router as in the demo, then as peers; printed and written to
bench/cpu-floor.json (or $SLIPGRIP_CPU_FLOOR_JSON)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from bench.cpu_floor import format_floor, measure
from bench.test_cpu import _git_commit

pytestmark = pytest.mark.bench


def test_cpu_floor() -> None:
    runs = []
    for peers in (False, True):
        result = measure(seconds=20.0, warmup_s=3.0, can_buses=True, peers=peers)
        runs.append(result.as_dict())
        print("\n" + format_floor(result))
    out = Path(
        os.environ.get("SLIPGRIP_CPU_FLOOR_JSON", Path(__file__).with_name("cpu-floor.json"))
    )
    out.write_text(json.dumps({"commit": _git_commit(), "runs": runs}, indent=2) + "\n")
    print(f"written {out}")

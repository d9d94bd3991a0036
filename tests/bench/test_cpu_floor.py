"""bench/cpu_floor.py on a short window: every role runs, the traffic flows to each
subscriber, and the figures are well formed. Never a speed assertion."""

from __future__ import annotations

import pytest

from bench.cpu_floor import ROLES, format_floor, measure


@pytest.mark.parametrize("peers", [False, True], ids=["client", "peers"])
def test_the_floor_runs_the_demos_traffic(peers: bool) -> None:
    result = measure(seconds=1.0, warmup_s=1.0, can_buses=True, peers=peers)
    cores = result.cores
    assert set(cores) == {"router", *ROLES}
    assert all(value >= 0 for value in cores.values())
    assert result.total_cores == pytest.approx(sum(cores.values()), abs=1e-3)
    assert result.mode == ("peer" if peers else "client")
    received = result.received
    # every subscriber saw its traffic (the force role subscribes to nothing)
    for role in ("controller", "motor", "camera", "estimator", "recorder"):
        assert received[role] > 0, (role, received)
    # the recorder takes every key: at least the 500 Hz streams of the window
    assert received["recorder"] > received["motor"]
    text = format_floor(result)
    assert all(role in text for role in cores) and "total" in text

"""Real-time tuning: the PM QoS CPU latency request, SCHED_FIFO and CPU affinity, held
by a real service process for its lifetime (the request released when it stops)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from common.errors import ConfigError
from common.tuning import (
    CPU_DMA_LATENCY,
    CpuLatencyRequest,
    TuningSettings,
    cpu_latency_request_allowed,
    current_cpu_latency_us,
    parse_cpu_list,
    rt_priority_allowed,
    set_cpu_affinity,
)
from tests.conftest import ProcessManager
from tests.services.pipeline.test_processes import AliveWatcher, service_args

# reading the effective value back needs read access too
needs_pm_qos = pytest.mark.skipif(not (cpu_latency_request_allowed() and os.access(CPU_DMA_LATENCY, os.R_OK)),
                                  reason=f"{CPU_DMA_LATENCY} not readable and writable here (needs root)")
needs_fifo = pytest.mark.skipif(not rt_priority_allowed(), reason="SCHED_FIFO needs root or an rtprio limit here")
needs_two_cpus = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning needs two CPUs to choose from")


def test_bad_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="--cpu-dma-latency-us"):
        TuningSettings(cpu_dma_latency_us=-1)
    with pytest.raises(ConfigError, match="--rt-priority"):
        TuningSettings(rt_priority=100)
    with pytest.raises(ConfigError, match="--cpu-affinity"):
        TuningSettings(cpu_affinity=frozenset())


@pytest.mark.parametrize(("text", "cpus"), [("1", {1}), ("0,2", {0, 2}), ("0-2,5", {0, 1, 2, 5}), (" 3 , 1-1", {1, 3})])
def test_a_cpu_list_is_read_as_linux_writes_it(text: str, cpus: set[int]) -> None:
    assert parse_cpu_list(text) == cpus


@pytest.mark.parametrize("text", ["", "a", "1,,2", "-1", "2-1", "0-8192", "1.5"])
def test_a_bad_cpu_list_is_a_config_error(text: str) -> None:
    with pytest.raises(ConfigError, match="--cpu-affinity"):
        parse_cpu_list(text)


def test_pinning_to_a_cpu_not_ours_warns_and_runs_unpinned(caplog) -> None:
    before = os.sched_getaffinity(0)
    absent = max(before) + 1  # not a CPU this process may use
    with caplog.at_level(logging.WARNING, logger="common.tuning"):
        assert not set_cpu_affinity({absent})
    assert "running unpinned" in caplog.text and str(absent) in caplog.text
    assert os.sched_getaffinity(0) == before


@needs_pm_qos
def test_the_request_holds_while_open_and_goes_with_it() -> None:
    before = current_cpu_latency_us()
    value = min(before - 1, 123)  # below what is in force, so it is what the kernel applies
    with CpuLatencyRequest(value) as req:
        assert req.held
        assert current_cpu_latency_us() == value
    assert current_cpu_latency_us() == before


def test_a_request_that_cannot_be_made_warns_and_runs_untuned(tmp_path, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="common.tuning"), \
            CpuLatencyRequest(0, device=str(tmp_path / "no-such-device")) as req:
        assert not req.held
    assert "running untuned" in caplog.text and "No such file" in caplog.text


SWEEP = """
import os, threading
from common.tuning import set_rt_priority
stop = threading.Event()
before = threading.Thread(target=stop.wait)  # a thread already there
before.start()
assert set_rt_priority(3)
after = threading.Thread(target=stop.wait)  # one started later inherits it
after.start()
print(sorted({(os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority)
              for t in os.listdir("/proc/self/task")}), len(os.listdir("/proc/self/task")))
stop.set()
"""


@needs_fifo
def test_rt_priority_on_all_threads_covers_those_there_and_those_to_come() -> None:
    # in a child: a sweep of this test process would leave its other threads real-time
    out = subprocess.run([sys.executable, "-c", SWEEP], capture_output=True, text=True, timeout=30,
                         cwd=Path(__file__).resolve().parents[2], check=True).stdout.split()
    assert out == [f"[({os.SCHED_FIFO},", "3)]", "3"], out


PIN = """
import os, sys, threading
from common.tuning import set_cpu_affinity
stop = threading.Event()
before = threading.Thread(target=stop.wait)  # a thread already there
before.start()
assert set_cpu_affinity({int(sys.argv[1])})
after = threading.Thread(target=stop.wait)  # one started later inherits it
after.start()
print(sorted({tuple(sorted(os.sched_getaffinity(int(t)))) for t in os.listdir("/proc/self/task")}),
      len(os.listdir("/proc/self/task")))
stop.set()
"""


@needs_two_cpus
def test_cpu_affinity_on_all_threads_covers_those_there_and_those_to_come() -> None:
    cpu = max(os.sched_getaffinity(0))  # one of the CPUs, not all of them
    out = subprocess.run([sys.executable, "-c", PIN, str(cpu)], capture_output=True, text=True, timeout=30,
                         cwd=Path(__file__).resolve().parents[2], check=True).stdout.split()
    assert out == [f"[({cpu},)]", "3"], out


@needs_two_cpus
def test_a_service_runs_pinned(
    processes: ProcessManager, zenoh_router: str, open_session: Callable[..., zenoh.Session], rig_name: str
) -> None:
    cpu = min(os.sched_getaffinity(0))
    watcher = AliveWatcher(open_session(connect=[zenoh_router]), rig_name)
    proc = processes.python(*service_args("services.controller", rig_name, zenoh_router, "--cpu-affinity", str(cpu)),
                            name="controller")
    watcher.wait(["controller"], [proc])
    threads = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task")]
    assert len(threads) > 3  # the service thread and zenoh's
    for tid in threads:  # every one, zenoh's that receive and send included
        assert os.sched_getaffinity(tid) == {cpu}, tid
    assert proc.stop(signal.SIGTERM) == 0, proc.output()


def test_a_bad_cpu_list_stops_a_service_with_exit_2(processes: ProcessManager, rig_name: str) -> None:
    proc = processes.python("-m", "services.controller", "--rig", rig_name, "--cpu-affinity", "1-0", name="controller")
    assert proc.wait(30) == 2, proc.output()
    assert "--cpu-affinity '1-0'" in proc.output()


@needs_pm_qos
@needs_fifo
def test_a_service_holds_both_while_it_runs(
    processes: ProcessManager, zenoh_router: str, open_session: Callable[..., zenoh.Session], rig_name: str
) -> None:
    before = current_cpu_latency_us()
    value = min(before - 1, 77)
    watcher = AliveWatcher(open_session(connect=[zenoh_router]), rig_name)
    proc = processes.python(*service_args("services.controller", rig_name, zenoh_router,
                                          "--cpu-dma-latency-us", str(value), "--rt-priority", "5"),
                            name="controller")
    watcher.wait(["controller"], [proc])
    assert current_cpu_latency_us() == value
    threads = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task")]
    assert len(threads) > 3  # the service thread and zenoh's
    for tid in threads:  # every one, zenoh's that receive and send included
        assert os.sched_getscheduler(tid) == os.SCHED_FIFO, tid
        assert os.sched_getparam(tid).sched_priority == 5, tid
    assert proc.stop(signal.SIGTERM) == 0, proc.output()
    assert current_cpu_latency_us() == before

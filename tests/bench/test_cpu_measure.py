"""bench/test_cpu.py's measuring code on a small real process tree: well-formed
output (every process named, the kernel's total at least the sampled sum, the
table and the JSON document complete). Never a speed assertion."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from bench.proc_cpu import process_name
from bench.test_cpu import format_table, measure_tree

# a parent that starts a child burning CPU until it has used 0.3 s, then waits for it
_CHILD = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.3:\n    pass\n"
_PARENT = f"import subprocess, sys\nsubprocess.run([sys.executable, '-c', {_CHILD!r}], check=True)\n"


def test_measure_tree_accounts_parent_and_child() -> None:
    run = measure_tree([sys.executable, "-c", _PARENT], sample_s=0.02, timeout_s=60.0)
    assert run.exit_code == 0
    pids = {p.pid for p in run.processes}
    assert len(pids) == 2  # the parent and its child, each once
    child = max(run.processes, key=lambda p: p.cpu_s)
    assert child.cpu_s >= 0.2  # it burnt 0.3 s; the last sample may miss up to sample_s
    assert run.total_cpu_s >= sum(p.cpu_s for p in run.processes) - 0.02
    assert run.wall_s > 0 and run.cores > 0
    for p in run.processes:
        assert abs(p.cpu_s - (p.user_s + p.system_s)) < 1e-9
        assert 0.0 <= p.first_seen_s <= p.last_seen_s <= run.wall_s
    doc = json.loads(json.dumps(run.as_dict()))
    assert doc["total_cpu_s"] == run.total_cpu_s
    assert len(doc["processes"]) == 2
    assert {"name", "pid", "cpu_s", "share_of_run", "share_of_own_lifetime"} <= set(doc["processes"][0])
    assert len(doc["loadavg_start"]) == len(doc["loadavg_end"]) == 3
    table = format_table(run).splitlines()
    assert len(table) == 1 + 2 + 2  # header, two processes, total and load lines
    assert table[-2].startswith("total (kernel, whole tree)")


def test_a_child_is_named_after_its_exec(tmp_path: Path) -> None:
    # the child is seen between fork and exec with its parent's command line first
    script = tmp_path / "burn.py"
    script.write_text(_CHILD)
    parent = (
        "import os, sys, time\n"
        "pid = os.fork()\n"
        "if pid == 0:\n"
        "    time.sleep(0.2)\n"
        f"    os.execv(sys.executable, [sys.executable, {str(script)!r}, 'x'])\n"
        "os.waitpid(pid, 0)\n"
    )
    run = measure_tree([sys.executable, "-c", parent], sample_s=0.02, timeout_s=60.0)
    assert run.exit_code == 0
    assert sorted(p.name for p in run.processes) == ["-c", "burn:x"]


def test_process_names() -> None:
    assert process_name(["/v/bin/python", "-m", "services.force", "--rate-hz", "500"]) == "force"
    assert process_name(["/v/bin/python", "-m", "common.transport", "--listen", "x"]) == "router"
    assert process_name(["/v/bin/python", "-m", "common.standby", "services.estimator", "--rig", "r"]) == "estimator"
    assert process_name(["/v/bin/python", "-m", "can_remote", "-i", "virtual"]) == "can-bus"
    assert process_name(["/v/bin/slipgrip", "demo"]) == "slipgrip"
    assert process_name(["/usr/bin/python3", "-c", "pass"]) == "-c"
    assert process_name([]) == "?"
    assert process_name(["/v/bin/python", "bench/dora/nodes.py", "estimator"]) == "dora-estimator"
    probe = ["/v/bin/python", "bench/test_pipeline_latency.py", "frames"]
    assert process_name(probe) == "test_pipeline_latency:frames"

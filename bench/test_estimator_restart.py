"""Kill to valid estimates again: the estimator SIGKILLed under supervision, with where the time goes.

``RestartRig`` of ``tests/services/estimator/test_supervised_restart.py``: a router and
the estimator in a ``ProcessGroup`` at the rig's niceness (``RIG_NICE``, as ``slipgrip
up``), the supervisor's loop with the default back-off, a played camera and force
sensor in a loaded hold (phi 0.25). KILLS kills, each after the restarted process ran
HEALTHY_S s (a long healthy run: the back-off starts again at its first delay). Per
kill, in s after it: the supervisor saw the exit, spawned the new process, the new
process's session was open, it took up the stored template, its liveliness token
arrived, its first estimate, its first valid one. Then the interpreter's start-up
alone: ``python -c "import services.estimator.__main__"`` IMPORT_RUNS times (wall
clock), and ``-X importtime``'s largest cumulative entries of one more run.
Printed; nothing is asserted. Run:
``.venv/bin/python -m pytest -q -s -m bench bench/test_estimator_restart.py``.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from services.launcher.group import REPO, RIG_NICE
from services.supervision import BackOff
from tests.services.estimator.test_supervised_restart import Restart, RestartRig

KILLS = 3
HEALTHY_S = 12.0  # > BackOff.reset_after_s (10 s)
IMPORT_RUNS = 3
IMPORT = "import services.estimator.__main__"
#: the -X importtime entries printed (cumulative us), the estimator's own heavy imports
WATCHED = ("numpy", "numba", "cv2", "zenoh", "common.mdr", "common.subpixel", "common.vision",
           "common.history_estimation", "common.runtime", "services.estimator.service",
           "services.estimator.__main__")


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def _import_wall_s() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", IMPORT], check=True, env=_env())
    return time.perf_counter() - t0


def _importtime() -> dict[str, float]:
    """{module: cumulative import time in s} of one run, for WATCHED."""
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", IMPORT], check=True, env=_env(),
                         capture_output=True, text=True).stderr
    got: dict[str, float] = {}
    for line in out.splitlines():
        parts = line.split("|")
        if len(parts) == 3 and (name := parts[2].strip()) in WATCHED and name not in got:
            got[name] = int(parts[1]) * 1e-6
    return got


def measure_kills(log_dir: Path, kills: int = KILLS, backoff: BackOff | None = None) -> list[Restart]:
    """``kills`` kills of the estimator under supervision, each after HEALTHY_S s of valid
    estimates; prints and returns their times."""
    runs: list[Restart] = []
    rig = RestartRig(f"b{uuid.uuid4().hex[:12]}", log_dir, nice=RIG_NICE, backoff=backoff)
    with rig.open():
        for i in range(kills):
            started = time.monotonic()
            # a healthy run before each kill (the back-off's reset), valid estimates meanwhile
            rig.wait_valid(time.time(), 60.0)
            while time.monotonic() - started < HEALTHY_S:
                rig.wait_valid(time.time(), 60.0)
            runs.append(rig.kill())
            print(f"kill {i + 1}: {runs[-1].line()}  (load average {os.getloadavg()[0]:.1f})", flush=True)
    print(f"kill -> first valid estimate: median {statistics.median(r.valid_s for r in runs):.2f} s, "
          f"max {max(r.valid_s for r in runs):.2f} s over {len(runs)} kills; spawn -> session open median "
          f"{statistics.median(r.session_s - r.spawned_s for r in runs):.2f} s; the new process attached a median "
          f"{statistics.median(r.attach_age_s for r in runs):.2f} s after it started, with "
          f"{statistics.median(r.attach_cpu_s for r in runs):.2f} s of CPU, "
          f"{statistics.median(r.cpu_at_valid_s for r in runs):.2f} s at its first valid estimate", flush=True)
    return runs


@pytest.mark.bench
def test_estimator_restart_times(tmp_path: Path) -> None:
    print()
    measure_kills(tmp_path)
    walls = [_import_wall_s() for _ in range(IMPORT_RUNS)]
    cumulative = _importtime()
    print(f"python -c {IMPORT!r}: {', '.join(f'{w:.2f}' for w in walls)} s wall "
          f"(load average {os.getloadavg()[0]:.1f})")
    print("-X importtime, cumulative: " + ", ".join(f"{k} {v:.3f}" for k, v in cumulative.items()))

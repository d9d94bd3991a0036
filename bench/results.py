"""bench/results.json: every figure of ``make bench``, with the machine and the commit.

A benchmark calls ``record(section, figures)`` once it has measured: the file is read,
``section`` (one per benchmark, e.g. ``"pipeline_latency"``) replaced by
``{"measured_at": ..., "machine": ..., "commit": ..., "figures": figures}``, and the
file written back whole (through a temporary file, so a reader never sees half of
it). Sections of the other benchmarks stay as they were, so a partial run updates
only what it ran; each section says when and on what it was measured. ``figures``
must be JSON: dicts, lists, str, int, float (NaN and infinities are written as
null, so the file stays standard JSON) and bool.

``machine()`` is what the figures depend on here: nproc, the CPU model, the load
average at the time (other work on a shared machine moves every latency), the
Python and zenoh versions. ``path`` defaults to bench/results.json;
``SLIPGRIP_BENCH_RESULTS`` overrides it (the correctness tests write elsewhere).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import subprocess
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PATH = REPO / "bench" / "results.json"
ENV_PATH = "SLIPGRIP_BENCH_RESULTS"


def results_path() -> Path:
    """Where ``record`` writes: ``$SLIPGRIP_BENCH_RESULTS`` or bench/results.json."""
    return Path(os.environ.get(ENV_PATH) or DEFAULT_PATH)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> dict[str, Any]:
    """The checkout's HEAD and whether tracked files differ from it (``dirty``)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {"sha": None, "dirty": None}
    return {"sha": head or None, "dirty": dirty}


def machine() -> dict[str, Any]:
    """nproc, the CPUs this process may use, the CPU model, the load average (1, 5
    and 15 min) now, the kernel, Python and zenoh versions."""
    try:
        import zenoh

        zenoh_version = getattr(zenoh, "__version__", None)
    except ImportError:
        zenoh_version = None
    if zenoh_version is None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            zenoh_version = version("eclipse-zenoh")
        except PackageNotFoundError:
            zenoh_version = None
    return {
        "nproc": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)),
        "cpu_model": _cpu_model(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "kernel": platform.release(),
        "python": platform.python_version(),
        "zenoh": zenoh_version,
    }


def _clean(value: Any) -> Any:
    """``value`` with NaN and infinities as None and tuples as lists (standard JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def load(path: Path | None = None) -> dict[str, Any]:
    """The results file as a dict (empty when there is none yet)."""
    path = path or results_path()
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def record(section: str, figures: dict[str, Any], path: Path | None = None) -> Path:
    """Write ``figures`` as ``section`` of the results file, with the machine, the
    commit and the UTC time; the path written. Raises ValueError if ``section`` is
    empty or ``figures`` is not a dict."""
    if not section:
        raise ValueError("section must be a non-empty name")
    if not isinstance(figures, dict):
        raise ValueError(f"figures must be a dict, got {type(figures).__name__}")
    path = path or results_path()
    data = load(path)
    data[section] = {
        "measured_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "commit": commit(),
        "figures": _clean(figures),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)
    return path

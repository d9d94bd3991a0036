"""The dora-rs dataflow of the peer chain, and where its Python and CLI are.

``write_dataflow(path, ...)`` writes the ``dora run`` descriptor of camera -> estimator
-> controller (with the wrench and the sink, bench/dora/README.md) for one bench run;
``dora_cli()`` is the ``dora`` program of bench/dora/.venv, or None when ``make bench``
has not made that venv. The nodes log at ``error`` only (``min_log_level``): dora-rs
1.1 logs three WARN diagnostics per large output (dora-rs/dora#2742), which would
be a cost of the bench, not of dora's transport.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
VENV = HERE / ".venv"
NODES = HERE / "nodes.py"
REPO = HERE.parents[1]


def dora_python() -> Path | None:
    """The Python of bench/dora/.venv, if it has dora-rs."""
    python = VENV / "bin" / "python"
    found = list((VENV / "lib").glob("python3*/site-packages/dora/__init__.py")) if python.exists() else []
    return python if found else None


def dora_cli() -> Path | None:
    """The ``dora`` command of bench/dora/.venv, if installed."""
    cli = VENV / "bin" / "dora"
    return cli if cli.exists() and dora_python() is not None else None


def dora_env() -> dict[str, str]:
    """The environment ``dora run`` wants: RUST_BACKTRACE unset (a set one makes
    every node capture backtraces, a cost of its own)."""
    env = {k: v for k, v in os.environ.items() if k != "RUST_BACKTRACE"}
    env["PYTHONPATH"] = str(REPO)
    return env


def write_dataflow(path: Path, *, fps: float, count: int, wrench_hz: float, loaded_k: int,
                   constant_scene_s: float, out_dir: Path) -> Path:
    """Write the dataflow to ``path``; the nodes write ``published.txt`` (the
    controller) and ``received.txt`` (the sink) into ``out_dir``."""
    python = dora_python()
    if python is None:
        raise FileNotFoundError(f"no dora-rs in {VENV}: run `make bench` (it makes that venv)")
    env = {"PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", "XDG_STATE_HOME": str(out_dir)}

    def node(role: str, inputs: dict[str, str], outputs: list[str], *flags: str) -> dict[str, object]:
        spec: dict[str, object] = {
            "id": role,
            "path": str(python),
            "args": " ".join([str(NODES), role, *flags]),
            "env": env,
            "min_log_level": "error",
        }
        if inputs:
            spec["inputs"] = inputs
        if outputs:
            spec["outputs"] = outputs
        return spec

    nodes = [
        node("camera", {"ready_estimator": "estimator/ready", "ready_controller": "controller/ready"},
             ["frame", "done"], "--fps", str(fps), "--count", str(count), "--loaded-k", str(loaded_k)),
        node("wrench", {"done": "camera/done"}, ["wrench"], "--rate-hz", str(wrench_hz),
             "--constant-scene-s", str(constant_scene_s)),
        node("estimator", {"frame": "camera/frame", "wrench": "wrench/wrench"}, ["slip", "ready"]),
        node("controller", {"slip": "estimator/slip", "wrench": "wrench/wrench"},
             ["current_cmd", "grip", "ready"], "--probe-out", str(out_dir / "published.txt")),
        node("sink", {"slip": "estimator/slip", "current_cmd": "controller/current_cmd"}, [],
             "--out", str(out_dir / "received.txt")),
    ]
    path.write_text(yaml.safe_dump({"nodes": nodes}, sort_keys=False))
    return path

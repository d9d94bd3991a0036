"""CPU of ``common.messages``' encode and decode per message, against an earlier commit's.

``.venv/bin/python bench/codec_cpu.py [--against REV] [--rounds R] [--n N]``: loads
``common/messages.py`` as it is in the working tree and as it was at ``REV`` (default
HEAD) side by side in this process, and times ``encode`` and ``decode`` of one sample
of each hot message type (the 500 Hz ones and the frame) for ``N`` calls, the two
versions alternating ``R`` rounds back to back. Prints the median CPU per call
(``time.process_time``: this process's CPU, not wall time, so the machine's load
moves it less) of each version and their ratio. A script, not a test: nothing is
asserted; each version's output is checked equal to the other's before timing.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def samples(m: ModuleType) -> dict[str, Any]:
    """One message of each hot type, as the services make them."""
    img = bytes(range(256)) * (320 * 240 // 256)
    return {
        "Wrench": m.Wrench(seq=1, stamp_ns=1_765_000_000_000_000_000, force_n=(0.1, -0.2, 1.5),
                           torque_nm=(0.0, 0.01, -0.02), status=0, valid=True),
        "CurrentCommand": m.CurrentCommand(seq=7, stamp_ns=1_765_000_000_000_000_000, current_a=0.3,
                                           grip_force_n=2.5, cause_stamp_ns=1_765_000_000_000_000_000),
        "GripCommand": m.GripCommand(seq=3, stamp_ns=1_765_000_000_000_000_000, grip_force_n=2.5,
                                     phi_target=0.2, phi=float("nan"), law="feedforward", mu_hat=0.8),
        "MotorState": m.MotorState(seq=8, stamp_ns=1_765_000_000_000_000_000, current_a=0.29,
                                   position_m=0.001, velocity_m_s=-0.0001, enabled=True, fault=None),
        "SimTruth": m.SimTruth(seq=9, stamp_ns=1_765_000_000_000_000_000, phi=0.21, mu=0.8,
                               grip_force_n=2.5, load_force_n=0.4, contact_radius_m=0.004,
                               displacement_m=1e-4, gross_slip=False, object_slip_m=0.0),
        "SlipEstimate": m.SlipEstimate(
            seq=3, stamp_ns=1_765_000_000_000_000_000, phi=0.2, gamma=0.8, alpha=0.7,
            contact_radius_m=0.004, eccentricity=(0.01, -0.05), displacement_m=1e-4,
            tangential_force_n=0.5, normal_force_n=2.0, valid=True, reason=None, frame_seq=3,
            wrench_skew_ns=-1500, phi_std=0.01, dot_shift_m=1e-6),
        "Frame": m.Frame(seq=5, stamp_ns=1_765_000_000_000_000_000, width=320, height=240, data=img),
    }


def cpu_per_call_us(fn: Callable[[], object], n: int) -> float:
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n * 1e6


def call(m: ModuleType, op: str, msg: Any, payload: bytes) -> Callable[[], object]:
    """``m.encode(msg)`` or ``m.decode(payload, type(msg))``, as a function of nothing."""
    if op == "encode":
        return lambda: m.encode(msg)
    cls = type(msg)
    return lambda: m.decode(payload, cls)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", default="HEAD", help="the commit to compare with (default HEAD)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--n", type=int, default=20_000, help="calls per round")
    parser.add_argument("--types", default="", help="comma-separated message types (default: all)")
    args = parser.parse_args()

    source = subprocess.run(["git", "show", f"{args.against}:common/messages.py"], cwd=ROOT,
                            check=True, capture_output=True).stdout
    with tempfile.TemporaryDirectory() as tmp:
        old_path = Path(tmp) / "messages_before.py"
        old_path.write_bytes(source)
        before = load(old_path, "bench_messages_before")
    after = load(ROOT / "common" / "messages.py", "bench_messages_after")

    versions = {"before": before, "after": after}
    msgs = {label: samples(m) for label, m in versions.items()}
    wanted = [t for t in args.types.split(",") if t] or list(msgs["after"])
    print(f"against {args.against}, {args.rounds} rounds of {args.n} calls, CPU us per call (median)")
    print(f"{'message':16} {'op':7} {'before':>8} {'after':>8} {'after/before':>12}")
    for name in wanted:
        payloads = {label: versions[label].encode(msgs[label][name]) for label in versions}
        if payloads["before"] != payloads["after"]:
            raise SystemExit(f"{name}: the two versions encode differently")
        for op in ("encode", "decode"):
            fns = {label: call(m, op, msgs[label][name], payloads[label]) for label, m in versions.items()}
            times: dict[str, list[float]] = {label: [] for label in versions}
            for _ in range(args.rounds):
                for label in versions:  # alternating, back to back
                    times[label].append(cpu_per_call_us(fns[label], args.n))
            b, a = statistics.median(times["before"]), statistics.median(times["after"])
            print(f"{name:16} {op:7} {b:8.2f} {a:8.2f} {a / b:12.2f}", flush=True)


if __name__ == "__main__":
    main()

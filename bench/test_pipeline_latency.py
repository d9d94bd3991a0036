"""Latency of the pipeline: a frame's stamp to the CurrentCommand it caused.

Processes on loopback zenoh, through a zenoh router process (``python -m
common.transport``, as ``slipgrip up`` runs the rig): a frame publisher (this file,
``frames``: the rendered sequence's ten neutral frames, then one loaded image again and
again, each stamped with the clock just before it is published), the wrench publisher
of the pipeline tests at 500 Hz or 1 kHz (the constant load of that image), the
estimator and the controller. The controller runs under ``publish_probe.py``, which
notes when each CurrentCommand was put; a subscriber in this process notes when it
arrived (one more hop of a small message). Each minus the command's
``cause_stamp_ns`` is a latency (frame-caused commands only; the template frames and a
warm-up are left out).

Two configurations of the estimator and the controller (CONFIGS):

- ``default``: no flags. The estimator waits for the wrench sample after the frame's
  stamp (``--alignment interpolate``), so the wrench period bounds part of the
  latency (about half a period on average): hence 500 Hz and 1 kHz.
- ``tuned``: the estimator extends the line of the recent samples instead of
  waiting (``--alignment extrapolate``) and reruns the newest frame's path 4 ms before
  the next is due (``--prewarm-ms 4``, common.prewarm), and both hold a CPU latency
  request and run their threads under SCHED_FIFO (common.tuning); the frame, wrench and
  bare publishers run under SCHED_FIFO too, as tuned camera and force services would.
  With two CPUs or more the estimator runs on the last one (``--cpu-affinity``) and
  the controller and the publishers on the others. This process, which is not part
  of a rig, is left to the scheduler (pinning it made the published p50 worse:
  docs/benchmarks.md). Needs root; skipped (and said so) without it.

In the same run:

- bare zenoh: a publisher process (this file, ``bare``) puts 76,800-byte payloads (the
  frame's bytes, send time in the first 8) at the same rate through the router to a
  bare subscriber here: the floor a frame costs to move at all; for ``tuned`` with
  this process holding the same CPU latency request.
- the peer, for ``default``: the same chain as dora-rs 1.1 nodes (bench/dora: the
  services' own classes with their default flags on a dora runtime, ``dora run``),
  measured the same way (published: after the controller's send; received: by a sink
  node). Skipped, and said so, without bench/dora/.venv (``make bench`` makes it).

CPU per frame: the user + system CPU of every process of a chain (frame and wrench
sources, router or dora's daemon, estimator, controller; not this process nor dora's
sink, the measuring ends) over the steady state (the measured frames' stamps), per
frame (bench/proc_cpu.py). Prints p50 and p99 of each, the ratios ours / bare and
ours / dora, and each process's share of a core, at 30 and 200 fps, and at 30 fps
whether the published p99 is under the 2 ms target (printed, not asserted: it moves
with the machine's noise). Every figure goes to bench/results.json
(``pipeline_latency``, bench/results.py). ``SLIPGRIP_BENCH_DURATION_S``,
``SLIPGRIP_BENCH_FPS`` and ``SLIPGRIP_BENCH_WRENCH_HZ`` shorten a run (to check the code).

Run: ``make bench`` or ``.venv/bin/python -m pytest -s -m bench bench/test_pipeline_latency.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import signal
import struct
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

import numpy as np
import pytest
import zenoh

from bench import results
from bench.dora.dataflow import dora_cli, dora_env, write_dataflow
from bench.pacing import paced
from bench.proc_cpu import CpuSampler
from bench.processes import alive_services, start_router, wait_matched
from common import keys
from common.messages import CurrentCommand, Frame, SlipEstimate, decode, encode
from common.transport import add_common_args, zenoh_config, zenoh_config_from_args
from common.tuning import (
    CpuLatencyRequest,
    add_tuning_args,
    cpu_latency_request_allowed,
    cpu_list,
    rt_priority_allowed,
    tuned,
    tuning_settings,
)
from tests.conftest import (
    ProcessManager,
    find_free_port,
    loopback_config,
    wait_until,
)
from tests.services.pipeline import case

FRAME_BYTES = 320 * 240
LOADED_K = case.NEUTRAL_FRAMES + 30  # one second into the ramp: phi 0.35
DURATION_S = {30.0: 30.0, 200.0: 4.0}  # 870 and 770 frames, for a steadier p99
if os.environ.get("SLIPGRIP_BENCH_DURATION_S"):  # a short run (a check of the code, not a figure)
    DURATION_S = dict.fromkeys(DURATION_S, float(os.environ["SLIPGRIP_BENCH_DURATION_S"]))
WARMUP_FRAMES = case.NEUTRAL_FRAMES + 20
FPS = tuple(float(x) for x in os.environ.get("SLIPGRIP_BENCH_FPS", "30,200").split(","))  # a subset of DURATION_S
WRENCH_HZ = tuple(float(x) for x in os.environ.get("SLIPGRIP_BENCH_WRENCH_HZ", "500,1000").split(","))
TARGET_P99_MS = 2.0  # issue 3's target for the published latency at 30 fps
PROBE = Path(__file__).with_name("publish_probe.py")
TUNING = ["--cpu-dma-latency-us", "0", "--rt-priority", "10"]
_CPUS = sorted(os.sched_getaffinity(0))
# tuned: the estimator on the last CPU, the controller and the publishers on the others (one CPU: none pinned)
ESTIMATOR_CPUS, OTHER_CPUS = (cpu_list(_CPUS[-1:]), cpu_list(_CPUS[:-1])) if len(_CPUS) > 1 else (None, None)
ESTIMATOR_PIN = ["--cpu-affinity", ESTIMATOR_CPUS] if ESTIMATOR_CPUS else []
OTHER_PIN = ["--cpu-affinity", OTHER_CPUS] if OTHER_CPUS else []
CONFIGS = {  # name -> (estimator flags, controller flags)
    "default": ([], []),
    "tuned": (["--alignment", "extrapolate", "--prewarm-ms", "4", *TUNING, *ESTIMATOR_PIN], [*TUNING, *OTHER_PIN]),
}
# the frame, wrench and bare publishers, as the camera and force services would run
SOURCE_FLAGS = {"default": [], "tuned": ["--rt-priority", "10", *OTHER_PIN]}


# ---------------------------------------------------------------------------- publishers



def publish_frames(args: argparse.Namespace) -> None:
    neutral = [case.render_frame(k) for k in range(case.NEUTRAL_FRAMES)]
    loaded = case.render_frame(LOADED_K)
    with zenoh.open(zenoh_config_from_args(args)) as session:
        pub = session.declare_publisher(keys.full_key(args.rig, keys.FRAME), encoding="application/msgpack")
        wait_matched(pub)
        for i in paced(args.fps, args.count):
            image = neutral[i] if i < len(neutral) else loaded
            pub.put(encode(Frame.from_image(image, time.time_ns(), seq=i)))  # stamped at publication
        pub.undeclare()


def publish_bare(args: argparse.Namespace) -> None:
    payload = bytearray(np.random.default_rng(0).integers(0, 256, FRAME_BYTES, dtype=np.uint8).tobytes())
    with zenoh.open(zenoh_config_from_args(args)) as session:
        pub = session.declare_publisher(keys.full_key(args.rig, "bench/bare"), encoding="application/msgpack")
        wait_matched(pub)
        for i in paced(args.fps, args.count):
            struct.pack_into("<qq", payload, 0, time.time_ns(), i)
            pub.put(bytes(payload))
        pub.undeclare()


def main(argv: list[str]) -> int:
    parser = add_common_args(argparse.ArgumentParser(description="publishers of the pipeline latency bench"))
    parser.add_argument("kind", choices=("frames", "bare"))
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--count", type=int, default=300)
    add_tuning_args(parser)
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        with tuned(tuning_settings(args)):  # as a tuned camera would run
            (publish_frames if args.kind == "frames" else publish_bare)(args)
    except KeyboardInterrupt:
        return 0
    return 0


# ---------------------------------------------------------------------------- the benchmark


@contextlib.contextmanager
def _quiet_collector():
    """This process's garbage collector held off while it measures: a full collection
    of pytest's objects (about 43,000 here) takes about 11 ms of one of the two cores
    the pipeline runs on. The few objects a run makes are collected after it."""
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()


def _p50_p99_ms(latencies_ns: list[int]) -> tuple[float, float]:
    arr = np.asarray(latencies_ns, dtype=np.float64) / 1e6
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def _publisher(manager: ProcessManager, kind: str, rig: str, endpoint: str, fps: float, count: int, config: str):
    return manager.python(__file__, kind, "--rig", rig, "--connect", endpoint, "--fps", str(fps),
                          "--count", str(count), "--log-level", "WARNING", *SOURCE_FLAGS[config], name=kind)


def _bare(manager: ProcessManager, endpoint: str, fps: float, config: str) -> list[int]:
    rig = f"b{uuid.uuid4().hex[:10]}"
    count = int(DURATION_S[fps] * fps)
    latencies: list[int] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        sent_ns, i = struct.unpack_from("<qq", sample.payload.to_bytes())
        if i >= WARMUP_FRAMES:
            with lock:
                latencies.append(recv_ns - sent_ns)

    with _quiet_collector(), zenoh.open(zenoh_config(connect=[endpoint])) as session:
        sub = session.declare_subscriber(keys.full_key(rig, "bench/bare"), on_sample)
        proc = _publisher(manager, "bare", rig, endpoint, fps, count, config)
        assert proc.wait(DURATION_S[fps] + 30) == 0, proc.output()
        wait_until(lambda: len(latencies) >= count - WARMUP_FRAMES - 2, 5.0, what="bare samples")
        sub.undeclare()
    return latencies


@dataclass
class _Run:
    received: list[int]  # frame stamp -> frame-caused CurrentCommand received here, ns
    published: list[int]  # ... -> that command's publication by the controller, ns
    estimates: list[int]  # frame stamp -> SlipEstimate received here, ns
    sent: int  # frames sent
    cpu_wall_s: float = 0.0  # the steady-state window the CPU was taken over
    cpu_s: dict[str, float] | None = None  # CPU seconds per process in that window

    def cpu_per_frame_ms(self, fps: float) -> float:
        """The chain's CPU (every process but the bench's own sink) per frame, ms."""
        chain = sum(v for k, v in (self.cpu_s or {}).items() if k not in NOT_CHAIN)
        return 1e3 * chain / (self.cpu_wall_s * fps) if self.cpu_wall_s > 0 else float("nan")

    def cpu_cores(self) -> dict[str, float]:
        """Each process's share of one core over the window."""
        return {k: v / self.cpu_wall_s for k, v in (self.cpu_s or {}).items()} if self.cpu_wall_s > 0 else {}


NOT_CHAIN = {"dora-sink"}  # the dora counterpart of this process's subscribers


def _latencies(slips: list[tuple[int, bytes]], commands_raw: list[tuple[int, bytes]],
               published_lines: list[str], sent: int) -> _Run:
    """Latencies of frame-caused commands past the warm-up, from what was noted."""
    slip_stamps: dict[int, int] = {}  # stamp -> frame_seq
    slip_latency: list[int] = []
    for recv_ns, payload in slips:
        e = decode(payload, SlipEstimate)
        slip_stamps[e.stamp_ns] = e.frame_seq
        if e.frame_seq >= WARMUP_FRAMES:
            slip_latency.append(recv_ns - e.stamp_ns)
    commands = [(recv_ns, decode(payload, CurrentCommand).cause_stamp_ns) for recv_ns, payload in commands_raw]
    received = [recv - cause for recv, cause in commands if slip_stamps.get(cause, -1) >= WARMUP_FRAMES]
    published = []
    for line in published_lines:
        t_ns, hex_payload = line.split()
        cause = decode(bytes.fromhex(hex_payload), CurrentCommand).cause_stamp_ns
        if slip_stamps.get(cause, -1) >= WARMUP_FRAMES:
            published.append(int(t_ns) - cause)
    return _Run(received, published, slip_latency, sent)


def _steady_window(slips: list[tuple[int, bytes]]) -> tuple[int, int]:
    """CLOCK_REALTIME window of the measured frames: the first past the warm-up to the last."""
    stamps = sorted(e.stamp_ns for e in (decode(p, SlipEstimate) for _, p in slips) if e.frame_seq >= WARMUP_FRAMES)
    return stamps[0], stamps[-1]


def _take_cpu(run: _Run, sampler: CpuSampler, window: tuple[int, int]) -> None:
    try:
        run.cpu_wall_s, run.cpu_s = sampler.between(*window)
    except ValueError:  # too short a window for two samples (a very short run)
        run.cpu_wall_s, run.cpu_s = 0.0, {}


def _pipeline(manager: ProcessManager, endpoint: str, fps: float, wrench_hz: float, config: str, tmp: Path,
              sampler: CpuSampler) -> _Run:
    rig = f"b{uuid.uuid4().hex[:10]}"
    count = int(DURATION_S[fps] * fps)
    # The callbacks only note the time and keep the bytes (decoded after the run): this
    # process shares the two cores with the pipeline, and decoding here would compete
    # with the controller for a CPU just when the estimate it decodes too comes out.
    slips: list[tuple[int, bytes]] = []  # (recv_ns, SlipEstimate payload)
    commands_raw: list[tuple[int, bytes]] = []  # (recv_ns, CurrentCommand payload)

    def on_slip(sample: zenoh.Sample) -> None:
        slips.append((time.time_ns(), sample.payload.to_bytes()))  # list.append: atomic

    def on_cmd(sample: zenoh.Sample) -> None:
        commands_raw.append((time.time_ns(), sample.payload.to_bytes()))

    common = ["--rig", rig, "--connect", endpoint, "--log-level", "WARNING"]
    env = {"XDG_STATE_HOME": str(tmp)}  # the estimator's template store: not the user's
    published_log = tmp / f"published-{rig}.txt"
    with _quiet_collector(), zenoh.open(loopback_config(connect=[endpoint])) as session:
        subs = [session.declare_subscriber(keys.full_key(rig, keys.SLIP), on_slip),
                session.declare_subscriber(keys.full_key(rig, keys.CURRENT_CMD), on_cmd)]
        estimator_flags, controller_flags = CONFIGS[config]
        procs = [manager.python("-m", "services.estimator", *common, *estimator_flags, name="estimator", env=env),
                 manager.python(str(PROBE), str(published_log), keys.CURRENT_CMD, "-m", "services.controller",
                                *common, *controller_flags, name="controller"),
                 manager.python("-m", "tests.services.pipeline.wrench_publisher", *common,
                                "--rate-hz", str(wrench_hz), "--constant-scene-s", str(LOADED_K / case.FPS),
                                *SOURCE_FLAGS[config], name="wrench")]
        for p in procs:
            sampler.add(p.pid)
        wait_until(lambda: {"estimator", "controller", "wrench_publisher"} <= alive_services(session, rig), 30.0, 0.1,
                   what="services alive")
        frames = _publisher(manager, "frames", rig, endpoint, fps, count, config)
        sampler.add(frames.pid)
        assert frames.wait(DURATION_S[fps] + 30) == 0, frames.output()
        # an estimate per frame, or none for 3 s (frames dropped by a starved machine: the
        # count of latencies below says how many were measured)
        wait_until(lambda: len(slips) >= count - 1 or (slips and time.time_ns() - slips[-1][0] > 3e9), 30.0,
                   what="an estimate per frame")
        last_stamp = decode(slips[-1][1], SlipEstimate).stamp_ns  # the controller answers each
        wait_until(lambda: any(decode(c, CurrentCommand).cause_stamp_ns == last_stamp for _, c in commands_raw[-20:]),
                   5.0, what="the command of the last estimate")
        for p in procs:
            assert p.stop(signal.SIGINT) == 0, p.output()
        for s in subs:
            s.undeclare()
    run = _latencies(slips, commands_raw, published_log.read_text().splitlines(), count)
    _take_cpu(run, sampler, _steady_window(slips))
    return run


def _dora(manager: ProcessManager, fps: float, wrench_hz: float, tmp: Path) -> _Run:
    """The same chain as dora-rs nodes (bench/dora): ``dora run`` of its dataflow."""
    cli = dora_cli()
    assert cli is not None
    count = int(DURATION_S[fps] * fps)
    out = tmp / f"dora-{uuid.uuid4().hex[:8]}"
    out.mkdir()
    dataflow = write_dataflow(out / "dataflow.yml", fps=fps, count=count, wrench_hz=wrench_hz, loaded_k=LOADED_K,
                              constant_scene_s=LOADED_K / case.FPS, out_dir=out)
    with CpuSampler() as sampler:
        proc = manager.start([str(cli), "run", str(dataflow)], name="dora", env=dora_env())
        sampler.add(proc.pid)
        code = proc.wait(DURATION_S[fps] + 180)  # the nodes' start-up (imports, numba) included
        assert code == 0, proc.output()[-4000:]
    slips: list[tuple[int, bytes]] = []
    commands_raw: list[tuple[int, bytes]] = []
    for line in (out / "received.txt").read_text().splitlines():
        name, t_ns, payload = line.split()
        (slips if name == "slip" else commands_raw).append((int(t_ns), bytes.fromhex(payload)))
    run = _latencies(slips, commands_raw, (out / "published.txt").read_text().splitlines(), count)
    _take_cpu(run, sampler, _steady_window(slips))
    return run


class _Figures(TypedDict):
    """One chain's figures at one rate, as results.json keeps them."""

    n: int
    published_p50_ms: float
    published_p99_ms: float
    received_p50_ms: float
    received_p99_ms: float
    estimate_p50_ms: float
    estimate_p99_ms: float
    cpu_per_frame_ms: float
    cpu_window_s: float
    cpu_cores_by_process: dict[str, float]


def _figures(run: _Run, fps: float) -> _Figures:
    u50, u99 = _p50_p99_ms(run.published)
    r50, r99 = _p50_p99_ms(run.received)
    e50, e99 = _p50_p99_ms(run.estimates)
    return {"n": len(run.published), "published_p50_ms": u50, "published_p99_ms": u99,
            "received_p50_ms": r50, "received_p99_ms": r99, "estimate_p50_ms": e50, "estimate_p99_ms": e99,
            "cpu_per_frame_ms": run.cpu_per_frame_ms(fps), "cpu_window_s": run.cpu_wall_s,
            "cpu_cores_by_process": run.cpu_cores()}


@pytest.mark.bench
@pytest.mark.timeout(1500)  # about 8 minutes of runs (dora's node start-up included): over the 300 s default
def test_frame_to_command_latency(tmp_path: Path) -> None:
    manager = ProcessManager(tmp_path)
    endpoint = f"tcp/127.0.0.1:{find_free_port()}"
    configs = [c for c in CONFIGS if c == "default" or (cpu_latency_request_allowed() and rt_priority_allowed())]
    with_dora = dora_cli() is not None
    rows = []
    try:
        router = start_router(manager, endpoint)
        for config in configs:
            for fps in FPS:
                with contextlib.ExitStack() as tuning:
                    if config == "tuned":
                        tuning.enter_context(CpuLatencyRequest(0))  # the bare floor, tuned alike
                    bare = _bare(manager, endpoint, fps, config)
                for wrench_hz in WRENCH_HZ:
                    with CpuSampler([router.pid]) as sampler:
                        run = _pipeline(manager, endpoint, fps, wrench_hz, config, tmp_path, sampler)
                    peer = _dora(manager, fps, wrench_hz, tmp_path) if config == "default" and with_dora else None
                    rows.append((config, fps, wrench_hz, bare, run, peer))
    finally:
        for p in manager.started:
            p.kill()
    print()
    print("frame stamp -> CurrentCommand published by the controller / received here (estimator +")
    print("controller processes, a zenoh router process on loopback), vs bare zenoh 76,800 B publisher ->")
    print("subscriber through that router, same rate, same run, same tuning; estimate: frame stamp ->")
    print("SlipEstimate received here; dora: the same chain as dora-rs 1.1 nodes (bench/dora), same run;")
    print("CPU: every process of the chain (sources, router or dora daemon, estimator, controller) per frame")
    for config in CONFIGS:
        if config not in configs:
            print(f"  {config}: skipped, needs root (a CPU latency request and SCHED_FIFO)")
    if not with_dora:
        print("  dora: skipped, no bench/dora/.venv (`make bench` makes it)")
    if "tuned" in configs:
        print(f"  tuned: the estimator on CPU {ESTIMATOR_CPUS}, the controller and the publishers on CPU {OTHER_CPUS}"
              if ESTIMATOR_CPUS else "  tuned: one CPU, nothing pinned")
    targets = []  # the target as a figure, not an assertion: the p99 moves with the machine's noise
    figures: list[dict[str, object]] = []
    for config, fps, wrench_hz, bare, run, peer in rows:
        for chain in (run, peer):
            if chain is not None:
                assert len(chain.received) > 0.5 * (chain.sent - WARMUP_FRAMES), (config, fps, wrench_hz, chain)
                assert len(chain.published) >= len(chain.received), (len(chain.published), len(chain.received))
        b50, b99 = _p50_p99_ms(bare)
        row: dict[str, object] = {"config": config, "fps": fps, "wrench_hz": wrench_hz,
                                  "bare": {"n": len(bare), "p50_ms": b50, "p99_ms": b99}, "ours": _figures(run, fps)}
        ours = row["ours"]
        assert isinstance(ours, dict)
        u50, u99 = ours["published_p50_ms"], ours["published_p99_ms"]
        print(f"  {config:7s} {fps:3.0f} fps, wrench {wrench_hz:4.0f} Hz (n={len(run.published)}): published "
              f"p50 {u50:.2f} p99 {u99:.2f} ms | received p50 {ours['received_p50_ms']:.2f} p99 "
              f"{ours['received_p99_ms']:.2f} ms | estimate p50 {ours['estimate_p50_ms']:.2f} p99 "
              f"{ours['estimate_p99_ms']:.2f} ms | CPU {ours['cpu_per_frame_ms']:.2f} ms/frame | bare p50 "
              f"{b50:.2f} p99 {b99:.2f} ms | published/bare p50 {u50 / b50:.1f}x p99 {u99 / b99:.1f}x")
        if peer is not None:
            theirs = _figures(peer, fps)
            row["dora"] = theirs
            d50, d99 = theirs["published_p50_ms"], theirs["published_p99_ms"]
            assert isinstance(d50, float) and isinstance(d99, float)
            row["ours_over_dora_p50"], row["ours_over_dora_p99"] = u50 / d50, u99 / d99
            row["ours_over_dora_cpu"] = run.cpu_per_frame_ms(fps) / peer.cpu_per_frame_ms(fps)
            print(f"  {'dora':7s} {fps:3.0f} fps, wrench {wrench_hz:4.0f} Hz (n={len(peer.published)}): published "
                  f"p50 {d50:.2f} p99 {d99:.2f} ms | received p50 {theirs['received_p50_ms']:.2f} p99 "
                  f"{theirs['received_p99_ms']:.2f} ms | estimate p50 {theirs['estimate_p50_ms']:.2f} p99 "
                  f"{theirs['estimate_p99_ms']:.2f} ms | CPU {theirs['cpu_per_frame_ms']:.2f} ms/frame | "
                  f"ours/dora p50 {u50 / d50:.2f}x p99 {u99 / d99:.2f}x CPU {row['ours_over_dora_cpu']:.2f}x")
            for name, cores in (("ours", run.cpu_cores()), ("dora", peer.cpu_cores())):
                shares = ", ".join(f"{k} {v:.2f}" for k, v in sorted(cores.items(), key=lambda kv: -kv[1]))
                print(f"      {name} cores: {shares}")
        row["ours_over_bare_p50"], row["ours_over_bare_p99"] = u50 / b50, u99 / b99
        figures.append(row)
        if fps == 30.0:
            verdict = "under" if u99 < TARGET_P99_MS else "NOT under"
            targets.append(f"  target: {config} 30 fps, wrench {wrench_hz:4.0f} Hz: published p99 {u99:.2f} ms, "
                           f"{verdict} {TARGET_P99_MS:g} ms")
    print("\n".join(targets))
    path = results.record("pipeline_latency", {"duration_s": DURATION_S, "warmup_frames": WARMUP_FRAMES,
                                               "topology": "router process; ours and dora in the same run",
                                               "dora": "dora-rs 1.1.0" if with_dora else None, "rows": figures})
    print(f"  written to {path}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""How the estimator's cost grows with pixels: 320x240, 640x480 and 1280x960.

The same scene at three resolutions (scale s = 1, 2, 4: the contact radius, the
offset, the dot and the blur in pixels times s, ``--pixels-per-m`` 3500 s), the
pipeline tests' loaded frame (phi 0.35) after ten neutral ones:

1. **Analysis per frame, in this process**: ``analyze_contact`` with the rig's
   defaults (what the estimator's ``_measure`` runs) plus the template's
   eccentricity, on one core (OpenCV held to one thread): median and p99 of
   ANALYSIS_FRAMES frames, wall clock, and the median of the thread's CPU time (less
   moved by other work on the machine).
2. **The estimator process**: ``python -m services.estimator`` with default flags but
   ``--pixels-per-m``, the pipeline tests' wrench publisher at 500 Hz, and a frame
   publisher (this file, ``frames``) through a zenoh router process. The frames come
   in steps of RATES_HZ, STEP_S each, 1 s apart (a backlog of one step drains before
   the next). A step is **kept** when every frame of it was answered with a
   SlipEstimate and the p90 of frame stamp -> estimate received stayed under
   KEPT_LATENCY_MS (a backlog that grows passes that within the step). The highest
   kept rate is printed; and the estimator's CPU per frame at 30 fps (bench/proc_cpu.py,
   the whole process: decode, analysis, estimation, publication).

The growth: the exponent k of cost ~ pixels^k between the sizes (1 would be linear).
Printed and written to bench/results.json (``growth``); nothing about speed is asserted.
Run: ``make bench`` or ``.venv/bin/python -m pytest -s -m bench bench/test_growth.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import time
import uuid
from pathlib import Path
from typing import TypedDict

import cv2
import numpy as np
import pytest
import zenoh

from bench import results
from bench.proc_cpu import CpuSampler
from bench.processes import alive_services, start_router
from common import keys
from common.messages import Frame, SlipEstimate, decode, encode
from common.physics import contact_radius_m, displacement_m
from common.render import render_contact
from common.transport import add_common_args, free_loopback_port, zenoh_config_from_args
from common.vision import Template, analyze_contact
from tests.conftest import ProcessManager, has_subscribers, loopback_config, wait_until
from tests.services.pipeline import case

SCALES = (1, 2, 4)  # 320x240, 640x480, 1280x960
RATES_HZ = tuple(float(x) for x in os.environ.get("SLIPGRIP_BENCH_GROWTH_RATES", "30,60,120,240,480").split(","))
STEP_S = float(os.environ.get("SLIPGRIP_BENCH_GROWTH_STEP_S", "3"))
PAUSE_S = 1.0
ANALYSIS_FRAMES = int(os.environ.get("SLIPGRIP_BENCH_GROWTH_FRAMES", "300"))
KEPT_LATENCY_MS = 100.0
LOADED_K = case.NEUTRAL_FRAMES + 30  # phi 0.35, as the latency bench


def render(k: int, scale: int, seed: int = 0) -> np.ndarray:
    """Frame ``k`` of the pipeline tests' sequence at ``scale`` times 320x240."""
    phi = case.phi_at(k / case.FPS)
    a_px = contact_radius_m(case.GRIP_N, case.FINGER) * case.PPM * scale
    delta_px = displacement_m(phi, case.MU, case.GRIP_N, case.FINGER) * case.PPM * scale if phi > 0 else 0.0
    rng = np.random.default_rng(seed * 100_003 + k)
    return render_contact(320 * scale, 240 * scale, radius_px=a_px, offset_px=(0.0, delta_px),
                          dot_radius_px=3.5 * scale, noise_sigma=2.0, blur_sigma_px=0.7 * scale, rng=rng)


# ---------------------------------------------------------------------------- the frame publisher


def publish_frames(args: argparse.Namespace) -> None:
    """The template frames, then the loaded frame in steps of ``--rates`` (each stamped
    at publication); prints ``step <rate> <first seq> <last seq>`` per step."""
    neutral = [render(k, args.scale) for k in range(case.NEUTRAL_FRAMES)]
    loaded = render(LOADED_K, args.scale)
    with zenoh.open(zenoh_config_from_args(args)) as session:
        pub = session.declare_publisher(keys.full_key(args.rig, keys.FRAME), encoding="application/msgpack")
        deadline = time.monotonic() + 10.0
        while not has_subscribers(pub) and time.monotonic() < deadline:
            time.sleep(0.01)
        seq = 0
        for image in neutral + [loaded] * int(case.FPS):  # the template, then a second at 30 fps
            pub.put(encode(Frame.from_image(image, time.time_ns(), seq=seq)))
            seq += 1
            time.sleep(1 / case.FPS)
        for rate in (float(r) for r in args.rates.split(",")):
            time.sleep(PAUSE_S)
            first = seq
            period_ns = round(1e9 / rate)
            next_ns = time.monotonic_ns()
            for _ in range(int(rate * args.step_s)):
                pub.put(encode(Frame.from_image(loaded, time.time_ns(), seq=seq)))
                seq += 1
                next_ns += period_ns
                delay_ns = next_ns - time.monotonic_ns()
                if delay_ns > 0:
                    time.sleep(delay_ns / 1e9)
            print(f"step {rate:g} {first} {seq - 1}", flush=True)
        time.sleep(PAUSE_S)
        pub.undeclare()


def main(argv: list[str]) -> int:
    parser = add_common_args(argparse.ArgumentParser(description="the frame publisher of the growth bench"))
    parser.add_argument("kind", choices=("frames",))
    parser.add_argument("--scale", type=int, default=1)
    parser.add_argument("--rates", default=",".join(f"{r:g}" for r in RATES_HZ))
    parser.add_argument("--step-s", type=float, default=STEP_S)
    args = parser.parse_args(argv)
    publish_frames(args)
    return 0


# ---------------------------------------------------------------------------- the benchmark


def analysis_ms(scale: int, frames: int = ANALYSIS_FRAMES) -> tuple[float, float, float]:
    """Median and p99 of analyze_contact + eccentricity at ``scale``, one core, ms, and
    the median of the CPU time it took (the thread's clock: what a loaded machine's
    preemptions do not add to)."""
    template = Template.from_frames([render(k, scale) for k in range(case.NEUTRAL_FRAMES)])
    images = [render(LOADED_K, scale, seed=s) for s in range(8)]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    times, cpu = [], []
    try:
        for i in range(frames + 20):
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            template.eccentricity(analyze_contact(images[i % len(images)]))
            if i >= 20:
                times.append(time.perf_counter_ns() - t0)
                cpu.append(time.thread_time_ns() - c0)
    finally:
        cv2.setNumThreads(threads)
    arr = np.asarray(times, dtype=np.float64) / 1e6
    return float(np.median(arr)), float(np.percentile(arr, 99)), float(np.median(cpu)) / 1e6


class Step(TypedDict):
    """One rate step of the estimator process."""

    rate_hz: float
    sent: int
    answered: int
    estimate_p50_ms: float
    estimate_p90_ms: float
    kept: bool
    estimator_cpu_cores: float
    estimator_cpu_per_frame_ms: float


class Steps(TypedDict):
    """The estimator process through the steps of the rates, at one size."""

    steps: list[Step]
    highest_kept_hz: float | None
    marginal_cpu_per_frame_ms: float


class Size(Steps):
    """One image size: the analysis alone, and the estimator process's steps."""

    width: int
    height: int
    pixels: int
    analysis_median_ms: float
    analysis_p99_ms: float
    analysis_cpu_median_ms: float


def estimator_steps(manager: ProcessManager, tmp: Path, scale: int, rates: tuple[float, ...] = RATES_HZ,
                    step_s: float = STEP_S) -> Steps:
    """The estimator process at ``scale`` through the steps of ``rates``: per step the
    frames sent and answered, the estimate latency, kept or not; the estimator's CPU
    per frame at the first step's rate."""
    rig = f"g{uuid.uuid4().hex[:10]}"
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = start_router(manager, endpoint)
    estimates: list[tuple[int, bytes]] = []
    common = ["--rig", rig, "--connect", endpoint, "--log-level", "WARNING"]
    with zenoh.open(loopback_config(connect=[endpoint])) as session:
        sub = session.declare_subscriber(keys.full_key(rig, keys.SLIP),
                                         lambda s: estimates.append((time.time_ns(), s.payload.to_bytes())))
        estimator = manager.python("-m", "services.estimator", *common, "--pixels-per-m", str(case.PPM * scale),
                                   name="estimator", env={"XDG_STATE_HOME": str(tmp)})
        wrench = manager.python("-m", "tests.services.pipeline.wrench_publisher", *common, "--rate-hz", "500",
                                "--constant-scene-s", str(LOADED_K / case.FPS), name="wrench")

        wait_until(lambda: {"estimator", "wrench_publisher"} <= alive_services(session, rig), 30.0, 0.1, what="estimator alive")
        with CpuSampler([estimator.pid]) as sampler:
            frames = manager.python(__file__, "frames", *common, "--scale", str(scale),
                                    "--rates", ",".join(f"{r:g}" for r in rates), "--step-s", str(step_s),
                                    name="frames")
            budget_s = case.NEUTRAL_FRAMES / case.FPS + 1 + len(rates) * (step_s + PAUSE_S) + 60
            assert frames.wait(budget_s) == 0, frames.output()
        steps = [line.split()[1:] for line in frames.output().splitlines() if line.startswith("step ")]
        last_seq = int(steps[-1][2])

        def settled() -> bool:  # the last frame answered, or nothing more for 3 s (it was dropped)
            if not estimates:
                return False
            last_recv_ns, payload = estimates[-1]
            return decode(payload, SlipEstimate).frame_seq >= last_seq or time.time_ns() - last_recv_ns > 3e9

        wait_until(settled, 60.0, 0.1, what="the estimates of the last step")
        for p in (estimator, wrench, router):
            assert p.stop(signal.SIGINT) == 0, p.output()
        sub.undeclare()
    answered: dict[int, tuple[int, int]] = {}  # frame seq -> (stamp, received)
    for recv_ns, payload in estimates:
        e = decode(payload, SlipEstimate)
        answered[e.frame_seq] = (e.stamp_ns, recv_ns)
    rows: list[Step] = []
    for rate_s, first_s, last_s in steps:
        rate, first, last = float(rate_s), int(first_s), int(last_s)
        got = [answered[s] for s in range(first, last + 1) if s in answered]
        lat_ms = np.array([r - st for st, r in got], dtype=np.float64) / 1e6
        p90 = float(np.percentile(lat_ms, 90)) if len(lat_ms) else float("nan")
        row: Step = {
            "rate_hz": rate, "sent": last - first + 1, "answered": len(got),
            "estimate_p50_ms": float(np.percentile(lat_ms, 50)) if len(lat_ms) else float("nan"),
            "estimate_p90_ms": p90,
            "kept": len(got) == last - first + 1 and p90 < KEPT_LATENCY_MS,
            "estimator_cpu_cores": float("nan"),
            "estimator_cpu_per_frame_ms": float("nan"),
        }
        if got:
            with contextlib.suppress(ValueError):  # a step too short for two samples
                wall_s, cpu = sampler.between(got[0][0], got[-1][0])
                row["estimator_cpu_cores"] = sum(cpu.values()) / wall_s
                row["estimator_cpu_per_frame_ms"] = 1e3 * sum(cpu.values()) / (wall_s * rate)
        rows.append(row)
    kept = [r["rate_hz"] for r in rows if r["kept"]]
    # the CPU one more frame costs, from the first two steps: what the wrench's 500 Hz and
    # the status timer cost whatever the frame rate cancels out
    marginal = float("nan")
    if len(rows) > 1:
        c0, c1 = rows[0]["estimator_cpu_cores"], rows[1]["estimator_cpu_cores"]
        marginal = 1e3 * (c1 - c0) / (rows[1]["rate_hz"] - rows[0]["rate_hz"])
    return {"steps": rows, "highest_kept_hz": max(kept) if kept else None, "marginal_cpu_per_frame_ms": marginal}


def _exponent(a: float, b: float, pixels_a: int, pixels_b: int) -> float:
    return math.log(b / a) / math.log(pixels_b / pixels_a) if a > 0 and b > 0 else float("nan")


@pytest.mark.bench
@pytest.mark.timeout(900)
def test_estimator_growth_with_pixels(tmp_path: Path) -> None:
    manager = ProcessManager(tmp_path)
    sizes: list[Size] = []
    try:
        for scale in SCALES:
            med, p99, cpu_med = analysis_ms(scale)
            run = estimator_steps(manager, tmp_path, scale)
            sizes.append({"width": 320 * scale, "height": 240 * scale, "pixels": 76_800 * scale * scale,
                          "analysis_median_ms": med, "analysis_p99_ms": p99, "analysis_cpu_median_ms": cpu_med,
                          **run})
    finally:
        for p in manager.started:
            p.kill()
    print()
    print(f"the estimator at three sizes: analysis (analyze_contact + eccentricity, one core, {ANALYSIS_FRAMES} "
          f"frames); the estimator process fed steps of {', '.join(f'{r:g}' for r in RATES_HZ)} fps, {STEP_S:g} s "
          f"each (kept: every frame answered, estimate p90 < {KEPT_LATENCY_MS:g} ms)")
    for s in sizes:
        steps = s["steps"]
        assert isinstance(steps, list)
        cpu30 = steps[0].get("estimator_cpu_per_frame_ms", float("nan"))
        print(f"  {s['width']:4d}x{s['height']:<4d}: analysis median {s['analysis_median_ms']:.3f} ms p99 "
              f"{s['analysis_p99_ms']:.3f} ms, CPU median {s['analysis_cpu_median_ms']:.3f} ms | estimator CPU {cpu30:.2f} ms/frame at {steps[0]['rate_hz']:g} fps, "
              f"{s['marginal_cpu_per_frame_ms']:.2f} ms a frame more (steps 1-2) | "
              f"highest kept {s['highest_kept_hz']} fps")
        for r in steps:
            print(f"      {r['rate_hz']:5g} fps: {r['answered']}/{r['sent']} answered, estimate p50 "
                  f"{r['estimate_p50_ms']:.2f} p90 {r['estimate_p90_ms']:.2f} ms, CPU "
                  f"{r.get('estimator_cpu_per_frame_ms', float('nan')):.2f} ms/frame, {'kept' if r['kept'] else 'NOT kept'}")
    growth = {}
    for a, b in zip(sizes, sizes[1:], strict=False):
        label = f"{a['width']}x{a['height']}->{b['width']}x{b['height']}"
        steps_a, steps_b = a["steps"], b["steps"]
        assert isinstance(steps_a, list) and isinstance(steps_b, list)
        growth[label] = {
            "analysis_exponent": _exponent(a["analysis_median_ms"], b["analysis_median_ms"], a["pixels"], b["pixels"]),
            "analysis_cpu_exponent": _exponent(a["analysis_cpu_median_ms"], b["analysis_cpu_median_ms"],
                                               a["pixels"], b["pixels"]),
            "cpu_exponent": _exponent(steps_a[0].get("estimator_cpu_per_frame_ms", float("nan")),
                                      steps_b[0].get("estimator_cpu_per_frame_ms", float("nan")),
                                      a["pixels"], b["pixels"]),
            "marginal_cpu_exponent": _exponent(a["marginal_cpu_per_frame_ms"], b["marginal_cpu_per_frame_ms"],
                                               a["pixels"], b["pixels"]),
        }
        g = growth[label]
        print(f"  {label}: cost ~ pixels^k, analysis k = {g['analysis_exponent']:.2f} (CPU time "
              f"k = {g['analysis_cpu_exponent']:.2f}), "
              f"estimator CPU at the first rate k = {g['cpu_exponent']:.2f}, per frame more "
              f"k = {g['marginal_cpu_exponent']:.2f}")
    path = results.record("growth", {"rates_hz": RATES_HZ, "step_s": STEP_S, "kept_latency_ms": KEPT_LATENCY_MS,
                                     "sizes": sizes, "growth": growth})
    print(f"  written to {path}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Speed of the contact-image analysis plus the slip estimation, per frame, one core.

For 320x240 and 640x480 mono8 frames (contact radius 45 and 90 px, noise sigma 2,
the contact offset by a varying load), each method: >= 1000 frames of
analyze_contact + eccentricity against a registered template + estimate_slip.
Prints the median, the 99th percentile and the frame rate the median allows, and
the analysis alone. OpenCV is held to one thread (``cv2.setNumThreads(1)``) so
the figures are for one core. Run: ``.venv/bin/python -m pytest -s -m bench bench/test_vision.py``.
"""

from __future__ import annotations

import contextlib
import math
import time

import cv2
import numpy as np
import pytest

from common.estimation import estimate_slip
from common.physics import Finger
from common.render import render_contact
from common.tuning import CPU_DMA_LATENCY, CpuLatencyRequest, cpu_latency_request_allowed
from common.vision import Method, Template, analyze_contact

FRAMES = 1500
WARMUP = 50
POOL = 64
PIXELS_PER_M = 3500.0
FINGER = Finger()
SIZES = ((320, 240, 45.0), (640, 480, 90.0))


def _pool(width: int, height: int, radius_px: float) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    frames = []
    for i in range(POOL):
        delta = 0.3 * radius_px * i / POOL
        theta = 2.0 * math.pi * i / POOL
        frames.append(
            render_contact(
                width,
                height,
                radius_px=radius_px,
                offset_px=(delta * math.cos(theta), delta * math.sin(theta)),
                noise_sigma=2.0,
                rng=rng,
            )
        )
    return frames


@pytest.mark.bench
@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h, _ in SIZES])
@pytest.mark.parametrize("method", ["binary", "subpixel"])
def test_analysis_speed(size: tuple[int, int, float], method: Method) -> None:
    width, height, radius_px = size
    frames = _pool(width, height, radius_px)
    tmpl = Template.from_frames(
        [
            render_contact(width, height, radius_px=radius_px, noise_sigma=2.0, rng=s)
            for s in range(10)
        ],
        method=method,
    )
    total, analysis = [], []
    valid = 0
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for i in range(FRAMES + WARMUP):
            img = frames[i % POOL]
            t0 = time.perf_counter_ns()
            m = analyze_contact(img, method=method)
            t1 = time.perf_counter_ns()
            ex, ey = tmpl.eccentricity(m)
            res = estimate_slip(ex, ey, m.contact_radius_px / PIXELS_PER_M, 1.0, FINGER)
            t2 = time.perf_counter_ns()
            if i >= WARMUP:
                analysis.append(t1 - t0)
                total.append(t2 - t0)
                valid += res.valid
    finally:
        cv2.setNumThreads(threads)
    tot = np.asarray(total) / 1e6
    ana = np.asarray(analysis) / 1e6
    med = float(np.median(tot))
    print()
    print(
        f"{width}x{height} {method:8s}: analysis+estimation median {med:.3f} ms, "
        f"p99 {np.percentile(tot, 99):.3f} ms, {1000.0 / med:.0f} fps | analysis alone median "
        f"{np.median(ana):.3f} ms, p99 {np.percentile(ana, 99):.3f} ms ({len(tot)} frames)"
    )
    assert len(tot) == FRAMES and valid > 0


IDLE_S = 1 / 30  # a 30 fps camera's frame period
IDLE_FRAMES = 200


def _after_idle_ms(frames: list[np.ndarray], method: Method, latency_us: int | None) -> np.ndarray:
    """Analysis + estimation of one frame after IDLE_S of sleep, as a service sees it
    at 30 fps; with ``latency_us`` a CPU latency request is held meanwhile."""
    out = []
    with contextlib.ExitStack() as stack:
        if latency_us is not None:
            stack.enter_context(CpuLatencyRequest(latency_us))
        for i in range(IDLE_FRAMES + 10):
            time.sleep(IDLE_S)
            t0 = time.perf_counter_ns()
            m = analyze_contact(frames[i % POOL], method=method)
            estimate_slip(0.0, 0.0, m.contact_radius_px / PIXELS_PER_M, 1.0, FINGER)
            out.append(time.perf_counter_ns() - t0)
    return np.asarray(out[10:]) / 1e6


@pytest.mark.bench
@pytest.mark.skipif(not cpu_latency_request_allowed(), reason=f"{CPU_DMA_LATENCY} not writable (needs root)")
def test_analysis_after_idle_with_and_without_a_cpu_latency_request() -> None:
    """A CPU woken from a deep idle state runs the analysis with cold caches: the
    figures behind common.tuning's --cpu-dma-latency-us."""
    frames = _pool(320, 240, 45.0)
    print()
    methods: tuple[Method, ...] = ("subpixel", "binary")
    for method in methods:
        hot = []
        for i in range(IDLE_FRAMES):
            t0 = time.perf_counter_ns()
            analyze_contact(frames[i % POOL], method=method)
            hot.append(time.perf_counter_ns() - t0)
        idle = _after_idle_ms(frames, method, None)
        held = _after_idle_ms(frames, method, 0)
        hot_ms = np.asarray(hot[10:]) / 1e6
        print(f"320x240 {method:8s} after {IDLE_S * 1e3:.0f} ms idle: median {np.median(idle):.3f} ms, p99 "
              f"{np.percentile(idle, 99):.3f} ms | with --cpu-dma-latency-us 0: median {np.median(held):.3f} ms, "
              f"p99 {np.percentile(held, 99):.3f} ms | back to back (analysis alone): median "
              f"{np.median(hot_ms):.3f} ms ({IDLE_FRAMES} frames each)")
        assert len(idle) == len(held) == IDLE_FRAMES

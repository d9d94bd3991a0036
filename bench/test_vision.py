"""Speed of the contact-image analysis plus the slip estimation, per frame, one core.

For 320x240 and 640x480 mono8 frames (contact radius 45 and 90 px, noise sigma 2,
the contact offset by a varying load), each method: >= 1000 frames of
analyze_contact + eccentricity against a registered template + estimate_slip.
Prints the median, the 99th percentile and the frame rate the median allows, and
the analysis alone. OpenCV is held to one thread (``cv2.setNumThreads(1)``) so
the figures are for one core. Run: ``.venv/bin/python -m pytest -s -m bench bench/test_vision.py``.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

from common.estimation import estimate_slip
from common.physics import Finger
from common.render import render_contact
from common.vision import Template, analyze_contact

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
def test_analysis_speed(size: tuple[int, int, float], method: str) -> None:
    width, height, radius_px = size
    frames = _pool(width, height, radius_px)
    tmpl = Template.from_frames(
        [
            render_contact(width, height, radius_px=radius_px, noise_sigma=2.0, rng=s)
            for s in range(10)
        ],
        method=method,  # type: ignore[arg-type]
    )
    total, analysis = [], []
    valid = 0
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for i in range(FRAMES + WARMUP):
            img = frames[i % POOL]
            t0 = time.perf_counter_ns()
            m = analyze_contact(img, method=method)  # type: ignore[arg-type]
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

"""A rendered loading sequence shared by the pipeline tests: frames on disk, a load
profile of time, and the truth at each frame.

Grip fixed at 8 N, mu 0.5 (a = 12.3 mm = 43 px at 3500 px/m). Ten neutral frames
for the template, then phi ramps 0 -> 0.7 over 2 s, holds, and falls to 0.1.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from common.physics import Finger, contact_radius_m, displacement_m
from common.render import render_contact

FPS = 30.0
GRIP_N = 8.0
MU = 0.5
NEUTRAL_FRAMES = 10
PPM = 3500.0
FINGER = Finger()
T_NEUTRAL_S = NEUTRAL_FRAMES / FPS


def phi_at(t_s: float) -> float:
    """The true phi at ``t_s`` seconds after the first frame."""
    t = t_s - T_NEUTRAL_S
    if t <= 0:
        return 0.0
    if t < 2.0:
        return 0.7 * t / 2.0
    if t < 2.5:
        return 0.7
    if t < 4.0:
        return 0.7 - 0.6 * (t - 2.5) / 1.5
    return 0.1


def load_n(t_s: float) -> float:
    """Tangential load (along +y) at ``t_s``, N."""
    return phi_at(t_s) * MU * GRIP_N


def n_frames(duration_s: float = 4.6) -> int:
    return int(round((T_NEUTRAL_S + duration_s) * FPS))


def render_frame(k: int, seed: int = 0) -> np.ndarray:
    phi = phi_at(k / FPS)
    a_px = contact_radius_m(GRIP_N, FINGER) * PPM
    delta_px = displacement_m(phi, MU, GRIP_N, FINGER) * PPM if phi > 0 else 0.0
    rng = np.random.default_rng(seed * 100_003 + k)
    return render_contact(radius_px=a_px, offset_px=(0.0, delta_px), noise_sigma=2.0,
                          blur_sigma_px=0.7, rng=rng)


def write_frames(folder: Path, count: int | None = None) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(count or n_frames()):
        path = folder / f"frame_{k:05d}.png"
        cv2.imwrite(str(path), render_frame(k))
        paths.append(path)
    return paths


def wrench_force(t_s: float) -> tuple[float, float, float]:
    return (0.0, load_n(t_s), -GRIP_N)


def finite(x: float) -> bool:
    return isinstance(x, float) and math.isfinite(x)

"""The compiled sub-pixel pass (common.subpixel) against its numpy formulation.

``_reference`` is the method as it was first written with OpenCV morphology and
numpy arrays (erode and dilate with square kernels, plane fits over the masks,
a coverage map, the dot's aperture, the separable split). The compiled pass
reads its masks off chessboard distances and sums in its own order; the reference
here is in float64 like it (the first map was float32), so on rendered contacts
the two agree to rounding.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common import subpixel, vision
from common.render import render_contact

BAND = 3

#: what both passes take: the grey levels around the contact, its segmentation, the
#: box's offset in them, the dot's centroid and the dot's box (x, y, w, h)
Crop = tuple[np.ndarray, vision._Segmentation, int, int, tuple[float, float], tuple[int, int, int, int]]


def _square(size: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))


def _erode(mask: np.ndarray, size: int) -> np.ndarray:
    return np.asarray(cv2.erode(mask, _square(size)), dtype=np.uint8)


def _dilate(mask: np.ndarray, size: int) -> np.ndarray:
    return np.asarray(cv2.dilate(mask, _square(size)), dtype=np.uint8)


def _plane(g: np.ndarray, mask: np.ndarray) -> tuple[float, float, float]:
    iy, ix = np.nonzero(mask)
    a = np.column_stack([np.ones(len(ix)), ix, iy]).astype(np.float64)
    coef, *_ = np.linalg.lstsq(a, g[iy, ix].astype(np.float64), rcond=None)
    return float(coef[0]), float(coef[1]), float(coef[2])


def _crop(image: np.ndarray, grey: np.ndarray | None = None) -> Crop | None:
    """Segment like common.vision and return what both passes take (None: no dot)."""
    seg = image
    grey = image if grey is None else grey
    sg = vision._segment(seg, "auto", 5, 30.0, 50)
    dot = vision._find_dot(sg.holes, 3)
    if dot is None:
        return None
    bx, by, bw, bh = sg.box
    margin = BAND + 4
    h, w = seg.shape
    x0, y0 = max(0, bx - margin), max(0, by - margin)
    x1, y1 = min(w, bx + bw + margin), min(h, by + bh + margin)
    (dx, dy), (hx, hy, hw, hh) = dot
    ox, oy = bx - x0, by - y0
    g = np.ascontiguousarray(grey[y0:y1, x0:x1], dtype=np.float32)
    return g, sg, ox, oy, (dx + ox, dy + oy), (hx + ox, hy + oy, hw, hh)


def _reference(
    g: np.ndarray, sg: vision._Segmentation, ox: int, oy: int, dot: tuple[float, float],
    hole: tuple[int, int, int, int],
) -> dict[str, Any]:
    ch, cw = g.shape
    bh, bw = sg.filled.shape
    filled = np.zeros((ch, cw), np.uint8)
    filled[oy : oy + bh, ox : ox + bw] = sg.filled
    k = 2 * BAND + 1
    interior, outer = _erode(filled, k), _dilate(filled, k)
    inner_ring = interior - _erode(interior, 5)
    outer_ring = _dilate(outer, 5) - outer
    inside = _erode(filled, 3)
    zone = np.zeros_like(filled)
    zone[oy : oy + bh, ox : ox + bw] = sg.holes
    zone = _dilate(zone, 5) & inside
    fg, bg = _plane(g, inner_ring & (1 - zone)), _plane(g, outer_ring)
    xs, ys = np.arange(cw, dtype=np.float64), np.arange(ch, dtype=np.float64)
    bg_map = bg[0] + bg[1] * xs[None, :] + bg[2] * ys[:, None]
    span = (fg[0] - bg[0]) + (fg[1] - bg[1]) * xs[None, :] + (fg[2] - bg[2]) * ys[:, None]
    band = (outer - interior).astype(bool)
    cov = np.where(band, (g - bg_map) / span, interior.astype(np.float64))
    cov[zone.astype(bool)] = 1.0
    # the dot: darkness below the contact plane around the hole, two re-centrings
    hx, hy, hw, hh = hole
    pad = vision._DOT_PAD_PX
    wx0, wy0, wx1, wy1 = max(0, hx - pad), max(0, hy - pad), min(cw, hx + hw + pad), min(ch, hy + hh + pad)
    wxs, wys = xs[wx0:wx1], ys[wy0:wy1]
    fg_win = fg[0] + fg[1] * wxs[None, :] + fg[2] * wys[:, None]
    dark = (fg_win - g[wy0:wy1, wx0:wx1]) * inside[wy0:wy1, wx0:wx1]
    dot_x, dot_y = float((dark.sum(axis=0) @ wxs) / dark.sum()), float((dark.sum(axis=1) @ wys) / dark.sum())
    aperture = max(hw, hh) / 2.0 + vision._DOT_APERTURE_PX
    for _ in range(vision._DOT_ITERATIONS):
        dist = np.hypot((wxs - dot_x)[None, :], (wys - dot_y)[:, None])
        weighted = dark * np.clip(aperture + 0.5 - dist, 0.0, 1.0)
        dot_x = float((weighted.sum(axis=0) @ wxs) / weighted.sum())
        dot_y = float((weighted.sum(axis=1) @ wys) / weighted.sum())
    fr, fd = np.clip(xs + 0.5 - dot_x, 0.0, 1.0), np.clip(ys + 0.5 - dot_y, 0.0, 1.0)
    q = (
        float((1 - fd) @ cov @ fr),
        float((1 - fd) @ cov @ (1 - fr)),
        float(fd @ cov @ (1 - fr)),
        float(fd @ cov @ fr),
    )
    return {"fg": fg, "bg": bg, "q": q, "sum_x": float(cov.sum(axis=0) @ xs),
            "sum_y": float(cov.sum(axis=1) @ ys), "dot": (dot_x, dot_y)}


def _compiled(
    g: np.ndarray, sg: vision._Segmentation, ox: int, oy: int, dot: tuple[float, float],
    hole: tuple[int, int, int, int],
) -> np.ndarray:
    return subpixel.measure(g, sg.filled, sg.holes, ox, oy, BAND, *hole, *dot, vision._DOT_PAD_PX,
                            vision._DOT_APERTURE_PX, vision._DOT_ITERATIONS)


def _agree(args: Crop) -> None:
    r = _compiled(*args)
    ref = _reference(*args)
    assert r[0] == 0
    area = sum(ref["q"])
    assert r[7:11] == pytest.approx(ref["q"], abs=1e-9 * area)
    assert (r[11], r[12]) == pytest.approx((ref["sum_x"], ref["sum_y"]), rel=1e-9)
    assert tuple(r[1:4]) == pytest.approx(ref["fg"], rel=1e-7, abs=1e-7)
    assert tuple(r[4:7]) == pytest.approx(ref["bg"], rel=1e-7, abs=1e-7)
    assert (r[13], r[14]) == pytest.approx(ref["dot"], abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(15.0, 70.0),
    ox=st.floats(-0.45, 0.45),
    oy=st.floats(-0.45, 0.45),
    noise=st.sampled_from([0.0, 2.0, 6.0]),
    blur=st.sampled_from([0.0, 0.8, 1.5]),
    gx=st.floats(-0.2, 0.2),
    dot_r=st.floats(3.0, 6.0),
    seed=st.integers(0, 2**31),
)
def test_matches_the_numpy_formulation(a, ox, oy, noise, blur, gx, dot_r, seed) -> None:
    size = math.ceil(3.0 * a + 60.0)
    image = render_contact(width=size, height=size, radius_px=a, dot_px=(size / 2 + 1.3, size / 2 - 0.7),
                           offset_px=(ox * a, oy * a), dot_radius_px=dot_r, noise_sigma=noise,
                           blur_sigma_px=blur, gradient=(gx, -gx / 2), background_level=40.0, rng=seed)
    args = _crop(image)
    assume(args is not None)  # a small dot under blur and noise may not survive the median
    assert args is not None
    _agree(args)


def test_matches_on_a_template_mean() -> None:
    frames = [render_contact(radius_px=45.0, noise_sigma=2.0, rng=i) for i in range(10)]
    mean = np.mean(np.stack(frames).astype(np.float64), axis=0).astype(np.float32)
    args = _crop(np.clip(np.rint(mean), 0, 255).astype(np.uint8), mean)
    assert args is not None
    _agree(args)


def _distance_to_zero(mask: np.ndarray) -> np.ndarray:
    """By brute force: chessboard distance from each pixel to the nearest 0 of mask."""
    far = 1 << 14
    zeros = np.argwhere(mask == 0)
    out = np.full(mask.shape, far, np.int64)
    for (y, x), _ in np.ndenumerate(mask):
        if len(zeros):
            out[y, x] = int(np.max(np.abs(zeros - (y, x)), axis=1).min())
    return out


@settings(max_examples=60, deadline=None)
@given(shape=st.tuples(st.integers(1, 40), st.integers(1, 40)), fill=st.floats(0.0, 1.0), seed=st.integers(0, 2**31))
def test_chessboard_distance_is_exact(shape, fill, seed) -> None:
    mask = (np.random.default_rng(seed).random(shape) < fill).astype(np.uint8)
    far = 1 << 14
    d0 = np.full((shape[0] + 2, shape[1] + 2), far, np.int32)  # a far border all round
    d1 = d0.copy()
    d0[1:-1, 1:-1] = np.where(mask != 0, far, 0)
    d1[1:-1, 1:-1] = np.where(mask != 0, 0, far)
    subpixel._chessboard(d0, d1)
    assert np.array_equal(d0[1:-1, 1:-1], _distance_to_zero(mask))
    assert np.array_equal(d1[1:-1, 1:-1], _distance_to_zero(1 - mask))


def test_too_few_background_pixels_is_reported() -> None:
    # a crop with no room outside the contact: the background plane cannot be fitted
    filled = np.ones((30, 30), np.uint8)
    holes = np.zeros((30, 30), np.uint8)
    holes[14:17, 14:17] = 1
    g = np.full((30, 30), 200.0, np.float32)
    r = subpixel.measure(g, filled, holes, 0, 0, BAND, 14, 14, 3, 3, 15.0, 15.0, 4, 2.0, 2)
    assert r[0] == subpixel.FIT_FAILED

"""The sub-pixel measurement of a segmented contact, compiled (numba): ``measure``.

``common.vision`` segments the contact with OpenCV (median, threshold, outline,
holes filled); what follows, for the sub-pixel method, is a pass over the crop
around it: the edge band, the two grey-level planes, the coverage, the dot's
centroid and the quadrant split (see the ``common.vision`` docstring for the
method). Written as numpy, that pass was some forty array operations of a few
microseconds each, about 0.22 ms at 320x240; here it is one compiled call of
about 0.08 ms, in float64 throughout (``bench/test_vision.py`` times the whole
analysis). A frame that comes after 33 ms of idle finds cold caches, and one
call suffers less from that than forty.
``tests/common/test_subpixel.py`` checks it against the numpy formulation.

The masks of the method are morphology with square kernels, which this pass
reads off two chessboard distances instead: ``d0``, from a pixel of the filled
contact to the nearest pixel outside it, and ``d1``, from a pixel outside to
the nearest contact pixel (0 on the other side; no pixel beyond the crop
counts, as for OpenCV's default erode and dilate borders). With b the band's
half-width, erode by a (2r + 1) square keeps d0 > r and dilate keeps d1 <= r:

    interior   d0 > b                 band        d0 <= b and d1 <= b
    inner ring b < d0 <= b + 2        outer ring  b < d1 <= b + 2
    inside     d0 > 1                 dot zone    within 2 of a hole, and inside

Compiled at import for the one signature used (about 2 s the first time; the
machine code is cached beside this file, or in ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["FIT_FAILED", "measure"]

#: ``measure``'s first value when a grey-level plane has too few pixels to fit
FIT_FAILED = 1.0
_FAR = 1 << 14  # farther than any crop


@njit("void(int32[:, ::1], int32[:, ::1])", cache=True, nogil=True)
def _chessboard(d0: np.ndarray, d1: np.ndarray) -> None:  # pragma: no cover - compiled
    """In place, over both arrays: each non-zero entry becomes its chessboard distance
    to the nearest zero. Two passes of the 8-neighbour chamfer with unit steps, which
    is exact for this metric. The outermost rows and columns are a border, left as
    they are (set them far: no zero lies beyond the crop)."""
    ch, cw = d0.shape
    for y in range(1, ch - 1):
        # row views, and the pixel to the left carried in a local: half the loads
        up0, row0, up1, row1 = d0[y - 1], d0[y], d1[y - 1], d1[y]
        left0, left1 = row0[0], row1[0]
        for x in range(1, cw - 1):
            left0 = min(row0[x], min(min(left0, up0[x - 1]), min(up0[x], up0[x + 1])) + 1)
            row0[x] = left0
            left1 = min(row1[x], min(min(left1, up1[x - 1]), min(up1[x], up1[x + 1])) + 1)
            row1[x] = left1
    for y in range(ch - 2, 0, -1):
        down0, row0, down1, row1 = d0[y + 1], d0[y], d1[y + 1], d1[y]
        right0, right1 = row0[cw - 1], row1[cw - 1]
        for x in range(cw - 2, 0, -1):
            right0 = min(row0[x], min(min(right0, down0[x + 1]), min(down0[x], down0[x - 1])) + 1)
            row0[x] = right0
            right1 = min(row1[x], min(min(right1, down1[x + 1]), min(down1[x], down1[x - 1])) + 1)
            row1[x] = right1


@njit("UniTuple(float64, 4)(float64[::1], float64, float64)", cache=True, nogil=True)
def _plane(sums: np.ndarray, xc: float, yc: float) -> tuple[float, float, float, float]:  # pragma: no cover
    """The plane I = c0 + c1 x + c2 y from ``measure``'s sums about (xc, yc): (c0, c1,
    c2, 1.0), or a last value of 0.0 with fewer than 10 pixels or a degenerate layout."""
    n = sums[0]
    if n < 10:
        return 0.0, 0.0, 0.0, 0.0
    sx, sy, sv = sums[1], sums[2], sums[3]
    # moments about the means
    sxx, syy, sxy = sums[4] - sx * sx / n, sums[5] - sy * sy / n, sums[6] - sx * sy / n
    sxv, syv = sums[7] - sx * sv / n, sums[8] - sy * sv / n
    det = sxx * syy - sxy * sxy
    if det <= 1e-9 * max(sxx * syy, 1.0):
        return 0.0, 0.0, 0.0, 0.0
    c1 = (syy * sxv - sxy * syv) / det
    c2 = (sxx * syv - sxy * sxv) / det
    return sv / n - c1 * (sx / n + xc) - c2 * (sy / n + yc), c1, c2, 1.0


@njit(
    "float64[::1](float32[:, ::1], uint8[:, ::1], uint8[:, ::1], int64, int64, int64, "
    "int64, int64, int64, int64, float64, float64, int64, float64, int64)",
    cache=True,
    nogil=True,
)
def measure(  # pragma: no cover - compiled
    g: np.ndarray,
    filled: np.ndarray,
    holes: np.ndarray,
    ox: int,
    oy: int,
    band: int,
    hx: int,
    hy: int,
    hw: int,
    hh: int,
    dot_x: float,
    dot_y: float,
    pad: int,
    aperture_extra_px: float,
    iterations: int,
) -> np.ndarray:
    """The sub-pixel measurement over a crop C (all positions in C's pixels).

    Args:
        g: the crop's grey levels, float32 (ch, cw).
        filled, holes: the contact with its holes filled, and the holes, 0/1 over
            the contact's box, which lies at (ox, oy) in C.
        band: the edge band's half-width, px.
        hx, hy, hw, hh: the dot's hole box; dot_x, dot_y: its centroid (the start).
        pad, aperture_extra_px, iterations: the dot's window margin, its round
            aperture's radius beyond the hole's half-size, and the re-centrings.

    Returns:
        float64[16]: status (0, or FIT_FAILED and the rest undefined), the contact
        plane (c0, cx, cy), the background plane (c0, cx, cy), S1..S4, the sums
        of coverage times x and times y, the dot (x, y), and the lowest
        contact-minus-background span at C's corners.
    """
    out = np.zeros(16)
    ch, cw = g.shape
    bh, bw = filled.shape
    # with a border of one far pixel all round, so the passes need no bounds checks
    e0 = np.full((ch + 2, cw + 2), _FAR, np.int32)
    e1 = np.full((ch + 2, cw + 2), _FAR, np.int32)
    e0[1:-1, 1:-1] = 0
    for y in range(bh):
        for x in range(bw):
            if filled[y, x] != 0:
                e0[y + oy + 1, x + ox + 1] = _FAR
                e1[y + oy + 1, x + ox + 1] = 0
    _chessboard(e0, e1)
    d0, d1 = e0[1:-1, 1:-1], e1[1:-1, 1:-1]

    # the dot zone, over the hole's box grown by 2: counted as contact
    zx0, zy0 = max(hx - 2, 0), max(hy - 2, 0)
    zx1, zy1 = min(hx + hw + 2, cw), min(hy + hh + 2, ch)
    zone = np.zeros((ch, cw), np.bool_)
    for y in range(hy, hy + hh):
        for x in range(hx, hx + hw):
            if holes[y - oy, x - ox] != 0:
                for yy in range(max(y - 2, zy0), min(y + 3, zy1)):
                    for xx in range(max(x - 2, zx0), min(x + 3, zx1)):
                        if d0[yy, xx] > 1:
                            zone[yy, xx] = True

    # least-squares planes I = c0 + c1 x + c2 y: the contact's on the inner ring
    # without the dot zone, the background's on the outer ring. One pass of sums
    # about the crop's centre (well conditioned: |x|, |y| < 100), then the moments
    # about the means.
    xc, yc = 0.5 * (cw - 1), 0.5 * (ch - 1)
    sums = np.zeros((2, 9))  # per plane (0 contact, 1 background): n, x, y, v, xx, yy, xy, xv, yv
    for y in range(ch):
        row0, row1, grow, zrow = d0[y], d1[y], g[y], zone[y]
        w = y - yc
        for x in range(cw):
            if band < row0[x] <= band + 2 and not zrow[x]:
                k = 0
            elif band < row1[x] <= band + 2:
                k = 1
            else:
                continue
            u, v = x - xc, np.float64(grow[x])
            acc = sums[k]
            acc[0] += 1.0
            acc[1] += u
            acc[2] += w
            acc[3] += v
            acc[4] += u * u
            acc[5] += w * w
            acc[6] += u * w
            acc[7] += u * v
            acc[8] += w * v
    f0, f1, f2, f_ok = _plane(sums[0], xc, yc)
    b0, b1, b2, b_ok = _plane(sums[1], xc, yc)
    if not (f_ok and b_ok):
        out[0] = FIT_FAILED
        return out
    s0, s1, s2 = f0 - b0, f1 - b1, f2 - b2
    lowest = min(s0, s0 + s1 * (cw - 1), s0 + s2 * (ch - 1), s0 + s1 * (cw - 1) + s2 * (ch - 1))

    # the dot: centroid of the darkness below the contact plane around the hole
    # (inside pixels only), then re-centred through a round aperture
    wx0, wy0 = max(0, hx - pad), max(0, hy - pad)
    wx1, wy1 = min(cw, hx + hw + pad), min(ch, hy + hh + pad)
    dark = np.zeros((wy1 - wy0, wx1 - wx0))
    total = mx = my = 0.0
    for y in range(wy0, wy1):
        for x in range(wx0, wx1):
            if d0[y, x] > 1:
                v = (f0 + f1 * x + f2 * y) - g[y, x]
                dark[y - wy0, x - wx0] = v
                total += v
                mx += v * x
                my += v * y
    if total > 0:
        dot_x, dot_y = mx / total, my / total
        aperture_px = max(hw, hh) / 2.0 + aperture_extra_px
        for _ in range(iterations):
            total = mx = my = 0.0
            for y in range(wy0, wy1):
                for x in range(wx0, wx1):
                    # a one-pixel ramp across the rim: the centroid moves smoothly
                    r = np.sqrt((x - dot_x) ** 2 + (y - dot_y) ** 2)
                    v = dark[y - wy0, x - wx0] * min(max(aperture_px + 0.5 - r, 0.0), 1.0)
                    total += v
                    mx += v * x
                    my += v * y
            if total <= 0:
                break
            dot_x, dot_y = mx / total, my / total

    # coverage: 1 inside (and on the dot zone), (I - B) / (C - B) in the band; each
    # pixel split by the lines through the dot in proportion (separable in x and y)
    q1 = q2 = q3 = q4 = sum_x = sum_y = 0.0
    for y in range(ch):
        fd = min(max(y + 0.5 - dot_y, 0.0), 1.0)
        row0, row1, grow, zrow = d0[y], d1[y], g[y], zone[y]
        b_row, s_row = b0 + b2 * y, s0 + s2 * y
        row = right = row_x = 0.0
        for x in range(cw):
            if zrow[x] or row0[x] > band:
                c = 1.0
            elif row1[x] <= band:
                c = (grow[x] - (b_row + b1 * x)) / (s_row + s1 * x)
            else:
                continue
            row += c
            right += c * min(max(x + 0.5 - dot_x, 0.0), 1.0)
            row_x += c * x
        left = row - right
        q1 += (1.0 - fd) * right
        q2 += (1.0 - fd) * left
        q3 += fd * left
        q4 += fd * right
        sum_x += row_x
        sum_y += row * y
    out[1], out[2], out[3], out[4], out[5], out[6] = f0, f1, f2, b0, b1, b2
    out[7], out[8], out[9], out[10] = q1, q2, q3, q4
    out[11], out[12], out[13], out[14], out[15] = sum_x, sum_y, dot_x, dot_y, lowest
    return out

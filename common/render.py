"""Synthetic contact images: what the camera sees through the plate.

A bright disc (the contact of the finger on the plate, lit by the LED) on a dark
background, with a dark dot (the feature point drawn on the finger's apex).
Edges are area-weighted with the exact pixel coverage of the disc, so the
rendered image carries the sub-pixel geometry the eccentricity measures.

Pixel convention (the one OpenCV uses): pixel (column i, row j) is the unit
square centred on (x, y) = (i, j), x to the right, y down. The image centre of
a W x H image is ((W - 1) / 2, (H - 1) / 2).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["disc_coverage", "render_contact"]


def _primitive(t: np.ndarray, r: float) -> np.ndarray:
    """F(t) = integral_0^t sqrt(r^2 - s^2) ds for 0 <= t <= r (px^2)."""
    return 0.5 * (t * np.sqrt(np.maximum(r * r - t * t, 0.0)) + r * r * np.arcsin(t / r))


def disc_coverage(
    radius_px: float,
    centre_px: tuple[float, float],
    x0: int,
    y0: int,
    width: int,
    height: int,
) -> np.ndarray:
    """Exact fraction of each pixel covered by a disc, over a window of pixels.

    The window is the pixels with columns x0 .. x0 + width - 1 and rows
    y0 .. y0 + height - 1. The coverage is exact (closed form, no sampling): with
    the disc centred at the origin, the oriented area of disc n [0, x] x [0, y]
    is sign(x) sign(y) P(|x|, |y|), where for the first quadrant
    P(x, y) = x y if x <= x_s(y) = sqrt(r^2 - y^2), else x_s y + F(x) - F(x_s),
    x and y clamped to [0, r]; a pixel's coverage is then the inclusion-exclusion
    of P over its four corners. Every term is a function of x alone or y alone,
    so the 2-D work is one compare, one multiply and a few adds per corner.

    Args:
        radius_px: disc radius in pixels (>= 0).
        centre_px: disc centre (x, y) in pixels.
        x0, y0: first column and row of the window.
        width, height: size of the window in pixels (>= 0).

    Returns:
        float64 array (height, width) of coverages in [0, 1].

    Raises:
        ValueError: negative radius or window size.
    """
    if radius_px < 0 or width < 0 or height < 0:
        raise ValueError(f"radius and window size must be >= 0, got {radius_px}, {width}x{height}")
    r = float(radius_px)
    if r == 0.0 or width == 0 or height == 0:
        return np.zeros((height, width))
    cx, cy = centre_px
    # Pixel corners relative to the centre.
    xs = np.arange(x0, x0 + width + 1, dtype=np.float64) - 0.5 - cx
    ys = np.arange(y0, y0 + height + 1, dtype=np.float64) - 0.5 - cy
    ax = np.minimum(np.abs(xs), r)
    ay = np.minimum(np.abs(ys), r)
    sgn = np.sign(ys)[:, None] * np.sign(xs)[None, :]
    fx = _primitive(ax, r)
    xs_y = np.sqrt(np.maximum(r * r - ay * ay, 0.0))  # where the circle crosses height y
    f_xs = _primitive(xs_y, r)
    inside = ax[None, :] <= xs_y[:, None]
    rect = ay[:, None] * ax[None, :]
    capped = (xs_y * ay - f_xs)[:, None] + fx[None, :]
    p = sgn * np.where(inside, rect, capped)
    cov = p[1:, 1:] - p[:-1, 1:] - p[1:, :-1] + p[:-1, :-1]
    np.clip(cov, 0.0, 1.0, out=cov)
    return cov


def _box(
    centre: tuple[float, float], radius: float, margin: int, width: int, height: int
) -> tuple[int, int, int, int]:
    """Pixel window [x0, x1) x [y0, y1) holding a disc plus a margin, clipped to the image."""
    x0 = max(0, math.floor(centre[0] - radius - 0.5) - margin)
    y0 = max(0, math.floor(centre[1] - radius - 0.5) - margin)
    x1 = min(width, math.ceil(centre[0] + radius + 0.5) + 1 + margin)
    y1 = min(height, math.ceil(centre[1] + radius + 0.5) + 1 + margin)
    return x0, y0, max(x0, x1), max(y0, y1)


def render_contact(
    width: int = 320,
    height: int = 240,
    radius_px: float = 40.0,
    offset_px: tuple[float, float] = (0.0, 0.0),
    dot_px: tuple[float, float] | None = None,
    dot_radius_px: float = 3.5,
    contact_level: float = 200.0,
    background_level: float = 20.0,
    dot_level: float = 30.0,
    blur_sigma_px: float = 0.0,
    noise_sigma: float = 0.0,
    gradient: tuple[float, float] = (0.0, 0.0),
    rng: np.random.Generator | int | None = None,
) -> np.ndarray:
    """Render one mono8 contact image.

    The contact disc has radius ``radius_px`` and its centre at ``dot_px + offset_px``
    (the dot stays stuck to the plate, the contact moves by delta along the
    load). The dot is drawn only where the finger touches the plate (inside the
    contact); where a pixel is partly dot and partly contact, the two coverages
    are multiplied (exact whenever the dot lies inside the contact).

    Args:
        width, height: image size in pixels (> 0).
        radius_px: contact radius a in pixels (>= 0; 0 renders no contact).
        offset_px: (dx, dy) of the contact centre from the dot, pixels.
        dot_px: dot centre (x, y) in pixels; default the image centre.
        dot_radius_px: dot radius in pixels (>= 0; 0 renders no dot). With the
            analyser's 5 x 5 median the dot needs a radius of 2.5 px or more.
        contact_level, background_level, dot_level: grey levels (0-255).
        blur_sigma_px: Gaussian blur (optics), pixels; 0 for none.
        noise_sigma: standard deviation of additive Gaussian noise, grey levels.
        gradient: (gx, gy) additive illumination gradient in grey levels per
            pixel, zero at the image centre.
        rng: a numpy Generator or an integer seed; needed only with noise
            (None then means seed 0, so a call is always deterministic).

    Returns:
        uint8 array (height, width), rounded and clipped to 0..255.

    Raises:
        ValueError: a size, radius, sigma or level out of range.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    if radius_px < 0 or dot_radius_px < 0 or blur_sigma_px < 0 or noise_sigma < 0:
        raise ValueError("radius_px, dot_radius_px, blur_sigma_px and noise_sigma must be >= 0")
    for name, level in (
        ("contact_level", contact_level),
        ("background_level", background_level),
        ("dot_level", dot_level),
    ):
        if not 0.0 <= level <= 255.0:
            raise ValueError(f"{name} must be in 0..255, got {level}")
    if dot_px is None:
        dot_px = ((width - 1) / 2.0, (height - 1) / 2.0)
    centre = (dot_px[0] + offset_px[0], dot_px[1] + offset_px[1])

    img = np.full((height, width), background_level, dtype=np.float32)
    blur_margin = math.ceil(4.0 * blur_sigma_px) + 1 if blur_sigma_px > 0 else 0
    x0, y0, x1, y1 = _box(centre, radius_px, blur_margin, width, height)
    if radius_px > 0 and x1 > x0 and y1 > y0:
        cov = disc_coverage(radius_px, centre, x0, y0, x1 - x0, y1 - y0)
        patch = background_level + (contact_level - background_level) * cov
        if dot_radius_px > 0:
            dx0, dy0, dx1, dy1 = _box(dot_px, dot_radius_px, 0, width, height)
            # Dot window, intersected with the contact window.
            dx0, dy0 = max(dx0, x0), max(dy0, y0)
            dx1, dy1 = min(dx1, x1), min(dy1, y1)
            if dx1 > dx0 and dy1 > dy0:
                dcov = disc_coverage(dot_radius_px, dot_px, dx0, dy0, dx1 - dx0, dy1 - dy0)
                sub = (slice(dy0 - y0, dy1 - y0), slice(dx0 - x0, dx1 - x0))
                patch[sub] += (dot_level - contact_level) * dcov * cov[sub]
        img[y0:y1, x0:x1] = patch
        if blur_sigma_px > 0:
            # Outside the window the image is constant, so blurring the window
            # (with its margin of 4 sigma) is the same as blurring the image.
            img[y0:y1, x0:x1] = cv2.GaussianBlur(
                img[y0:y1, x0:x1], (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE
            )
    gx, gy = gradient
    if gx != 0.0 or gy != 0.0:
        xs = (np.arange(width, dtype=np.float32) - (width - 1) / 2.0) * np.float32(gx)
        ys = (np.arange(height, dtype=np.float32) - (height - 1) / 2.0) * np.float32(gy)
        img += ys[:, None] + xs[None, :]
    if noise_sigma > 0:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng or 0)
        img += gen.standard_normal((height, width), dtype=np.float32) * np.float32(noise_sigma)
    np.rint(img, out=img)
    np.clip(img, 0.0, 255.0, out=img)
    return img.astype(np.uint8)

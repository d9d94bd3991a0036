"""Contact-image analysis: area, quadrant imbalance and dot of the contact (paper section IV).

The camera looks through the plate at the finger: the contact is a bright disc
on a dark background and the feature point (the dot drawn on the finger's
apex) is a dark blob inside it. ``analyze_contact`` follows the paper's steps:
grey, 5 x 5 median, binarise (fixed threshold or Otsu), the largest bright
connected component is the contact, its holes are filled (the dot is a hole),
the dot is the one dark blob inside the contact. The contact is then split into
four quadrants by the vertical and horizontal lines through the dot, numbered
counter-clockwise as seen on screen (image y down):

    S2 | S1        S   = S1 + S2 + S3 + S4                     (eq. 11)
    ---+---        S_x = (S1 + S4) - (S2 + S3)   right - left  (eq. 12)
    S3 | S4        S_y = (S3 + S4) - (S1 + S2)   lower - upper (eq. 13)

and ``eccentricity`` compares a target with the neutral template (eqs. 14-15).

Two methods:
- ``"binary"`` (the paper's): a pixel counts 1 if it is in the filled binary
  contact, and lies in the quadrant that holds its centre (a pixel centre on a
  dividing line counts half to each side); the dot is the centroid of the hole.
- ``"subpixel"``: the binary contact only locates the edge. Pixels deeper than
  ``edge_band_px`` inside count 1; in a band of +-``edge_band_px`` around the
  edge a pixel counts (I - B) / (C - B), its grey level I (before the median,
  which is not linear) between the background level B and the contact level C,
  both fitted as planes (so an illumination gradient is tolerated) to the
  contact interior and to a ring just outside the band. Noise is not clipped,
  so it averages out instead of biasing the area. The dot is the centroid of
  the darkness C - I around the hole, re-centred through a round aperture, and
  a pixel straddling a dividing line is split in proportion (pixel squares,
  dividing lines axis-aligned, so the split is separable in x and y).

For speed the contact is first located on the image shrunk by 2, and the
paper's steps then run on a crop around it (see ``docs/vision.md``, which also
has the measured accuracy and speed of both methods).

Pixel convention: pixel (column i, row j) is the unit square centred on
(x, y) = (i, j), as in OpenCV and ``common.render``. Areas are in px^2,
positions in px.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypedDict, Unpack

import cv2
import numpy as np

from common import subpixel
from common.errors import ConfigError, ContactImageError

__all__ = [
    "ContactMeasurement",
    "Template",
    "analyze_contact",
    "eccentricity",
]

log = logging.getLogger(__name__)

# The dot's centroid: the darkness in the hole's box plus this margin, then
# re-centred twice through a round aperture of the hole's half-size plus
# _DOT_APERTURE_PX (its rim a one-pixel ramp, so the estimate moves smoothly).
# A square window truncates a blurred dot unevenly (0.1 px at blur sigma 1.5);
# the aperture also halves the noise of the far corners.
_DOT_PAD_PX = 4
_DOT_APERTURE_PX = 2.0
_DOT_ITERATIONS = 2

Method = Literal["binary", "subpixel"]
#: a binarisation threshold: "auto" (Otsu) or a fixed grey level 0-255
Threshold = Literal["auto"] | int
METHODS: tuple[str, ...] = ("binary", "subpixel")


@dataclass(frozen=True)
class ContactMeasurement:
    """What one contact image measures (px and px^2, image axes: x right, y down).

    Attributes:
        area_px: contact area S, px^2 (eq. 11), dot included.
        sx: S_x = (S1 + S4) - (S2 + S3), right minus left of the dot, px^2 (eq. 12).
        sy: S_y = (S3 + S4) - (S1 + S2), below minus above the dot, px^2 (eq. 13).
        quadrants_px: (S1, S2, S3, S4), upper-right, upper-left, lower-left,
            lower-right, px^2.
        contact_radius_px: sqrt(S / pi), px.
        dot_px: (x, y) of the dot, px.
        centroid_px: (x, y) of the contact's centroid, px.
        threshold: the grey level the image was binarised at (Otsu's or the fixed one).
        contact_level: estimated grey level of the contact (at its centroid).
        background_level: estimated grey level of the background (at the centroid).
        method: "binary" or "subpixel".
    """

    area_px: float
    sx: float
    sy: float
    quadrants_px: tuple[float, float, float, float]
    contact_radius_px: float
    dot_px: tuple[float, float]
    centroid_px: tuple[float, float]
    threshold: float
    contact_level: float
    background_level: float
    method: str


def eccentricity(target: ContactMeasurement, template: ContactMeasurement) -> tuple[float, float]:
    """Eccentricity (e_x, e_y) of a target against the neutral template (eqs. 14-15).

    e_x = S_tx / S_t - S_sx / S_s and e_y = S_ty / S_t - S_sy / S_s, dimensionless.
    For a disc offset by delta from the dot, e = (2/pi)(asin x + x sqrt(1 - x^2))
    with x = delta / a, per axis (``common.physics.offset_of_eccentricity`` inverts it).

    Raises:
        ValueError: the two were measured with different methods.
    """
    if target.method != template.method:
        raise ValueError(
            f"target measured with {target.method!r} but template with {template.method!r}"
        )
    ex = target.sx / target.area_px - template.sx / template.area_px
    ey = target.sy / target.area_px - template.sy / template.area_px
    return ex, ey


# --------------------------------------------------------------------------- input


def _to_grey(image: object) -> np.ndarray:
    """A contiguous 2-D uint8 grey image from mono8 or BGR/BGRA uint8 (raises bad_image)."""
    if not isinstance(image, np.ndarray):
        raise ContactImageError("bad_image", f"expected a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ContactImageError("bad_image", f"expected dtype uint8 (mono8), got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    if image.ndim != 2:
        raise ContactImageError(
            "bad_image", f"expected (H, W) mono8 or (H, W, 3) BGR, got shape {image.shape}"
        )
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ContactImageError(
            "bad_image", f"image {image.shape[1]}x{image.shape[0]} is too small"
        )
    return np.ascontiguousarray(image)


def _check_args(threshold: object, method: str, median_ksize: int, edge_band_px: int) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if threshold != "auto" and (
        isinstance(threshold, bool)
        or not isinstance(threshold, int | np.integer)
        or not 0 <= int(threshold) <= 255
    ):
        raise ValueError(f'threshold must be "auto" or an int in 0..255, got {threshold!r}')
    if median_ksize < 1 or median_ksize % 2 == 0:
        raise ValueError(f"median_ksize must be an odd int >= 1, got {median_ksize}")
    if edge_band_px < 1:
        raise ValueError(f"edge_band_px must be >= 1, got {edge_band_px}")


# --------------------------------------------------------------------------- helpers


def _split(cov: np.ndarray, fr: np.ndarray, fd: np.ndarray) -> tuple[float, float, float, float]:
    """Quadrant areas (S1, S2, S3, S4) of a coverage map with separable split fractions.

    fr[i] is the part of column i right of the dot, fd[j] the part of row j below it.
    """
    right_rows = cov @ fr
    left_rows = cov.sum(axis=1) - right_rows
    fu = 1.0 - fd
    s1 = float(fu @ right_rows)
    s2 = float(fu @ left_rows)
    s3 = float(fd @ left_rows)
    s4 = float(fd @ right_rows)
    return s1, s2, s3, s4


def _dot_at_edge(filled: np.ndarray) -> bool:
    """True when the contact outline has a notch deeper than 1.5 px (a dot cut by the edge)."""
    contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return False
    contour = max(contours, key=cv2.contourArea)
    if len(contour) < 4:
        return False
    hull = cv2.convexHull(contour, returnPoints=False)
    try:
        defects = cv2.convexityDefects(contour, hull)
    except cv2.error:
        return False
    if defects is None or defects.size == 0:
        return False
    return float(np.asarray(defects).reshape(-1, 4)[:, 3].max()) / 256.0 > 1.5


# --------------------------------------------------------------------------- analysis


def _locate(
    seg: np.ndarray, threshold: Threshold, median_ksize: int, min_contrast: float
) -> tuple[float, np.ndarray, np.ndarray | None]:
    """Median, binarise and find the largest bright outline of an image (or crop).

    Returns (threshold used, binary image 0/1, the largest external contour or None).
    """
    med = cv2.medianBlur(seg, median_ksize) if median_ksize > 1 else seg
    if threshold == "auto":
        lo, hi, _, _ = cv2.minMaxLoc(med)
        if hi - lo < min_contrast:
            raise ContactImageError(
                "no_contact", f"grey levels span {lo:.0f}..{hi:.0f}, less than {min_contrast:.0f}"
            )
        t, binary = cv2.threshold(med, 0, 1, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    else:
        t, binary = cv2.threshold(med, int(threshold), 1, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return float(t), binary, None
    best = max(contours, key=lambda c: (cv2.contourArea(c), len(c)))
    return float(t), binary, best


@dataclass
class _Segmentation:
    threshold: float
    box: tuple[int, int, int, int]  # contact's x, y, w, h in the image
    filled: np.ndarray  # uint8 0/1 over the box: the contact with its holes filled
    holes: np.ndarray  # uint8 0/1 over the box: filled but not bright


def _segment(
    seg: np.ndarray,
    threshold: Threshold,
    median_ksize: int,
    min_contrast: float,
    min_contact_area_px: int,
) -> _Segmentation:
    """Find the contact: median, binarise, largest bright region, holes filled.

    For speed the contact is first located on the image shrunk by 2 (area
    averaged), then the paper's steps run on a crop around it; if the contact
    comes near the crop's edge they are redone on the whole image. With "auto"
    the threshold is Otsu's of that crop (contact and its surroundings).
    """
    h_img, w_img = seg.shape
    room = median_ksize // 2 + 2  # contact kept clear of the median's border effects
    pad = room + 4  # plus the coarse location's uncertainty
    rx0, ry0, rx1, ry1 = 0, 0, w_img, h_img
    if min(h_img, w_img) >= 64:
        small = cv2.resize(seg, (w_img // 2, h_img // 2), interpolation=cv2.INTER_AREA)
        _, _, coarse = _locate(small, threshold, 1, min_contrast)
        if coarse is None:
            raise ContactImageError("no_contact", "nothing brighter than the threshold")
        cx, cy, cw, ch = cv2.boundingRect(coarse)
        rx0, ry0 = max(0, 2 * cx - pad), max(0, 2 * cy - pad)
        rx1, ry1 = min(w_img, 2 * (cx + cw) + pad), min(h_img, 2 * (cy + ch) + pad)
    for _attempt in range(2):
        t, binary, contour = _locate(
            np.ascontiguousarray(seg[ry0:ry1, rx0:rx1]), threshold, median_ksize, min_contrast
        )
        if contour is None:
            raise ContactImageError("no_contact", f"nothing brighter than {t:.0f}")
        bx, by, bw, bh = cv2.boundingRect(contour)
        near_crop_edge = (
            (bx < room and rx0 > 0)
            or (by < room and ry0 > 0)
            or (bx + bw > rx1 - rx0 - room and rx1 < w_img)
            or (by + bh > ry1 - ry0 - room and ry1 < h_img)
        )
        if not near_crop_edge:
            break
        rx0, ry0, rx1, ry1 = 0, 0, w_img, h_img
    assert contour is not None  # the loop raises otherwise
    if bx + rx0 == 0 or by + ry0 == 0 or bx + rx0 + bw == w_img or by + ry0 + bh == h_img:
        raise ContactImageError(
            "contact_at_border",
            f"contact box x {bx + rx0}..{bx + rx0 + bw - 1}, y {by + ry0}..{by + ry0 + bh - 1} "
            f"touches the {w_img}x{h_img} image edge",
        )
    filled = np.zeros((bh, bw), dtype=np.uint8)
    cv2.drawContours(filled, [contour], -1, 1, thickness=-1, offset=(-bx, -by))
    area = int(cv2.countNonZero(filled))
    if area < min_contact_area_px:
        raise ContactImageError(
            "no_contact", f"largest bright region is {area} px, less than {min_contact_area_px}"
        )
    holes = filled & (1 - binary[by : by + bh, bx : bx + bw])
    return _Segmentation(float(t), (bx + rx0, by + ry0, bw, bh), filled, holes)


def _find_dot(
    holes: np.ndarray, min_dot_area_px: int
) -> tuple[tuple[float, float], tuple[int, int, int, int]] | None:
    """The one hole of at least min_dot_area_px: (centroid, box), in the holes' coordinates.

    Returns None without one; raises several_dots with more than one.
    """
    hx, hy, hw, hh = cv2.boundingRect(holes)
    if hw == 0:
        return None
    sub = np.ascontiguousarray(holes[hy : hy + hh, hx : hx + hw])
    contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if len(contours) == 1:
        blobs = [sub]
    else:
        blobs = []
        for c in contours:
            blob = np.zeros_like(sub)
            cv2.drawContours(blob, [c], -1, 1, thickness=-1)
            blobs.append(blob & sub)
    found = []
    for blob in blobs:
        m = cv2.moments(blob, binaryImage=True)
        if m["m00"] >= min_dot_area_px:
            bx, by, bw, bh = cv2.boundingRect(blob)
            found.append(
                ((m["m10"] / m["m00"] + hx, m["m01"] / m["m00"] + hy), (bx + hx, by + hy, bw, bh))
            )
    if len(found) > 1:
        sizes = ", ".join(str(int(cv2.countNonZero(b))) for b in blobs)
        raise ContactImageError(
            "several_dots", f"{len(found)} dark blobs inside the contact ({sizes} px)"
        )
    return found[0] if found else None


def _analyze(
    seg: np.ndarray,
    grey: np.ndarray,
    threshold: Threshold,
    method: str,
    median_ksize: int,
    edge_band_px: int,
    min_contrast: float,
    min_contact_area_px: int,
    min_dot_area_px: int,
) -> ContactMeasurement:
    """Analyse a contact image: seg (uint8) is segmented, grey (the same image, uint8
    or float) gives the grey levels of the sub-pixel method."""
    h_img, w_img = seg.shape
    sg = _segment(seg, threshold, median_ksize, min_contrast, min_contact_area_px)
    dot = _find_dot(sg.holes, min_dot_area_px)
    if dot is None:
        if _dot_at_edge(sg.filled):
            raise ContactImageError(
                "dot_outside_contact", "the dot cuts the contact's edge instead of lying inside it"
            )
        raise ContactImageError("no_dot", "no dark blob inside the contact")
    bx, by, bw, bh = sg.box

    # The crop C: the contact's box plus room for the edge band and the
    # background ring (sub-pixel method), clipped to the image.
    margin = edge_band_px + 4 if method == "subpixel" else 0
    x0, y0 = max(0, bx - margin), max(0, by - margin)
    x1, y1 = min(w_img, bx + bw + margin), min(h_img, by + bh + margin)
    ox, oy = bx - x0, by - y0  # the box inside C
    (dot_x, dot_y), (hx, hy, hw, hh) = dot
    dot_x, dot_y, hx, hy = dot_x + ox, dot_y + oy, hx + ox, hy + oy  # C coordinates

    fits: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    if method == "binary":
        filled = sg.filled
        cov = filled.astype(np.float64)
        xs = np.arange(x1 - x0, dtype=np.float64)
        ys = np.arange(y1 - y0, dtype=np.float64)
        fr = (xs > dot_x) + 0.5 * (xs == dot_x)
        fd = (ys > dot_y) + 0.5 * (ys == dot_y)
        s1, s2, s3, s4 = _split(cov, fr, fd)
        sum_x, sum_y = float(cov.sum(axis=0) @ xs), float(cov.sum(axis=1) @ ys)
        box = grey[y0:y1, x0:x1]
        contact_level = float(cv2.mean(box, mask=filled - sg.holes)[0])
        outside = 1 - filled  # the corners of the box
        background_level = (
            float(cv2.mean(box, mask=outside)[0]) if cv2.countNonZero(outside) else math.nan
        )
    else:
        # One compiled pass over C (common.subpixel): band, planes, coverage, dot, split.
        r = subpixel.measure(
            np.ascontiguousarray(grey[y0:y1, x0:x1], dtype=np.float32),
            sg.filled, sg.holes, ox, oy, edge_band_px, hx, hy, hw, hh, dot_x, dot_y,
            _DOT_PAD_PX, _DOT_APERTURE_PX, _DOT_ITERATIONS,
        )
        if r[0] == subpixel.FIT_FAILED:
            raise ContactImageError(
                "contact_at_border", "no room around the contact to estimate the grey levels"
            )
        if r[15] < min_contrast / 2:  # the lowest span C - B, at a corner of C
            raise ContactImageError(
                "no_contact", f"contact only {r[15]:.1f} grey levels above the background"
            )
        fits = ((r[1], r[2], r[3]), (r[4], r[5], r[6]))
        s1, s2, s3, s4 = float(r[7]), float(r[8]), float(r[9]), float(r[10])
        sum_x, sum_y = float(r[11]), float(r[12])
        dot_x, dot_y = float(r[13]), float(r[14])

    area = s1 + s2 + s3 + s4
    if area <= 0:
        raise ContactImageError("no_contact", "the contact's measured area is not positive")
    cx, cy = sum_x / area, sum_y / area
    if fits is not None:
        (f0, f1, f2), (b0, b1, b2) = fits
        contact_level = f0 + f1 * cx + f2 * cy
        background_level = b0 + b1 * cx + b2 * cy
    return ContactMeasurement(
        area_px=area,
        sx=(s1 + s4) - (s2 + s3),
        sy=(s3 + s4) - (s1 + s2),
        quadrants_px=(s1, s2, s3, s4),
        contact_radius_px=math.sqrt(area / math.pi),
        dot_px=(dot_x + x0, dot_y + y0),
        centroid_px=(cx + x0, cy + y0),
        threshold=sg.threshold,
        contact_level=contact_level,
        background_level=background_level,
        method=method,
    )


def load_image(path: str, what: str = "image", grey: bool = False) -> np.ndarray:
    """Read an image file with OpenCV (as grey with ``grey``).

    Raises ConfigError naming ``what`` and the path: no such file, or not an
    image OpenCV can read.
    """
    if not Path(path).is_file():
        raise ConfigError(f"{what} {path}: no such file")
    image = cv2.imread(path, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ConfigError(f"{what} {path}: not an image OpenCV can read")
    return image


class AnalysisOptions(TypedDict, total=False):
    """The keyword arguments of ``analyze_contact`` that ``Template.from_frames`` takes
    too (their defaults and meaning: ``analyze_contact``)."""

    threshold: Threshold
    method: Method
    median_ksize: int
    edge_band_px: int
    min_contrast: float
    min_contact_area_px: int
    min_dot_area_px: int


def analyze_contact(
    image: np.ndarray,
    threshold: Literal["auto"] | int = "auto",
    method: Method = "subpixel",
    median_ksize: int = 5,
    *,
    edge_band_px: int = 3,
    min_contrast: float = 30.0,
    min_contact_area_px: int = 50,
    min_dot_area_px: int = 3,
    grey_levels: np.ndarray | None = None,
) -> ContactMeasurement:
    """Measure the contact, its quadrant imbalance and the dot in one camera image.

    Args:
        image: mono8 (H, W) uint8, or (H, W, 3) BGR / (H, W, 4) BGRA uint8 (converted to grey).
        threshold: "auto" (Otsu on the median-filtered image) or a fixed grey
            level 0..255; a pixel brighter than it is contact.
        method: "subpixel" (grey-level edge coverage, grey-weighted dot,
            fractional quadrant split) or "binary" (the paper's pixel counting).
        median_ksize: median filter size (odd; 1 for none). The dot must survive
            it: with 5 x 5 it needs a radius of 2.5 px or more (measured: 2.2 px
            fails one frame in five, 2.4 px one in 200).
        edge_band_px: half-width of the band around the binary edge in which
            the sub-pixel method reads coverage from grey levels (cover the blur).
        min_contrast: with "auto", the least span of grey levels that counts as
            a contact (grey levels).
        min_contact_area_px: smallest bright region that counts as a contact, px^2.
        min_dot_area_px: smallest hole (after the median) that counts as a dot, px^2;
            smaller holes are filled in as contact.
        grey_levels: the grey levels the sub-pixel method reads, float or uint8, of
            ``image``'s shape (``Template.from_frames``: the mean of the frames, of
            which ``image`` is the rounding); None: ``image``'s own.

    Returns:
        ContactMeasurement.

    Raises:
        ContactImageError: reason "bad_image" (not a non-empty uint8 mono8/BGR
            array), "no_contact", "contact_at_border", "no_dot", "several_dots"
            or "dot_outside_contact" (the dot cuts the contact's edge).
        ValueError: an argument out of range, or ``grey_levels`` not of the image's shape.
    """
    _check_args(threshold, method, median_ksize, edge_band_px)
    grey = _to_grey(image)
    if grey_levels is not None and grey_levels.shape != grey.shape:
        raise ValueError(f"grey_levels of shape {grey_levels.shape}: must be the image's, {grey.shape}")
    return _analyze(
        grey,
        grey if grey_levels is None else grey_levels,
        threshold,
        method,
        median_ksize,
        edge_band_px,
        min_contrast,
        min_contact_area_px,
        min_dot_area_px,
    )


@dataclass(frozen=True)
class Template:
    """The neutral (unloaded) contact the estimator registers, from the mean of N frames.

    Averaging the frames as float before the analysis lowers the noise of the
    template by sqrt(N) and keeps the sub-pixel grey levels the mean carries
    (the sub-pixel method reads the float mean; segmentation uses it rounded).

    Attributes:
        measurement: the analysis of the mean image.
        image: the mean image, float32 (H, W), grey levels.
        n_frames: how many frames were averaged.
    """

    measurement: ContactMeasurement
    image: np.ndarray
    n_frames: int

    @classmethod
    def from_frames(cls, frames: Iterable[np.ndarray], **analysis: Unpack[AnalysisOptions]) -> Template:
        """Average neutral frames (all of one shape) and analyse the mean.

        The keyword arguments after ``frames`` are those of ``analyze_contact``, with
        its defaults; use the same ones for the targets.

        Raises:
            ContactImageError: "bad_image" (no frames, frames of different
                shapes, not uint8), or any reason ``analyze_contact`` raises.
            ValueError: an argument out of range.
        """
        acc: np.ndarray | None = None
        n = 0
        for frame in frames:
            grey = _to_grey(frame)
            if acc is None:
                acc = np.zeros(grey.shape, dtype=np.float64)
            elif grey.shape != acc.shape:
                raise ContactImageError(
                    "bad_image", f"frame {n} is {grey.shape}, the first was {acc.shape}"
                )
            acc += grey
            n += 1
        if acc is None:
            raise ContactImageError("bad_image", "no frames to build a template from")
        mean = (acc / n).astype(np.float32)
        seg = np.clip(np.rint(mean), 0, 255).astype(np.uint8)
        measurement = analyze_contact(seg, grey_levels=mean, **analysis)
        log.debug("template from %s frames: %s", n, measurement)
        return cls(measurement=measurement, image=mean, n_frames=n)

    def eccentricity(self, target: ContactMeasurement) -> tuple[float, float]:
        """(e_x, e_y) of a target against this template; see ``eccentricity``."""
        return eccentricity(target, self.measurement)

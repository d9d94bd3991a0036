"""The estimator's neutral template: when to register it, the load it was taken under, its store.

Three parts, all without I/O except the store's two functions:

- ``RegisteredTemplate``: a ``common.vision.Template`` with where it came from
  (``source``), when (``stamp_ns``, the last averaged frame's) and the mean
  tangential load it was taken under (``residual_force_n`` [fx0, fy0]). At small
  loads Cattaneo-Mindlin's displacement is delta0 = (2 - nu) f_l0 / (8 G a0),
  whatever mu (``common.physics.compliance_m_per_n``), along the load; the image
  axes are the wrench's x and y (services/camera/sim_source.py), so the template's
  contact centre sits delta0 (a vector) from where an unloaded one would. Each
  disc's offset from its dot is read in pixels, a f^-1(S_x / S) per axis (f the
  disc relation of ``common.physics.eccentricity_of_offset``, or 4 x / pi with the
  ``linear`` model, a = sqrt(S / pi) its own radius), and the template's is
  subtracted in pixels (``displacement_px``), not as a normalised eccentricity: a dot
  drawn off the finger's apex keeps its offset in metres as the contact grows, and
  eqs. 14-15's difference S_tx / S_t - S_sx / S_s would leave d0 (1 - a / a0) of it
  in every displacement (docs/physics.md, "The template"). ``eccentricity()`` then
  adds delta0 back and gives f((d + delta0) / a) per axis: the rest of the estimator
  sees the eccentricity against an unloaded contact. The small-load form is exact
  as phi0 -> 0 and overstates nothing: at phi0 = f_l0 / (mu f_g) = 0.15 the true
  delta0 is 2.7 % larger than it assumes (the bracket 1 - (1 - phi)^(2/3) against
  2 phi / 3), at 0.3 6 %.
- ``Registrar``: which frames the template is averaged from. A frame is a
  candidate once the wrench at its stamp is known; a window of
  ``template_frames`` consecutive candidates is registered when every one has
  |f_l| = hypot(fx, fy) at most ``max_load_n`` and the contact did not move over
  it: the dot and the contact centroid less the displacement its load explains
  (the small-load form above) each stayed within ``still_px`` (max - min, per
  axis). So a load that ramps from the first frame still gives a template while
  it is below the floor, its mean compensated. A frame that moved drops the
  window's older frames until the rest are within ``still_px`` of it. A window
  that is unloaded and still but shorter than ``template_frames`` is registered
  when the next frame ends it (loaded, or moved), if it holds ``MIN_FRAMES`` (10)
  or more: a load applied 4 s into the run leaves a template of the 4 s before
  it, not one averaged across the step. If no such
  window comes within ``wait_s`` of the first candidate (frame stamps), the
  least loaded still window seen is taken (the compensation's error grows with
  the load: about phi0 / 6 of delta0), or, when none was still, the newest
  ``template_frames`` candidates as they are (source ``registered_under_load``
  when a frame was above the floor). A forced registration takes the next
  ``template_frames`` candidates as they are.
- The store (``save``, ``load``): the template in use in one ``.npz`` file, so a
  restarted estimator takes it up (source ``stored``) rather than registering
  under the load of a hold. Written to a temporary file and renamed over the old
  one (``os.replace``), so a reader never sees half a file.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.config import RigSettings
from common.physics import compliance_m_per_n, eccentricity_of_offset, offset_of_eccentricity
from common.state import state_path
from common.vision import ContactMeasurement, Template

log = logging.getLogger(__name__)

#: where the template came from (``RegisteredTemplate.source``)
REGISTERED, REGISTERED_UNDER_LOAD, STORED, FILE = "registered", "registered_under_load", "stored", "file"
STORE_VERSION = 1
#: the ``--template-store`` values that say: the state directory's file / no store
STORE_AUTO, STORE_NONE = "auto", "none"


class TemplateStoreError(Exception):
    """A stored template that cannot be used (unreadable, corrupt, of other settings);
    the message says which and why. The estimator logs it and registers anew."""


def default_store_path(rig: str, environ: Mapping[str, str] | None = None) -> Path:
    """``$XDG_STATE_HOME/slipgrip/<rig>/estimator-template.npz`` (common.state)."""
    return state_path(rig, "estimator-template.npz", environ)


def resolve_store(value: str | None, rig: str) -> str | None:
    """A ``--template-store`` value as a path: ``auto`` the state directory's file of
    ``rig``, ``none`` (or None, or empty) no store, anything else the path itself."""
    if value is None or value == "" or value.lower() == STORE_NONE:
        return None
    if value == STORE_AUTO:
        return str(default_store_path(rig))
    return value


def _offset_eccentricity(x: float, model: str) -> float:
    return eccentricity_of_offset(x) if model == "exact" else 4.0 * x / math.pi


def _eccentricity_offset(e: float, model: str) -> float:
    """The inverse of ``_offset_eccentricity``: x = delta / a from e (|e| clipped to 1)."""
    e = max(-1.0, min(1.0, e))
    return offset_of_eccentricity(e) if model == "exact" else math.pi * e / 4.0


def _offset_px(m: ContactMeasurement, model: str) -> tuple[float, float]:
    """The contact centre's offset from the dot, px per axis: a f^-1(S_x / S), a = sqrt(S / pi)."""
    a = math.sqrt(m.area_px / math.pi)
    return a * _eccentricity_offset(m.sx / m.area_px, model), a * _eccentricity_offset(m.sy / m.area_px, model)


@dataclass(frozen=True)
class RegisteredTemplate:
    """The template in use and the load it was taken under (see the module docstring).

    Attributes:
        template: the mean image and its analysis.
        source: ``registered``, ``registered_under_load``, ``stored`` or ``file``.
        stamp_ns: the stamp of the last frame averaged (0 for a file).
        residual_force_n: mean (fx, fy) over the frames averaged, N.
        finger_compliance_m_per_n: (2 - nu) / (8 G a0) at the template's radius a0.
        pixels_per_m: the camera scale the template's radius was converted with.
        eccentricity_model: ``exact`` or ``linear``, as the inversion uses.
        registered_as: for a stored template, the source it had when registered.
    """

    template: Template
    source: str
    stamp_ns: int
    residual_force_n: tuple[float, float]
    finger_compliance_m_per_n: float
    pixels_per_m: float
    eccentricity_model: str = "exact"
    registered_as: str | None = None
    # derived once: the template's own offset from its dot and its residual load's
    # displacement, px per axis (every frame subtracts and adds them)
    _offset0_px: tuple[float, float] = field(init=False, repr=False, compare=False)
    _delta0_px: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_offset0_px", _offset_px(self.template.measurement, self.eccentricity_model))
        d0x, d0y = self.residual_displacement_vector_m
        object.__setattr__(self, "_delta0_px", (d0x * self.pixels_per_m, d0y * self.pixels_per_m))

    @classmethod
    def build(cls, template: Template, source: str, stamp_ns: int, residual_force_n: tuple[float, float],
              rig: RigSettings, registered_as: str | None = None) -> RegisteredTemplate:
        """The template with the compensation of ``residual_force_n`` for ``rig``'s finger."""
        a0_m = template.measurement.contact_radius_px / rig.vision.pixels_per_m
        compliance = compliance_m_per_n(a0_m, rig.finger) if a0_m > 0 else 0.0
        return cls(template, source, stamp_ns, residual_force_n, compliance, rig.vision.pixels_per_m,
                   rig.vision.eccentricity, registered_as)

    # the Template's own attributes, so the service reads either the same way
    @property
    def image(self) -> np.ndarray:
        return self.template.image

    @property
    def measurement(self) -> ContactMeasurement:
        return self.template.measurement

    @property
    def contact_radius_m(self) -> float:
        """a0, the template's contact radius, m."""
        return self.template.measurement.contact_radius_px / self.pixels_per_m

    @property
    def residual_load_n(self) -> float:
        """|f_l0| = hypot(fx0, fy0), N."""
        return math.hypot(*self.residual_force_n)

    @property
    def residual_displacement_vector_m(self) -> tuple[float, float]:
        """delta0 along (fx0, fy0), m (image axes)."""
        c = self.finger_compliance_m_per_n
        return c * self.residual_force_n[0], c * self.residual_force_n[1]

    @property
    def residual_displacement_m(self) -> float:
        """|delta0| = (2 - nu) |f_l0| / (8 G a0), m."""
        return self.finger_compliance_m_per_n * self.residual_load_n

    def displacement_px(self, target: ContactMeasurement) -> tuple[float, float]:
        """How far ``target``'s contact centre moved from its dot since the template, px
        per axis: each disc's offset at its own radius, the template's subtracted."""
        tx, ty = _offset_px(target, self.eccentricity_model)
        return tx - self._offset0_px[0], ty - self._offset0_px[1]

    def _eccentricity_of(self, target: ContactMeasurement, dx_px: float, dy_px: float) -> tuple[float, float]:
        a = math.sqrt(target.area_px / math.pi)
        model = self.eccentricity_model
        return (_offset_eccentricity(max(-1.0, min(1.0, dx_px / a)), model),
                _offset_eccentricity(max(-1.0, min(1.0, dy_px / a)), model))

    def eccentricities(self, target: ContactMeasurement) -> tuple[tuple[float, float], tuple[float, float]]:
        """``(eccentricity(target), relative_eccentricity(target))`` from one reading of
        the target's offset (the estimator needs both of each frame)."""
        dx, dy = self.displacement_px(target)
        d0x, d0y = self._delta0_px
        return self._eccentricity_of(target, dx + d0x, dy + d0y), self._eccentricity_of(target, dx, dy)

    def relative_eccentricity(self, target: ContactMeasurement) -> tuple[float, float]:
        """(e_x, e_y) of ``target`` against the template's state, its residual load not
        added back: f(d / a) of ``displacement_px`` at the target's radius a."""
        return self._eccentricity_of(target, *self.displacement_px(target))

    def eccentricity(self, target: ContactMeasurement) -> tuple[float, float]:
        """(e_x, e_y) of ``target`` against an unloaded contact: f((d + delta0) / a) per
        axis, d the displacement since the template, delta0 the template's own under
        its residual load."""
        return self.eccentricities(target)[0]

    def describe(self, now_ns: int) -> dict[str, Any]:
        """The status fields: source, age_s, load_n, displacement_m, radius and frames."""
        return {
            "source": self.source,
            "registered_as": self.registered_as,
            "age_s": (now_ns - self.stamp_ns) * 1e-9 if self.stamp_ns else None,
            "stamp_ns": self.stamp_ns,
            "load_n": self.residual_load_n,
            "force_n": list(self.residual_force_n),
            "displacement_m": self.residual_displacement_m,
            "contact_radius_m": self.contact_radius_m,
            "frames": self.template.n_frames,
        }


# ---------------------------------------------------------------------------- registration


@dataclass(frozen=True)
class Candidate:
    """A frame offered to the template: its image, its analysis, the wrench at its stamp."""

    seq: int
    stamp_ns: int
    image: np.ndarray
    measurement: ContactMeasurement
    force_n: tuple[float, float] | None = None  # (fx, fy) at the stamp; None: none usable


@dataclass(frozen=True)
class Registration:
    """What the registrar decided: the frames to average and under which source."""

    frames: tuple[Candidate, ...]
    source: str
    reason: str  # why these frames, for the log

    @property
    def mean_force_n(self) -> tuple[float, float]:
        forces = [c.force_n for c in self.frames if c.force_n is not None]
        if not forces:
            return 0.0, 0.0
        return (math.fsum(f[0] for f in forces) / len(forces), math.fsum(f[1] for f in forces) / len(forces))


def _position_px(c: Candidate, rig: RigSettings) -> tuple[float, float, float, float]:
    """The dot's x, y and the contact centroid's x, y less the displacement its load
    explains (delta = (2 - nu) f / (8 G a) along the load, the small-load form), px:
    constant while the contact does not move but for its load."""
    m = c.measurement
    ppm = rig.vision.pixels_per_m
    fx, fy = c.force_n if c.force_n is not None else (0.0, 0.0)
    a_m = m.contact_radius_px / ppm
    k = compliance_m_per_n(a_m, rig.finger) * ppm if a_m > 0 else 0.0  # px per N
    return m.dot_px[0], m.dot_px[1], m.centroid_px[0] - k * fx, m.centroid_px[1] - k * fy


def spread_px(frames: list[Candidate], rig: RigSettings) -> float:
    """The largest max - min over ``frames`` of ``_position_px``'s four coordinates, px."""
    pos = [_position_px(c, rig) for c in frames]
    return max(max(p[k] for p in pos) - min(p[k] for p in pos) for k in range(4))


def _max_load_n(frames: tuple[Candidate, ...]) -> float:
    return max(math.hypot(*c.force_n) for c in frames if c.force_n is not None)


#: the fewest frames a template is averaged from when the unloaded, still contact
#: ends before ``template_frames`` (the paper's count)
MIN_FRAMES = 10


class Registrar:
    """Decides which candidate frames make the template (see the module docstring).

    ``state`` says what it is doing, for the estimates' reason: ``averaging`` (the
    window grows with unloaded, still frames) or ``waiting`` (the newest candidate
    was loaded or moved, or a frame could not be measured).
    """

    def __init__(self, frames: int, max_load_n: float, still_px: float, wait_s: float, rig: RigSettings, *,
                 forced: bool = False) -> None:
        self.frames = frames
        self.max_load_n = max_load_n
        self.still_px = still_px
        self.wait_ns = int(wait_s * 1e9)
        self.rig = rig
        self.forced = forced
        self.state = "averaging"
        self.first_stamp_ns: int | None = None
        self.newest_load_n: float | None = None
        self._window: list[Candidate] = []  # consecutive, still (less their load)
        self._best: tuple[Candidate, ...] | None = None  # the least loaded still window so far
        self._recent: deque[Candidate] = deque(maxlen=frames)

    @property
    def window_frames(self) -> int:
        return len(self._window)

    def reset(self) -> None:
        """A frame that could not be analysed: no window runs across it."""
        self._window.clear()
        self._recent.clear()
        self.state = "waiting"

    def offer(self, c: Candidate) -> Registration | None:
        """One more candidate, in stamp order; the registration once there is one."""
        if self.first_stamp_ns is None:
            self.first_stamp_ns = c.stamp_ns
        if c.force_n is None:  # no wrench to tell the load: not taken, the wait goes on
            return self._timed_out(c)
        self._recent.append(c)
        self.newest_load_n = math.hypot(*c.force_n)
        if self.forced:
            self.state = "averaging"
            if len(self._recent) == self.frames:
                return Registration(tuple(self._recent), self._source_of(tuple(self._recent)), "forced")
            return None
        early = self._ends_an_unloaded_window(c)
        if early is not None:
            return early
        trimmed = False
        while self._window and spread_px([*self._window, c], self.rig) > self.still_px:
            self._window.pop(0)
            trimmed = True
        self._window.append(c)
        if self._best is not None and spread_px([self._best[-1], c], self.rig) > self.still_px:
            self._best = None  # the contact moved since: that window is not this contact's
        unloaded = all(w.force_n is not None and math.hypot(*w.force_n) <= self.max_load_n for w in self._window)
        self.state = "averaging" if unloaded and not trimmed else "waiting"
        if len(self._window) > self.frames:
            self._window.pop(0)
        if len(self._window) == self.frames:
            window = tuple(self._window)
            if unloaded:
                return Registration(window, REGISTERED, "unloaded and still")
            if self._best is None or _max_load_n(window) < _max_load_n(self._best):
                self._best = window
        return self._timed_out(c)

    def _ends_an_unloaded_window(self, c: Candidate) -> Registration | None:
        """The unloaded, still window so far when ``c`` ends it (loaded, or moved) and it
        holds ``MIN_FRAMES`` or more: the template averages as many frames as the contact
        gave, rather than wait for ``frames`` and then take loaded ones."""
        window = self._window
        if len(window) < min(MIN_FRAMES, self.frames) or not all(
                w.force_n is not None and math.hypot(*w.force_n) <= self.max_load_n for w in window):
            return None
        assert c.force_n is not None
        if math.hypot(*c.force_n) > self.max_load_n:
            why = "loaded"
        elif spread_px([*window, c], self.rig) > self.still_px:
            why = "moved"
        else:
            return None
        return Registration(tuple(window), REGISTERED,
                            f"unloaded and still for {len(window)} frames, then the contact {why}")

    def _timed_out(self, c: Candidate) -> Registration | None:
        """After ``wait_s``: the least loaded still window, else the newest frames."""
        assert self.first_stamp_ns is not None
        if c.stamp_ns - self.first_stamp_ns >= self.wait_ns:
            wait = f"no unloaded, still contact within {self.wait_ns * 1e-9:g} s"
            if self._best is not None:
                return Registration(self._best, self._source_of(self._best), f"{wait}: the least loaded still frames")
            if len(self._recent) == self.frames:
                return Registration(tuple(self._recent), self._source_of(tuple(self._recent)),
                                    f"{wait} nor a still one: the newest frames")
        return None

    def _source_of(self, frames: tuple[Candidate, ...]) -> str:
        return REGISTERED_UNDER_LOAD if _max_load_n(frames) > self.max_load_n else REGISTERED


# ---------------------------------------------------------------------------- store


def _fingerprint(rig: RigSettings) -> dict[str, Any]:
    """The settings a stored template is only good for: the finger, the camera's scale
    and the analysis (threshold, method, eccentricity model)."""
    f, v = rig.finger, rig.vision
    return {
        "youngs_modulus_pa": f.youngs_modulus_pa,
        "poisson_ratio": f.poisson_ratio,
        "radius_m": f.radius_m,
        "pixels_per_m": v.pixels_per_m,
        "threshold": v.threshold,
        "method": v.method,
        "eccentricity": v.eccentricity,
    }


def save(path: str | os.PathLike[str], reg: RegisteredTemplate, rig: RigSettings) -> None:
    """Write ``reg`` to ``path`` atomically (temporary file in the same directory, then
    ``os.replace``); creates the directory. Raises OSError."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "version": STORE_VERSION,
        "source": reg.registered_as or reg.source,
        "stamp_ns": reg.stamp_ns,
        "n_frames": reg.template.n_frames,
        "residual_force_n": list(reg.residual_force_n),
        "measurement": asdict(reg.measurement),
        "settings": _fingerprint(rig),
    }
    fd, tmp = tempfile.mkstemp(prefix=target.name + ".", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, image=np.asarray(reg.image, dtype=np.float32), meta=np.array(json.dumps(meta)))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _quadrants(values: Any) -> tuple[float, float, float, float]:
    s1, s2, s3, s4 = (float(q) for q in values)  # ValueError unless exactly four
    return s1, s2, s3, s4


def _measurement(d: Mapping[str, Any]) -> ContactMeasurement:
    return ContactMeasurement(
        area_px=float(d["area_px"]), sx=float(d["sx"]), sy=float(d["sy"]),
        quadrants_px=_quadrants(d["quadrants_px"]),
        contact_radius_px=float(d["contact_radius_px"]),
        dot_px=(float(d["dot_px"][0]), float(d["dot_px"][1])),
        centroid_px=(float(d["centroid_px"][0]), float(d["centroid_px"][1])),
        threshold=float(d["threshold"]), contact_level=float(d["contact_level"]),
        background_level=float(d["background_level"]), method=str(d["method"]),
    )


def load(path: str | os.PathLike[str], rig: RigSettings) -> RegisteredTemplate:
    """The template stored at ``path`` for ``rig``'s settings, source ``stored``.

    Raises:
        FileNotFoundError: no file there (the first run).
        TemplateStoreError: unreadable, corrupt, another version, or taken with
            other settings (the message names the first that differs).
    """
    try:
        with np.load(path, allow_pickle=False) as npz:
            image = np.array(npz["image"], dtype=np.float32)
            meta = json.loads(str(npz["meta"]))
    except FileNotFoundError:
        raise
    except Exception as err:  # a truncated zip, a missing array, bad JSON: all corrupt
        raise TemplateStoreError(f"{path}: not a readable template store ({err})") from err
    try:
        if meta.get("version") != STORE_VERSION:
            raise TemplateStoreError(f"{path}: store version {meta.get('version')!r}, expected {STORE_VERSION}")
        stored = meta["settings"]
        for name, value in _fingerprint(rig).items():
            if stored.get(name) != value:
                raise TemplateStoreError(f"{path}: taken with {name} = {stored.get(name)!r}, now {value!r}")
        if image.ndim != 2 or image.size == 0 or not np.all(np.isfinite(image)):
            raise TemplateStoreError(f"{path}: the stored image is not a finite 2-D image")
        m = _measurement(meta["measurement"])
        fx, fy = (float(v) for v in meta["residual_force_n"])
        n_frames, stamp_ns = int(meta["n_frames"]), int(meta["stamp_ns"])
        source = str(meta["source"])
    except TemplateStoreError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise TemplateStoreError(f"{path}: a field is missing or malformed ({err!r})") from err
    if not (math.isfinite(fx) and math.isfinite(fy) and m.contact_radius_px > 0):
        raise TemplateStoreError(f"{path}: residual load or contact radius not usable")
    template = Template(measurement=m, image=image, n_frames=n_frames)
    return RegisteredTemplate.build(template, STORED, stamp_ns, (fx, fy), rig, registered_as=source)

"""The estimator service: frames and wrench in, one slip estimate per frame out.

Keys in: ``camera/frame`` (Frame), ``force/wrench`` (Wrench).
Key out: ``estimator/slip`` (SlipEstimate), stamped with the frame's capture time.
Queryables: ``estimator/template``: re-register the neutral template (reply:
JSON; refused while the contact is loaded unless forced); ``estimator/stats``:
the template in use (source, age, residual load) and the counters (JSON).

The template (template.py): averaged from ``template_frames`` consecutive frames
whose wrench at their stamp has |f_l| <= ``template_max_load_n`` and whose dot
and contact centroid stayed within ``template_still_px``; while there are none
the estimates say ``waiting_for_unloaded_contact``. After ``template_wait_s``
without, it is taken under the load that remains. Either way the mean load of
its frames is compensated (``RegisteredTemplate.eccentricity``). With
``template_store`` the template in use is kept in a file and a restarted
estimator takes it up instead of registering under a held load.

A frame whose dot moved more than ``gross_slip_px`` since the previous frame
is gross slip (the dot cannot move while the contact sticks): invalid, reason
``gross_slip``, ``dot_shift_m`` set; the controller's reflex answers it.

Per frame: measure the contact (common.vision), compare it with the neutral
template (eccentricity), look up the wrench at the frame's stamp (interpolated
between its neighbours), and invert for phi (common.estimation). A frame whose
wrench has not arrived yet waits up to ``max_wait_ms``; every failure is
published as an invalid estimate with its reason, except frames older than the
wrench buffer, which are dropped and counted.

``alignment``: "interpolate" (the default) waits for the sample after the stamp,
so the estimate depends on the stamps alone and a replay reproduces it bit for
bit. "extrapolate" does not wait when two or more samples lie within
``max_skew_ms`` before the stamp: it extends their line to it (see
alignment.py), saving up to one wrench period of latency (a camera that
publishes at its capture time is always ahead of the sample after it), at the
cost of more of the sensor's noise; the estimate then depends on when the
samples arrived. A camera with a delivery latency above the wrench's gets the
same interpolated estimates either way.

``timeouts`` (the offline replay only): the frames a live run answered
``wrench_timeout`` or ``no_wrench``, by frame seq. With it no frame expires by
the clock: those frames get the live answer and every other waits for its
sample, since a recording holds the recorder's receive times, not the
estimator's (see offline.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import keys
from common.clock import StampCheck
from common.config import RigSettings, config_of
from common.errors import ConfigError, ContactImageError
from common.estimation import (
    DEFAULT_MIN_TANGENTIAL_FORCE_N,
    SlipResult,
    alpha_from_displacement,
    estimate_slip,
)
from common.history_estimation import SLIP_METHODS, HistoryEstimator, HistorySettings
from common.messages import Frame, SlipEstimate, Wrench, encode
from common.prewarm import Prewarm, check_lead_ms
from common.process import process_age_s
from common.runtime import Runtime, Timer
from common.settings import add_args, from_args, setting, settings_given, table_of
from common.standby import woken_since
from common.vision import ContactMeasurement, Template, Threshold, analyze_contact, load_image
from services.estimator import template as tpl
from services.estimator.alignment import Aligned, Lookup, WrenchBuffer, WrenchSample
from services.estimator.template import Candidate, RegisteredTemplate, Registrar, TemplateStoreError

log = logging.getLogger(__name__)

NAN = math.nan
ALIGNMENTS = ("interpolate", "extrapolate")
#: a history estimate too uncertain to act on (see EstimatorSettings.max_phi_std)
MU_NOT_OBSERVED = "mu_not_observed"
WRENCH_TIMEOUT, NO_WRENCH = "wrench_timeout", "no_wrench"
#: the answers that depend on when the estimator received the wrench
TIMEOUT_REASONS = (WRENCH_TIMEOUT, NO_WRENCH)
WAITING_FOR_UNLOADED = "waiting_for_unloaded_contact"
#: the reasons of the frames answered while there is no template
TEMPLATE_REASONS = ("registering_template", "re_registering_template", WAITING_FOR_UNLOADED)
STATS_KEY = "estimator/stats"
#: the estimator's table in rig.toml
SECTION = "estimator"
#: a frame whose seq is this far past the previous one, at most, is the same camera's
#: (frames lost between them); see EstimatorService._drop_frame
MAX_SEQ_STEP = 100
#: a frame of another run of seq stamped this long after the followed camera's newest
#: is taken up (a restarted camera, which takes longer than this to come back); earlier,
#: it is dropped as another publisher's. 0.5 s was too short on a loaded 2-core machine:
#: the camera process, starved for 0.52 s, lost the estimator to a second publisher
PUBLISHER_SILENT_S = 2.0
DROP_REPORT_PERIOD_S = 1.0


@dataclass(frozen=True)
class EstimatorSettings:
    """The estimator's settings; ``rig`` holds the finger and camera constants."""

    rig: RigSettings = field(default_factory=RigSettings)
    max_skew_ms: float = setting(
        5.0, "a wrench sample around the frame stamp farther than this: wrench_skew_exceeded, ms")
    max_wait_ms: float = setting(20.0, "how long a frame waits for the wrench to reach its stamp, ms")
    alignment: str = setting(
        "interpolate", "interpolate: wait for the wrench sample after the frame's stamp; extrapolate: "
        "extend the line through the samples of the last --max-skew-ms instead, no wait "
        "(lower latency, not reproducible by a replay)", choices=ALIGNMENTS)
    template_frames: int = setting(10, "neutral frames averaged into the template")
    template_file: str | None = setting(
        None, "a neutral image to use as the template instead of the first frames",
        name="template", metavar="FILE")
    # the template waits for a contact this unloaded: |f_l| at each frame's stamp. Well above
    # the sensor's noise (~0.003 N), and high enough that a load ramping from the first
    # frame (0.225 N/s) leaves the ten frames of a template below it; the mean load is
    # compensated, leaving about phi0 / 6 of its displacement (0.6 um at 0.1 N, mu 0.3, 8 N)
    template_max_load_n: float = setting(
        0.1, "the template waits for frames with |f_l| at most this, N", metavar="N")
    # ... and this still: max - min of the dot's and the contact centroid's x and y over
    # the frames averaged (the dot is located to ~0.01 px)
    template_still_px: float = setting(
        0.1, "... and a dot and contact centroid within this over the frames averaged, px",
        metavar="PX")
    # after this long (frame stamps) with no such contact, take it under the load that remains
    template_wait_s: float = setting(
        2.0, "with no unloaded, still contact for this long, register under the load that "
        "remains, compensated, s", metavar="S")
    # the file the template in use is kept in, for a restart; None: none (the default
    # here, so lockstep runs and replays are independent of earlier runs; the service's
    # command line defaults to the state directory, see template.default_store_path)
    template_store: str | None = setting(
        None, "keep the template in use in this file and take it up on start; auto: "
        "$XDG_STATE_HOME/slipgrip/<rig>/estimator-template.npz; none: no store", metavar="PATH")
    wrench_buffer: int = 4096
    # one-sigma measurement noise, for phi_std: the dot is located to about 0.005 px
    # per frame at 2 grey levels of noise (docs/vision.md); the force to a few mN
    displacement_noise_px: float = setting(
        0.005, "one-sigma noise of the measured displacement, for phi_std, px")
    force_noise_n: float = setting(0.003, "one-sigma noise of the tangential force, for phi_std, N")
    # one-sigma error of a frame's stamp against the wrench's (exposure vs stamp, the
    # sensor's filter): while the load changes it is an error in f_l of the load's
    # rate times this, which dominates phi_std at a load's onset (see _estimate)
    stamp_error_ms: float = setting(
        2.0, "one-sigma error of a frame's stamp against the wrench's; times the load's rate "
        "it is a force error, for phi_std, ms")
    # the dot is stuck to the plate while the contact sticks; a frame-to-frame jump
    # larger than this is gross slip (the dot is located to ~0.01 px)
    gross_slip_px: float = setting(0.3, "a dot jump between frames above this is gross slip, px")
    # how long before its stamp a wrench was measured (bus transfer, the sensor's own
    # filter): subtracted from every wrench stamp before the alignment
    wrench_latency_ms: float = setting(
        0.0, "how long before its stamp a wrench was measured (transfer, sensor filter); "
        "subtracted before the alignment, ms")
    # this long before the next frame is due, run the newest frame's whole path again
    # without publishing, so the next frame finds warm caches; 0: off (see prewarm())
    prewarm_ms: float = setting(
        0.0, "this long before the next frame is due, run the newest frame's path again "
        "without publishing, so the next frame finds warm caches; for frame periods "
        "of 10 ms and more; 0: off", metavar="MS")
    # how phi is estimated: "history" fits mu with a contact-memory model over the
    # history of (a, f_l, delta) (common.history_estimation); "inversion" inverts each
    # frame alone on the monotonic Cattaneo-Mindlin curve (common.estimation, the paper)
    slip_method: str = setting(
        "history", "history: fit mu with a contact-memory model over the history of the contact; "
        "inversion: invert each frame alone on the monotonic Cattaneo-Mindlin curve, the paper's",
        choices=SLIP_METHODS)
    # history: how long a frame's evidence on mu counts, s
    history_forget_s: float = setting(
        20.0, "history: how long a frame's evidence on mu counts, s", metavar="S")
    # history: an estimate whose phi_std is above this is not acted on (invalid,
    # "mu_not_observed": no frame so far has said enough about mu)
    max_phi_std: float = setting(
        0.05, "history: an estimate with a larger phi_std is invalid, mu_not_observed")

    def __post_init__(self) -> None:
        if not self.max_skew_ms > 0:
            raise ConfigError(f"max_skew_ms = {self.max_skew_ms!r}: must be > 0")
        if self.alignment not in ALIGNMENTS:
            raise ConfigError(f"alignment = {self.alignment!r}: must be one of {', '.join(ALIGNMENTS)}")
        if not self.max_wait_ms >= 0:
            raise ConfigError(f"max_wait_ms = {self.max_wait_ms!r}: must be >= 0")
        if not 1 <= self.template_frames <= 10_000:
            raise ConfigError(f"template_frames = {self.template_frames!r}: must be in [1, 10000]")
        if not 0 <= self.template_max_load_n <= 100:
            raise ConfigError(f"template_max_load_n = {self.template_max_load_n!r}: must be in [0, 100] N")
        if not 0 < self.template_still_px <= 100:
            raise ConfigError(f"template_still_px = {self.template_still_px!r}: must be in (0, 100] px")
        if not 0 <= self.template_wait_s <= 3600:
            raise ConfigError(f"template_wait_s = {self.template_wait_s!r}: must be in [0, 3600] s")
        if not 0 <= self.wrench_latency_ms <= 100:
            raise ConfigError(f"wrench_latency_ms = {self.wrench_latency_ms!r}: must be in [0, 100] ms")
        check_lead_ms(self.prewarm_ms)
        if self.slip_method not in SLIP_METHODS:
            raise ConfigError(f"slip_method = {self.slip_method!r}: must be one of {', '.join(SLIP_METHODS)}")
        if not 0 < self.max_phi_std <= 10:
            raise ConfigError(f"max_phi_std = {self.max_phi_std!r}: must be in (0, 10]")
        HistorySettings(forget_s=self.history_forget_s)  # raises ConfigError naming a bad value
        if not self.gross_slip_px > 0:
            raise ConfigError(f"gross_slip_px = {self.gross_slip_px!r}: must be > 0")
        if not (self.displacement_noise_px >= 0 and self.force_noise_n >= 0):
            raise ConfigError(
                f"displacement_noise_px = {self.displacement_noise_px!r}, force_noise_n = "
                f"{self.force_noise_n!r}: both must be >= 0"
            )
        if not 0 <= self.stamp_error_ms <= 100:
            raise ConfigError(f"stamp_error_ms = {self.stamp_error_ms!r}: must be in [0, 100] ms")


@dataclass
class _Pending:
    frame_seq: int
    stamp_ns: int
    deadline_ns: int
    measurement: ContactMeasurement
    ecc: tuple[float, float]  # against an unloaded contact (RegisteredTemplate.eccentricity)
    dot_shift_px: float | None
    relative_ecc: tuple[float, float] | None = None  # against the template's state, its residual not added
    timeout: Timer | None = None  # fires at the deadline; cancelled once resolved


@dataclass
class _TemplateFrame:
    """A frame taken while there is no template, waiting for the wrench at its stamp."""

    seq: int
    stamp_ns: int
    image: np.ndarray
    measurement: ContactMeasurement
    deadline_ns: int
    timeout: Timer | None = None
    answered: bool = False  # its answer is out (a timeout); it is still offered


class EstimatorService:
    """Frames + wrench -> SlipEstimate, one per frame (see the module docstring)."""

    name = "estimator"

    def __init__(self, settings: EstimatorSettings, *, timeouts: Mapping[int, str] | None = None) -> None:
        self.settings = settings
        self._timeouts = timeouts
        vision = settings.rig.vision
        self._threshold: Threshold = "auto" if vision.threshold is None else vision.threshold
        self.buffer = WrenchBuffer(settings.wrench_buffer, int(settings.max_skew_ms * 1e6))
        self._wrench_latency_ns = int(settings.wrench_latency_ms * 1e6)
        self._extrapolate = settings.alignment == "extrapolate"
        self.template: RegisteredTemplate | None = None
        self._registering_reason = "registering_template"
        self._registrar = self._new_registrar()
        self._announce_reason = False
        self._candidates: deque[_TemplateFrame] = deque()  # waiting for the wrench at their stamp
        self._template_confirmed = False  # a stored template's size is checked on the first frame
        self._newest_wrench: WrenchSample | None = None  # the newest valid sample, for the query
        self.template_store = settings.template_store
        self._pending: deque[_Pending] = deque()
        self._last_frame: tuple[int, int] | None = None  # (seq, stamp) of the newest frame
        self._last_dot_px: tuple[float, float] | None = None
        self._warm: Frame | None = None  # the newest analysed frame, for prewarm()
        self._prewarm: Prewarm | None = None
        self.gross_slips = 0
        self.dropped_too_old = 0
        self.dropped_duplicate = 0
        self.dropped_other_publisher = 0
        self._reported_drops = (0, 0, 0, 0)
        self.published = 0
        self.stamps = StampCheck()  # frames and wrenches from the wrong clock (common.clock)
        self._history: HistoryEstimator | None = None
        self._history_template: object = None  # the template the history was started on
        self._history_slipped = False  # a gross slip since the last history update
        self._history_last: tuple[int, float, float] | None = None  # (stamp, a, f_n) of its last frame
        self.rt: Runtime | None = None
        if settings.template_file:
            image = load_image(settings.template_file, "--template", grey=True)
            self.template = RegisteredTemplate.build(self._make_template([image]), tpl.FILE, 0, (0.0, 0.0),
                                                     settings.rig)
            self._template_confirmed = True

    # ------------------------------------------------------------------ wiring
    @property
    def prewarms(self) -> int:
        return self._prewarm.runs if self._prewarm is not None else 0

    def attach(self, rt: Runtime) -> None:
        self.rt = rt
        # where a restart's time goes (docs/faults.md, the estimator's restart)
        woken = woken_since()
        if woken is not None:
            log.info("attaching %.2f s after it was woken from its standby, %.2f s of CPU since (the "
                     "session; its imports were done before)", *woken)
        elif (started := process_age_s()) is not None:
            log.info("attaching %.2f s after the process started, %.2f s of CPU since (the interpreter, "
                     "its imports, the session)", started, time.process_time())
        self._prewarm = Prewarm(rt, self.settings.prewarm_ms, self.prewarm)
        rt.subscribe(keys.WRENCH, Wrench, self.on_wrench)
        rt.subscribe(keys.FRAME, Frame, self.on_frame)
        rt.queryable("estimator/template", self.on_template_query)
        rt.queryable(STATS_KEY, self.on_stats_query)
        rt.every(DROP_REPORT_PERIOD_S, self._report_drops)
        if self.template is None and self.template_store:
            self._load_store(self.template_store)  # here, not in __init__: the log is set up by now

    def close(self) -> None:
        """Publish what is still waiting, as timed out, so no frame goes unanswered."""
        while self._candidates:
            c = self._candidates.popleft()
            if not c.answered:
                self._publish_invalid(c.seq, c.stamp_ns, WRENCH_TIMEOUT, c.measurement)
        while self._pending:
            p = self._pending.popleft()
            self._publish_invalid(p.frame_seq, p.stamp_ns, WRENCH_TIMEOUT, p.measurement, p.ecc,
                                  p.dot_shift_px)

    # ------------------------------------------------------------------ template
    def _make_template(self, images: list[np.ndarray]) -> Template:
        vision = self.settings.rig.vision
        return Template.from_frames(images, threshold=self._threshold, method=vision.method)

    def _new_registrar(self, forced: bool = False) -> Registrar:
        s = self.settings
        return Registrar(s.template_frames, s.template_max_load_n, s.template_still_px, s.template_wait_s,
                         s.rig, forced=forced)

    def _load_store(self, path: str) -> None:
        try:
            self.template = tpl.load(path, self.settings.rig)
        except FileNotFoundError:
            log.info("no stored template at %s: registering one", path)
        except TemplateStoreError as err:
            log.warning("stored template ignored, registering anew: %s", err)
        else:
            t = self.template
            log.info("template taken up from %s (registered as %s, %.3f N residual load, %.2f um): "
                     "radius %.2f px", path, t.registered_as, t.residual_load_n, t.residual_displacement_m * 1e6,
                     t.measurement.contact_radius_px)

    def _forget_template(self, reason: str, forced: bool = False) -> None:
        self.template = None
        self._template_confirmed = False
        self._registrar = self._new_registrar(forced)
        self._last_dot_px = None  # a re-tare may follow a move: no jump to compare against
        self._registering_reason = reason
        # the first frame answered after a query says so whatever the contact does, so a
        # recording shows where the re-registration began (offline.py replays it there)
        self._announce_reason = reason == "re_registering_template"

    def on_template_query(self, payload: bytes | None) -> bytes:
        """Re-register the template from the next frames; replies JSON. Refused while
        the newest wrench is loaded above ``template_max_load_n``, unless the payload
        is JSON ``{"force": true}``: then the next frames are taken as they are and their
        load compensated."""
        force = False
        if payload:
            try:
                request = json.loads(payload)
            except (UnicodeDecodeError, ValueError):
                request = None  # any other payload asks as before: unforced
            force = isinstance(request, dict) and request.get("force") is True
        load = self._newest_load_n()
        n = self.settings.template_frames
        loaded = load is not None and load > self.settings.template_max_load_n
        if loaded and not force:
            log.warning("template re-registration refused: the contact is loaded (%.3f N > %.3f N); "
                        "send {\"force\": true} to register under the load", load,
                        self.settings.template_max_load_n)
            return json.dumps({"status": "refused", "reason": "loaded", "load_n": load,
                               "max_load_n": self.settings.template_max_load_n}).encode()
        self._forget_template("re_registering_template", forced=force)  # visible in the estimates
        if force:
            log.warning("template re-registration forced at %s N: averaging the next %s frames as they are, "
                        "their load compensated", "unknown" if load is None else f"{load:.3f}", n)
            return json.dumps({"status": "registering", "frames": n, "forced": True, "load_n": load}).encode()
        log.info("template re-registration requested: waiting for %s frames of an unloaded, still contact", n)
        return json.dumps({"status": "registering", "frames": n}).encode()

    def _newest_load_n(self) -> float | None:
        w = self._newest_wrench
        return None if w is None else math.hypot(w.force_n[0], w.force_n[1])

    def template_status(self) -> dict[str, object]:
        """The template's part of ``estimator/stats``: ``state`` (``registered`` or, while
        there is none, ``averaging`` / ``waiting``), and for the template in use its
        source, age_s, load_n and displacement_m at registration."""
        assert self.rt is not None
        if self.template is not None:
            return {"state": "registered", **self.template.describe(self.rt.now_ns())}
        r = self._registrar
        waited = None
        if r.first_stamp_ns is not None and self._last_frame is not None:
            waited = (self._last_frame[1] - r.first_stamp_ns) * 1e-9
        return {"state": "waiting" if r.state == "waiting" else "averaging", "source": None,
                "window_frames": r.window_frames, "frames": self.settings.template_frames,
                "newest_load_n": r.newest_load_n, "waited_s": waited, "forced": r.forced}

    def stats(self) -> dict[str, object]:
        """``estimator/stats``: the template and the service's counters."""
        return {"template": self.template_status(), "published": self.published, "gross_slips": self.gross_slips,
                "dropped_too_old": self.dropped_too_old, "dropped_duplicate": self.dropped_duplicate,
                "dropped_other_publisher": self.dropped_other_publisher,
                "queue_dropped": getattr(self.rt, "dropped", 0),
                "rejected_stamps": dict(self.stamps.rejected),
                "stamp_lag_s": self.stamps.lags_s, "stamp_offset_s": self.stamps.offsets_s,
                "template_store": self.template_store}

    def on_stats_query(self, payload: bytes | None) -> bytes:
        return json.dumps(self.stats()).encode()

    def _offer_candidates(self, expire: bool = False) -> None:
        """Answer the frames taken while there is no template, in order, once the wrench
        at their stamp is known: each is offered to the registrar (interpolated, so the
        registration depends on the stamps alone and a replay registers the same
        template) and answered with the registration's reason; the frame that completes
        the template, and any after it, are estimated against it. ``expire`` as in
        ``_resolve_pending``: a frame past its deadline is answered ``wrench_timeout``
        (or ``no_wrench``; in a replay, where the live run said so) but still offered
        once its wrench is in, so when the wrench came does not change the template.
        A frame whose wrench has a gap or is invalid is answered so and not offered."""
        assert self.rt is not None
        now = self.rt.now_ns()
        for c in self._candidates:  # the answers that cannot wait for the wrench
            if c.answered:
                continue
            live_timeout = None if self._timeouts is None else self._timeouts.get(c.seq)
            status, _ = self.buffer.lookup(c.stamp_ns)
            waiting = status in (Lookup.WAIT, Lookup.EMPTY)
            if live_timeout is not None:
                self._answer_template_frame(c, live_timeout)
            elif waiting and expire and now >= c.deadline_ns and self._timeouts is None:
                self._answer_template_frame(c, WRENCH_TIMEOUT if status is Lookup.WAIT else NO_WRENCH)
            else:
                break  # this one waits on, and every later one with it
        while self._candidates and self.template is None:
            c = self._candidates[0]
            status, aligned = self.buffer.lookup(c.stamp_ns)
            if status in (Lookup.WAIT, Lookup.EMPTY):
                break
            self._candidates.popleft()
            if c.timeout is not None:
                c.timeout.cancel()
            if status is not Lookup.OK or aligned is None:
                # no usable wrench: not offered, and no run broken (the stillness check
                # spans the gap)
                if status is Lookup.TOO_OLD and not c.answered:
                    self.dropped_too_old += 1
                elif not c.answered:
                    self._publish_invalid(c.seq, c.stamp_ns, status.value, c.measurement)
                continue
            force = (aligned.force_n[0], aligned.force_n[1])
            reg = self._registrar.offer(Candidate(c.seq, c.stamp_ns, c.image, c.measurement, force))
            if reg is not None:
                self._register(reg)
            if c.answered:
                continue
            if self.template is None:
                self._publish_invalid(c.seq, c.stamp_ns, self._template_reason(), c.measurement)
            else:
                self._admit(c.seq, c.stamp_ns, c.measurement, c.deadline_ns)
        if self.template is not None:
            while self._candidates:  # newer than the template: estimated against it
                c = self._candidates.popleft()
                if c.timeout is not None:
                    c.timeout.cancel()
                if not c.answered:
                    self._admit(c.seq, c.stamp_ns, c.measurement, c.deadline_ns)
        while len(self._candidates) > self.settings.template_frames and self._candidates[0].answered:
            self._candidates.popleft()  # the wrench has stopped: keep no more than a template's worth

    def _answer_template_frame(self, c: _TemplateFrame, reason: str) -> None:
        c.answered = True
        if c.timeout is not None:
            c.timeout.cancel()
        self._publish_invalid(c.seq, c.stamp_ns, reason, c.measurement)

    def _register(self, reg: tpl.Registration) -> None:
        try:
            template = self._make_template([c.image for c in reg.frames])
        except ContactImageError as err:
            # each frame was measured alone; their mean was not (a moving contact)
            log.warning("template from %s frames not measured (%s): waiting for others", len(reg.frames), err)
            self._registrar.reset()
            return
        self.template = RegisteredTemplate.build(template, reg.source, reg.frames[-1].stamp_ns, reg.mean_force_n,
                                                 self.settings.rig)
        self._template_confirmed = True
        t = self.template
        level = logging.WARNING if reg.source == tpl.REGISTERED_UNDER_LOAD else logging.INFO
        log.log(level, "template %s (%s) from frames %s-%s: radius %.2f px, residual load %.3f N "
                "(%+.3f, %+.3f), compensated as a displacement of %.2f um", reg.source, reg.reason,
                reg.frames[0].seq, reg.frames[-1].seq, t.measurement.contact_radius_px, t.residual_load_n,
                *t.residual_force_n, t.residual_displacement_m * 1e6)
        if self.template_store:
            try:
                tpl.save(self.template_store, t, self.settings.rig)
            except OSError as err:
                log.warning("template not stored at %s: %s", self.template_store, err)
                assert self.rt is not None
                self.rt.report_error(f"template not stored: {err}")

    def _template_reason(self) -> str:
        if self._announce_reason:
            self._announce_reason = False
            return self._registering_reason
        return WAITING_FOR_UNLOADED if self._registrar.state == "waiting" else self._registering_reason

    # ------------------------------------------------------------------ inputs
    def _bad_stamp(self, what: str, stamp_ns: int) -> bool:
        """A stamp beyond common.clock's bound from now: counted, reported, never used."""
        assert self.rt is not None
        return self.stamps.reject(what, stamp_ns, self.rt.now_ns(), self.rt.report_error)

    def on_wrench(self, msg: Wrench) -> None:
        if self._bad_stamp("wrench", msg.stamp_ns):
            return
        sample = WrenchSample(msg.stamp_ns - self._wrench_latency_ns, msg.seq, msg.force_n, msg.torque_nm, msg.valid)
        self.buffer.add(sample)
        if sample.valid and (self._newest_wrench is None or sample.stamp_ns > self._newest_wrench.stamp_ns):
            self._newest_wrench = sample
        self._resolve_pending()
        if self._candidates:  # newer than every pending frame: after them
            self._offer_candidates()

    def on_deadline(self) -> None:
        """Time out the frames whose wrench is late (a frame's timer, at its deadline).
        Both runtimes run a message that arrived before a timer was due ahead of it, so
        a wrench already on its way is taken before the frame that waits for it times out."""
        self._resolve_pending(expire=True)
        self._offer_candidates(expire=True)

    def _drop_frame(self, msg: Frame) -> bool:
        """Whether ``msg`` is dropped, not answered (counted): a repeat or an older frame
        of the camera followed (``dropped_duplicate``), or a frame of another publisher
        on the key while the followed one goes on (``dropped_other_publisher``). zenoh
        tells a subscriber no publisher id, so the run of ``seq`` tells them apart (as
        the recorder's gaps do): a frame continues the followed run when its seq is
        1 to ``MAX_SEQ_STEP`` past the previous one. Any other frame stamped
        ``PUBLISHER_SILENT_S`` or more after the followed run's newest starts a run of
        its own, then followed (a restarted camera, seq from 0)."""
        last = self._last_frame
        if last is None:
            return False
        step = msg.seq - last[0]
        if step == 0 or (0 < step <= MAX_SEQ_STEP and msg.stamp_ns <= last[1]):
            self.dropped_duplicate += 1  # a repeated or older frame is not new data
            return True
        if 0 < step <= MAX_SEQ_STEP:
            return False
        if msg.stamp_ns - last[1] >= PUBLISHER_SILENT_S * 1e9:
            log.info("camera/frame: frame seq %s follows seq %s, stamped %.3f s later: a new run of seq "
                     "(a restarted camera), followed", msg.seq, last[0], (msg.stamp_ns - last[1]) * 1e-9)
            return False
        self.dropped_other_publisher += 1
        return True

    def _report_drops(self) -> None:
        """The frames dropped so far in the status' last_error, once a second while the
        count grows (``slipgrip status`` shows it; ``estimator/stats`` has each count)."""
        assert self.rt is not None
        queue = getattr(self.rt, "dropped", 0)  # the runtime's hand-off queue, if it has one
        now = (self.dropped_other_publisher, self.dropped_duplicate, self.dropped_too_old, queue)
        if now == self._reported_drops:
            return
        self._reported_drops = now
        self.rt.report_error(f"frames dropped: {sum(now[:3])} ({now[0]} of another publisher on camera/frame, "
                             f"{now[1]} repeated or older, {now[2]} older than the wrench buffer); "
                             f"{queue} frames and wrenches dropped with the service thread behind")

    def on_frame(self, msg: Frame) -> None:
        if self._bad_stamp("frame", msg.stamp_ns):
            return
        if self._drop_frame(msg):
            return
        self._last_frame = (msg.seq, msg.stamp_ns)
        assert self.rt is not None
        arrived_ns = self.rt.now_ns()
        image = msg.image()
        if self.template is not None and not self._template_confirmed:
            self._template_confirmed = True
            if image.shape != self.template.image.shape:
                log.warning("stored template ignored: it is %s, the frames are %s; registering anew",
                            self.template.image.shape, image.shape)
                self._forget_template("registering_template")
        if self.template is None:
            self._on_template_frame(msg, image)
            if self.template is not None:  # this frame completed it and was estimated
                self._warm = msg
                assert self._prewarm is not None
                self._prewarm.arrived(arrived_ns)
            return
        if image.shape != self.template.image.shape:
            # pixels of another image size are not comparable with the template's
            self._publish_invalid(msg.seq, msg.stamp_ns, "frame_size_changed")
            return
        try:
            measurement = self._measure(image)
        except ContactImageError as err:
            self._publish_invalid(msg.seq, msg.stamp_ns, err.reason)
            return
        deadline = self.rt.now_ns() + int(self.settings.max_wait_ms * 1e6)
        self._admit(msg.seq, msg.stamp_ns, measurement, deadline, self.settings.max_wait_ms * 1e-3)
        self._warm = msg
        assert self._prewarm is not None
        self._prewarm.arrived(arrived_ns)  # after the estimate is out: off the frame's path

    def _admit(self, seq: int, stamp_ns: int, measurement: ContactMeasurement, deadline_ns: int,
               delay_s: float | None = None) -> None:
        """A measured frame against the template: gross slip, else wait for its wrench
        (until ``deadline_ns``, ``delay_s`` from now when the caller knows it)."""
        assert self.rt is not None and self.template is not None
        ecc, relative = self.template.eccentricities(measurement)
        shift = None
        if self._last_dot_px is not None:
            shift = math.hypot(measurement.dot_px[0] - self._last_dot_px[0],
                               measurement.dot_px[1] - self._last_dot_px[1])
        self._last_dot_px = measurement.dot_px
        if shift is not None and shift > self.settings.gross_slip_px:
            self.gross_slips += 1
            self._history_slipped = True
            log.info("gross slip: the dot moved %.2f px since the previous frame", shift)
            self._publish_invalid(seq, stamp_ns, "gross_slip", measurement, ecc, shift)
            return
        pending = _Pending(seq, stamp_ns, deadline_ns, measurement, ecc, shift, relative_ecc=relative)
        self._pending.append(pending)
        self._resolve_pending()
        if self._pending and self._pending[-1] is pending and self._timeouts is None:  # wake at its deadline
            if delay_s is None:
                delay_s = max(deadline_ns - self.rt.now_ns(), 0) * 1e-9
            pending.timeout = self.rt.call_later(delay_s, self.on_deadline)

    def _on_template_frame(self, msg: Frame, image: np.ndarray) -> None:
        """A frame while there is no template: measured, then offered to the registrar
        once the wrench at its stamp is known (it waits for it as any frame does)."""
        assert self.rt is not None
        try:
            measurement = self._measure(image)
        except ContactImageError as err:
            self._registrar.reset()  # no run of frames across one that cannot be measured
            self._publish_invalid(msg.seq, msg.stamp_ns, f"template_{err.reason}")
            return
        if self._candidates and self._candidates[-1].image.shape != image.shape:
            self._registrar.reset()  # frames of two sizes make no template
        if not self._candidates and len(self.buffer) == 0:
            # no wrench has come at all (the force service not up yet): no load to judge
            # the frame by, and none may come; answered at once, not offered
            self._publish_invalid(msg.seq, msg.stamp_ns, self._template_reason(), measurement)
            return
        deadline = self.rt.now_ns() + int(self.settings.max_wait_ms * 1e6)
        waiting = _TemplateFrame(msg.seq, msg.stamp_ns, image.copy(), measurement, deadline)
        self._candidates.append(waiting)
        self._offer_candidates()
        if self._candidates and self._candidates[-1] is waiting and self._timeouts is None:
            waiting.timeout = self.rt.call_later(self.settings.max_wait_ms * 1e-3, self.on_deadline)

    def _measure(self, image: np.ndarray) -> ContactMeasurement:
        """The contact in one frame, with the rig's threshold and method."""
        method = self.settings.rig.vision.method
        return analyze_contact(image, threshold=self._threshold, method=method)

    # ------------------------------------------------------------------ prewarm
    def prewarm(self) -> None:
        """Run the newest frame's path again, from its pixels to the encoded estimate,
        and drop the result. After a frame period of idle (33 ms at 30 fps) the caches
        hold other processes' data (common.prewarm). Nothing is published and no state
        changes."""
        frame, template = self._warm, self.template
        if frame is None or template is None:
            return
        assert self.rt is not None
        try:
            m = self._measure(frame.image())
        except ContactImageError:
            return
        ecc, relative = template.eccentricities(m)
        p = _Pending(frame.seq, self.rt.now_ns(), 0, m, ecc, None, relative_ecc=relative)
        _, aligned = self.buffer.lookup(p.stamp_ns, extrapolate=self._extrapolate)
        if aligned is None:
            aligned = Aligned((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0)
        encode(self._estimate(p, aligned))

    # ------------------------------------------------------------------ output
    def _resolve_pending(self, expire: bool = False) -> None:
        """Publish the waiting frames whose wrench is there, in frame order; with
        ``expire`` (only from a deadline timer, see ``on_deadline``) also those past
        their deadline."""
        if not self._pending:
            return
        assert self.rt is not None
        now = self.rt.now_ns()
        while self._pending:
            p = self._pending[0]
            status, aligned = self.buffer.lookup(p.stamp_ns, extrapolate=self._extrapolate)
            live_timeout = None if self._timeouts is None else self._timeouts.get(p.frame_seq)
            waiting = status in (Lookup.WAIT, Lookup.EMPTY)
            expired = expire and now >= p.deadline_ns and self._timeouts is None
            if waiting and live_timeout is None and not expired:
                return  # frames resolve in order: the rest are newer still
            self._pending.popleft()
            if p.timeout is not None:
                p.timeout.cancel()
            if live_timeout is not None:
                self._publish_invalid(p.frame_seq, p.stamp_ns, live_timeout, p.measurement, p.ecc,
                                      p.dot_shift_px)
            elif status is Lookup.OK:
                assert aligned is not None
                self._publish_estimate(p, aligned)
            elif status is Lookup.TOO_OLD:
                self.dropped_too_old += 1
                log.debug("frame %s older than the wrench buffer: dropped", p.frame_seq)
            elif status in (Lookup.WAIT, Lookup.EMPTY):
                reason = WRENCH_TIMEOUT if status is Lookup.WAIT else NO_WRENCH
                self._publish_invalid(p.frame_seq, p.stamp_ns, reason, p.measurement, p.ecc, p.dot_shift_px)
            else:
                self._publish_invalid(p.frame_seq, p.stamp_ns, status.value, p.measurement, p.ecc,
                                      p.dot_shift_px)

    def _shift_m(self, shift_px: float | None) -> float | None:
        return None if shift_px is None else shift_px / self.settings.rig.vision.pixels_per_m

    def _radius_m(self, m: ContactMeasurement) -> float:
        return m.contact_radius_px / self.settings.rig.vision.pixels_per_m

    def _publish_estimate(self, p: _Pending, w: Aligned) -> None:
        self._publish(self._estimate(p, w))

    def _estimate(self, p: _Pending, w: Aligned) -> SlipEstimate:
        if self.settings.slip_method == "history":
            return self._estimate_history(p, w)
        rig = self.settings.rig
        f_l = math.hypot(w.force_n[0], w.force_n[1])
        a_m = self._radius_m(p.measurement)
        # The load's error at the frame's stamp: the sensor's noise, and the load's rate
        # times the stamps' error. At a load's onset (f_l small, changing fast) the
        # second is several times the first, and phi, ill-conditioned there, with it.
        timing_n = self.buffer.load_rate(p.stamp_ns) * self.settings.stamp_error_ms * 1e-3
        r: SlipResult = estimate_slip(
            p.ecc[0], p.ecc[1], a_m, f_l, rig.finger, rig.vision.eccentricity,
            displacement_noise_m=self.settings.displacement_noise_px / rig.vision.pixels_per_m,
            force_noise_n=math.hypot(self.settings.force_noise_n, timing_n),
        )
        return SlipEstimate(
            stamp_ns=p.stamp_ns,
            phi=r.phi,
            gamma=r.gamma,
            alpha=r.alpha,
            contact_radius_m=a_m,
            eccentricity=p.ecc,
            displacement_m=r.displacement_m,
            tangential_force_n=f_l,
            normal_force_n=abs(w.force_n[2]),
            valid=r.valid,
            reason=r.reason,
            frame_seq=p.frame_seq,
            wrench_skew_ns=w.skew_ns,
            phi_std=r.phi_std if r.valid and math.isfinite(r.phi_std) else None,
            dot_shift_m=self._shift_m(p.dot_shift_px),
        )

    def _history_for_template(self, along: tuple[float, float]) -> HistoryEstimator:
        """The history estimator of the template in use, started on the template's state
        when the template changed: its radius and its residual load along ``along``, the
        load's direction (the bank is one axis: a residual across the load, the sensor's
        offset on the other axis, is not a displacement along it)."""
        t = self.template
        if self._history is None or self._history_template is not t:
            h = HistoryEstimator(self.settings.rig.finger, HistorySettings(forget_s=self.settings.history_forget_s))
            if t is not None:
                fx0, fy0 = t.residual_force_n
                h.register(t.contact_radius_m, fx0 * along[0] + fy0 * along[1])
            self._history, self._history_template = h, t
            self._history_slipped = False
            self._history_last = None
        return self._history

    def _estimate_history(self, p: _Pending, w: Aligned) -> SlipEstimate:
        """phi from the contact's history (common.history_estimation): the frame's radius,
        load and eccentricity along the load advance a bank of contact-memory models, one
        per candidate mu, and the best mu gives phi = f_l / (mu_hat F_N(a))."""
        rig = self.settings.rig
        fx, fy, fz = w.force_n
        f_l = math.hypot(fx, fy)
        a_m = self._radius_m(p.measurement)
        t = self.template
        # the eccentricity against the template itself: the history adds each candidate's
        # own displacement at the template back (exact, where the template's
        # compensation is the small-load form)
        ex, ey = p.relative_ecc if p.relative_ecc is not None else p.ecc
        reason: str | None = None
        if not all(math.isfinite(v) for v in (ex, ey, a_m, f_l)):
            reason = "non_finite_input"
        elif a_m <= 0:
            reason = "no_contact"
        elif abs(ex) > 1.0 or abs(ey) > 1.0:
            reason = "eccentricity_out_of_range"
        if reason is not None:
            return self._history_invalid(p, w, reason, a_m, f_l)
        # along the load (the image axes are the wrench's x and y): the component across
        # it is noise, and a signed reading lets the load fall below the template's. The
        # direction is the frame's load, else the template's residual, else +y.
        if f_l > DEFAULT_MIN_TANGENTIAL_FORCE_N:
            ux, uy = fx / f_l, fy / f_l
        elif t is not None and t.residual_load_n > DEFAULT_MIN_TANGENTIAL_FORCE_N:
            ux, uy = (v / t.residual_load_n for v in t.residual_force_n)
        else:
            ux, uy = 0.0, 1.0
        h = self._history_for_template((ux, uy))
        if self._history_slipped:  # the contact slid: its springs are not the bank's
            h.reset_contact(a_m, f_l)
            self._history_slipped = False
        timing_n = self.buffer.load_rate(p.stamp_ns) * self.settings.stamp_error_ms * 1e-3
        r = h.update(p.stamp_ns * 1e-9, a_m, f_l, ex * ux + ey * uy,
                     self.settings.displacement_noise_px / rig.vision.pixels_per_m,
                     math.hypot(self.settings.force_noise_n, timing_n), self._history_path(p.stamp_ns))
        self._history_last = (p.stamp_ns, a_m, abs(fz))
        if f_l < DEFAULT_MIN_TANGENTIAL_FORCE_N:
            return self._history_invalid(p, w, "tangential_force_below_floor", a_m, f_l)
        if not (math.isfinite(r.phi) and r.phi_std <= self.settings.max_phi_std):
            return self._history_invalid(p, w, MU_NOT_OBSERVED, a_m, f_l, r.displacement_m)
        alpha = alpha_from_displacement(r.displacement_m, a_m, f_l, rig.finger)
        return SlipEstimate(
            stamp_ns=p.stamp_ns, phi=r.phi, gamma=1.0 - r.phi, alpha=alpha, contact_radius_m=a_m,
            eccentricity=p.ecc, displacement_m=r.displacement_m, tangential_force_n=f_l,
            normal_force_n=abs(fz), valid=True, reason=None, frame_seq=p.frame_seq,
            wrench_skew_ns=w.skew_ns, phi_std=r.phi_std, dot_shift_m=self._shift_m(p.dot_shift_px),
        )

    def _history_path(self, stamp_ns: int) -> list[tuple[float, float]] | None:
        """The (a, f_l) the contact went through since the history's last frame: the
        force samples between the two frames, a from the last frame's by Hertz's
        a ~ f_n^(1/3) (None, a straight line, without a normal force to scale by)."""
        last = self._history_last
        if last is None:
            return None
        stamp0, a0, fn0 = last
        if not fn0 > 0.05:
            return None
        path = []
        for sm in self.buffer.between(stamp0, stamp_ns):
            fx, fy, fz = sm.force_n
            fn = abs(fz)
            if not fn > 0:
                return None
            path.append((a0 * (fn / fn0) ** (1.0 / 3.0), math.hypot(fx, fy)))
        return path or None

    def _history_invalid(self, p: _Pending, w: Aligned, reason: str, a_m: float, f_l: float,
                         displacement_m: float = NAN) -> SlipEstimate:
        return SlipEstimate(
            stamp_ns=p.stamp_ns, phi=NAN, gamma=NAN, alpha=NAN, contact_radius_m=a_m,
            eccentricity=p.ecc, displacement_m=displacement_m, tangential_force_n=f_l,
            normal_force_n=abs(w.force_n[2]), valid=False, reason=reason, frame_seq=p.frame_seq,
            wrench_skew_ns=w.skew_ns, phi_std=None, dot_shift_m=self._shift_m(p.dot_shift_px),
        )

    def _publish_invalid(
        self,
        frame_seq: int,
        stamp_ns: int,
        reason: str,
        m: ContactMeasurement | None = None,
        ecc: tuple[float, float] = (NAN, NAN),
        dot_shift_px: float | None = None,
    ) -> None:
        self._publish(
            SlipEstimate(
                stamp_ns=stamp_ns,
                phi=NAN,
                gamma=NAN,
                alpha=NAN,
                contact_radius_m=self._radius_m(m) if m is not None else NAN,
                eccentricity=ecc,
                displacement_m=NAN,
                tangential_force_n=NAN,
                normal_force_n=NAN,
                valid=False,
                reason=reason,
                frame_seq=frame_seq,
                wrench_skew_ns=-1,
                dot_shift_m=self._shift_m(dot_shift_px),
            )
        )

    def _publish(self, msg: SlipEstimate) -> None:
        assert self.rt is not None
        self.published += 1
        self.rt.publish(keys.SLIP, msg)


def add_estimator_args(parser: argparse.ArgumentParser, *, template_store: str = tpl.STORE_NONE) -> None:
    """The estimator's own flags (the finger and camera flags come from common.config).
    ``template_store``: the default of ``--template-store``, ``none`` (a replay) or
    ``auto`` (the service: the state directory's file of its rig)."""
    add_args(parser, EstimatorSettings, title="estimator", defaults={"template_store": template_store})


def estimator_settings(args: argparse.Namespace, rig: RigSettings,
                       toml: Mapping[str, Any] | None = None) -> EstimatorSettings:
    """Settings from parsed flags over rig.toml ``[estimator]`` (``args.config`` or
    ``toml``; keys: the fields' names); raises ConfigError naming a bad one."""
    config = config_of(args) if toml is None else toml
    store = getattr(args, "template_store", None)
    table = table_of(config, SECTION)
    if not settings_given(args, "template_store") and "template_store" in table:
        store = table["template_store"]
    return from_args(
        EstimatorSettings, args, config, section=SECTION, rig=rig,
        template_store=tpl.resolve_store(store, getattr(args, "rig", None) or keys.DEFAULT_RIG),
    )

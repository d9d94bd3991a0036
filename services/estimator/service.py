"""The estimator service: frames and wrench in, one slip estimate per frame out.

Keys in: ``camera/frame`` (Frame), ``force/wrench`` (Wrench).
Key out: ``estimator/slip`` (SlipEstimate), stamped with the frame's capture time.
Queryable: ``estimator/template``: re-register the neutral template from the
next ``template_frames`` frames (reply: JSON).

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
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from common import keys
from common.config import RigSettings
from common.errors import ConfigError, ContactImageError
from common.estimation import SlipResult, estimate_slip
from common.messages import Frame, SlipEstimate, Wrench, encode
from common.prewarm import Prewarm, check_lead_ms
from common.runtime import Runtime, Timer
from common.vision import ContactMeasurement, Template, analyze_contact, load_image
from services.estimator.alignment import Aligned, Lookup, WrenchBuffer, WrenchSample

log = logging.getLogger(__name__)

NAN = math.nan
ALIGNMENTS = ("interpolate", "extrapolate")
WRENCH_TIMEOUT, NO_WRENCH = "wrench_timeout", "no_wrench"
#: the answers that depend on when the estimator received the wrench
TIMEOUT_REASONS = (WRENCH_TIMEOUT, NO_WRENCH)


@dataclass(frozen=True)
class EstimatorSettings:
    """The estimator's settings; ``rig`` holds the finger and camera constants."""

    rig: RigSettings = field(default_factory=RigSettings)
    max_skew_ms: float = 5.0
    max_wait_ms: float = 20.0
    alignment: str = "interpolate"
    template_frames: int = 10
    template_file: str | None = None
    wrench_buffer: int = 4096
    # one-sigma measurement noise, for phi_std: the dot is located to about 0.005 px
    # per frame at 2 grey levels of noise (docs/vision.md); the force to a few mN
    displacement_noise_px: float = 0.005
    force_noise_n: float = 0.003
    # one-sigma error of a frame's stamp against the wrench's (exposure vs stamp, the
    # sensor's filter): while the load changes it is an error in f_l of the load's
    # rate times this, which dominates phi_std at a load's onset (see _estimate)
    stamp_error_ms: float = 2.0
    # the dot is stuck to the plate while the contact sticks; a frame-to-frame jump
    # larger than this is gross slip (the dot is located to ~0.01 px)
    gross_slip_px: float = 0.3
    # how long before its stamp a wrench was measured (bus transfer, the sensor's own
    # filter): subtracted from every wrench stamp before the alignment
    wrench_latency_ms: float = 0.0
    # this long before the next frame is due, run the newest frame's whole path again
    # without publishing, so the next frame finds warm caches; 0: off (see prewarm())
    prewarm_ms: float = 0.0

    def __post_init__(self) -> None:
        if not self.max_skew_ms > 0:
            raise ConfigError(f"max_skew_ms = {self.max_skew_ms!r}: must be > 0")
        if self.alignment not in ALIGNMENTS:
            raise ConfigError(f"alignment = {self.alignment!r}: must be one of {', '.join(ALIGNMENTS)}")
        if not self.max_wait_ms >= 0:
            raise ConfigError(f"max_wait_ms = {self.max_wait_ms!r}: must be >= 0")
        if not 1 <= self.template_frames <= 10_000:
            raise ConfigError(f"template_frames = {self.template_frames!r}: must be in [1, 10000]")
        if not 0 <= self.wrench_latency_ms <= 100:
            raise ConfigError(f"wrench_latency_ms = {self.wrench_latency_ms!r}: must be in [0, 100] ms")
        check_lead_ms(self.prewarm_ms)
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
    ecc: tuple[float, float]
    dot_shift_px: float | None
    timeout: Timer | None = None  # fires at the deadline; cancelled once resolved


class EstimatorService:
    """Frames + wrench -> SlipEstimate, one per frame (see the module docstring)."""

    name = "estimator"

    def __init__(self, settings: EstimatorSettings, *, timeouts: Mapping[int, str] | None = None) -> None:
        self.settings = settings
        self._timeouts = timeouts
        vision = settings.rig.vision
        self._threshold: int | str = "auto" if vision.threshold is None else vision.threshold
        self.buffer = WrenchBuffer(settings.wrench_buffer, int(settings.max_skew_ms * 1e6))
        self._wrench_latency_ns = int(settings.wrench_latency_ms * 1e6)
        self._extrapolate = settings.alignment == "extrapolate"
        self.template: Template | None = None
        self._template_images: list[np.ndarray] = []
        self._registering_reason = "registering_template"
        self._pending: deque[_Pending] = deque()
        self._last_frame: tuple[int, int] | None = None  # (seq, stamp) of the newest frame
        self._last_dot_px: tuple[float, float] | None = None
        self._warm: Frame | None = None  # the newest analysed frame, for prewarm()
        self._prewarm: Prewarm | None = None
        self.gross_slips = 0
        self.dropped_too_old = 0
        self.dropped_duplicate = 0
        self.published = 0
        self.rt: Runtime | None = None
        if settings.template_file:
            image = load_image(settings.template_file, "--template", grey=True)
            self.template = self._make_template([image])

    # ------------------------------------------------------------------ wiring
    @property
    def prewarms(self) -> int:
        return self._prewarm.runs if self._prewarm is not None else 0

    def attach(self, rt: Runtime) -> None:
        self.rt = rt
        self._prewarm = Prewarm(rt, self.settings.prewarm_ms, self.prewarm)
        rt.subscribe(keys.WRENCH, Wrench, self.on_wrench)
        rt.subscribe(keys.FRAME, Frame, self.on_frame)
        rt.queryable("estimator/template", self.on_template_query)

    def close(self) -> None:
        """Publish what is still waiting, as timed out, so no frame goes unanswered."""
        while self._pending:
            p = self._pending.popleft()
            self._publish_invalid(p.frame_seq, p.stamp_ns, WRENCH_TIMEOUT, p.measurement, p.ecc,
                                  p.dot_shift_px)

    # ------------------------------------------------------------------ template
    def _make_template(self, images: list[np.ndarray]) -> Template:
        vision = self.settings.rig.vision
        return Template.from_frames(images, threshold=self._threshold, method=vision.method)  # type: ignore[arg-type]

    def on_template_query(self, payload: bytes | None) -> bytes:
        """Re-register the template from the next frames; replies JSON."""
        self.template = None
        self._template_images = []
        self._last_dot_px = None  # a re-tare may follow a move: no jump to compare against
        self._registering_reason = "re_registering_template"  # visible in the estimates
        n = self.settings.template_frames
        log.info("template re-registration requested: averaging the next %s frames", n)
        return json.dumps({"status": "registering", "frames": n}).encode()

    # ------------------------------------------------------------------ inputs
    def on_wrench(self, msg: Wrench) -> None:
        self.buffer.add(
            WrenchSample(msg.stamp_ns - self._wrench_latency_ns, msg.seq, tuple(msg.force_n), tuple(msg.torque_nm), msg.valid)  # type: ignore[arg-type]
        )
        self._resolve_pending()

    def on_deadline(self) -> None:
        """Time out the frames whose wrench is late (a frame's timer, at its deadline).
        Both runtimes run a message that arrived before a timer was due ahead of it, so
        a wrench already on its way is taken before the frame that waits for it times out."""
        self._resolve_pending(expire=True)

    def on_frame(self, msg: Frame) -> None:
        if self._last_frame is not None and (
            msg.seq == self._last_frame[0] or msg.stamp_ns <= self._last_frame[1]
        ):
            self.dropped_duplicate += 1  # a repeated or older frame is not new data
            return
        self._last_frame = (msg.seq, msg.stamp_ns)
        assert self.rt is not None
        arrived_ns = self.rt.now_ns()
        image = msg.image()
        if self.template is None:
            self._template_images.append(image.copy())
            if len(self._template_images) < self.settings.template_frames:
                self._publish_invalid(msg.seq, msg.stamp_ns, self._registering_reason)
                return
            try:
                self.template = self._make_template(self._template_images)
            except ContactImageError as err:
                self._template_images = []
                self._publish_invalid(msg.seq, msg.stamp_ns, f"template_{err.reason}")
                return
            finally:
                self._template_images = []
            log.info("template registered: radius %.2f px", self.template.measurement.contact_radius_px)
        if image.shape != self.template.image.shape:
            # pixels of another image size are not comparable with the template's
            self._publish_invalid(msg.seq, msg.stamp_ns, "frame_size_changed")
            return
        try:
            measurement = self._measure(image)
        except ContactImageError as err:
            self._publish_invalid(msg.seq, msg.stamp_ns, err.reason)
            return
        ecc = self.template.eccentricity(measurement)
        shift = None
        if self._last_dot_px is not None:
            shift = math.hypot(measurement.dot_px[0] - self._last_dot_px[0],
                               measurement.dot_px[1] - self._last_dot_px[1])
        self._last_dot_px = measurement.dot_px
        if shift is not None and shift > self.settings.gross_slip_px:
            self.gross_slips += 1
            log.info("gross slip: the dot moved %.2f px since the previous frame", shift)
            self._publish_invalid(msg.seq, msg.stamp_ns, "gross_slip", measurement, ecc, shift)
            return
        deadline = self.rt.now_ns() + int(self.settings.max_wait_ms * 1e6)
        pending = _Pending(msg.seq, msg.stamp_ns, deadline, measurement, ecc, shift)
        self._pending.append(pending)
        self._resolve_pending()
        if self._pending and self._pending[-1] is pending and self._timeouts is None:  # wake at its deadline
            pending.timeout = self.rt.call_later(self.settings.max_wait_ms * 1e-3, self.on_deadline)
        self._warm = msg
        assert self._prewarm is not None
        self._prewarm.arrived(arrived_ns)  # after the estimate is out: off the frame's path

    def _measure(self, image: np.ndarray) -> ContactMeasurement:
        """The contact in one frame, with the rig's threshold and method."""
        method = self.settings.rig.vision.method
        return analyze_contact(image, threshold=self._threshold, method=method)  # type: ignore[arg-type]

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
        p = _Pending(frame.seq, self.rt.now_ns(), 0, m, template.eccentricity(m), None)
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


def add_estimator_args(parser: argparse.ArgumentParser) -> None:
    """The estimator's own flags (the finger and camera flags come from common.config)."""
    d = EstimatorSettings()
    g = parser.add_argument_group("estimator")
    g.add_argument("--max-skew-ms", type=float, default=d.max_skew_ms,
                   help="a wrench neighbour farther than this from the frame stamp: invalid (%(default)s)")
    g.add_argument("--max-wait-ms", type=float, default=d.max_wait_ms,
                   help="how long a frame waits for the wrench to reach its stamp (%(default)s)")
    g.add_argument("--alignment", choices=ALIGNMENTS, default=d.alignment,
                   help="interpolate: wait for the wrench sample after the frame's stamp; extrapolate: "
                        "extend the line through the samples of the last --max-skew-ms instead, no wait "
                        "(lower latency, not reproducible by a replay) (%(default)s)")
    g.add_argument("--template-frames", type=int, default=d.template_frames,
                   help="neutral frames averaged into the template (%(default)s)")
    g.add_argument("--template", default=None, metavar="FILE",
                   help="a neutral image to use as the template instead of the first frames")
    g.add_argument("--wrench-latency-ms", type=float, default=d.wrench_latency_ms,
                   help="how long before its stamp a wrench was measured (transfer, sensor filter); "
                        "subtracted before the alignment (%(default)s ms)")
    g.add_argument("--prewarm-ms", type=float, default=d.prewarm_ms, metavar="MS",
                   help="this long before the next frame is due, run the newest frame's path again "
                        "without publishing, so the next frame finds warm caches; for frame periods "
                        "of 10 ms and more; 0: off (%(default)s)")
    g.add_argument("--gross-slip-px", type=float, default=d.gross_slip_px,
                   help="a dot jump between frames above this is gross slip (%(default)s px)")
    g.add_argument("--displacement-noise-px", type=float, default=d.displacement_noise_px,
                   help="one-sigma noise of the measured displacement, for phi_std (%(default)s px)")
    g.add_argument("--force-noise-n", type=float, default=d.force_noise_n,
                   help="one-sigma noise of the tangential force, for phi_std (%(default)s N)")
    g.add_argument("--stamp-error-ms", type=float, default=d.stamp_error_ms,
                   help="one-sigma error of a frame's stamp against the wrench's; times the load's "
                        "rate it is a force error, for phi_std (%(default)s ms)")


def estimator_settings(args: argparse.Namespace, rig: RigSettings) -> EstimatorSettings:
    """Settings from parsed flags; raises ConfigError naming a bad one."""
    return EstimatorSettings(
        rig=rig,
        max_skew_ms=args.max_skew_ms,
        max_wait_ms=args.max_wait_ms,
        alignment=args.alignment,
        template_frames=args.template_frames,
        template_file=args.template,
        displacement_noise_px=args.displacement_noise_px,
        gross_slip_px=args.gross_slip_px,
        wrench_latency_ms=args.wrench_latency_ms,
        force_noise_n=args.force_noise_n,
        stamp_error_ms=args.stamp_error_ms,
        prewarm_ms=args.prewarm_ms,
    )

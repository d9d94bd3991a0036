"""The slip margin from the contact's history: mu fitted with a contact-memory model.

The per-frame inversion (common.estimation) reads alpha = 16 G a delta / ((6 - 3 nu) f_l)
and takes the monotonic Cattaneo-Mindlin curve for granted. A real contact has
memory (Mindlin-Deresiewicz): after unloading, or after the grip rose at a
constant load, the same (a, delta, f_l) means another phi, and the inversion
reads it as approaching slip (docs/physics.md, "Contact memory").

Here mu is the one unknown. A bank of contacts, one per candidate mu on a
logarithmic grid (common.mdr.SpringRows), is driven through the measured
history (the contact radius from the image, the tangential force from the
sensor); each predicts the displacement delta the camera should see. Each
frame's measured delta scores every candidate by its squared, noise-weighted
residual; the scores are summed with exponential forgetting (``forget_s``), so
evidence from a well-conditioned moment (phi high) keeps informing the estimate
when the load drops to where a single frame says little. The best mu (parabolic
refinement of the score in log mu, with a broad prior) gives

    phi = f_l / (mu_hat F_N(a)),   F_N(a) = (4/3) E* a^3 / R (the model's own),

and phi_std from the score's curvature, scaled up by sqrt(chi2 / n) when the
residuals are larger than the noise says (the model and the data disagree).

The memory family's load goes through a play (backlash) of half-width
``PLAY_SIGMAS`` force noises before its springs see it (the noise: the larger of
the caller's ``force_noise_n`` and the estimator's own, from the force samples'
successive differences). Every down-up of the sensor's noise would otherwise be an
unloading and a reloading, which Mindlin-Deresiewicz remembers: after such an
excursion the bank's delta lies above the monotonic curve, a higher mu fits it,
and the memory family, whose response to the noise is the flatter one, outscores
the memoryless family on a contact without memory (the hold read mu 1.0-1.1 at a
true 0.8; the demo's plateau, phi 0.2, with the estimator alone, a bias of -0.004
at the real-time board's 4.7 mN: docs/experiments.md). While the load stands within the band, the play's
output goes on along its leg to the mean of the samples (a grip changed under a
standing load then acts on the load the contact carries). The output still lags
the load by up to the half-width, so each frame's prediction is the committed
state moved on to the frame's own measured load along the current leg: a probe on
the bank's own curve where the load goes on in the leg's direction, its mirror
image (the same curve, continued backwards) where it went back by less than the
play. A load change of more than twice the half-width is a reversal as before.

A template registered under a residual load f_l0 (radius a0) shows each
candidate's displacement relative to the one it had then: the bank is loaded
monotonically to (a0, f_l0) first, and each candidate's own delta0 is added back
to the measured displacement since the template (in metres: the template's offset
is subtracted in pixels, services/estimator/template.py), so no linearisation is
assumed.

Pure: numpy only, no I/O, no clocks (the caller passes the stamps).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError
from common.mdr import EXTENT_RADII, SpringRows, stiffness_ratio
from common.physics import Finger, offset_of_eccentricity

#: a chi2 per frame above this says the model does not fit: phi_std counts the frames as one
MISFIT_CHI2 = 4.0

#: families whose best scores are closer than this (chi2; a likelihood ratio below e) are not
#: told apart by the data
FAMILY_GAP_CHI2 = 2.0

#: substeps at most between two frames (HistoryEstimator._advance)
MAX_SUBSTEPS = 24

#: half-width of the play (backlash) the memory family's load goes through, in
#: one-sigma noises of the tangential force (``force_noise_n``): a load reversal
#: counts once the load has come back by more than twice this. A Gaussian sample
#: lies beyond 4 sigma on one side once in 31,600 (3.2e-5): at the force sensor's
#: 500 Hz once a minute, so over the score's 20 s a standing load's noise turns the
#: play's output less than once, where without it every sample is a reversal the
#: memory model remembers. At 3 sigma it would be 0.7 times a second.
PLAY_SIGMAS = 4.0

#: the force samples whose successive differences give the estimator's own noise of
#: the load (a second of the sensor's 500 Hz): the play's sigma is the larger of it
#: and the caller's ``force_noise_n``
NOISE_WINDOW = 500

#: the measured (a, f_l) samples kept to pair the play's output with the radius the
#: contact had when the load was there (HistoryEstimator._advance)
RECENT_SAMPLES = 64

#: median |x[i+1] - x[i]| of white Gaussian samples, in their sigma: sqrt(2) * 0.6745
_MEDIAN_ABS_DIFF = math.sqrt(2.0) * 0.674490

#: how the estimator may estimate phi: from the contact's history (this module) or by
#: the per-frame inversion of common.estimation (the paper's)
SLIP_METHODS = ("history", "inversion")

@dataclass(frozen=True)
class HistorySettings:
    """Settings of the history estimator."""

    mu_min: float = 0.08
    mu_max: float = 3.0
    candidates: int = 192  # 1.9 % apart: a memorised state frozen near slip is that sensitive to mu
    springs: int = 600  # over [0, 2R] (common.mdr): a spacing of R/300
    # how long a frame's evidence counts (exponential forgetting), s: long enough to
    # carry mu across a low-load stretch, short enough to follow a new object
    forget_s: float = 20.0
    # a broad prior on log mu, so a flat score (no load yet) still has a minimum
    prior_mu: float = 0.5
    prior_log_sigma: float = 1.5
    # one-sigma relative error of the model itself (the finger's constants, Hertz at
    # a/R ~ 0.5): added to each frame's displacement noise in quadrature
    model_error: float = 0.003

    def __post_init__(self) -> None:
        if not 0 < self.mu_min < self.mu_max <= 5:
            raise ConfigError(f"mu range [{self.mu_min!r}, {self.mu_max!r}]: need 0 < min < max <= 5")
        if not 8 <= self.candidates <= 400:
            raise ConfigError(f"candidates = {self.candidates!r}: must be in [8, 400]")
        if not 100 <= self.springs <= 10000:
            raise ConfigError(f"springs = {self.springs!r}: must be in [100, 10000]")
        if not 0.1 <= self.forget_s <= 3600:
            raise ConfigError(f"forget_s = {self.forget_s!r}: must be in [0.1, 3600] s")
        if not (0 < self.prior_mu <= 5 and self.prior_log_sigma > 0):
            raise ConfigError(
                f"prior_mu = {self.prior_mu!r}, prior_log_sigma = {self.prior_log_sigma!r}: "
                "need a mu in (0, 5] and a sigma > 0"
            )
        if not 0 <= self.model_error < 0.5:
            raise ConfigError(f"model_error = {self.model_error!r}: must be in [0, 0.5)")


@dataclass(frozen=True)
class HistoryResult:
    """One estimate: phi, its one-sigma error, the fitted mu and how well the model fits."""

    phi: float
    phi_std: float
    mu_hat: float
    displacement_m: float  # the measured delta along the load (the best candidate's reading)
    chi2_per_frame: float  # forgotten sum of squared normalised residuals over its weight
    frames: float  # the forgotten weight of the evidence (frames)
    model: str  # the family that fits best: "memory" or "cattaneo"


#: the two model families, in the order of the score's rows
FAMILIES = ("memory", "cattaneo")


class HistoryEstimator:
    """phi from the history of (a, f_l, delta); see the module docstring.

    Two families of candidates are scored side by side: ``memory`` (the contact
    remembers its history: Mindlin-Deresiewicz by MDR, a real contact) and
    ``cattaneo`` (the monotonic closed form at every instant, no memory: the
    paper's model, and the simulated rig's default). They agree while the load
    rises at a steady grip; where they part (unloading, a grip change under load)
    the data choose, and the estimate takes the mu of the family that fits best.

    Call :meth:`register` once with the template's state, then :meth:`update` for
    each measured frame in stamp order. :meth:`reset_contact` after a gross slip.
    """

    def __init__(self, finger: Finger, settings: HistorySettings | None = None) -> None:
        self.finger = finger
        self.settings = s = settings or HistorySettings()
        self.mu = np.geomspace(s.mu_min, s.mu_max, s.candidates)
        self._log_mu = np.log(self.mu)
        self._prior = ((self._log_mu - math.log(s.prior_mu)) / s.prior_log_sigma) ** 2
        self._scale = self.mu * stiffness_ratio(finger) / finger.radius_m  # delta = scale a^2 bracket
        self._hertz = 4.0 * finger.effective_modulus_pa / (3.0 * finger.radius_m)  # F_N = hertz a^3
        self.rows = SpringRows(finger, self.mu, s.springs)
        self.score = np.zeros((len(FAMILIES), s.candidates))
        self.weight = 0.0
        self._last_stamp_s: float | None = None
        self._delta0 = np.zeros((len(FAMILIES), s.candidates))  # each candidate's delta at the template
        self.registered = False
        self._last_state: tuple[float, float] | None = None  # (a, f_l) of the last step
        self._leg = 1.0  # the direction the play's output last moved in (+1 loading, -1 unloading)
        self._within = (0, 0.0)  # load samples since the play's output was last pushed: count, sum
        self._recent: deque[tuple[float, float]] = deque(maxlen=RECENT_SAMPLES)  # (a, f_l) as measured
        self._diffs: deque[float] = deque(maxlen=NOISE_WINDOW)  # |successive differences| of the load
        self._last_sample: float | None = None  # the last force sample of the last path
        self._mu_ref = self.settings.prior_mu  # the last fit's mu, for the noise model
        self._sensitivity = 0.0  # the largest d ln(delta) / d ln(mu) lately (forgotten as the score)

    def _cattaneo(self, contact_radius_m: float, load_n: float) -> np.ndarray:
        """The memoryless family's delta for each mu (the closed form at this instant)."""
        a = contact_radius_m
        f_n = self._hertz * a**3
        phi = np.minimum(abs(load_n) / (self.mu * max(f_n, 1e-300)), 1.0)
        bracket = -np.expm1((2.0 / 3.0) * np.log1p(-np.minimum(phi, 1.0 - 1e-16)))
        return np.copysign(self._scale * a * a * bracket, load_n)

    def register(self, contact_radius_m: float, load_n: float) -> None:
        """The template's state: the contact at radius a0 carrying f_l0 (0 for an unloaded
        template), reached by loading monotonically from zero."""
        self.rows = SpringRows(self.finger, self.mu, self.settings.springs)
        a0 = contact_radius_m
        self._delta0 = np.stack([self.rows.step(a0, load_n), self._cattaneo(a0, load_n)])
        self._start_play(a0, load_n)
        self.score[:] = 0.0
        self.weight = 0.0
        self._sensitivity = 0.0
        self._last_stamp_s = None
        self.registered = True

    def _start_play(self, contact_radius_m: float, load_n: float) -> None:
        """The committed state (a, f_l) reached by monotonic loading: the play's output
        at the load, its leg the load's direction, nothing within the band yet."""
        self._last_state = (contact_radius_m, load_n)
        self._leg = -1.0 if load_n < 0 else 1.0
        self._within = (0, 0.0)
        self._recent.clear()

    def reset_contact(self, contact_radius_m: float, load_n: float) -> None:
        """After a gross slip the contact's state is not the bank's: load every candidate
        monotonically to the present (a, f_l) again; the evidence so far is kept."""
        rows = SpringRows(self.finger, self.mu, self.settings.springs)
        rows.step(contact_radius_m, load_n)
        self.rows = rows
        self._start_play(contact_radius_m, load_n)

    def _advance(self, contact_radius_m: float, load_n: float,
                 path: Sequence[tuple[float, float]] | None, play_n: float) -> None:
        """Take the memory family from the last frame's committed (a, f_l) to this one's
        through ``path``, the (a, f_l) points measured between them (the force sensor's
        samples, with a from the normal force), or the straight line when there is none:
        a grip and a load that rise together between two frames leave another state
        than the grip first, then the load (springs that enter the contact late carry
        less), by several per cent of delta over a 0.5 s step at 25 fps.

        The load goes through the play of half-width ``play_n`` first (the module
        docstring): its output moves only where the load leaves the band f +- play_n,
        and the springs see that output; between pushes it goes on along the leg to
        the load's mean. A point is stepped through where a moved
        0.2 % or the play's output 1 % since the last one kept, at most
        ``MAX_SUBSTEPS`` (evenly thinned); a frame after which little moved costs one
        step. The committed state is the play's output at this frame's a."""
        prev = self._last_state
        if prev is None:
            self._last_state = (contact_radius_m, load_n)
            self.rows.step(contact_radius_m, load_n)
            return
        a0, y = prev
        if path:
            points = [*path, (contact_radius_m, load_n)]
        else:
            da, df = contact_radius_m - a0, load_n - y
            n = 1 + int(max(abs(da) / (0.002 * max(contact_radius_m, 1e-9)),
                            abs(df) / (0.01 * max(abs(load_n), abs(y), 0.05))))
            n = min(n, MAX_SUBSTEPS)
            points = [(a0 + da * i / n, y + df * i / n) for i in range(1, n + 1)]
        played: list[tuple[float, float]] = []
        count, total = self._within
        sigma = play_n / PLAY_SIGMAS
        for a, f in points:
            if f > y + play_n:
                y, self._leg, count, total = f - play_n, 1.0, 0, 0.0
            elif f < y - play_n:
                y, self._leg, count, total = f + play_n, -1.0, 0, 0.0
            else:
                # Within the band the load stands (or creeps): the output lags it by up
                # to the half-width, and a grip that changes meanwhile would act on a
                # contact carrying the wrong load (several per cent of phi on the
                # grip-cycle's memorised state). It goes on along the leg to the mean
                # of the samples since it was last pushed, less two sigmas of that
                # mean (so a lucky few samples do not carry it past the load: it
                # cannot come back without a reversal).
                count, total = count + 1, total + f
                bound = total / count - self._leg * 2.0 * sigma / math.sqrt(count)
                if (bound - y) * self._leg > 0:
                    y = bound
            # The output lags the load in time, not only in size: on a ramp it is where
            # the load was a few samples ago, and the radius it goes with is the one of
            # then. Paired with the radius of now, a grip that rises with the load
            # would meet a contact short of its load all along the ramp, and the
            # springs entering the contact late would carry the difference (the
            # load-cycle scenario's mu 0.5 read 20 % low from a 12 mN lag).
            # A radius within the thinning's 0.2 % of the present one is the present one:
            # the samples' radii carry the normal force's noise, which would make the
            # contact breathe.
            self._recent.append((a, f))
            paired = self._recent[0][0]
            for ak, fk in reversed(self._recent):
                if (fk - y) * self._leg <= 0:
                    paired = ak
                    break
            played.append((paired if abs(paired - a) >= 0.002 * a else a, y))
        self._within = (count, total)
        kept: list[tuple[float, float]] = []
        ka, kf = a0, prev[1]
        for a, f in played[:-1]:
            if abs(a - ka) >= 0.002 * max(a, 1e-9) or abs(f - kf) >= 0.01 * max(abs(f), abs(kf), 0.05):
                kept.append((a, f))
                ka, kf = a, f
        if len(kept) >= MAX_SUBSTEPS:
            kept = [kept[int(i * len(kept) / (MAX_SUBSTEPS - 1))] for i in range(MAX_SUBSTEPS - 1)]
        kept.append(played[-1])
        arr = np.array(kept)
        self.rows.step_path(arr[:, 0], arr[:, 1])
        self._last_state = played[-1]

    def load_noise_n(self) -> float:
        """The load's one-sigma noise as the force samples of the paths show it: the
        median of their successive differences over the last ``NOISE_WINDOW`` (robust
        to a load step among them, and to a slow load change); 0 before 20 of them."""
        if len(self._diffs) < 20:
            return 0.0
        return float(np.median(np.fromiter(self._diffs, float, len(self._diffs)))) / _MEDIAN_ABS_DIFF

    def _take_samples(self, path: Sequence[tuple[float, float]] | None) -> None:
        if not path:
            self._last_sample = None
            return
        last = self._last_sample
        for _, f in path:
            if last is not None:
                self._diffs.append(abs(f - last))
            last = f
        self._last_sample = last

    def _at_load(self, contact_radius_m: float, load_n: float) -> tuple[np.ndarray, np.ndarray]:
        """The memory family's delta and sliding at the frame's (a, f_l), from the committed
        state (a_c, y), the play's output and the radius it is paired with: the bank is
        taken to the frame's a at the load y, then on to y + |f_l - y| along the current
        leg, and put back. Where the load went on in the leg's direction that is the
        answer; where it went back (by less than the play, which the noise does), the
        same curve continued backwards, 2 delta(y) - delta(y + |f_l - y|), to second
        order in the difference: the springs are not unloaded by what the play calls
        noise."""
        rows = self.rows
        a_c, y = self._last_state if self._last_state is not None else (contact_radius_m, load_n)
        along = (load_n - y) * self._leg
        if along == 0.0 and a_c == contact_radius_m:
            return rows.delta_m.copy(), rows.sliding.copy()
        saved = _RowsState(rows, max(a_c, contact_radius_m))
        a = np.array([contact_radius_m])
        middle = rows.step_path(a, np.array([y])).copy()
        probed, sliding = middle, rows.sliding.copy()
        if along != 0.0:
            probed = rows.step_path(a, np.array([y + abs(along) * self._leg])).copy()
            if along > 0:
                sliding = rows.sliding.copy()
            else:
                probed = 2.0 * middle - probed
        saved.restore(rows)
        return probed, sliding

    def update(
        self,
        stamp_s: float,
        contact_radius_m: float,
        load_n: float,
        eccentricity_along_load: float,
        displacement_noise_m: float,
        force_noise_n: float,
        path: Sequence[tuple[float, float]] | None = None,
    ) -> HistoryResult:
        """One frame: advance the bank to (a, f_l) (through ``path``, the (a, f_l) points
        measured since the last frame, if any), score it against the measured
        eccentricity along the load (relative to the template), and fit mu."""
        s = self.settings
        a = contact_radius_m
        if not self.registered:
            self.register(a, 0.0)
        self._take_samples(path)
        self._advance(a, load_n, path, PLAY_SIGMAS * max(force_noise_n, self.load_noise_n()))
        memory, memory_sliding = self._at_load(a, load_n)
        predicted = np.stack([memory, self._cattaneo(a, load_n)])  # (families, K)
        # the measured delta as each candidate reads it: its own delta at the template added back
        displacement = a * offset_of_eccentricity(max(-1.0, min(1.0, eccentricity_along_load)))
        measured = displacement + self._delta0
        # noise of the residual: the camera, the load through the contact's compliance,
        # and the model's own error. One variance for every candidate, taken at the
        # last fit: a variance that differed by candidate would favour the candidates
        # it calls noisy (those near slip) on data that says nothing.
        f_n = self._hertz * a**3
        phi_ref = min(abs(load_n) / (self._mu_ref * max(f_n, 1e-12)), 0.95)
        compliance = (2.0 - self.finger.poisson_ratio) / (8.0 * self.finger.shear_modulus_pa * a)
        slope = compliance / math.cbrt(1.0 - phi_ref)
        delta_ref = float(np.interp(math.log(self._mu_ref), self._log_mu, memory))
        var = displacement_noise_m**2 + (slope * force_noise_n) ** 2 + (s.model_error * delta_ref) ** 2
        chi = (measured - predicted) ** 2 / max(var, 1e-30)
        slipping = np.stack([memory_sliding, abs(load_n) >= self.mu * f_n])
        chi = np.where(slipping, np.maximum(chi, 25.0), chi)  # a candidate that slips is out
        keep = 1.0
        if self._last_stamp_s is not None and stamp_s > self._last_stamp_s:
            keep = math.exp(-(stamp_s - self._last_stamp_s) / s.forget_s)
            self.score *= keep
            self.weight *= keep
        self._last_stamp_s = stamp_s
        self.score += chi
        self.weight += 1.0
        total = self.score + self._prior
        best = total.min(axis=1)
        family = int(np.argmin(best))
        log_mu, curvature = _parabolic_min(self._log_mu, total[family])
        # Where the data cannot tell the families apart (a still load: the grip's
        # history leaves delta nearly the same either way, while the two read different
        # mu from it), the estimate is the family's that reads the lower mu, the larger
        # phi: the grip errs towards holding.
        other = 1 - family
        if best[other] - best[family] < FAMILY_GAP_CHI2:
            log_mu_other, curvature_other = _parabolic_min(self._log_mu, total[other])
            if log_mu_other < log_mu:
                family, log_mu, curvature = other, log_mu_other, curvature_other
        mu_hat = math.exp(log_mu)
        self._mu_ref = mu_hat
        # the score is a chi2 sum: its curvature is 2 / sigma^2 in log mu
        sigma_log = math.sqrt(2.0 / curvature) if curvature > 0 else math.inf
        chi2 = float(self.score[family].min()) / max(self.weight, 1e-12)
        sigma_log *= math.sqrt(max(1.0, chi2))
        if chi2 > MISFIT_CHI2:
            # the model does not describe these data (a finger's constant off, a camera
            # scale wrong): the frames are not independent evidence, count them as one
            sigma_log *= math.sqrt(max(self.weight, 1.0))
        # The model's own error is the same from frame to frame, so it does not average
        # out: mu is known no better than model_error over the largest sensitivity
        # d ln(delta) / d ln(mu) seen lately. After the grip rose under load most of a
        # memorised contact sticks and delta hardly depends on mu at all (0.07 % between
        # mu 0.4 and 0.5 on the load-cycle scenario), which the frames' count would hide.
        k = int(np.clip(np.argmin(total[family]), 1, len(self.mu) - 2))
        d = np.abs(predicted[family, k - 1:k + 2])
        if d[0] > 0 and d[2] > 0:
            sensitivity = abs(math.log(d[2] / d[0])) / (self._log_mu[k + 1] - self._log_mu[k - 1])
            self._sensitivity = max(sensitivity, self._sensitivity * keep)
        floor = s.model_error / self._sensitivity if self._sensitivity > 0 else math.inf
        sigma_log = math.hypot(sigma_log, floor)
        phi = abs(load_n) / (mu_hat * f_n) if f_n > 0 else math.nan
        return HistoryResult(
            phi=phi,
            phi_std=phi * sigma_log if math.isfinite(sigma_log) else math.inf,
            mu_hat=mu_hat,
            displacement_m=float(np.interp(log_mu, self._log_mu, measured[family])),
            chi2_per_frame=chi2,
            frames=self.weight,
            model=FAMILIES[family],
        )


def _parabolic_min(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The minimum of y(x) by a parabola through the lowest sample and its neighbours:
    (x_min, y'' there). At an end of the grid, the end and its second derivative."""
    k = int(np.argmin(y))
    if k == 0 or k == len(y) - 1:
        j = 1 if k == 0 else len(y) - 2
        h = x[j + 1] - x[j]
        return float(x[k]), float((y[j + 1] - 2 * y[j] + y[j - 1]) / (h * h))
    x0, x1 = x[k - 1], x[k]
    y0, y1, y2 = y[k - 1], y[k], y[k + 1]
    h = x1 - x0  # the grid is uniform in log mu
    curvature = (y2 - 2.0 * y1 + y0) / (h * h)
    if curvature <= 0:
        return float(x1), 0.0
    offset = h * (y0 - y2) / (2.0 * (y2 - 2.0 * y1 + y0))
    return float(x1 + offset), float(curvature)


class _RowsState:
    """A bank's state saved before a probe and put back after it: the springs within
    ``reach_m`` of the centre (the probe's radius and the committed one: no spring
    beyond them moves) and the scalars of common.mdr.SpringRows."""

    def __init__(self, rows: SpringRows, reach_m: float) -> None:
        springs = rows.u.shape[1]
        n = min(springs, int(reach_m * springs / (EXTENT_RADII * rows.finger.radius_m)) + 2)
        self.n = n
        self.u = rows.u[:, :n].copy()
        self.limit = rows._limit[:, :n].copy()  # noqa: SLF001 - the bank's own state, put back as it was
        self.delta = rows.delta_m.copy()
        self.sliding = rows.sliding.copy()
        self.scalars = (rows._active, rows.contact_radius_m, rows.normal_force_n,  # noqa: SLF001
                        rows.tangential_force_n)

    def restore(self, rows: SpringRows) -> None:
        n = self.n
        rows.u[:, :n] = self.u
        rows._limit[:, :n] = self.limit  # noqa: SLF001
        rows.delta_m[:] = self.delta
        rows.sliding[:] = self.sliding
        (rows._active, rows.contact_radius_m, rows.normal_force_n,  # noqa: SLF001
         rows.tangential_force_n) = self.scalars

"""``slipgrip calibrate compliance``: an effective shear modulus from small tangential loads.

At a high grip and small loads, Cattaneo-Mindlin gives
delta = C f_l (1 + phi/6 + ...) with C = (2 - nu) / (8 G a), phi = f_l / (mu f_g).
A least-squares fit delta = C f_l + D f_l^2 over the frames of a recording (a,
delta and f_l as the estimator measured them, per frame) gives C without
knowing mu, and G_eff = (2 - nu) / (8 C a). Because it uses the measured a and
delta, G_eff also absorbs an error in the camera scale: the estimator then
inverts with constants that match its own measurements.

Two ways in:
- ``slipgrip calibrate compliance REC.mcap``: a recording of the real rig (hold
  a high grip, apply small loads by hand); its estimates are used, or the
  estimator is run over it offline if it has none.
- ``slipgrip calibrate compliance --sim``: runs the calibration on the
  simulated rig in lockstep (``--rig-youngs-modulus-pa`` sets the simulated
  finger's true E), then fits.
``--write rig.toml`` writes the result as ``[finger] youngs_modulus_pa``.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import keys
from common.errors import ConfigError, MessageError, SlipgripError
from common.messages import SlipEstimate, decode
from common.physics import Finger
from common.settings import add_args, from_args, setting
from services.estimator.offline import build_parser as est_parser
from services.estimator.offline import run_offline
from services.recorder.mcapio import RecordingError, iter_messages
from services.sim.scenario import run_lockstep
from services.sim.scenario_config import load_scenario

#: the calibration keeps to loads where the fit's curvature term stays small
DEFAULT_MAX_LOAD_N = 0.5
DEFAULT_MIN_LOAD_N = 0.03


@dataclass(frozen=True)
class ComplianceFit:
    """The result of a compliance calibration."""

    compliance_m_per_n: float  # C
    curvature_m_per_n2: float  # D
    contact_radius_m: float  # mean a over the frames used
    shear_modulus_pa: float  # G_eff
    youngs_modulus_pa: float  # E_eff = 2 (1 + nu) G_eff
    frames: int
    residual_rms_m: float


def fit_compliance(
    loads_n: np.ndarray, displacements_m: np.ndarray, radii_m: np.ndarray, poisson_ratio: float
) -> ComplianceFit:
    """Fit delta = delta_0 + C f_l + D f_l^2; raises ConfigError on too few points.

    The intercept delta_0 takes up the offset the template's own noise leaves in
    every displacement; without it C is biased by about a percent, which the
    inversion turns into several hundredths of phi.
    """
    if len(loads_n) < 5:
        raise ConfigError(f"compliance fit: {len(loads_n)} usable frames, need at least 5 "
                          "(small loads at a steady grip)")
    design = np.column_stack([np.ones_like(loads_n), loads_n, loads_n**2])
    (offset, c, d), *_ = np.linalg.lstsq(design, displacements_m, rcond=None)
    if not c > 0:
        raise ConfigError(f"compliance fit: slope {c:.3g} m/N is not positive; is the load applied?")
    a = float(np.mean(radii_m))
    g = (2.0 - poisson_ratio) / (8.0 * c * a)
    residual = displacements_m - design @ np.array([offset, c, d])
    return ComplianceFit(float(c), float(d), a, float(g), float(2 * (1 + poisson_ratio) * g),
                         len(loads_n), float(np.sqrt(np.mean(residual**2))))


def fit_from_recording(
    path: str | Path,
    poisson_ratio: float,
    *,
    min_load_n: float = DEFAULT_MIN_LOAD_N,
    max_load_n: float = DEFAULT_MAX_LOAD_N,
    key: str = keys.SLIP,
) -> ComplianceFit:
    """Fit from the slip estimates of a recording (any rig; every frame whose wrench was aligned)."""
    loads, deltas, radii = [], [], []
    for m in iter_messages(path):
        try:
            _, rest = keys.split_key(m.key)
        except ValueError:
            continue
        if rest != key:
            continue
        try:
            e = decode(m.payload, SlipEstimate)
        except MessageError:
            continue
        values = (e.tangential_force_n, e.displacement_m, e.contact_radius_m)
        if not all(math.isfinite(v) for v in values):
            continue
        if min_load_n <= e.tangential_force_n <= max_load_n:
            loads.append(e.tangential_force_n)
            deltas.append(e.displacement_m)
            radii.append(e.contact_radius_m)
    return fit_compliance(np.array(loads), np.array(deltas), np.array(radii), poisson_ratio)


def has_estimates(path: str | Path) -> bool:
    return any(m.key.endswith("/" + keys.SLIP) for m in iter_messages(path))


def run_sim_calibration(out_mcap: Path, rig_youngs_modulus_pa: float | None, grip_n: float = 15.0,
                        mu: float = 0.5, seed: int = 11) -> None:
    """Hold a steady grip on the simulated rig and ramp small loads; records to ``out_mcap``."""
    overrides = argparse.Namespace(
        mu=mu, load_profile=f"0:0,1.5:0,5.5:{DEFAULT_MAX_LOAD_N * 0.8:g}", law=None, gain=None,
        duration=6.0, seed=seed, rig_youngs_modulus_pa=rig_youngs_modulus_pa,
        estimator_youngs_modulus_pa=None,
    )
    scn = load_scenario("demo", overrides)
    # no controller: the drive holds the start-up grip, so a stays constant
    from dataclasses import replace

    scn = replace(scn, initial_grip_force_n=grip_n)
    run_lockstep(scn, out_mcap, progress=False, with_controller=False)


def write_rig_toml(path: Path, fit: ComplianceFit, finger: Finger) -> None:
    """Write (or replace) the [finger] table of a rig.toml with the calibrated E."""
    lines = []
    if path.exists():
        skip = False
        for line in path.read_text().splitlines():
            if line.strip().startswith("["):
                skip = line.strip() == "[finger]"
            if not skip:
                lines.append(line)
    lines += [
        "[finger]",
        f"# compliance calibration: G_eff = {fit.shear_modulus_pa:.1f} Pa from {fit.frames} frames",
        f"youngs_modulus_pa = {fit.youngs_modulus_pa:.1f}",
        f"poisson_ratio = {finger.poisson_ratio}",
        f"finger_radius_m = {finger.radius_m}",
    ]
    path.write_text("\n".join(lines) + "\n")


@dataclass(frozen=True)
class CalibrationSettings:
    """The switches of ``slipgrip calibrate compliance``."""

    sim: bool = setting(False, "calibrate the simulated rig (lockstep)")
    rig_youngs_modulus_pa: float | None = setting(
        None, "--sim: the simulated finger's true E, Pa", show="Table I")
    poisson_ratio: float = setting(Finger().poisson_ratio, "the finger's nu, of E_eff = 2 (1 + nu) G_eff")
    min_load_n: float = setting(DEFAULT_MIN_LOAD_N, "smallest tangential load of the fit, N")
    max_load_n: float = setting(DEFAULT_MAX_LOAD_N, "largest tangential load of the fit, N")
    write: str | None = setting(None, "write [finger] youngs_modulus_pa", metavar="rig.toml")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="slipgrip calibrate", description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("compliance",), help="what to calibrate")
    p.add_argument("recording", nargs="?", help="REC.mcap of small loads at a steady grip")
    add_args(p, CalibrationSettings)
    return p


def calibrate(args: argparse.Namespace) -> ComplianceFit:
    settings = from_args(CalibrationSettings, args)
    if settings.sim == bool(args.recording):
        raise ConfigError("give either a recording or --sim")
    with tempfile.TemporaryDirectory() as tmp:
        if settings.sim:
            path = Path(tmp) / "calibration.mcap"
            run_sim_calibration(path, settings.rig_youngs_modulus_pa)
        else:
            path = Path(args.recording)
            if not path.is_file():
                raise ConfigError(f"{path}: no such file")
            if not has_estimates(path):
                est = Path(tmp) / "estimates.mcap"
                run_offline(str(path), str(est), est_parser().parse_args([str(path), "-o", str(est)]),
                            progress=False)
                path = est
        return fit_from_recording(path, settings.poisson_ratio, min_load_n=settings.min_load_n,
                                  max_load_n=settings.max_load_n)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    settings = from_args(CalibrationSettings, args)
    try:
        fit = calibrate(args)
    except (ConfigError, RecordingError, SlipgripError) as err:
        print(f"slipgrip calibrate: {err}", file=sys.stderr)
        return 2
    nominal = Finger()
    print(f"compliance {fit.compliance_m_per_n * 1e3:.4f} mm/N at a = {fit.contact_radius_m * 1e3:.2f} mm "
          f"from {fit.frames} frames (residual {fit.residual_rms_m * 1e9:.0f} nm RMS)")
    print(f"G_eff = {fit.shear_modulus_pa:.1f} Pa, E_eff = {fit.youngs_modulus_pa:.1f} Pa "
          f"(nominal {nominal.youngs_modulus_pa:.0f} Pa, {100 * (fit.youngs_modulus_pa / nominal.youngs_modulus_pa - 1):+.1f} %)")
    if settings.write:
        write_rig_toml(Path(settings.write), fit, Finger(youngs_modulus_pa=fit.youngs_modulus_pa,
                                                         poisson_ratio=settings.poisson_ratio))
        print(f"wrote {settings.write}: use it with --config {settings.write}")
    return 0

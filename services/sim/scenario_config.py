"""Scenario files (``services/sim/scenarios/*.toml``) and their command-line overrides.

A scenario is the rig (friction, start-up grip, the true finger), the load
profile, the camera, the controller and the estimator's settings, and a
duration. See ``services/sim/scenarios/paper-fig8.toml`` for the layout. The named
scenarios ship inside the package (``services.sim`` package data) and are found
with importlib.resources, so an installed wheel has them wherever it runs.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from common.config import RigSettings
from common.control import LAWS, ControlSettings
from common.errors import ConfigError
from common.history_estimation import SLIP_METHODS
from common.physics import Finger
from common.settings import add_args, from_args, setting
from services.controller.service import DEFAULT_GAIN, ControllerSettings
from services.sim.world import CONTACT_MODELS, LoadProfile, RigModel

#: the named scenarios, package data of services.sim
SCENARIO_DIR: Traversable = resources.files("services.sim") / "scenarios"


@dataclass(frozen=True)
class CameraSettings:
    fps: float = 25.0
    pixels_per_m: float = 3500.0
    noise_std: float = 2.0
    blur_px: float = 0.8
    dot_offset_x_m: float = 0.0  # the dot drawn off the finger's apex, m (image axes)
    dot_offset_y_m: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """One experiment on the simulated rig."""

    name: str
    description: str
    duration_s: float
    seed: int
    model: RigModel
    initial_grip_force_n: float
    load: LoadProfile
    camera: CameraSettings
    controller: ControllerSettings
    estimator_rig: RigSettings = field(default_factory=RigSettings)
    slip_method: str = "history"  # the estimator's (services.estimator.service.SLIP_METHODS)
    source: str = ""

    @property
    def phi_target(self) -> float:
        return self.controller.control.phi_target


_FILE = "the scenario's"


@dataclass(frozen=True)
class ScenarioOverrides:
    """The command line's overrides of a scenario file; None: the file's value."""

    mu: float | None = setting(None, "friction coefficient of the simulated contact", show=_FILE)
    contact_model: str | None = setting(
        None, "the simulated contact: cattaneo (monotonic, the paper's) or memory "
        "(Mindlin-Deresiewicz history by a spring row); the file's [rig] contact_model",
        choices=CONTACT_MODELS, show=_FILE)
    load_profile: str | None = setting(
        None, "tangential load, seconds:newtons, linear between points; @FILE: read from FILE "
        "(points separated by commas or newlines)", metavar='"t:f,..."', show=_FILE)
    law: str | None = setting(None, "grip law", choices=LAWS, show=_FILE)
    gain: float | None = setting(None, "k_d of the law", show="the scenario's, or the law's "
                                 "default when --law changes the law")
    duration: float | None = setting(None, "seconds", show=_FILE)
    seed: int | None = setting(None, "noise seed", show=_FILE)
    reflex_gain: float | None = setting(None, "gross-slip reflex gain (0: off)", show=_FILE)
    slip_method: str | None = setting(
        None, "the estimator's: history (mu fitted over the contact's history) or inversion "
        "(each frame alone, the paper's); the file's [estimator] slip_method",
        choices=SLIP_METHODS, show="the scenario's, else history")
    rig_youngs_modulus_pa: float | None = setting(
        None, "the simulated finger's true E (the estimator keeps its nominal one)", show=_FILE)
    estimator_youngs_modulus_pa: float | None = setting(
        None, "the E the estimator assumes (e.g. from `slipgrip calibrate compliance`)", show=_FILE)


def sine_profile(
    mean_n: float, amplitude_n: float, period_s: float, start_s: float, end_s: float, rise_s: float = 0.5
) -> LoadProfile:
    """A load rising to ``mean_n`` over ``rise_s`` from ``start_s``, then
    mean + amplitude sin(2 pi t / period) until ``end_s``, as 40 points a period."""
    if not (period_s > 0 and 0 <= amplitude_n <= mean_n and end_s > start_s + rise_s):
        raise ConfigError(
            f"sine load: need period > 0, 0 <= amplitude <= mean and end > start + rise "
            f"(got period {period_s}, amplitude {amplitude_n}, mean {mean_n}, {start_s}..{end_s} s)"
        )
    points = [(0.0, 0.0), (start_s, 0.0), (start_s + rise_s, mean_n)]
    t0 = start_s + rise_s
    n = int((end_s - t0) / period_s * 40)
    for i in range(1, n + 1):
        t = t0 + i * period_s / 40
        points.append((t, mean_n + amplitude_n * math.sin(2 * math.pi * (t - t0) / period_s)))
    return LoadProfile(tuple(points))


def scenario_names() -> list[str]:
    """The names of the scenarios that ship with the package, sorted."""
    return sorted(p.name.removesuffix(".toml") for p in SCENARIO_DIR.iterdir()
                  if p.name.endswith(".toml") and p.is_file())


def resolve(name_or_file: str) -> Path | Traversable:
    """A scenario name (``services/sim/scenarios/NAME.toml``, a Path for a package on
    the file system) or a file path. Raises ConfigError."""
    path = Path(name_or_file)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"scenario file {name_or_file}: no such file")
        return path
    candidate = SCENARIO_DIR / f"{name_or_file}.toml"
    if not candidate.is_file():
        raise ConfigError(f"unknown scenario {name_or_file!r}; one of {', '.join(scenario_names())} or a FILE.toml")
    return candidate


def _table(doc: dict[str, Any], name: str) -> dict[str, Any]:
    value = doc.get(name, {})
    if not isinstance(value, dict):
        raise ConfigError(f"scenario [{name}] must be a table")
    return value


def load_scenario(name_or_file: str, overrides: argparse.Namespace | None = None) -> Scenario:
    """Read a scenario and apply the command-line overrides. Raises ConfigError."""
    path = resolve(name_or_file)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"scenario {path}: not valid TOML: {err}") from err
    o = from_args(ScenarioOverrides, overrides)
    rig_t, load_t, cam_t, ctl_t, est_t = (
        _table(doc, n) for n in ("rig", "load", "camera", "controller", "estimator")
    )
    nominal = Finger()
    true_finger = Finger(
        youngs_modulus_pa=float(o.rig_youngs_modulus_pa or rig_t.get("youngs_modulus_pa", nominal.youngs_modulus_pa)),
        poisson_ratio=float(rig_t.get("poisson_ratio", nominal.poisson_ratio)),
        radius_m=float(rig_t.get("finger_radius_m", nominal.radius_m)),
    )
    mu = float(o.mu or rig_t.get("mu", 0.3))
    contact_model = str(o.contact_model or rig_t.get("contact_model", "cattaneo"))
    model = RigModel(finger=true_finger, mu=mu, mu_kinetic=rig_t.get("mu_kinetic"), contact_model=contact_model)
    profile_text = o.load_profile or load_t.get("profile")
    if profile_text:
        load = LoadProfile.parse(str(profile_text))
    elif "sine_amplitude_n" in load_t:
        load = sine_profile(
            mean_n=float(load_t.get("sine_mean_n", 0.0)),
            amplitude_n=float(load_t["sine_amplitude_n"]),
            period_s=float(load_t.get("sine_period_s", 2.0)),
            start_s=float(load_t.get("start_s", 0.0)),
            end_s=float(load_t.get("end_s", doc.get("duration_s", 20.0))),
            rise_s=float(load_t.get("rise_s", 0.5)),
        )
    else:
        raise ConfigError(f"scenario {path}: [load] needs a profile or sine_amplitude_n")
    camera = CameraSettings(
        fps=float(cam_t.get("fps", 25.0)),
        pixels_per_m=float(cam_t.get("pixels_per_m", 3500.0)),
        noise_std=float(cam_t.get("noise_std", 2.0)),
        blur_px=float(cam_t.get("blur_px", 0.8)),
        dot_offset_x_m=float(cam_t.get("dot_offset_x_m", 0.0)),
        dot_offset_y_m=float(cam_t.get("dot_offset_y_m", 0.0)),
    )
    law = o.law or ctl_t.get("law", "paper")
    if law not in LAWS:
        raise ConfigError(f"law = {law!r}: must be one of {', '.join(LAWS)}")
    if o.gain is not None:
        gain = float(o.gain)
    elif o.law and o.law != ctl_t.get("law"):
        gain = DEFAULT_GAIN[law]
    else:
        gain = float(ctl_t.get("gain", DEFAULT_GAIN[law]))
    defaults = ControlSettings()
    control = ControlSettings(
        law=law,
        phi_target=float(ctl_t.get("phi_target", 0.2)),
        gain=gain,
        min_grip_force_n=float(ctl_t.get("min_grip_force_n", defaults.min_grip_force_n)),
        max_grip_force_n=float(ctl_t.get("max_grip_force_n", defaults.max_grip_force_n)),
        max_rate_n_per_s=float(ctl_t.get("max_rate_n_per_s", defaults.max_rate_n_per_s)),
    )
    initial = float(rig_t.get("initial_grip_force_n", 5.0))
    reflex = o.reflex_gain
    controller = ControllerSettings(
        control=control,
        initial_grip_force_n=float(ctl_t.get("initial_grip_force_n", initial)),
        max_current_a=float(ctl_t.get("max_current_a", 1.5)),
        mu_prior=float(ctl_t.get("mu_prior", 0.3)),
        load_lead_ms=float(ctl_t.get("load_lead_ms", 0.0)),
        reflex_gain=float(reflex if reflex is not None else ctl_t.get("reflex_gain", 0.5)),
    )
    est_finger = Finger(
        youngs_modulus_pa=float(o.estimator_youngs_modulus_pa or est_t.get("youngs_modulus_pa", nominal.youngs_modulus_pa)),
        poisson_ratio=float(est_t.get("poisson_ratio", nominal.poisson_ratio)),
        radius_m=float(est_t.get("finger_radius_m", nominal.radius_m)),
    )
    slip_method = str(o.slip_method or est_t.get("slip_method", "history"))
    if slip_method not in SLIP_METHODS:
        raise ConfigError(f"slip_method = {slip_method!r}: must be one of {', '.join(SLIP_METHODS)}")
    base_rig = RigSettings()
    estimator_rig = RigSettings(finger=est_finger, vision=replace(base_rig.vision, pixels_per_m=camera.pixels_per_m))
    duration = float(o.duration or doc.get("duration_s", 20.0))
    if not (math.isfinite(duration) and 0 < duration <= 3600):
        raise ConfigError(f"duration = {duration!r}: must be in (0, 3600] s")
    seed = o.seed
    return Scenario(
        name=Path(path.name).stem,
        description=str(doc.get("description", Path(path.name).stem)),
        duration_s=duration,
        seed=int(seed if seed is not None else doc.get("seed", 0)),
        model=model,
        initial_grip_force_n=initial,
        load=load,
        camera=camera,
        controller=controller,
        estimator_rig=estimator_rig,
        slip_method=slip_method,
        source=str(path),
    )


def add_override_args(parser: argparse.ArgumentParser) -> None:
    """--mu, --contact-model, --load-profile, --law, --gain, --duration, --seed and the finger overrides."""
    add_args(parser, ScenarioOverrides, title="overrides of the scenario file")

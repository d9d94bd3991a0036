"""Finger and camera settings: one source for each, dataclass defaults -> rig.toml -> flags.

Defaults are the paper's Table I and a 3.5 px/mm camera. A ``rig.toml`` may hold

    [finger]
    youngs_modulus_pa = 50000
    poisson_ratio = 0.48
    finger_radius_m = 0.02

    [camera]
    pixels_per_m = 3500
    threshold = "auto"        # or 0-255

and a flag given on the command line wins over both. Everything is validated
once, here, with a message naming the setting, its value and the accepted range.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from common.errors import ConfigError
from common.physics import Finger

ImageMethod = Literal["binary", "subpixel"]
EccentricityModel = Literal["exact", "linear"]


@dataclass(frozen=True)
class VisionSettings:
    """How contact images are measured."""

    pixels_per_m: float = 3500.0
    threshold: int | None = None  # None: Otsu ("auto")
    method: ImageMethod = "subpixel"
    eccentricity: EccentricityModel = "exact"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.pixels_per_m) and 1.0 <= self.pixels_per_m <= 1e8):
            raise ConfigError(f"pixels_per_m = {self.pixels_per_m!r}: must be in [1, 1e8]")
        if self.threshold is not None and not (
            isinstance(self.threshold, int) and 0 <= self.threshold <= 255
        ):
            raise ConfigError(f"threshold = {self.threshold!r}: must be 'auto' or an integer 0-255")
        if self.method not in ("binary", "subpixel"):
            raise ConfigError(f"method = {self.method!r}: must be 'binary' or 'subpixel'")
        if self.eccentricity not in ("exact", "linear"):
            raise ConfigError(f"eccentricity = {self.eccentricity!r}: must be 'exact' or 'linear'")


@dataclass(frozen=True)
class RigSettings:
    """The finger and camera settings of a rig."""

    finger: Finger = field(default_factory=Finger)
    vision: VisionSettings = field(default_factory=VisionSettings)


def parse_threshold(text: str | int | None) -> int | None:
    """'auto' (or None) -> None; '0'..'255' -> int. Raises ConfigError otherwise."""
    if text is None or text == "auto":
        return None
    try:
        value = int(text)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"threshold = {text!r}: must be 'auto' or an integer 0-255") from err
    if not 0 <= value <= 255:
        raise ConfigError(f"threshold = {text!r}: must be 'auto' or an integer 0-255")
    return value


def add_rig_args(parser: argparse.ArgumentParser) -> None:
    """Add the finger and camera flags (defaults None: 'not given', so rig.toml can fill in)."""
    group = parser.add_argument_group("finger and camera (defaults: paper Table I, 3.5 px/mm)")
    group.add_argument("--youngs-modulus-pa", type=float, default=None, help="finger E (50000)")
    group.add_argument("--poisson-ratio", type=float, default=None, help="finger nu (0.48)")
    group.add_argument("--finger-radius-m", type=float, default=None, help="finger R (0.02)")
    group.add_argument("--pixels-per-m", type=float, default=None, help="camera scale (3500)")
    group.add_argument("--threshold", default=None, help="binarisation: auto (Otsu) or 0-255")
    group.add_argument(
        "--method", choices=("binary", "subpixel"), default=None, help="image method (subpixel)"
    )
    group.add_argument(
        "--eccentricity", choices=("exact", "linear"), default=None,
        help="eccentricity inversion: exact disc relation or the paper's linear eq. 18 (exact)",
    )


def load_rig_toml(path: str | Path) -> dict[str, Any]:
    """Read a rig.toml. Raises ConfigError for a missing or malformed file."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except OSError as err:
        raise ConfigError(f"--config {path}: cannot read: {err.strerror}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"--config {path}: not valid TOML: {err}") from err


def _pick(flag: Any, table: dict[str, Any], key: str, default: Any) -> Any:
    if flag is not None:
        return flag
    return table.get(key, default)


def rig_settings(args: argparse.Namespace | None = None, toml: dict[str, Any] | None = None) -> RigSettings:
    """Merge defaults, a rig.toml (``args.config`` or ``toml``) and flags into RigSettings."""
    if toml is None:
        path = getattr(args, "config", None) if args is not None else None
        toml = load_rig_toml(path) if path else {}
    finger_t = toml.get("finger", {})
    camera_t = toml.get("camera", {})
    for name, table in (("finger", finger_t), ("camera", camera_t)):
        if not isinstance(table, dict):
            raise ConfigError(f"rig.toml [{name}] must be a table")
    a = vars(args) if args is not None else {}
    base_f, base_v = Finger(), VisionSettings()
    finger = Finger(
        youngs_modulus_pa=float(
            _pick(a.get("youngs_modulus_pa"), finger_t, "youngs_modulus_pa", base_f.youngs_modulus_pa)
        ),
        poisson_ratio=float(_pick(a.get("poisson_ratio"), finger_t, "poisson_ratio", base_f.poisson_ratio)),
        radius_m=float(_pick(a.get("finger_radius_m"), finger_t, "finger_radius_m", base_f.radius_m)),
    )
    vision = VisionSettings(
        pixels_per_m=float(_pick(a.get("pixels_per_m"), camera_t, "pixels_per_m", base_v.pixels_per_m)),
        threshold=parse_threshold(_pick(a.get("threshold"), camera_t, "threshold", None)),
        method=_pick(a.get("method"), camera_t, "method", base_v.method),
        eccentricity=_pick(a.get("eccentricity"), camera_t, "eccentricity", base_v.eccentricity),
    )
    return RigSettings(finger=finger, vision=vision)

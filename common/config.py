"""Finger and camera settings: one source for each, dataclass defaults -> rig.toml -> flags.

Defaults are the paper's Table I and a 3.5 px/mm camera. A ``rig.toml`` may hold

    [finger]
    youngs_modulus_pa = 50000
    poisson_ratio = 0.48
    finger_radius_m = 0.02

    [camera]
    pixels_per_m = 3500
    threshold = "auto"        # or 0-255

and a flag given on the command line wins over both (common.settings derives the
flags and the keys from the fields). Everything is validated once, here, with a
message naming the setting, its value and the accepted range.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from common.errors import ConfigError
from common.physics import Finger
from common.settings import Flag, add_args, from_args, nested, setting

ImageMethod = Literal["binary", "subpixel"]
EccentricityModel = Literal["exact", "linear"]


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


@dataclass(frozen=True)
class VisionSettings:
    """How contact images are measured."""

    pixels_per_m: float = setting(3500.0, "camera scale at the plate, px/m")
    threshold: int | None = setting(  # None: Otsu ("auto")
        None, "binarisation: auto (Otsu) or 0-255", parse=str, convert=parse_threshold, show="auto")
    method: ImageMethod = setting("subpixel", "image method")
    eccentricity: EccentricityModel = setting(
        "exact", "eccentricity inversion: exact disc relation or the paper's linear eq. 18")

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


_RIG_GROUP = "finger and camera (defaults: paper Table I, 3.5 px/mm)"


@dataclass(frozen=True)
class RigSettings:
    """The finger and camera settings of a rig: rig.toml ``[finger]`` and ``[camera]``
    (tables the camera service shares, so other keys there are not refused)."""

    finger: Finger = nested(Finger, title=_RIG_GROUP, section="finger", strict=False, flags={
        "youngs_modulus_pa": Flag("finger E, Pa"),
        "poisson_ratio": Flag("finger nu"),
        "radius_m": Flag("finger R, m", name="finger-radius-m", key="finger_radius_m"),
    })
    vision: VisionSettings = nested(VisionSettings, title=_RIG_GROUP, section="camera", strict=False)


def add_rig_args(parser: argparse.ArgumentParser) -> None:
    """Add the finger and camera flags (a flag given wins over rig.toml)."""
    add_args(parser, RigSettings)


def load_rig_toml(path: str | Path) -> dict[str, Any]:
    """Read a rig.toml. Raises ConfigError for a missing or malformed file."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except OSError as err:
        raise ConfigError(f"--config {path}: cannot read: {err.strerror}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"--config {path}: not valid TOML: {err}") from err


def config_of(args: argparse.Namespace | None) -> dict[str, Any]:
    """The rig.toml of ``args.config`` (``--config``), parsed; empty without one."""
    path = getattr(args, "config", None) if args is not None else None
    return load_rig_toml(path) if path else {}


def rig_settings(args: argparse.Namespace | None = None, toml: dict[str, Any] | None = None) -> RigSettings:
    """Merge defaults, a rig.toml (``args.config`` or ``toml``) and flags into RigSettings."""
    return from_args(RigSettings, args, config_of(args) if toml is None else toml)

"""``slipgrip analyze IMAGE --template IMAGE --force-n FX,FY,FZ``: one image, one JSON line.

Exit 0 when the image was measured (also when the estimate is not valid; the
JSON says so), 2 with a one-line error on bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import NoReturn

from common.config import add_rig_args, rig_settings
from common.errors import ConfigError, ContactImageError
from common.estimation import estimate_slip
from common.vision import Threshold, analyze_contact, eccentricity, load_image


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="slipgrip analyze", description=__doc__.splitlines()[0])
    p.add_argument("image", help="the contact image under load")
    p.add_argument("--template", required=True, help="the neutral (unloaded) contact image")
    p.add_argument("--force-n", required=True, metavar="FX,FY,FZ",
                   help="the force at the image, N; the tangential force is hypot(FX, FY)")
    p.add_argument("--config", default=None, metavar="rig.toml", help="finger and camera settings")
    add_rig_args(p)
    return p


def _parse_force(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError as err:
        raise ConfigError(f"--force-n {text!r}: expected three numbers FX,FY,FZ") from err
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--force-n {text!r}: expected three finite numbers FX,FY,FZ")
    return values


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def analyze(argv: list[str]) -> dict[str, object]:
    """Measure one image against a template; returns the JSON object. Raises on bad input."""
    args = _parser().parse_args(argv)
    rig = rig_settings(args)
    force = _parse_force(args.force_n)
    threshold: Threshold = "auto" if rig.vision.threshold is None else rig.vision.threshold
    method = rig.vision.method
    template = analyze_contact(load_image(args.template, "--template"), threshold, method)
    target = analyze_contact(load_image(args.image, "IMAGE"), threshold, method)
    ex, ey = eccentricity(target, template)
    a_m = target.contact_radius_px / rig.vision.pixels_per_m
    result = estimate_slip(ex, ey, a_m, math.hypot(force[0], force[1]), rig.finger, rig.vision.eccentricity)
    return {
        "area_px": target.area_px,
        "contact_radius_px": target.contact_radius_px,
        "contact_radius_m": a_m,
        "dot_px": list(target.dot_px),
        "eccentricity": [ex, ey],
        "displacement_m": _finite_or_none(result.displacement_m),
        "alpha": _finite_or_none(result.alpha),
        "phi": _finite_or_none(result.phi),
        "valid": result.valid,
        "reason": result.reason,
        "method": method,
    }


def main(argv: list[str]) -> int:
    if any(a in ("-h", "--help") for a in argv):
        _parser().print_help()
        return 0
    try:
        out = analyze(argv)
    except ContactImageError as err:
        print(f"slipgrip analyze: {err}", file=sys.stderr)
        return 2
    except (ConfigError, ValueError) as err:
        print(f"slipgrip analyze: {err}", file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0

"""Settings: defaults, rig.toml, flags, in that order; validation names the setting."""

import argparse

import pytest

from common.config import add_rig_args, rig_settings
from common.errors import ConfigError


def _parse(argv):
    p = argparse.ArgumentParser()
    p.add_argument("--config")
    add_rig_args(p)
    return p.parse_args(argv)


def test_defaults_are_table_one():
    s = rig_settings(_parse([]))
    assert (s.finger.youngs_modulus_pa, s.finger.poisson_ratio, s.finger.radius_m) == (50e3, 0.48, 0.02)
    assert s.vision.pixels_per_m == 3500 and s.vision.threshold is None


def test_toml_then_flags(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[finger]\nyoungs_modulus_pa = 60000\npoisson_ratio = 0.45\n[camera]\nthreshold = 90\n')
    s = rig_settings(_parse(["--config", str(cfg), "--poisson-ratio", "0.4"]))
    assert s.finger.youngs_modulus_pa == 60000
    assert s.finger.poisson_ratio == 0.4
    assert s.vision.threshold == 90


@pytest.mark.parametrize(
    ("argv", "name"),
    [(["--threshold", "300"], "threshold"), (["--poisson-ratio", "0.9"], "poisson_ratio"),
     (["--pixels-per-m", "-3"], "pixels_per_m")],
)
def test_bad_values_are_named(argv, name):
    with pytest.raises(ConfigError, match=name):
        rig_settings(_parse(argv))


def test_bad_toml(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text("[finger\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        rig_settings(_parse(["--config", str(bad)]))
    with pytest.raises(ConfigError, match="cannot read"):
        rig_settings(_parse(["--config", str(tmp_path / "missing.toml")]))

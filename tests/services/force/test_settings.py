"""Force settings: defaults -> rig.toml [force] -> flags, validated once with clear messages."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from common.canbus import CanSettings
from common.errors import ConfigError
from common.transport import add_common_args
from services.force.service import ForceSettings, add_force_args, force_settings


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_common_args(parser)
    add_force_args(parser)
    return parser.parse_args(list(argv))


def test_defaults() -> None:
    settings = force_settings(parse())
    assert settings == ForceSettings()
    assert (settings.base_id, settings.rate_hz, settings.tare_samples) == (0x7F, 500.0, 100)
    assert settings.can == CanSettings(None, None, None)


def test_rig_toml_then_flags(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(
        "[force]\nbase_id = 0x12\nrate_hz = 250\ntimeout_ms = 4.5\n"
        'can_interface = "socketcan"\ncan_channel = "can1"\n'
    )
    settings = force_settings(
        parse("--config", str(rig), "--rate-hz", "1000", "--can-channel", "can0")
    )
    assert settings.base_id == 0x12
    assert settings.rate_hz == 1000.0  # the flag wins
    assert settings.timeout_ms == 4.5
    assert settings.can == CanSettings("socketcan", "can0", None)


def test_unknown_rig_toml_key_is_named() -> None:
    with pytest.raises(ConfigError, match="unknown keys \\['rate'\\]"):
        force_settings(parse(), toml={"force": {"rate": 5}})
    with pytest.raises(ConfigError, match="rate_hz = 'fast'"):
        force_settings(parse(), toml={"force": {"rate_hz": "fast"}})


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (("--rate-hz", "0"), "--rate-hz 0.0: must be in \\[1, 2000\\]"),
        (("--base-id", "0x80"), "--base-id 0x80: must be in 0x00..0x7f"),
        (("--calibration", "16"), "--calibration 16: must be in 0..15"),
        (("--timeout-ms", "0"), "--timeout-ms"),
        (("--tare-samples", "-1"), "--tare-samples"),
        (("--fault-after", "0"), "--fault-after"),
        (("--drive-node-id", "200"), "--drive-node-id 200"),
    ],
)
def test_out_of_range_settings_are_named(argv: tuple[str, ...], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        force_settings(parse(*argv))


def test_base_id_colliding_with_the_drive_is_refused() -> None:
    with pytest.raises(ConfigError, match="0x281 .*TPDO2"):
        force_settings(parse("--base-id", "0x28", "--drive-node-id", "1"))
    # with no drive on the bus there is nothing to collide with
    assert force_settings(parse("--base-id", "0x28", "--drive-node-id", "0")).base_id == 0x28

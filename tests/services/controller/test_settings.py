"""The controller's command line and rig.toml [controller]: flag given > file > default."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import ConfigError
from services.controller.__main__ import build_parser
from services.controller.service import ControllerSettings, controller_settings


def _settings(argv: list[str], toml: str | None = None, tmp_path: Path | None = None) -> ControllerSettings:
    if toml is not None:
        assert tmp_path is not None
        (tmp_path / "rig.toml").write_text(toml)
        argv = [*argv, "--config", str(tmp_path / "rig.toml")]
    return controller_settings(build_parser().parse_args(argv))


def test_the_gain_defaults_per_law_unless_given() -> None:
    assert _settings([]) == ControllerSettings()
    assert _settings(["--law", "normalized"]).control.gain == 2.5
    assert _settings(["--law", "feedforward"]).control.gain == 0.5
    s = _settings(["--law", "feedforward", "--gain", "0.7", "--own-grip-guard", "on", "--gear-ratio", "10"])
    assert (s.control.gain, s.own_grip_guard, s.transmission.gear_ratio) == (0.7, True, 10.0)


def test_the_file_under_the_flags(tmp_path: Path) -> None:
    toml = '[controller]\nlaw = "normalized"\ngain = 1.5\nown_grip_guard = true\nmax_current_a = 0.8\n'
    s = _settings(["--max-current-a", "0.6"], toml, tmp_path)
    assert (s.control.law, s.control.gain, s.own_grip_guard, s.max_current_a) == ("normalized", 1.5, True, 0.6)
    assert _settings([], '[controller]\nlaw = "normalized"\n', tmp_path).control.gain == 2.5


@pytest.mark.parametrize(("toml", "match"), [
    ("[controller]\nlaws = 1\n", r"unknown keys \['laws'\]"),
    ('[controller]\nlaw = "fast"\n', "law = 'fast': must be one of"),
    ("[controller]\nresume_wait_ms = -1\n", "resume_wait_ms"),
])
def test_a_bad_key_is_named(toml: str, match: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=match):
        _settings([], toml, tmp_path)

"""The estimator's command line and rig.toml [estimator]: flag given > file > default."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import rig_settings
from common.errors import ConfigError
from services.estimator.__main__ import build_parser
from services.estimator.service import EstimatorSettings, estimator_settings


def _settings(argv: list[str], toml: str | None, tmp_path: Path) -> EstimatorSettings:
    if toml is not None:
        (tmp_path / "rig.toml").write_text(toml)
        argv = [*argv, "--config", str(tmp_path / "rig.toml")]
    args = build_parser().parse_args(["--template-store", "none", *argv])
    return estimator_settings(args, rig_settings(args))


def test_defaults_then_the_file_then_the_flags(tmp_path: Path) -> None:
    assert _settings([], None, tmp_path) == EstimatorSettings()
    toml = ('[estimator]\nmax_wait_ms = 30\nalignment = "extrapolate"\ntemplate_file = "t.png"\n'
            '[finger]\npoisson_ratio = 0.45\n')
    s = _settings(["--max-wait-ms", "7"], toml, tmp_path)
    assert (s.max_wait_ms, s.alignment, s.template_file) == (7.0, "extrapolate", "t.png")
    assert s.rig.finger.poisson_ratio == 0.45 and s.template_store is None


def test_the_store_from_the_file_is_resolved_unless_a_flag_says(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    (tmp_path / "rig.toml").write_text('[estimator]\ntemplate_store = "auto"\n')
    args = build_parser().parse_args(["--rig", "rig3", "--config", str(tmp_path / "rig.toml")])
    assert estimator_settings(args, rig_settings(args)).template_store == str(
        tmp_path / "slipgrip/rig3/estimator-template.npz")
    args = build_parser().parse_args(["--config", str(tmp_path / "rig.toml"), "--template-store", "none"])
    assert estimator_settings(args, rig_settings(args)).template_store is None


@pytest.mark.parametrize(("toml", "match"), [
    ("[estimator]\nmax_wait = 30\n", r"unknown keys \['max_wait'\]"),
    ("[estimator]\nmax_skew_ms = 0\n", "max_skew_ms = 0.0: must be > 0"),
    ('[estimator]\nslip_method = "guess"\n', "slip_method = 'guess': must be one of"),
])
def test_a_bad_key_is_named(toml: str, match: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=match):
        _settings([], toml, tmp_path)

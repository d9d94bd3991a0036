"""The motor service's command line and rig.toml [motor]: flag given > file > default."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import ConfigError
from services.motor.__main__ import build_parser, motor_args
from services.motor.master import MasterConfig
from services.motor.service import MotorSettings


def test_defaults_flags_and_the_file(tmp_path: Path) -> None:
    s = motor_args(build_parser().parse_args([]))
    assert (s.drive, s.service) == (MasterConfig(), MotorSettings())
    s = motor_args(build_parser().parse_args(["--command-timeout-ms", "700", "--hold-on-exit", "--node-id", "3"]))
    assert (s.service.command_timeout_s, s.service.hold_on_exit, s.drive.node_id) == (0.7, True, 3)
    (tmp_path / "rig.toml").write_text("[motor]\ncommand_timeout_s = 0.2\nwatchdog_ms = 0\nnode_id = 2\n")
    s = motor_args(build_parser().parse_args(["--config", str(tmp_path / "rig.toml"), "--node-id", "4"]))
    assert (s.service.command_timeout_s, s.drive.watchdog_ms, s.drive.node_id) == (0.2, 0, 4)


def test_a_bad_setting_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="command_timeout_s"):
        motor_args(build_parser().parse_args(["--command-timeout-ms", "0"]))
    (tmp_path / "rig.toml").write_text("[motor]\ncommand_timeout_ms = 200\n")
    with pytest.raises(ConfigError, match=r"unknown keys \['command_timeout_ms'\]"):
        motor_args(build_parser().parse_args(["--config", str(tmp_path / "rig.toml")]))

"""slipgrip record's settings: the command line's defaults, flags over rig.toml [recorder]."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import ConfigError
from common.settings import from_args
from services.recorder.__main__ import SECTION, RecordSettings, build_parser


def test_the_command_line_defaults_and_the_file_under_the_flags() -> None:
    s = from_args(RecordSettings, build_parser().parse_args(["-o", "x.mcap"]))
    r = s.recording
    assert (r.fsync_s, r.if_exists, r.overflow, r.chunk_age_s, s.duration_s) == (1.0, "rename", "drop", 0.5, None)
    toml = {SECTION: {"fsync_s": 5, "overflow": "wait", "duration_s": 3}}
    s = from_args(RecordSettings, build_parser().parse_args(["-o", "x.mcap", "--fsync-s", "2"]), toml,
                  section=SECTION)
    assert (s.recording.fsync_s, s.recording.overflow, s.duration_s) == (2.0, "wait", 3.0)


def test_a_bad_value_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="chunk_age_s must be in"):
        from_args(RecordSettings, build_parser().parse_args(["-o", "x.mcap", "--chunk-age-s", "99"]))
    with pytest.raises(ConfigError, match="overflow = 'later': must be one of drop, wait"):
        from_args(RecordSettings, build_parser().parse_args(["-o", "x.mcap"]), {SECTION: {"overflow": "later"}},
                  section=SECTION)

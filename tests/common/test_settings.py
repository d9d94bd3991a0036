"""common.settings: flags, help and config-file keys derived from dataclass fields,
and the dataclass built back: flag given > file > default."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pytest

from common.errors import ConfigError
from common.settings import Flag, add_args, flag_defaults, from_args, nested, on_off, setting


@dataclass(frozen=True)
class Core:
    """A core class without help of its own."""

    gain: float = 0.3
    limit_n: float = 60.0
    hidden: int = 7


@dataclass(frozen=True)
class Demo:
    core: Core = nested(Core, title="core", flags={
        "gain": Flag("the gain"), "limit_n": Flag("the limit, N", name="max-force-n", key="max_force_n")})
    wait_ms: float = setting(20.0, "how long to wait, ms (70 % of a frame)")
    mode: Literal["fast", "slow"] = setting("fast", "the mode")
    count: int = setting(10, "how many", parse=lambda t: int(t, 0))
    path: Path | None = setting(None, "a file", metavar="FILE")
    loud: bool = setting(False, "say more")
    quiet: bool = setting(True, "say less", name="no-quiet")
    guard: bool = setting(False, "a guard", parse=on_off)
    internal: int = 4096


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_args(parser, Demo, title="demo")
    return parser.parse_args(argv)


def test_flags_types_choices_and_the_default_in_the_help() -> None:
    parser = argparse.ArgumentParser()
    add_args(parser, Demo, title="demo")
    help_text = " ".join(parser.format_help().split())
    assert "--wait-ms WAIT_MS how long to wait, ms (70 % of a frame) (default 20)" in help_text
    assert "--mode {fast,slow}" in help_text and "--max-force-n" in help_text
    assert "--internal" not in help_text and "--hidden" not in help_text
    assert flag_defaults(parser) == {
        "--gain": "0.3", "--max-force-n": "60", "--wait-ms": "20", "--mode": "fast", "--count": "10",
        "--path": "none", "--loud": "off", "--no-quiet": "off", "--guard": "off"}
    args = parser.parse_args([])
    assert (args.wait_ms, args.mode, args.path, args.loud, args.no_quiet, args.guard) == (
        20.0, "fast", None, False, True, False)
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "medium"])


def test_the_dataclass_from_flags_over_the_file_over_the_defaults() -> None:
    assert from_args(Demo, _parse([])) == Demo()
    args = _parse(["--gain", "0.5", "--count", "0x10", "--loud", "--no-quiet", "--guard", "on",
                   "--path", "x.bin"])
    s = from_args(Demo, args)
    assert s == Demo(core=Core(gain=0.5), count=16, path=Path("x.bin"), loud=True, quiet=False, guard=True)
    toml = {"demo": {"gain": 0.9, "max_force_n": 30, "wait_ms": 5, "mode": "slow", "path": "y.bin"}}
    s = from_args(Demo, args, toml, section="demo")
    assert s.core == Core(gain=0.5, limit_n=30.0) and s.wait_ms == 5.0 and s.mode == "slow"
    assert s.path == Path("x.bin")  # the flag wins
    assert from_args(Demo, _parse([]), toml, section="demo", wait_ms=1.0).wait_ms == 1.0


def test_a_namespace_built_by_hand_counts_what_is_not_none() -> None:
    s = from_args(Demo, argparse.Namespace(gain=None, wait_ms=3.0), {"demo": {"gain": 0.4}}, section="demo")
    assert s.core.gain == 0.4 and s.wait_ms == 3.0


@pytest.mark.parametrize(("table", "match"), [
    ({"wait": 5}, r"unknown keys \['wait'\]"),
    ({"wait_ms": "soon"}, "wait_ms = 'soon'"),
    ({"count": 1.5}, "count = 1.5: must be of type int"),
    ({"mode": "medium"}, "mode = 'medium': must be one of fast, slow"),
    ({"loud": 1}, "loud = 1: must be of type bool"),
])
def test_a_bad_file_value_is_named(table: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        from_args(Demo, _parse([]), {"demo": table}, section="demo")
    from_args(Demo, _parse([]), {"demo": {"wait": 5}}, section="demo", strict=False)


@dataclass(frozen=True)
class Lists:
    endpoints: list[str] = setting(default_factory=lambda: ["tcp/127.0.0.1:7447"],
                                   help="an endpoint", name="endpoint", metavar="E")
    ports: list[int] = setting(default_factory=list, help="a port")


def test_a_list_is_a_repeatable_flag_that_replaces_its_default() -> None:
    parser = argparse.ArgumentParser()
    add_args(parser, Lists)
    help_text = " ".join(parser.format_help().split())
    assert "an endpoint (repeatable; default tcp/127.0.0.1:7447)" in help_text
    assert flag_defaults(parser) == {"--endpoint": "tcp/127.0.0.1:7447", "--ports": "none"}
    assert from_args(Lists, parser.parse_args([])) == Lists()
    args = parser.parse_args(["--endpoint", "tcp/127.0.0.1:1", "--ports", "7", "--endpoint", "x"])
    assert (args.endpoint, args.ports) == (["tcp/127.0.0.1:1", "x"], [7])
    assert from_args(Lists, args) == Lists(endpoints=["tcp/127.0.0.1:1", "x"], ports=[7])
    assert parser.get_default("endpoint") == ["tcp/127.0.0.1:7447"]  # the default not mutated
    assert from_args(Lists, parser.parse_args([]), {"l": {"ports": [1, "2"]}}, section="l").ports == [1, 2]
    with pytest.raises(ConfigError, match="ports = 3: must be a list"):
        from_args(Lists, parser.parse_args([]), {"l": {"ports": 3}}, section="l")

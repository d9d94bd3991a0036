"""Settings declared once: a dataclass field holds a setting's default and its help;
the command line, its help text and the config-file keys are derived from it.

    @dataclass(frozen=True)
    class EstimatorSettings:
        max_wait_ms: float = setting(20.0, "how long a frame waits for the wrench, ms")

:func:`add_args` adds ``--max-wait-ms`` to a parser: the flag is the field's name
with dashes, argparse's type comes from the annotation (``float``, ``int``, ``str``,
``Path``, ``X | None``; ``choices`` from a ``Literal``; a ``bool`` is a switch that
flips the default; a ``list[X]`` is a repeatable flag, each one adding an ``X``, the
first one given replacing the default), and the help ends with the default as
:func:`shown_default` writes it, so no help string and no README table types a default again
(``tests/test_settings_docs.py`` checks the tables). :func:`from_args` builds the
dataclass back from the parsed flags and a config file: the key of a setting is
its field's name (``Flag.key`` keeps an older spelling), in the table its class
is given (``section``); a flag given on the command line wins over the file, the
file over the field's default.

A field made by :func:`nested` holds a settings dataclass of its own, with its own
argument group and, if it says so, its own table. A class of the pure core that
has no help of its own (``Finger``, ``ControlSettings``) gets it from the
``flags`` of the ``nested`` field that holds it, so the core carries no
command-line text; its fields without a flag keep their defaults.

argparse holds the real default (``args.max_wait_ms`` is 20.0 without the flag);
the actions of this module record which flags were given, so a file can fill in
under them. A namespace built by hand (no record) counts every value that is not
None as given.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from common.errors import ConfigError

T = TypeVar("T")

#: the attribute of a parsed namespace holding the dests of the flags given
GIVEN_ATTR = "_settings_given"
_FLAG = "slipgrip.settings.flag"
_NESTED = "slipgrip.settings.nested"


@dataclass(frozen=True)
class Flag:
    """How one field is set from the command line and a config file.

    ``help``: what the setting does, with its unit (the default is appended).
    ``name``: the flag without ``--`` (default: the field's name with dashes).
    ``key``: its key in the config file (default: the field's name).
    ``parse``: argparse's ``type`` (default: from the annotation).
    ``convert``: applied to a value given (flag or file) before the dataclass is
    built, for a setting whose text is not its value (``"auto"`` -> None); its
    ConfigError names the setting.
    ``show``: the default as help and README write it, where ``str`` of the value
    does not say it (None meaning "the drive's own").
    ``scale``: the flag's units per unit of the field, where the flag takes
    another unit (``--command-timeout-ms`` of ``command_timeout_s``: 1000); the
    config file's key is the field's, in the field's unit.
    ``cli``: False: a config-file key only, no flag.
    """

    help: str
    name: str | None = None
    key: str | None = None
    parse: Callable[[str], Any] | None = None
    convert: Callable[[Any], Any] | None = None
    choices: tuple[Any, ...] | None = None
    metavar: str | None = None
    show: str | None = None
    scale: float | None = None
    cli: bool = True


@dataclass(frozen=True)
class Nested:
    """A field holding a settings dataclass: its argument group and its table."""

    title: str | None = None
    section: str | None = None
    strict: bool = True
    flags: Mapping[str, Flag] = dataclasses.field(default_factory=dict)


def setting(default: Any = MISSING, help: str = "", *, default_factory: Any = MISSING,
            **flag: Any) -> Any:
    """A dataclass field that is a setting: its default and its :class:`Flag`
    (``help`` and the keywords of ``Flag``)."""
    meta = {_FLAG: Flag(help=help, **flag)}
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def nested(cls: type, *, default_factory: Callable[[], Any] | None = None, title: str | None = None,
           section: str | None = None, strict: bool = True,
           flags: Mapping[str, Flag] | None = None) -> Any:
    """A dataclass field holding the settings dataclass ``cls`` (made by
    ``default_factory``, else ``cls()``): its flags under ``title`` (None: the
    parent's group), its keys in the file's table ``section`` (None: the parent's),
    unknown keys there a ConfigError when ``strict``; ``flags`` gives the fields of
    a class without :class:`Flag` metadata their help."""
    return dataclasses.field(
        default_factory=default_factory or cls,
        metadata={_NESTED: Nested(title, section, strict, dict(flags or {}))},
    )


def on_off(text: str) -> bool:
    """``on`` -> True, ``off`` -> False: argparse's type of an on/off flag."""
    if text in ("on", "off"):
        return text == "on"
    raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")


def int_auto(text: str) -> int:
    """An integer in any base Python reads (``0x7f``, ``127``): argparse's type."""
    try:
        return int(text, 0)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected an integer such as 0x7f, got {text!r}") from err


@dataclass(frozen=True)
class Entry:
    """One setting found by walking a settings dataclass."""

    path: tuple[str, ...]  # field names from the root
    flag: Flag
    kind: Any  # the annotation without None
    optional: bool
    default: Any
    title: str | None
    section: str | None

    @property
    def option(self) -> str:
        return "--" + (self.flag.name or self.path[-1].replace("_", "-"))

    @property
    def dest(self) -> str:
        return self.option[2:].replace("-", "_")

    @property
    def cli_default(self) -> Any:
        """The flag's default: the field's, in the flag's unit."""
        if self.flag.scale is not None and self.default is not None:
            return self.default * self.flag.scale
        return self.default

    @property
    def key(self) -> str:
        return self.flag.key or self.path[-1]

    @property
    def switch(self) -> bool:
        return self.kind is bool and self.flag.parse is None

    @property
    def repeated(self) -> bool:
        """A ``list[X]`` field: a flag given once per item."""
        return typing.get_origin(self.kind) is list

    @property
    def choices(self) -> tuple[Any, ...] | None:
        if self.flag.choices is not None:
            return self.flag.choices
        if typing.get_origin(self.kind) is Literal:
            return tuple(typing.get_args(self.kind))
        return None

    @property
    def parse(self) -> Callable[[str], Any]:
        if self.flag.parse is not None:
            return self.flag.parse
        if self.repeated:
            (item,) = typing.get_args(self.kind)
            return item if item in (int, float, str, Path) else str
        choices = self.choices
        if choices is not None:
            return type(choices[0])
        return self.kind if self.kind in (int, float, str, Path) else str


def _default(f: dataclasses.Field[Any]) -> Any:
    """A field's default (its factory's product; None when it has neither)."""
    if f.default is not MISSING:
        return f.default
    if callable(f.default_factory):
        return f.default_factory()
    return None


def _split_optional(annotation: Any) -> tuple[Any, bool]:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return annotation, False


def entries(cls: type, *, _instance: Any = None, _path: tuple[str, ...] = (),
            _title: str | None = None, _section: str | None = None,
            _flags: Mapping[str, Flag] | None = None,
            _strict: dict[str | None, bool] | None = None) -> Iterator[Entry]:
    """The settings of ``cls`` (its nested classes' included), in field order."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = getattr(_instance, f.name) if _instance is not None else _default(f)
        if _NESTED in f.metadata:
            n: Nested = f.metadata[_NESTED]
            section = n.section if n.section is not None else _section
            if _strict is not None:
                _strict[section] = _strict.get(section, True) and n.strict
            yield from entries(hints[f.name], _instance=default, _path=(*_path, f.name),
                               _title=n.title or _title, _section=section, _flags=n.flags,
                               _strict=_strict)
            continue
        flag = (_flags or {}).get(f.name) or f.metadata.get(_FLAG)
        if flag is None:
            continue
        kind, optional = _split_optional(hints[f.name])
        yield Entry((*_path, f.name), flag, kind, optional, default, _title, _section)


def shown_default(entry: Entry, default: Any = MISSING) -> str:
    """The default as help and README tables write it: ``Flag.show``, else ``off``
    for a switch or False, ``none`` for None, a float in its shortest exact form.
    ``default``: a parser's own default, where it is not the field's."""
    value = entry.cli_default if default is MISSING else default
    if entry.flag.show is not None and (default is MISSING or default is None):
        return entry.flag.show
    if entry.switch or value is False:
        return "off"
    if value is True:
        return "on"
    if value is None or (isinstance(value, list) and not value):
        return "none"
    if isinstance(value, list):
        return ",".join(map(str, value))
    if isinstance(value, float):
        text = f"{value:g}"
        return text if float(text) == value else repr(value)
    return str(value)


def flag_defaults(parser: argparse.ArgumentParser) -> dict[str, str]:
    """The flags :func:`add_args` added to ``parser``, each with its default as
    :func:`shown_default` writes it (what a README's flag table must say)."""
    return {a.option_strings[0]: a.shown for a in parser._actions if isinstance(a, _Given)}


class _Given(argparse.Action):
    """argparse's store (or store_const, for a switch) that records the dest given."""

    shown = ""  # the default as help writes it (set by add_args)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        setattr(namespace, self.dest, self.const if self.nargs == 0 else values)
        # a new set each time: the parser's default (an empty one) is shared by every parse
        setattr(namespace, GIVEN_ATTR, getattr(namespace, GIVEN_ATTR, frozenset()) | {self.dest})


class _Appended(_Given):
    """argparse's append that records the dest given; the first flag given replaces
    the default (a new list: the parser's default is shared by every parse)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        given: frozenset[str] = getattr(namespace, GIVEN_ATTR, frozenset())
        items = list(getattr(namespace, self.dest) or []) if self.dest in given else []
        super().__call__(parser, namespace, [*items, values], option_string)


def argument_group(parser: argparse.ArgumentParser, title: str) -> Any:
    """The parser's argument group of this title, made if it has none yet."""
    for group in parser._action_groups:
        if group.title == title:
            return group
    return parser.add_argument_group(title)


def add_args(parser: argparse.ArgumentParser, cls: type, *, title: str | None = None,
             defaults: Mapping[str, Any] | None = None, skip: Sequence[str] = ()) -> None:
    """Add the flags of the settings dataclass ``cls`` to ``parser``, in argument
    groups by their ``nested`` titles (``title`` for its own fields; None: the
    parser's). ``defaults`` overrides a flag's default by dest (a command line
    whose default differs from the dataclass', e.g. the estimator's store);
    ``skip`` leaves flags out by dest."""
    groups: dict[str | None, Any] = {}
    parser.set_defaults(**{GIVEN_ATTR: frozenset()})
    for e in entries(cls, _title=title):
        if not e.flag.cli or e.dest in skip:
            continue
        if e.title not in groups:
            groups[e.title] = argument_group(parser, e.title) if e.title else parser
        default = (defaults or {}).get(e.dest, e.cli_default)
        shown = shown_default(e, default if defaults and e.dest in defaults else MISSING)
        # a shown default in brackets says it all: "(required)"
        said = f"repeatable; default {shown}" if e.repeated else f"default {shown}"
        text = f"{e.flag.help} {shown}" if shown.startswith("(") else f"{e.flag.help} ({said})"
        kwargs: dict[str, Any] = {"default": default, "help": text.replace("%", "%%"),
                                  "action": _Appended if e.repeated else _Given}
        if e.switch:
            kwargs.update(nargs=0, const=not e.default)
        else:
            kwargs.update(type=e.parse, choices=e.choices, metavar=e.flag.metavar)
        action = groups[e.title].add_argument(e.option, **kwargs)
        action.shown = shown


def settings_given(args: argparse.Namespace | None, dest: str) -> bool:
    """Whether the flag of ``dest`` was given on the command line (see the module
    docstring for a namespace built by hand)."""
    if args is None or not hasattr(args, dest):
        return False
    given = getattr(args, GIVEN_ATTR, None)
    if given is None:
        return getattr(args, dest) is not None
    return dest in given


def _coerce(e: Entry, value: Any, where: str) -> Any:
    """A value of the config file as the setting's type; ConfigError names it."""
    try:
        if e.flag.convert is not None:
            return e.flag.convert(value)
        if value is None and e.optional:
            return None
        if e.repeated:
            if not isinstance(value, list):
                raise ConfigError(f"{where} = {value!r}: must be a list")
            return [e.parse(v) if isinstance(v, str) else v for v in value]
        choices = e.choices
        if isinstance(value, str) and e.kind is not str:
            value = e.parse(value)
        elif e.kind is float and isinstance(value, int | float) and not isinstance(value, bool):
            value = float(value)
        elif e.kind is int and isinstance(value, float) and value.is_integer():
            value = int(value)
        elif e.kind is Path and isinstance(value, str):
            value = Path(value)
        elif choices is None and not (isinstance(value, e.kind) and
                                      (e.kind is bool or not isinstance(value, bool))):
            raise ConfigError(f"{where} = {value!r}: must be of type {e.kind.__name__}")
        if choices is not None and value not in choices:
            raise ConfigError(f"{where} = {value!r}: must be one of {', '.join(map(str, choices))}")
        return value
    except ConfigError:
        raise
    except (TypeError, ValueError, argparse.ArgumentTypeError) as err:
        raise ConfigError(f"{where} = {value!r}: {err}") from err


def table_of(config: Mapping[str, Any] | None, section: str | None) -> Mapping[str, Any]:
    """The table ``section`` of a config file (empty when absent or no section)."""
    if config is None or section is None:
        return {}
    table = config.get(section, {})
    if not isinstance(table, dict):
        raise ConfigError(f"rig.toml [{section}] must be a table")
    return table


def from_args(cls: type[T], args: argparse.Namespace | None = None,
              config: Mapping[str, Any] | None = None, *, section: str | None = None,
              strict: bool = True, **fixed: Any) -> T:
    """Build ``cls`` from parsed flags (those given), the config file ``config``
    (a parsed rig.toml; ``cls``'s own keys in its table ``section``) and the
    defaults; ``fixed`` sets fields of ``cls`` outright. Raises ConfigError for an
    unknown key in a strict table, a value of the wrong type, or whatever the
    dataclasses' own checks refuse."""
    strictness: dict[str | None, bool] = {section: strict}
    found = list(entries(cls, _section=section, _strict=strictness))
    known: dict[str | None, set[str]] = {}
    for e in found:
        known.setdefault(e.section, set()).add(e.key)
    for name, keys in known.items():
        table = table_of(config, name)
        unknown = sorted(set(table) - keys)
        if strictness.get(name, True) and unknown:
            raise ConfigError(f"rig.toml [{name}]: unknown keys {unknown}; known: {sorted(keys)}")
    values: dict[tuple[str, ...], Any] = {}
    for e in found:
        if e.path[0] in fixed:
            continue
        table = table_of(config, e.section)
        if e.flag.cli and settings_given(args, e.dest):
            value = getattr(args, e.dest)
            if e.flag.convert is not None:
                value = e.flag.convert(value)
            if e.flag.scale is not None and value is not None:
                value = value / e.flag.scale
            values[e.path] = value
        elif e.key in table:
            values[e.path] = _coerce(e, table[e.key], f"[{e.section}] {e.key}")
    return _build(cls, (), values, fixed)


def _build(cls: type[T], path: tuple[str, ...], values: Mapping[tuple[str, ...], Any],
           fixed: Mapping[str, Any], base: Any = None) -> T:
    """``cls`` with the ``values`` under ``path`` (the rest from ``base``, the
    instance the parent's default made, else the defaults)."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = dict(fixed)
    for f in dataclasses.fields(typing.cast(Any, cls)):
        if f.name in kwargs or not f.init:
            continue
        here = (*path, f.name)
        if _NESTED in f.metadata:
            if any(p[:len(here)] == here for p in values):
                inner = getattr(base, f.name) if base is not None else _default(f)
                kwargs[f.name] = _build(hints[f.name], here, values, {}, inner)
        elif here in values:
            kwargs[f.name] = values[here]
    if base is not None:
        return typing.cast(T, dataclasses.replace(base, **kwargs))
    return cls(**kwargs)

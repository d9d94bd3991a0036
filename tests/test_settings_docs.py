"""Each service README's flag table says what its parser does: every flag that
common.settings derives from a dataclass is in the table with the default the
help shows, and every flag the table names exists."""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

from common.settings import flag_defaults

ROOT = Path(__file__).resolve().parents[1]

# service -> (its README, the heading of its flag table, the module of its build_parser)
SERVICES: dict[str, tuple[str, str, str]] = {
    "estimator": ("services/estimator/README.md", "Flags", "services.estimator.__main__"),
    "controller": ("services/controller/README.md", "Flags", "services.controller.__main__"),
    "force": ("services/force/README.md", "Flags", "services.force.__main__"),
    "camera": ("services/camera/README.md", "Flags", "services.camera.__main__"),
    "motor": ("services/motor/README.md", "Flags", "services.motor.__main__"),
    "recorder": ("services/recorder/README.md", "slipgrip record", "services.recorder.__main__"),
}
# flags a README leaves to another's table: the recorder's finger and camera flags
# are the estimator's, the motor's CAN flags the force service's
ELSEWHERE = {"recorder": ("services/estimator/README.md", "Flags"),
             "motor": ("services/force/README.md", "Flags")}
# the real-time tuning flags every service takes are in one table of docs/running.md,
# whose second column names the services: there, each is opt-in ("off")
TUNING = ("docs/running.md", "Latency tuning")

_ROW = re.compile(r"^\|\s*(`-[^|]*)\|\s*([^|]*(?:\\\|[^|]*)*)\|")


def readme_flags(path: Path, heading: str) -> dict[str, str]:
    """The flag table rows under ``## heading``: flag -> its default cell. A row of
    several flags (`--width`, `--height` | 320, 240) gives each its part."""
    out: dict[str, str] = {}
    inside = False
    for line in path.read_text().splitlines():
        if line.startswith("#"):  # the table ends at the next heading, a subsection's too
            inside = line.startswith("## ") and line[3:].strip() == heading
            continue
        match = _ROW.match(line) if inside else None
        if not match:
            continue
        flags = [cell.strip().strip("`").split()[0] for cell in match.group(1).split(",")]
        defaults = [match.group(2).strip()] if len(flags) == 1 else match.group(2).split(",")
        assert len(defaults) == len(flags), f"{path}: {line}"
        out.update(zip(flags, (d.strip() for d in defaults), strict=True))
    return out


def _agrees(cell: str, shown: str) -> bool:
    text = cell.replace("`", "").strip()
    try:
        return float(text.split()[0]) == float(shown)
    except (ValueError, IndexError):
        return text.lower().startswith(shown.lower())


def _parser(module: str) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = importlib.import_module(module).build_parser()
    return parser


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_the_flag_table_has_every_declared_flag_with_its_default(service: str) -> None:
    readme, heading, module = SERVICES[service]
    documented = readme_flags(ROOT / readme, heading)
    assert documented, f"{readme}: no flag table under ## {heading}"
    if service in ELSEWHERE:
        other, other_heading = ELSEWHERE[service]
        documented = readme_flags(ROOT / other, other_heading) | documented
    declared = flag_defaults(_parser(module))
    tuning = (set(readme_flags(ROOT / TUNING[0], TUNING[1])) & set(declared)) - set(documented)
    assert all(declared.pop(f) == "off" for f in tuning), f"{module}: a tuning flag on by default"
    missing = sorted(set(declared) - set(documented))
    assert not missing, f"{readme}: flags not in the table: {missing}"
    wrong = {f: (documented[f], shown) for f, shown in declared.items() if not _agrees(documented[f], shown)}
    assert not wrong, f"{readme}: table default vs the parser's (flag: (table, parser)): {wrong}"


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_every_flag_in_the_table_exists(service: str) -> None:
    readme, heading, module = SERVICES[service]
    options = {o for a in _parser(module)._actions for o in a.option_strings}
    unknown = sorted(set(readme_flags(ROOT / readme, heading)) - options)
    assert not unknown, f"{readme}: the table names flags the parser lacks: {unknown}"


def test_a_wrong_default_is_caught(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("## Flags\n\n| flag | default | meaning |\n| --- | --- | --- |\n"
                      "| `--max-wait-ms` | 25 | wait |\n| `--width`, `--height` | 320, 240 | size |\n")
    documented = readme_flags(readme, "Flags")
    assert documented == {"--max-wait-ms": "25", "--width": "320", "--height": "240"}
    shown = flag_defaults(_parser("services.estimator.__main__"))["--max-wait-ms"]
    assert shown == "20" and not _agrees(documented["--max-wait-ms"], shown)

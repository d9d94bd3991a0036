"""docs/contract.md against the code it describes: keys, messages and their fields.

The contract is written for people; these checks keep its tables true to
common/keys.py and common/messages.py, so the page cannot drift from the wire.
"""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

from common import keys
from common.messages import MESSAGE_TYPES, Message

CONTRACT = Path(__file__).resolve().parents[1] / "docs" / "contract.md"


def _table(heading: str) -> list[list[str]]:
    """The rows (cells, stripped) of the first table under ``## heading``."""
    text = CONTRACT.read_text(encoding="utf-8")
    section = text.split(f"\n## {heading}", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    return [[cell.strip() for cell in row.strip("|").split("|")] for row in rows[2:]]


def _names(cell: str) -> list[str]:
    """The backticked names in a cell, without any ``[...]`` detail."""
    return re.findall(r"`([a-z_<][a-z0-9_/<>]*)`", cell)


def test_key_table_is_the_keys_module() -> None:
    rows = _table("Key expressions")
    documented = {_names(row[0])[0]: row[2] for row in rows}
    code = {
        keys.FRAME: "Frame", keys.WRENCH: "Wrench", keys.SLIP: "SlipEstimate",
        keys.GRIP: "GripCommand", keys.CURRENT_CMD: "CurrentCommand",
        keys.MOTOR_STATE: "MotorState", keys.SIM_TRUTH: "SimTruth", keys.ESTOP: "Estop",
    }
    status_row = documented.pop("<service>/status")
    assert status_row == "Status"
    assert documented == code
    for key, name in code.items():
        cls = keys.message_type_for(key)
        assert cls is not None and cls.__name__ == name


def test_message_table_has_every_field() -> None:
    rows = _table("Messages")
    documented = {row[0]: set(_names(row[1])) for row in rows}
    assert set(documented) == {cls.__name__ for cls in MESSAGE_TYPES}
    base = {f.name for f in fields(Message)}
    for cls in MESSAGE_TYPES:
        own = {f.name for f in fields(cls)} - base
        assert documented[cls.__name__] == own, cls.__name__

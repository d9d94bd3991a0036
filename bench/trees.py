"""A copy of the working tree's code with some files as they were at a revision: the
"before" side of a benchmark that compares a change against its base, back to back."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tree_before(rev: str, into: Path, files: Iterable[str]) -> Path:
    """The working tree's ``common`` and ``services`` copied into ``into``, with
    ``files`` (paths from the repository's root) as at ``rev``; returns ``into``."""
    for top in ("common", "services"):
        shutil.copytree(ROOT / top, into / top, ignore=shutil.ignore_patterns("__pycache__"))
    for path in files:
        source = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True,
                                capture_output=True).stdout
        (into / path).write_bytes(source)
    return into

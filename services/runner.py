"""``slipgrip run SERVICE [flags]``: one service in the foreground, as ``python -m services.SERVICE``."""

from __future__ import annotations

import importlib
import sys

SERVICES = ("camera", "force", "motor", "estimator", "controller", "recorder", "sim")


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: slipgrip run SERVICE [flags]\n\nservices: {', '.join(SERVICES)}\n"
              "`slipgrip run SERVICE --help` for the flags of one service.")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SERVICES:
        print(f"slipgrip run: unknown service {name!r}; one of {', '.join(SERVICES)}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"services.{name}.__main__")
    code: int = module.main(rest)
    return code

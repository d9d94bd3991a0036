"""``python -m services.force`` / ``slipgrip run force``: flags -> the force service."""

from __future__ import annotations

import argparse
import logging
import sys

from common.errors import ConfigError
from common.runtime import run_service
from common.transport import add_common_args
from common.tuning import add_tuning_args
from services.force.service import ForceService, add_force_args, force_settings


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slipgrip run force",
        description="ATI Net CAN OEM F/T sensor on CAN -> Wrench on force/wrench",
    )
    add_common_args(parser)
    add_tuning_args(parser)
    add_force_args(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse the flags and run the service; the process exit code (2: bad flags)."""
    args = build_parser().parse_args(argv)
    try:
        settings = force_settings(args)
    except ConfigError as err:
        logging.basicConfig()
        logging.getLogger("force").error("%s", err)
        return 2
    # The poll thread wakes every period and must get the GIL at once; the default
    # 5 ms switch interval would let another thread keep it for longer than a period.
    sys.setswitchinterval(min(sys.getswitchinterval(), 0.25 / settings.rate_hz))
    return run_service(ForceService(settings), args)


if __name__ == "__main__":
    sys.exit(main())

"""``python -m services.controller`` / ``slipgrip run controller``: flags -> the controller service."""

from __future__ import annotations

import argparse
import logging
import sys

from common.errors import ConfigError
from common.runtime import run_service
from common.transport import add_common_args
from common.tuning import add_tuning_args
from services.controller.service import ControllerService, add_controller_args, controller_settings


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="slipgrip run controller", description="slip estimates -> grip commands")
    add_common_args(p)
    add_tuning_args(p)
    add_controller_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        service = ControllerService(controller_settings(args))
    except ConfigError as err:
        logging.basicConfig()
        logging.getLogger("controller").error("%s", err)
        return 2
    return run_service(service, args)


if __name__ == "__main__":
    sys.exit(main())

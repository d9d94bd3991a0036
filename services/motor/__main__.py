"""``python -m services.motor``: flags -> the motor service on an EPOS4 (see README.md)."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass

import canopen

from common.canbus import add_can_args, open_bus
from common.config import config_of
from common.errors import ConfigError, DeviceError
from common.runtime import run_service
from common.settings import Flag, add_args, argument_group, from_args, nested
from common.transport import add_common_args
from common.tuning import add_tuning_args
from services.motor.master import Epos4Master, MasterConfig
from services.motor.service import MotorService, MotorSettings
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4

logger = logging.getLogger(__name__)
#: the motor service's table in rig.toml
SECTION = "motor"


_DRIVE_GROUP = "drive"
#: the help of MasterConfig's fields that are flags (the others keep their defaults)
_DRIVE_FLAGS = {
    "node_id": Flag("CANopen node id"),
    "rate_hz": Flag("SYNC and motor/state rate, Hz"),
    "max_current_a": Flag("set-points are clamped to +-this, A"),
    "torque_constant_nm_per_a": Flag("motor torque constant, N m/A", show="drive's 0x3001:05"),
    "counts_per_rev": Flag("encoder increments per motor revolution (quadcounts)"),
    "gear_ratio": Flag("motor revolutions per pinion revolution"),
    "pinion_radius_m": Flag("pinion pitch radius for position/velocity, m"),
    "watchdog_ms": Flag("the drive keeps the last current this long after the master's heartbeat "
                        "stopped, then reacts as --abort-connection-option says (heartbeat "
                        "consumer 0x1016; 0: off, hold for ever), ms"),
    "abort_connection_option": Flag("the drive's reaction after --watchdog-ms without a master "
                                    "(0x6007): 0 none (hold for ever), 1 fault, 2 disable voltage, "
                                    "3 quick stop (0 A, no fault latched)", choices=(0, 1, 2, 3)),
    "master_node_id": Flag("node id of the master's own heartbeat 0x700+id"),
}


@dataclass(frozen=True)
class MotorArgs:
    """The motor service's settings: the drive's and the service's (rig.toml ``[motor]``,
    keyed by the fields' names)."""

    drive: MasterConfig = nested(MasterConfig, title=_DRIVE_GROUP, flags=_DRIVE_FLAGS)
    service: MotorSettings = nested(MotorSettings, title=_DRIVE_GROUP)


def build_parser() -> argparse.ArgumentParser:
    """The motor service's flags."""
    parser = argparse.ArgumentParser(
        prog="slipgrip run motor",
        description="Motor service: CANopen master for a Maxon EPOS4 in cyclic synchronous "
        "torque mode.")
    add_common_args(parser)
    add_tuning_args(parser)
    add_can_args(parser)
    add_args(parser, MotorArgs)
    argument_group(parser, _DRIVE_GROUP).add_argument(
        "--simulated-drive", action="store_true",
        help="also run a simulated EPOS4 in this process on the same CAN bus")
    return parser


def motor_args(args: argparse.Namespace) -> MotorArgs:
    """The settings of parsed flags over rig.toml ``[motor]``; raises ConfigError."""
    return from_args(MotorArgs, args, config_of(args), section=SECTION)


def main(argv: list[str] | None = None) -> int:
    """Run the motor service; returns the exit code (2: bad flags, 1: device error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.log_level != "DEBUG":  # canopen logs every SDO transfer at INFO
        logging.getLogger("canopen").setLevel(logging.WARNING)
    try:
        settings = motor_args(args)
    except ConfigError as err:
        print(f"motor: {err}", file=sys.stderr)
        return 2
    networks: list[canopen.Network] = []
    drive = None
    try:
        if args.simulated_drive:
            sim_network = canopen.Network(open_bus(args))
            sim_network.connect()
            networks.append(sim_network)
            drive = SimulatedEpos4(sim_network, SimulatedDriveConfig(node_id=settings.drive.node_id))
            drive.start()
        network = canopen.Network(open_bus(args))
        network.connect()
        networks.append(network)
        service = MotorService(Epos4Master(network, settings.drive), settings.service)
        return run_service(service, args)
    except DeviceError as err:
        logger.error("motor: %s", err)
        return 1
    finally:
        if drive is not None:
            drive.stop()
        for net in reversed(networks):
            net.disconnect()


if __name__ == "__main__":
    sys.exit(main())

"""``python -m services.motor``: flags -> the motor service on an EPOS4 (see README.md)."""

from __future__ import annotations

import argparse
import logging
import sys

import canopen

from common.canbus import add_can_args, open_bus
from common.errors import ConfigError, DeviceError
from common.runtime import run_service
from common.transport import add_common_args
from common.tuning import add_tuning_args
from services.motor.master import Epos4Master, MasterConfig
from services.motor.service import MotorService, MotorSettings
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """The motor service's flags."""
    parser = argparse.ArgumentParser(
        prog="slipgrip run motor",
        description="Motor service: CANopen master for a Maxon EPOS4 in cyclic synchronous "
        "torque mode.")
    add_common_args(parser)
    add_tuning_args(parser)
    add_can_args(parser)
    g = parser.add_argument_group("drive")
    g.add_argument("--node-id", type=int, default=1, help="CANopen node id (default 1)")
    g.add_argument("--rate-hz", type=float, default=100.0,
                   help="SYNC and motor/state rate (default 100)")
    g.add_argument("--max-current-a", type=float, default=1.0,
                   help="set-points are clamped to +-this (default 1.0 A)")
    g.add_argument("--command-timeout-ms", type=float, default=500.0,
                   help="a command older than this triggers --on-timeout (default 500: "
                   "15 frames, not tripped by a loaded 2-core machine)")
    g.add_argument("--on-timeout", choices=("hold", "release"), default="hold",
                   help="hold: keep the last current (default); release: 0 A")
    g.add_argument("--hold-on-exit", action="store_true",
                   help="on SIGINT/SIGTERM leave the drive enabled at its last current "
                   "(default: 0 A and disabled)")
    g.add_argument("--torque-constant-nm-per-a", type=float, default=None,
                   help="motor torque constant (default: the drive's 0x3001:05)")
    g.add_argument("--counts-per-rev", type=int, default=4096,
                   help="encoder increments per motor revolution (quadcounts; default 4096)")
    g.add_argument("--gear-ratio", type=float, default=1.0,
                   help="motor revolutions per pinion revolution (default 1)")
    g.add_argument("--pinion-radius-m", type=float, default=0.01,
                   help="pinion pitch radius for position/velocity in m (default 0.01)")
    g.add_argument("--watchdog-ms", type=int, default=MasterConfig.watchdog_ms,
                   help="the drive keeps the last current this long after the master's "
                   "heartbeat stopped, then reacts as --abort-connection-option says "
                   "(heartbeat consumer 0x1016; 0: off, hold for ever; default %(default)s)")
    g.add_argument("--abort-connection-option", type=int, choices=(0, 1, 2, 3), default=3,
                   help="the drive's reaction after --watchdog-ms without a master (0x6007): "
                   "0 none (hold for ever), 1 fault, 2 disable voltage, 3 quick stop "
                   "(default 3: 0 A, no fault latched)")
    g.add_argument("--master-node-id", type=int, default=127,
                   help="node id of the master's own heartbeat 0x700+id (default 127)")
    g.add_argument("--simulated-drive", action="store_true",
                   help="also run a simulated EPOS4 in this process on the same CAN bus")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the motor service; returns the exit code (2: bad flags, 1: device error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.log_level != "DEBUG":  # canopen logs every SDO transfer at INFO
        logging.getLogger("canopen").setLevel(logging.WARNING)
    try:
        config = MasterConfig(
            node_id=args.node_id, rate_hz=args.rate_hz, max_current_a=args.max_current_a,
            torque_constant_nm_per_a=args.torque_constant_nm_per_a,
            counts_per_rev=args.counts_per_rev, gear_ratio=args.gear_ratio,
            pinion_radius_m=args.pinion_radius_m, watchdog_ms=args.watchdog_ms,
            abort_connection_option=args.abort_connection_option,
            master_node_id=args.master_node_id)
        settings = MotorSettings(command_timeout_s=args.command_timeout_ms / 1000.0,
                                 on_timeout=args.on_timeout, hold_on_exit=args.hold_on_exit)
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
            drive = SimulatedEpos4(sim_network, SimulatedDriveConfig(node_id=args.node_id))
            drive.start()
        network = canopen.Network(open_bus(args))
        network.connect()
        networks.append(network)
        service = MotorService(Epos4Master(network, config), settings)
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

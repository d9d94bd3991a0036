"""``python -m services.sim`` / ``slipgrip run sim``: the simulated rig in real time.

It runs the world of a scenario (its friction, finger, start-up grip and load
profile) and publishes ``sim/truth``. With ``--devices can`` (the default) it
hosts the simulated NETCANOEM force/torque board on the force bus and the
simulated EPOS4 on the motor bus, so the force and motor services reach them
through the real protocols; with ``--devices direct`` it publishes the wrench
and motor state itself and takes current commands (no CAN, fewer processes).
"""

from __future__ import annotations

import argparse
import logging
import sys

import canopen

from common.canbus import CanSettings, open_bus
from common.errors import ConfigError, DeviceError
from common.runtime import run_service
from common.transport import add_common_args
from services.force.simulated import SimulatedBoardConfig, SimulatedNetCanOem
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
from services.sim.rig import RigService, RigSimSettings
from services.sim.scenario_config import add_override_args, load_scenario

log = logging.getLogger("services.sim")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="slipgrip run sim", description="the simulated rig, real time")
    add_common_args(p)
    p.add_argument("--scenario", default="demo", help="scenario NAME or FILE.toml for the physics (demo)")
    p.add_argument("--devices", choices=("can", "direct"), default="can",
                   help="host the CAN device simulators, or publish wrench/motor state directly (can)")
    p.add_argument("--start-on-query", action="store_true",
                   help="hold the scenario clock (the load profile) until a query on sim/start")
    p.add_argument("--truth-rate-hz", type=float, default=500.0, help="sim/truth rate (%(default)s)")
    p.add_argument("--physics-rate-hz", type=float, default=1000.0, help="world step rate (%(default)s)")
    g = p.add_argument_group("CAN buses of the hosted devices (--devices can)")
    g.add_argument("--force-can-interface", default=None, help="bus of the simulated force board")
    g.add_argument("--force-can-channel", default=None)
    g.add_argument("--motor-can-interface", default=None, help="bus of the simulated drive")
    g.add_argument("--motor-can-channel", default=None)
    g.add_argument("--force-noise-counts", type=float, default=2.0, help="gauge noise of the board (%(default)s)")
    g.add_argument("--node-id", type=int, default=1, help="CANopen node id of the drive (%(default)s)")
    add_override_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        scn = load_scenario(args.scenario, args)
        # with CAN devices the finger starts untouched: the force service tares on the
        # unloaded sensor and the controller's start-up grip closes the gripper
        initial = scn.initial_grip_force_n if args.devices == "direct" else 1e-3
        settings = RigSimSettings(
            model=scn.model, load=scn.load, initial_grip_force_n=initial,
            devices=args.devices, start_on_query=args.start_on_query, seed=scn.seed,
            truth_rate_hz=args.truth_rate_hz, physics_rate_hz=args.physics_rate_hz,
        )
    except ConfigError as err:
        log.error("%s", err)
        return 2
    if args.devices == "direct":
        return run_service(RigService(settings), args)
    try:
        force_bus = open_bus(CanSettings(args.force_can_interface, args.force_can_channel))
        motor_bus = open_bus(CanSettings(args.motor_can_interface, args.motor_can_channel))
    except DeviceError as err:
        log.error("%s", err)
        return 1
    network = canopen.Network(motor_bus)
    network.connect()
    board = SimulatedNetCanOem(force_bus, SimulatedBoardConfig(noise_counts=args.force_noise_counts, seed=scn.seed))
    drive = SimulatedEpos4(network, SimulatedDriveConfig(node_id=args.node_id))
    try:
        board.start()
        drive.start()
        return run_service(RigService(settings, force_board=board, drive=drive), args)
    finally:
        drive.stop()
        board.stop()
        network.disconnect()
        force_bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())

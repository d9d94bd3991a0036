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
from dataclasses import dataclass, replace

import canopen

from common.canbus import CanSettings, open_bus
from common.errors import ConfigError, DeviceError
from common.runtime import run_service
from common.settings import Flag, add_args, from_args, nested, setting
from common.transport import add_common_args
from services.force.simulated import SimulatedBoardConfig, SimulatedNetCanOem
from services.motor.simulated import SimulatedDriveConfig, SimulatedEpos4
from services.sim.rig import RigService, RigSimSettings
from services.sim.scenario_config import add_override_args, load_scenario

log = logging.getLogger("services.sim")


_HOSTED = "CAN buses of the hosted devices (--devices can)"


def _bus_flags(device: str, what: str) -> dict[str, Flag]:
    """``--DEVICE-can-interface`` and ``--DEVICE-can-channel`` of a hosted device's bus."""
    return {"interface": Flag(f"bus of the {what}: python-can interface", name=f"{device}-can-interface",
                              show="python-can's config"),
            "channel": Flag(f"bus of the {what}: channel", name=f"{device}-can-channel",
                            show="python-can's config")}


@dataclass(frozen=True)
class HostedDevices:
    """The CAN device simulators the sim hosts with ``--devices can``."""

    force_bus: CanSettings = nested(CanSettings, flags=_bus_flags("force", "simulated force board"))
    motor_bus: CanSettings = nested(CanSettings, flags=_bus_flags("motor", "simulated drive"))
    board: SimulatedBoardConfig = nested(
        SimulatedBoardConfig, default_factory=lambda: SimulatedBoardConfig(noise_counts=2.0),
        flags={"noise_counts": Flag("gauge noise of the board, counts", name="force-noise-counts")})
    drive: SimulatedDriveConfig = nested(
        SimulatedDriveConfig, flags={"node_id": Flag("CANopen node id of the drive")})


@dataclass(frozen=True)
class SimCommandLine:
    """The settings of ``slipgrip run sim`` (RigSimSettings' world, its model and
    load, come from the scenario)."""

    scenario: str = setting("demo", "scenario NAME or FILE.toml for the physics")
    # the command line hosts the CAN devices unless told otherwise; RigSimSettings' own
    # default (direct) is the in-process rig's
    rig: RigSimSettings = nested(RigSimSettings, default_factory=lambda: RigSimSettings(devices="can"), flags={
        "devices": Flag("host the CAN device simulators, or publish wrench/motor state directly",
                        choices=("can", "direct")),
        "start_on_query": Flag("hold the scenario clock (the load profile) until a query on sim/start"),
        "truth_rate_hz": Flag("sim/truth rate, Hz"),
        "physics_rate_hz": Flag("world step rate, Hz"),
    })
    hosted: HostedDevices = nested(HostedDevices, title=_HOSTED)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="slipgrip run sim", description="the simulated rig, real time")
    add_common_args(p)
    add_args(p, SimCommandLine)
    add_override_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cmd = from_args(SimCommandLine, args)
        scn = load_scenario(cmd.scenario, args)
        # with CAN devices the finger starts untouched: the force service tares on the
        # unloaded sensor and the controller's start-up grip closes the gripper
        initial = scn.initial_grip_force_n if cmd.rig.devices == "direct" else 1e-3
        settings = replace(cmd.rig, model=scn.model, load=scn.load, initial_grip_force_n=initial,
                           seed=scn.seed)
    except ConfigError as err:
        log.error("%s", err)
        return 2
    if settings.devices == "direct":
        return run_service(RigService(settings), args)
    hosted = cmd.hosted
    try:
        force_bus = open_bus(hosted.force_bus)
        motor_bus = open_bus(hosted.motor_bus)
    except DeviceError as err:
        log.error("%s", err)
        return 1
    network = canopen.Network(motor_bus)
    network.connect()
    board = SimulatedNetCanOem(force_bus, replace(hosted.board, seed=scn.seed))
    drive = SimulatedEpos4(network, hosted.drive)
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

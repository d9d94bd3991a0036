"""CPU per unit of work of the sim process's hot paths, two trees back to back.

    .venv/bin/python bench/sim_cpu.py TREE_A TREE_B [--rounds 5] [--kinds board,physics,...]

Each round runs, for each kind and each tree in turn (A, B, A, B, ...), a fresh
worker process (this file, ``--worker KIND``, its cwd and ``sys.path`` the tree) that
does the work ``n`` times after a warm-up and prints its CPU (``time.process_time``:
user + system of the process, all threads) per unit, in us. Kinds:

- ``board``: the simulated ATI board's answer to one READ_SG request
  (``SimulatedNetCanOem.handle``: the source, the gauges with noise, the two frames),
  its force source the rig's (``RigService._board_source``);
- ``wrench``: ``Calibration.wrench_si`` on six gauge counts (the force service's
  conversion of each sample);
- ``physics``: one tick of the rig's physics-and-truth timer
  (``RigService._on_physics_and_truth``, 1000 Hz: a World.step of four sub-steps, the
  drive's shaft motion, every second tick the truth built and encoded as
  ``Runtime.publish`` does), on a clock stepping 1 ms a tick, the demo's load ramp;
- ``drive``: the simulated EPOS4 in operation enabled (CST) on a ``virtual`` bus:
  one RPDO1 (controlword + target torque) and one SYNC, as the motor service sends
  each period, handed to the drive's ``canopen.Network.notify`` as its notifier
  thread does, the two TPDOs it sends back included (to a bus nobody reads).

It prints one line per run and, at the end, the median per kind and tree. Figures
are CPU, not wall time, so a loaded machine inflates both trees alike (run back to
back, alternating).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

KINDS = ("board", "wrench", "physics", "drive")
N_DEFAULT = {"board": 20_000, "wrench": 50_000, "physics": 20_000, "drive": 5_000}


def _cpu() -> float:
    return time.process_time()


def work_board(n: int) -> float:
    import can

    from services.force import netcanoem as table
    from services.force import protocol
    from services.force.simulated import SimulatedBoardConfig, SimulatedNetCanOem
    from services.sim.rig import RigService, RigSimSettings

    board = SimulatedNetCanOem(None, SimulatedBoardConfig(noise_counts=2.0, seed=1))  # type: ignore[arg-type]
    rig = RigService(RigSimSettings(devices="can"), force_board=board, drive=object())
    rig._wrench = ((0.0, 3.21, -14.7), (0.0, 0.0, 0.0))
    board.source = rig._board_source
    request = protocol.encode_request(table.DEFAULT_BASE_ID, table.READ_SG)
    msg = can.Message(arbitration_id=request.arbitration_id, data=request.data, is_extended_id=False)
    for _ in range(2000):
        board.handle(msg)
    t0 = _cpu()
    for _ in range(n):
        board.handle(msg)
    return _cpu() - t0


def work_wrench(n: int) -> float:
    import numpy as np

    from services.force.protocol import Calibration
    from services.force.simulated import DEFAULT_MATRIX

    cal = Calibration(np.asarray(DEFAULT_MATRIX, dtype=np.float32).astype(np.float64), 1_000_000, 1_000_000)
    gauges = (1200, -3400, 570, 830, -2090, 160)
    bias = np.array([118.0, -342.0, 57.0, 83.0, -209.0, 16.0])
    for _ in range(2000):
        cal.wrench_si(gauges, bias)
    t0 = _cpu()
    for _ in range(n):
        cal.wrench_si(gauges, bias)
    return _cpu() - t0


class _Rt:
    """What RigService takes of a Runtime: a clock stepping 1 ms a tick, and publish
    encoding each message as ``Runtime.publish`` does (no network)."""

    def __init__(self) -> None:
        from common.messages import encode

        self._encode = encode
        self.t_ns = 1_700_000_000_000_000_000
        self.seq = 0
        self.payloads = 0

    def now_ns(self) -> int:
        return self.t_ns

    def publish(self, key: str, msg: object) -> None:
        msg.seq = self.seq  # type: ignore[attr-defined]
        self.seq += 1
        self.payloads += len(self._encode(msg))  # type: ignore[arg-type]

    def queryable(self, *_: object) -> None:
        pass

    def every(self, *_: object) -> None:
        pass


def work_physics(n: int) -> float:
    import canopen

    from services.force.simulated import SimulatedBoardConfig, SimulatedNetCanOem
    from services.motor.simulated import SimulatedEpos4
    from services.sim.rig import RigService, RigSimSettings
    from services.sim.world import LoadProfile, RigModel

    network = canopen.Network()
    network.connect(interface="virtual", channel=f"sim_cpu_physics_{os.getpid()}",
                    receive_own_messages=False)
    drive = SimulatedEpos4(network)
    board = SimulatedNetCanOem(None, SimulatedBoardConfig())  # type: ignore[arg-type]
    # the demo's world: mu 0.5, its load profile, a grip of 14 N held (phi 0.1-0.2)
    load = LoadProfile.parse("0:0,4:0,4.2:1.37,12:1.37,12.2:2.74")
    model = RigModel(mu=0.5)
    rig = RigService(RigSimSettings(devices="can", model=model, load=load), force_board=board, drive=drive)
    drive._i0_a = drive._target_a = model.transmission.current_for_force_a(14.0)
    rt = _Rt()
    rig.attach(rt)  # type: ignore[arg-type]
    rig._steps_per_truth = 2

    def tick() -> None:
        rt.t_ns += 1_000_000
        rig._on_physics_and_truth()

    try:
        for _ in range(3000):  # past the grip's transient
            tick()
        t0 = _cpu()
        for _ in range(n):
            tick()
        cpu_s = _cpu() - t0
        assert rig.world.gross_slip_events == 0 and rig.world.grip_force_n > 10.0
        return cpu_s
    finally:
        network.disconnect()


def work_drive(n: int) -> float:
    import struct

    import can
    import canopen

    from services.motor import objects as obj
    from services.motor.simulated import SimulatedEpos4

    channel = f"sim_cpu_drive_{os.getpid()}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    drive = SimulatedEpos4(network)
    drive.start()
    master = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    notifier = can.Notifier(master, [], timeout=0.05)
    try:
        node = canopen.RemoteNode(1, drive.node.object_dictionary)
        m_net = canopen.Network(master)
        m_net.add_node(node)
        # the master's set-up, by SDO over the bus: the motor service's layout
        m_net.notifier = notifier
        notifier.add_listener(m_net.listeners[0])
        node.sdo[obj.MODES_OF_OPERATION].raw = obj.Mode.CYCLIC_SYNC_TORQUE
        for kind, maps, base in (("rpdo", node.rpdo, 0x200), ("tpdo", node.tpdo, 0x180)):
            layouts = {
                ("rpdo", 1): [(obj.CONTROLWORD, 0), (obj.TARGET_TORQUE, 0)],
                ("tpdo", 1): [(obj.STATUSWORD, 0), (obj.MODES_OF_OPERATION_DISPLAY, 0),
                              (obj.CURRENT_ACTUAL_VALUES, obj.CURRENT_ACTUAL_AVERAGED_SUB)],
                ("tpdo", 2): [(obj.POSITION_ACTUAL_VALUE, 0), (obj.VELOCITY_ACTUAL_VALUE, 0)],
            }
            for i in range(1, obj.PDO_COUNT + 1):
                pdo = maps[i]
                pdo.clear()
                pdo.cob_id = base + 0x100 * (i - 1) + 1
                pdo.trans_type = obj.PDO_TRANS_SYNC_EVERY
                layout = layouts.get((kind, i))
                pdo.enabled = layout is not None
                for index, subindex in layout or []:
                    pdo.add_variable(index, subindex)
                pdo.save()
        node.nmt.state = "OPERATIONAL"
        for cw in (0x06, 0x0F):  # shutdown, enable operation
            node.sdo[obj.CONTROLWORD].raw = cw
        assert drive.state == obj.State.OPERATION_ENABLED, drive.state

        # from here the drive's own work only: canopen's listener calls as its notifier
        # thread would, the TPDOs sent to a bus nobody reads
        notifier.stop()
        master.shutdown()
        notify = network.notify

        def period(k: int) -> None:
            permille = 100 + (k % 200)
            stamp = time.time()
            notify(0x201, bytearray(struct.pack("<Hh", 0x0F, permille)), stamp)
            notify(0x80, bytearray(), stamp)

        for k in range(300):
            period(k)
        t0 = _cpu()
        for k in range(n):
            period(k)
        assert drive.sync_count >= n and drive.rpdo_count >= n
        return _cpu() - t0
    finally:
        notifier.stop()
        master.shutdown()
        drive.stop()
        network.disconnect()


def _worker(kind: str, n: int) -> None:
    import logging

    logging.disable(logging.WARNING)
    cpu_s = globals()[f"work_{kind}"](n)
    print(f"{cpu_s / n * 1e6:.3f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trees", nargs="*", type=Path)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--n", type=int, default=0, help="units a run (default per kind)")
    parser.add_argument("--worker", choices=KINDS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker(args.worker, args.n or N_DEFAULT[args.worker])
        return 0
    kinds = [k for k in args.kinds.split(",") if k]
    results: dict[tuple[str, Path], list[float]] = {}
    for r in range(args.rounds):
        for kind in kinds:
            for tree in args.trees:
                env = dict(os.environ, PYTHONPATH=str(tree.resolve()))
                out = subprocess.run(
                    [sys.executable, str(Path(__file__).resolve()), "--worker", kind, "--n", str(args.n)],
                    cwd=tree, env=env, capture_output=True, text=True, check=False)
                if out.returncode != 0:
                    print(out.stderr, file=sys.stderr)
                    return 1
                us = float(out.stdout.split()[-1])
                results.setdefault((kind, tree), []).append(us)
                print(f"round {r + 1} {kind:8s} {tree}: {us:9.2f} us CPU a unit", flush=True)
    print("median over rounds, us of CPU a unit:")
    for kind in kinds:
        line = "  ".join(f"{tree}: {statistics.median(results[(kind, tree)]):.2f}" for tree in args.trees)
        print(f"  {kind:8s} {line}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

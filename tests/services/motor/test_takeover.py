"""A master meeting a drive another master left: take-over of an enabled drive,
and the recovery of a drive faulted by a lost master (in-process, real CAN frames
on python-can's virtual bus)."""

from __future__ import annotations

from collections.abc import Callable

import canopen

from services.motor import objects as obj
from services.motor.master import Epos4Master
from services.motor.od import build_object_dictionary
from services.motor.simulated import SimulatedEpos4
from tests.conftest import wait_until
from tests.services.motor.conftest import FrameLog


def test_a_new_master_takes_over_an_enabled_drive_at_its_current(
        drive: SimulatedEpos4, make_master: Callable[..., Epos4Master],
        frame_log: FrameLog) -> None:
    first = make_master()
    first.start()
    first.set_current(0.8)
    assert first.wait_for(lambda fb: abs(fb.current_a - 0.8) < 0.005, 5.0)
    first.close(hold=True)  # leaves the drive enabled at 0.8 A
    frame_log.clear()
    second = make_master()
    second.start()
    assert second.took_over_current_a is not None
    assert abs(second.took_over_current_a - 0.8) < 0.004  # one per mille is 3.2 mA
    assert second.commanded_current_a == second.took_over_current_a
    assert drive.state == obj.State.OPERATION_ENABLED
    assert abs(drive.actual_current_a - 0.8) < 0.005
    # no NMT command went out (a CiA 402 drive may treat one as a lost master)
    assert [bytes(m.data) for m in frame_log.frames(0x000)
            if m.data[0] != 0x01] == []  # only "start remote node"
    # every target torque the new master sent is the old one (the first RPDO1
    # goes out on the master's cycle thread and reaches the passive log a moment
    # after start() returns)
    wait_until(lambda: frame_log.frames(0x201), 2.0, what="the new master's first RPDO1")
    rpdo1 = frame_log.frames(0x201)
    assert {int.from_bytes(bytes(m.data[2:4]), "little", signed=True) for m in rpdo1} == {
        second.permille_for(0.8)}
    second.set_current(0.2)
    assert second.wait_for(lambda fb: abs(fb.current_a - 0.2) < 0.005, 5.0)


def test_a_drive_faulted_by_a_lost_master_is_reset_and_enabled(
        drive: SimulatedEpos4, make_master: Callable[..., Epos4Master],
        networks: Callable[[], canopen.Network]) -> None:
    """0x8130 with 0x6007 = 1: the manual's recovery is NMT reset communication,
    then a fault reset; the master does both."""
    network = networks()
    old = canopen.RemoteNode(1, build_object_dictionary(1))
    network.add_node(old)
    old.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw = obj.AbortConnectionOption.FAULT
    old.sdo[obj.CONSUMER_HEARTBEAT_TIME][1].raw = (127 << 16) | 50
    network.send_message(0x700 + 127, bytes([5]))  # one heartbeat, then silence
    wait_until(lambda: drive.state == obj.State.FAULT, 2.0, what="heartbeat-loss fault")
    master = make_master(abort_connection_option=obj.AbortConnectionOption.FAULT)
    master.start()
    assert master.took_over_current_a is None
    assert master.feedback.enabled and drive.state == obj.State.OPERATION_ENABLED
    master.set_current(0.5)
    assert master.wait_for(lambda fb: abs(fb.current_a - 0.5) < 0.005, 5.0)

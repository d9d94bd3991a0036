"""Message makers shared by the recorder tests (and the benchmark)."""

from __future__ import annotations

import math

import numpy as np

from common import messages as m

T0_NS = 1_700_000_000_000_000_000


def frame(seq: int, stamp_ns: int, width: int = 32, height: int = 24) -> m.Frame:
    img = np.full((height, width), (seq * 7) % 256, dtype=np.uint8)
    img[height // 2, :] = 255
    return m.Frame.from_image(img, stamp_ns, seq=seq)


def wrench(seq: int, stamp_ns: int, fx: float = 0.3, fy: float = 0.4, fz: float = -2.0) -> m.Wrench:
    return m.Wrench(seq=seq, stamp_ns=stamp_ns, force_n=(fx, fy, fz),
                    torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)


def motor_state(seq: int, stamp_ns: int) -> m.MotorState:
    return m.MotorState(seq=seq, stamp_ns=stamp_ns, current_a=0.1 * math.sin(seq),
                        position_m=0.001, velocity_m_s=0.0, enabled=True)


def grip(seq: int, stamp_ns: int, force_n: float) -> m.GripCommand:
    return m.GripCommand(seq=seq, stamp_ns=stamp_ns, grip_force_n=force_n, phi_target=0.2,
                         phi=0.3, law="normalised")


def slip(seq: int, stamp_ns: int, phi: float) -> m.SlipEstimate:
    return m.SlipEstimate(seq=seq, stamp_ns=stamp_ns, phi=phi, gamma=1 - phi, alpha=0.8,
                          contact_radius_m=0.003, eccentricity=(0.01, 0.0),
                          displacement_m=1e-4, tangential_force_n=0.5, normal_force_n=2.0,
                          valid=True, frame_seq=seq, wrench_skew_ns=0)


def truth(seq: int, stamp_ns: int, phi: float, force_n: float) -> m.SimTruth:
    return m.SimTruth(seq=seq, stamp_ns=stamp_ns, phi=phi, mu=0.8, grip_force_n=force_n,
                      load_force_n=0.5, contact_radius_m=0.003, displacement_m=1e-4,
                      gross_slip=False, object_slip_m=0.0)

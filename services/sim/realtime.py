"""A scenario in real time with every process: the multi-process path of ``slipgrip scenario``.

Start order, and why:
1. a zenoh router and two loopback CAN buses, one per device
   (``common.canbus.LoopbackCanBus``: UDP multicast on the loopback interface, no
   process; a device's frames reach the one client of its bus);
2. the rig (world, simulated force board, simulated drive), holding its
   scenario clock, and the recorder, so it hears everything that follows;
3. the force service, which tares on its first samples: the finger is not
   touched yet, so the tare is the unloaded sensor, as on a real rig;
4. once the first wrench is out (the tare is done): motor, camera, estimator
   and controller; the controller's start-up grip closes the gripper;
5. when every service is alive and the start-up grip has settled, the estimator's
   neutral template is registered again (its first frames saw the gripper close)
   from ``TEMPLATE_FRAMES`` frames, and ``sim/start`` starts the load profile;
6. at the end an ``estop`` (the operator's stop) is published and the drive must
   report itself disabled, then the recorder is stopped first.
At the end every process is stopped with SIGINT (the recorder finishes its file)
and any exit code other than 0 is an error naming the process and its log.
"""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import zenoh

from common import keys
from common.access import default_credentials_path, ensure_credentials
from common.canbus import LoopbackCanBus
from common.errors import SlipgripError
from common.messages import Estop, MotorState, SimTruth, decode, encode
from common.runtime import MSGPACK, query
from services.launcher.group import RIG_NICE, ProcessGroup
from services.sim.progress import Progress
from services.sim.rig import STATS_KEY
from services.sim.scenario_config import Scenario

log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 60.0
END_OF_SCENARIO = "end of scenario"
SIM_WATCHDOG_MS = 2000
#: the simulated board samples the world when asked; the force service stamps the
#: reply on receipt, after the pure-Python loopback bus relayed it: 1.3 ms later,
#: measured by fitting force/wrench to sim/truth on the demo's load ramps
LOOPBACK_WRENCH_LATENCY_MS = 1.3
#: neutral frames the estimator averages into its template (its default is 10). The
#: template's own image noise is inherited by every later estimate as one fixed error
#: of the displacement, a bias for the whole run: with the demo's camera (noise 2 grey
#: levels, blur 0.8 px) 10 frames leave a one-sigma phi bias of 0.006 on the first
#: plateau (phi 0.2, f_g 14 N), the "+0.005 to +0.01" real-time plateau bias, and 200
#: frames 0.0011 (docs/experiments.md, "Real time against lockstep: the plateau bias").
#: The run waits for the template before it starts the load: 8 s at 25 fps.
TEMPLATE_FRAMES = 200


#: a load profile longer than this goes to the sim as a file (``--load-profile @FILE``):
#: Linux takes at most 128 kB in one command-line argument
INLINE_PROFILE_CHARS = 4096


def _rig_args(scn: Scenario, run_dir: Path) -> list[str]:
    profile = scn.load.text()
    if len(profile) > INLINE_PROFILE_CHARS:
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / "load-profile.txt"
        path.write_text(profile.replace(",", "\n") + "\n")
        profile = f"@{path}"
    args = [
        "--scenario", scn.source or scn.name,
        "--mu", repr(scn.model.mu),
        "--load-profile", profile,
        "--seed", str(scn.seed),
        "--duration", repr(scn.duration_s),
        "--rig-youngs-modulus-pa", repr(scn.model.finger.youngs_modulus_pa),
    ]
    return args


def _controller_args(scn: Scenario) -> list[str]:
    c, s = scn.controller, scn.controller.control
    args = [
        "--law", s.law, "--gain", repr(s.gain), "--phi-target", repr(s.phi_target),
        "--min-grip-force-n", repr(s.min_grip_force_n), "--max-grip-force-n", repr(s.max_grip_force_n),
        "--max-rate-n-per-s", repr(s.max_rate_n_per_s),
        "--initial-grip-force-n", repr(c.initial_grip_force_n), "--max-current-a", repr(c.max_current_a),
        "--load-lead-ms", repr(c.load_lead_ms), "--reflex-gain", repr(c.reflex_gain),
    ]
    if c.mu_prior is not None:
        args += ["--mu-prior", repr(c.mu_prior)]
    return args


def _estimator_args(scn: Scenario) -> list[str]:
    f, v = scn.estimator_rig.finger, scn.estimator_rig.vision
    return [
        "--wrench-latency-ms", repr(LOOPBACK_WRENCH_LATENCY_MS), "--template-frames", str(TEMPLATE_FRAMES),
        "--youngs-modulus-pa", repr(f.youngs_modulus_pa), "--poisson-ratio", repr(f.poisson_ratio),
        "--finger-radius-m", repr(f.radius_m), "--pixels-per-m", repr(v.pixels_per_m),
        "--slip-method", scn.slip_method,
    ]


def _camera_args(scn: Scenario) -> list[str]:
    c = scn.camera
    return ["--source", "sim", "--fps", repr(c.fps), "--pixels-per-m", repr(c.pixels_per_m),
            "--noise-std", repr(c.noise_std), "--blur-px", repr(c.blur_px), "--seed", str(scn.seed),
            "--dot-offset-x-m", repr(c.dot_offset_x_m), "--dot-offset-y-m", repr(c.dot_offset_y_m)]


class _Watch:
    """The start-up grip, the first wrench and a disabled drive, from the group's session
    (callbacks only store). The truth (500 Hz) is subscribed to only while the start-up
    grip is watched; the progress line then asks ``sim/stats`` when it writes
    (``truth_line``) rather than take every truth for a line written at most 4 times a
    second (what each delivered truth cost here: docs/cpu.md)."""

    def __init__(self) -> None:
        self.wrench_seen = threading.Event()
        self.drive_disabled = threading.Event()
        self.grips: deque[tuple[float, float]] = deque(maxlen=2000)  # (monotonic s, grip N)

    def grip_settled(self, target_n: float, window_s: float = 0.3, tolerance: float = 0.01) -> bool:
        """The grip has stayed within ``tolerance`` of ``target_n`` for ``window_s``."""
        now = time.monotonic()
        recent = [g for t, g in list(self.grips) if now - t <= window_s]
        return len(recent) > 10 and all(abs(g - target_n) <= tolerance * target_n for g in recent)

    def on_motor_state(self, sample: zenoh.Sample) -> None:
        try:
            if not decode(sample.payload.to_bytes(), MotorState).enabled:
                self.drive_disabled.set()
        except Exception:
            return

    def on_truth(self, sample: zenoh.Sample) -> None:
        try:
            grip_n = decode(sample.payload.to_bytes(), SimTruth).grip_force_n
        except Exception:  # a bad truth is not ours to judge here
            return
        self.grips.append((time.monotonic(), grip_n))

    def on_wrench(self, sample: zenoh.Sample) -> None:
        self.wrench_seen.set()


def truth_line(session: zenoh.Session, rig: str, timeout_s: float = 1.0) -> str:
    """The progress line's truth (phi, grip, load) from ``sim/stats``; empty if the sim
    does not answer within ``timeout_s`` or its reply is not what it should be."""
    try:
        truth = json.loads(query(session, keys.full_key(rig, STATS_KEY), timeout_s=timeout_s))["truth"]
        phi = truth["phi"]
        return (f"phi {min(phi, 9.99) if phi is not None else 9.99:5.3f}  f_g {truth['grip_force_n']:6.2f} N  "
                f"f_l {truth['load_force_n']:5.2f} N")
    except (SlipgripError, ValueError, KeyError, TypeError):  # the line is for a human: no error
        return ""


def _wait(condition: Callable[[], bool], timeout_s: float, what: str, group: ProcessGroup, log_of: str,
          poll_s: float = 0.05) -> None:
    """Wait for ``condition`` (polled every ``poll_s``); raises SlipgripError naming ``what``
    and a log."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise SlipgripError(f"timed out after {timeout_s:g} s waiting for {what}; see {group.log_path(log_of)}")
        time.sleep(poll_s)


def run_realtime(scn: Scenario, out_mcap: Path, *, progress: bool = True) -> tuple[int, float]:
    """Run ``scn`` with every process; returns (scenario start ns, wall seconds)."""
    wall0 = time.monotonic()
    log_dir = out_mcap.with_name(out_mcap.stem + "-logs")
    watch = _Watch()
    stop = threading.Event()
    # access control on, as under slipgrip up: the rig's credentials (made on first use)
    credentials = ensure_credentials(default_credentials_path(keys.DEFAULT_RIG)).path
    with ProcessGroup(log_dir=log_dir, credentials=credentials, nice=RIG_NICE) as group:
        group.start_router()
        force_bus, motor_bus = LoopbackCanBus().start(), LoopbackCanBus().start()
        group.start("sim", "services.sim", [
            *_rig_args(scn, log_dir), "--devices", "can", "--start-on-query",
            "--force-can-interface", force_bus.interface, "--force-can-channel", force_bus.channel,
            "--motor-can-interface", motor_bus.interface, "--motor-can-channel", motor_bus.channel,
        ])
        # a re-run replaces its own output (the default would write <name>.1.mcap)
        group.start("recorder", "services.recorder", ["-o", str(out_mcap), "--if-exists", "overwrite"])
        session = group.session
        truth_sub = session.declare_subscriber(keys.full_key(group.rig, keys.SIM_TRUTH), watch.on_truth)
        wrench_sub = session.declare_subscriber(keys.full_key(group.rig, keys.WRENCH), watch.on_wrench)
        subs = [truth_sub, wrench_sub]
        try:
            group.wait_alive(["sim", "recorder"], timeout_s=STARTUP_TIMEOUT_S)
            group.start("force", "services.force", [*force_bus.args, "--rate-hz", "500", "--tare-store", "none"])
            group.wait_alive(["force"], timeout_s=STARTUP_TIMEOUT_S)
            if not watch.wrench_seen.wait(STARTUP_TIMEOUT_S):
                raise SlipgripError(f"no wrench from the force service in {STARTUP_TIMEOUT_S:g} s; "
                                    f"see {group.log_path('force')}")
            subs.remove(wrench_sub)
            wrench_sub.undeclare()  # the first wrench was all it was for (500 Hz after it)
            # the drive's heartbeat watchdog is a real drive's safety; here every process
            # shares two cores, where a thread can stall for a few hundred ms under load
            group.start("motor", "services.motor", [
                *motor_bus.args, "--rate-hz", "100", "--max-current-a", repr(scn.controller.max_current_a),
                "--watchdog-ms", str(SIM_WATCHDOG_MS),
            ])
            group.start("camera", "services.camera", _camera_args(scn))
            # the template store of this run only: a restart within the run takes up its
            # template, and no run starts with another run's (or rig's) template
            store = log_dir / "estimator-template.npz"
            store.unlink(missing_ok=True)
            group.start("estimator", "services.estimator", [*_estimator_args(scn), "--template-store", str(store)])
            group.start("controller", "services.controller", _controller_args(scn))
            group.wait_alive(["motor", "camera", "estimator", "controller"], timeout_s=STARTUP_TIMEOUT_S)
            # The estimator's first frames are taken while the gripper closes: once the
            # start-up grip has settled, register the neutral template again, as one
            # would on a real rig, and start the load only when it is in.
            _wait(lambda: watch.grip_settled(scn.controller.initial_grip_force_n), STARTUP_TIMEOUT_S,
                  "the start-up grip to settle", group, "sim")
            subs.remove(truth_sub)
            truth_sub.undeclare()  # the settled grip was all it was for (500 Hz after it)
            reply = json.loads(query(session, keys.full_key(group.rig, "estimator/template"), timeout_s=5.0))
            if reply.get("status") != "registering":
                raise SlipgripError(f"the estimator refused a new template before the load: {reply}")
            # in when the estimator says so: an estimate's reason is no sign of it (a frame
            # whose wrench came late says wrench_timeout while the registration goes on)
            def template_in() -> bool:
                stats = json.loads(query(session, keys.full_key(group.rig, "estimator/stats"), timeout_s=5.0))
                return bool(stats["template"]["state"] == "registered")

            # a query a poll: not at the grip's 20 Hz (the registration takes some 8 s)
            _wait(template_in, STARTUP_TIMEOUT_S, "the neutral template", group, "estimator", poll_s=0.2)
            reply = json.loads(query(session, keys.full_key(group.rig, "sim/start"), timeout_s=5.0))
            start_ns = int(reply["start_ns"])
            bar = Progress(f"[{scn.name} real time]", scn.duration_s, progress)
            t0 = time.monotonic()
            while not stop.wait(0.25):
                t = time.monotonic() - t0
                if bar.due(min(t, scn.duration_s)):
                    bar.update(min(t, scn.duration_s), truth_line(session, group.rig))
                if t >= scn.duration_s:
                    break
                if group.exited():
                    raise SlipgripError(f"a service stopped during the run: {group.exited()}; logs in {log_dir}")
            bar.done()
            # the operator's stop: the drive must answer it (quick stop, disabled) while
            # everything is still recorded
            watch.drive_disabled.clear()
            subs.append(session.declare_subscriber(keys.full_key(group.rig, keys.MOTOR_STATE),
                                                   watch.on_motor_state))
            session.put(keys.full_key(group.rig, keys.ESTOP),
                        encode(Estop(stamp_ns=time.time_ns(), reason=END_OF_SCENARIO)),
                        encoding=zenoh.Encoding(MSGPACK))
            if not watch.drive_disabled.wait(5.0):
                raise SlipgripError(f"the drive did not report disabled within 5 s of the estop; "
                                    f"see {group.log_path('motor')}")
        finally:
            for sub in subs:
                sub.undeclare()
            # the recorder first, so the recording ends with the scenario and not with
            # the drive being switched off under a held object
            recorder = group.process("recorder")
            if recorder.poll() is None:
                recorder.send_signal(signal.SIGINT)
                try:
                    recorder.wait(10.0)
                except subprocess.TimeoutExpired:
                    log.warning("recorder did not stop within 10 s; the group will escalate")
            codes = group.stop_all()
    bad = {name: code for name, code in codes.items() if code not in (0, None)}
    if bad:
        raise SlipgripError(f"services did not stop cleanly: {bad}; logs in {log_dir}")
    return start_ns, time.monotonic() - wall0

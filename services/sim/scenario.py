"""``slipgrip scenario NAME|FILE`` and ``slipgrip demo``: experiments on the simulated rig.

Real time (the default) starts every process: two loopback CAN buses, the rig
(hosting the simulated force board and drive), camera, force, motor,
estimator, controller and recorder, runs the scenario, stops them all.
``--lockstep`` runs the same estimator, controller, camera and recorder code
with the rig's direct devices on the in-process runtime, on a simulated clock,
faster than real time. Both write an MCAP of everything, a PNG laid out like
the paper's Figs. 8-9 and a summary (text on stdout, JSON beside the MCAP).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from common import keys
from common.errors import ConfigError, SlipgripError
from common.messages import Estop
from services.sim.progress import Progress
from services.sim.realtime import run_realtime
from services.sim.scenario_config import Scenario, add_override_args, load_scenario, scenario_names
from services.sim.summary import RunSummary, format_summary, summarize
from services.sim.world import LoadProfile

log = logging.getLogger(__name__)

#: the simulated clock of a lockstep run starts here (2024-01-01T00:00:00Z), so runs repeat
LOCKSTEP_EPOCH_NS = 1_704_067_200_000_000_000


@dataclass
class RunResult:
    mcap: Path
    png: Path
    summary_json: Path
    summary: RunSummary
    wall_s: float


def _metadata(scn: Scenario, mode: str) -> dict[str, dict[str, str]]:
    return {
        "scenario": {
            "name": scn.name,
            "source": scn.source,
            "mode": mode,
            "mu": f"{scn.model.mu:g}",
            "law": scn.controller.control.law,
            "load_profile": scn.load.text(),
            "duration_s": f"{scn.duration_s:g}",
            "seed": str(scn.seed),
        }
    }


def run_lockstep(
    scn: Scenario, out_mcap: Path, *, progress: bool = True, with_controller: bool = True
) -> tuple[int, float]:
    """Run ``scn`` on the in-process runtime; returns (scenario start ns, wall seconds)."""
    # the services of a lockstep run, imported here: a real-time run (slipgrip demo)
    # starts them as processes of their own and needs none of them (cv2, the estimator)
    from common.inprocess import InProcessBus
    from services.camera.camera import SimCameraConfig
    from services.camera.service import CameraService
    from services.controller.service import ControllerService
    from services.estimator.service import EstimatorService, EstimatorSettings
    from services.recorder.recorder import Recorder, RecorderConfig
    from services.sim.rig import RigService, RigSimSettings

    wall0 = time.monotonic()
    bus = InProcessBus(start_ns=LOCKSTEP_EPOCH_NS)
    try:
        rig = RigService(
            RigSimSettings(
                model=scn.model,
                load=scn.load,
                initial_grip_force_n=scn.initial_grip_force_n,
                devices="direct",
                seed=scn.seed,
            )
        )
        # the recorder first, so it hears everything from t = 0
        bus.add(Recorder(RecorderConfig(path=str(out_mcap), key_expr=f"{keys.ROOT}/**",
                                        metadata=_metadata(scn, "lockstep"))), name="recorder")
        bus.add(rig)
        cam = scn.camera
        bus.add(CameraService(SimCameraConfig(fps=cam.fps, pixels_per_m=cam.pixels_per_m,
                                              noise_std=cam.noise_std, blur_px=cam.blur_px, seed=scn.seed,
                                              dot_offset_x_m=cam.dot_offset_x_m,
                                              dot_offset_y_m=cam.dot_offset_y_m)))
        bus.add(EstimatorService(EstimatorSettings(rig=scn.estimator_rig, slip_method=scn.slip_method)))
        if with_controller:
            bus.add(ControllerService(scn.controller))
        start_ns = bus.now_ns
        bar = Progress(f"[{scn.name} lockstep]", scn.duration_s, progress)
        step_s = 0.5
        t = 0.0
        while t < scn.duration_s - 1e-9:
            dt = min(step_s, scn.duration_s - t)
            bus.run_for(dt)
            t += dt
            w = rig.world
            bar.update(t, f"phi {min(w.phi, 9.99):5.3f}  f_g {w.grip_force_n:6.2f} N  f_l {w.load_n:5.2f} N")
        # the operator's stop, as in the real-time run (the drive goes to 0 A)
        operator = bus.runtime("operator")
        operator.publish(keys.ESTOP, Estop(stamp_ns=bus.now_ns, reason="end of scenario"))
        bus.run_for(2.0 / rig.settings.motor_rate_hz)
    finally:
        bus.close()
    bar.done()
    return start_ns, time.monotonic() - wall0


#: a load profile longer than this is named by its size in a figure's title
TITLE_PROFILE_CHARS = 60


def _load_label(load: LoadProfile) -> str:
    """The load profile for a figure's title: its text (``t:N`` points), or for a long
    one (a half-hour sine has thousands of points) its count, range and span."""
    text = load.text()
    if len(text) <= TITLE_PROFILE_CHARS:
        return f"{text} (t:N)"
    forces = [f for _, f in load.points]
    span_s = load.points[-1][0] - load.points[0][0]
    return f"{len(load.points)} points, {min(forces):g} to {max(forces):g} N over {span_s:g} s"


def finish(scn: Scenario, mcap: Path, start_ns: int, wall_s: float) -> RunResult:
    """Summary and figure of a finished run."""
    from services.recorder.plot import collect, draw  # matplotlib: loaded only when a run is drawn

    summary = summarize(
        mcap, scenario=scn.name, law=scn.controller.control.law, mu=scn.model.mu,
        phi_target=scn.phi_target, load=scn.load, start_ns=start_ns, duration_s=scn.duration_s,
    )
    png = mcap.with_suffix(".png")
    c = scn.controller.control
    title = f"{scn.name}: {c.law} law, mu {scn.model.mu:g}, phi_d {c.phi_target:g}, load {_load_label(scn.load)}"
    draw(collect(mcap, time_base="stamp", t0_ns=start_ns), png, title=title)
    summary_json = mcap.with_suffix(".summary.json")
    doc = summary.as_dict() | {"wall_s": wall_s, "mcap": str(mcap), "png": str(png)}
    summary_json.write_text(json.dumps(doc, indent=2, allow_nan=True) + "\n")
    return RunResult(mcap, png, summary_json, summary, wall_s)


def run(scn: Scenario, out_mcap: Path, *, lockstep: bool, progress: bool = True) -> RunResult:
    out_mcap.parent.mkdir(parents=True, exist_ok=True)
    if lockstep:
        start_ns, wall_s = run_lockstep(scn, out_mcap, progress=progress)
    else:
        start_ns, wall_s = run_realtime(scn, out_mcap, progress=progress)
    return finish(scn, out_mcap, start_ns, wall_s)


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    if prog.endswith("scenario"):
        p.add_argument("scenario", help=f"a scenario name ({', '.join(scenario_names())}) or FILE.toml")
    p.add_argument("--lockstep", action="store_true",
                   help="in-process on a simulated clock, faster than real time")
    p.add_argument("-o", "--output", default=None, metavar="OUT.mcap",
                   help="the recording (default out/<scenario>[-lockstep].mcap); PNG and JSON beside it")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_override_args(p)
    return p


def main(argv: list[str]) -> int:
    demo = bool(argv) and argv[0] == "demo"
    prog = "slipgrip demo" if demo else "slipgrip scenario"
    args = build_parser(prog).parse_args(argv[1:] if demo else argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        scn = load_scenario("demo" if demo else args.scenario, args)
        default = Path("out") / f"{scn.name}{'-lockstep' if args.lockstep else ''}.mcap"
        out = Path(args.output) if args.output else default
        result = run(scn, out, lockstep=args.lockstep, progress=not args.quiet)
    except (ConfigError, SlipgripError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    print(format_summary(result.summary))
    print(f"  wall time {result.wall_s:.1f} s for {scn.duration_s:g} s of scenario")
    print(f"  recording {result.mcap}")
    print(f"  figure    {result.png}")
    print(f"  summary   {result.summary_json}")
    return 0

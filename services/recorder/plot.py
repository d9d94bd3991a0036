"""``slipgrip plot IN.mcap -o FIG.png``: the paper-style figure of a recording.

Top: grip force f_g (``controller/grip``, else ``sim/truth``) and load f_l,
the tangential force hypot(fx, fy) of ``force/wrench``, against time.
Bottom: the estimated phi (``estimator/slip``, valid estimates), the true phi
(``sim/truth``) if recorded, and phi_target (``controller/grip``).
Any of them may be missing; the figure shows what the recording has.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from services.recorder.mcapio import RecordingError, iter_messages, recording_path

log = logging.getLogger(__name__)

GRIP, WRENCH, SLIP, TRUTH = "controller/grip", "force/wrench", "estimator/slip", "sim/truth"


@dataclass
class Series:
    """Samples of one curve: time (s from the start of the recording) and value."""

    t_s: list[float] = field(default_factory=list)
    value: list[float] = field(default_factory=list)

    def add(self, t_s: float, value: object) -> None:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            v = float(value)
            if math.isfinite(v):
                self.t_s.append(t_s)
                self.value.append(v)

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class FigureData:
    """The curves of the figure."""

    grip_force_n: Series = field(default_factory=Series)
    grip_source: str = ""
    load_force_n: Series = field(default_factory=Series)
    phi_estimated: Series = field(default_factory=Series)
    phi_true: Series = field(default_factory=Series)
    phi_target: Series = field(default_factory=Series)


def _rig_of(key: str) -> str:
    parts = key.split("/", 2)
    return parts[1] if len(parts) == 3 else ""


def collect(
    path: str | Path, *, rig: str | None = None, time_base: str = "log", t0_ns: int | None = None
) -> FigureData:
    """Read the curves of the figure from a recording.

    ``time_base`` is "log" (receive time) or "stamp" (the messages' stamp_ns,
    the measurement time); ``t0_ns`` is time zero (default: the first message,
    a scenario passes its start). Raises RecordingError if the file is unreadable,
    ValueError for a bad ``time_base``.
    """
    if time_base not in ("log", "stamp"):
        raise ValueError(f"time_base must be 'log' or 'stamp', got {time_base!r}")
    wanted = (GRIP, WRENCH, SLIP, TRUTH)

    def relevant(key: str) -> bool:
        return key.split("/", 2)[-1] in wanted and (rig is None or _rig_of(key) == rig)

    data = FigureData()
    truth_grip = Series()
    for msg in iter_messages(recording_path(str(path)), keys=relevant):
        t_ns = msg.log_time_ns if time_base == "log" else msg.publish_time_ns
        if t0_ns is None:
            t0_ns = t_ns
        t_s = (t_ns - t0_ns) * 1e-9
        try:
            fields = msgpack.unpackb(msg.payload, raw=False)
        except (msgpack.UnpackException, ValueError):
            continue
        if not isinstance(fields, dict):
            continue
        kind = msg.key.split("/", 2)[-1]
        if kind == GRIP:
            data.grip_force_n.add(t_s, fields.get("grip_force_n"))
            data.phi_target.add(t_s, fields.get("phi_target"))
        elif kind == WRENCH:
            force = fields.get("force_n")
            if isinstance(force, (list, tuple)) and len(force) >= 2 and fields.get("valid", True):
                with contextlib.suppress(TypeError, ValueError):
                    data.load_force_n.add(t_s, math.hypot(float(force[0]), float(force[1])))
        elif kind == SLIP:
            if fields.get("valid", False):
                data.phi_estimated.add(t_s, fields.get("phi"))
        elif kind == TRUTH:
            data.phi_true.add(t_s, fields.get("phi"))
            truth_grip.add(t_s, fields.get("grip_force_n"))
    data.grip_source = GRIP
    if not data.grip_force_n:
        data.grip_force_n, data.grip_source = truth_grip, TRUTH
    return data


def draw(data: FigureData, out: str | Path, *, title: str = "") -> None:
    """Render the figure to ``out`` (any format matplotlib knows by extension)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(8, 6), constrained_layout=True)
    try:
        if data.grip_force_n:
            top.plot(data.grip_force_n.t_s, data.grip_force_n.value, color="C0",
                     label=f"grip force $f_g$ ({data.grip_source})")
        if data.load_force_n:
            top.plot(data.load_force_n.t_s, data.load_force_n.value, color="C1", linewidth=0.8,
                     label="load $f_l$ (tangential, force/wrench)")
        top.set_ylabel("force [N]")
        if data.grip_force_n or data.load_force_n:
            top.legend(loc="best")
        top.grid(True, alpha=0.3)
        if data.phi_estimated:
            bottom.plot(data.phi_estimated.t_s, data.phi_estimated.value, ".", markersize=2,
                        color="C2", label=r"estimated $\Phi$")
        if data.phi_true:
            bottom.plot(data.phi_true.t_s, data.phi_true.value, color="k", linewidth=0.8,
                        label=r"true $\Phi$ (sim)")
        if data.phi_target:
            bottom.plot(data.phi_target.t_s, data.phi_target.value, "--", color="C3",
                        label=r"$\Phi_d$ target")
        bottom.set_ylabel(r"slip $\Phi$")
        bottom.set_xlabel("time [s]")
        bottom.set_ylim(-0.05, 1.05)
        if data.phi_estimated or data.phi_true or data.phi_target:
            bottom.legend(loc="best")
        bottom.grid(True, alpha=0.3)
        if title:
            fig.suptitle(title)
        fig.savefig(str(out), dpi=120)
    finally:
        plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slipgrip plot", description="The paper-style figure (forces, slip) of a recording."
    )
    parser.add_argument("input", help="recording (MCAP)")
    parser.add_argument("-o", "--output", required=True, help="figure to write (PNG, PDF, SVG)")
    parser.add_argument("--rig", default=None, help="only this rig's keys (default: every rig)")
    parser.add_argument(
        "--time", dest="time_base", choices=("log", "stamp"), default="log",
        help="time axis: receive time (log) or measurement time (stamp)",
    )
    parser.add_argument("--title", default="", help="figure title")
    return parser


def main(argv: list[str]) -> int:
    """Entry point of ``slipgrip plot``; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        data = collect(args.input, rig=args.rig, time_base=args.time_base)
    except RecordingError as err:
        print(f"slipgrip plot: {err}", file=sys.stderr)
        return 1
    if not (data.grip_force_n or data.load_force_n or data.phi_estimated or data.phi_true):
        print(f"slipgrip plot: {args.input} has none of {GRIP}, {WRENCH}, {SLIP}, {TRUTH}",
              file=sys.stderr)
        return 1
    try:
        draw(data, args.output, title=args.title or Path(args.input).name)
    except OSError as err:
        print(f"slipgrip plot: cannot write {args.output}: {err.strerror or err}", file=sys.stderr)
        return 1
    print(
        f"{args.output}: f_g {len(data.grip_force_n)}, f_l {len(data.load_force_n)}, "
        f"phi {len(data.phi_estimated)} estimated / {len(data.phi_true)} true, "
        f"phi_target {len(data.phi_target)} samples"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""``slipgrip estimate IN.mcap -o OUT.mcap``: the estimator over a recording, offline.

The recorded frames and wrench are fed, in the order and at the times they
were received (MCAP log time), to the same EstimatorService on the in-process
runtime, as fast as it goes. Where the recording has live estimates, the run
starts at the first frame the live estimator answered and re-registers the
template where the live one did (a run of ``re_registering_template``).

Whether a frame's wrench came in time (``--max-wait-ms``) depends on when the
live estimator received it, which the recording does not hold: it has the
recorder's receive times, and a stall of one process but not the other puts
the two on different sides of the deadline. So by default (``--timeouts live``,
where the recording has live estimates) a frame is a ``wrench_timeout`` or
``no_wrench`` exactly where the live one was and every other frame waits for
its sample; ``--timeouts recorded`` decides by the recorder's times instead.
With the settings the live estimator had, the run reproduces the live estimates
bit for bit; with others, it shows what a changed estimator would have said
about a real experiment. The output holds
the new estimates on ``estimator/slip`` (``--remap`` to put them elsewhere) and
optionally a CSV.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from common import keys
from common.config import add_rig_args, rig_settings
from common.errors import ConfigError, MessageError, SlipgripError
from common.inprocess import InProcessBus
from common.messages import SlipEstimate, decode, encode
from common.settings import add_args, from_args, setting
from services.estimator.service import (
    TIMEOUT_REASONS,
    WAITING_FOR_UNLOADED,
    EstimatorService,
    add_estimator_args,
    estimator_settings,
)
from services.recorder.mcapio import RecordingError, RecordingWriter, iter_messages, read_header

log = logging.getLogger(__name__)

CSV_FIELDS = (
    "stamp_ns", "frame_seq", "valid", "reason", "phi", "gamma", "alpha", "contact_radius_m",
    "ex", "ey", "displacement_m", "tangential_force_n", "normal_force_n", "wrench_skew_ns",
)


@dataclass(frozen=True)
class OfflineSettings:
    """What ``slipgrip estimate`` reads and writes, besides the estimator's settings."""

    csv: str | None = setting(None, "the estimates as CSV too", metavar="FILE.csv")
    rig: str | None = setting(None, "the rig to read", show="the first one in the file")
    remap: str = setting(keys.SLIP, "key of the output estimates, relative to the rig",
                         metavar="KEY")
    first_frame_seq: int | None = setting(
        None, "start at this frame", metavar="SEQ",
        show="the first frame the live estimator answered, if the recording has live "
             "estimates, so its template is the same; else 0")
    timeouts: Literal["live", "recorded"] | None = setting(
        None, "live: a frame times out where the live estimator's did; recorded: by the "
              "recorder's receive times and --max-wait-ms",
        show="live if the recording has live estimates, else recorded")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="slipgrip estimate", description=__doc__.splitlines()[0])
    p.add_argument("input", metavar="IN.mcap", help="a recording with camera/frame and force/wrench")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mcap", help="the estimates")
    add_args(p, OfflineSettings)
    p.add_argument("--config", default=None, metavar="rig.toml", help="finger and camera settings")
    add_rig_args(p)
    add_estimator_args(p)
    return p


def run_offline(
    input_path: str, output_path: str, args: argparse.Namespace, *, progress: bool = True
) -> tuple[list[SlipEstimate], float, float]:
    """Estimate over a recording; returns (estimates, recording seconds, wall seconds)."""
    # as fast as it goes: nothing to prewarm between frames
    settings = dataclasses.replace(estimator_settings(args, rig_settings(args)), prewarm_ms=0.0)
    offline = from_args(OfflineSettings, args)
    rig = offline.rig
    # one pass: the inputs (of the first rig that has any, unless --rig says which)
    # and the live estimates, which say where to start and where to re-tare
    recorded: list[tuple[int, str, bytes, int]] = []
    live: list[SlipEstimate] = []
    for m in iter_messages(input_path):
        try:
            msg_rig, rest = keys.split_key(m.key)
        except ValueError:
            continue
        if rest in (keys.FRAME, keys.WRENCH):
            if rig is None:
                rig = msg_rig
            if msg_rig == rig:
                recorded.append((m.log_time_ns, rest, m.payload, m.seq))
        elif rest == keys.SLIP and (rig is None or msg_rig == rig):
            with contextlib.suppress(MessageError):
                live.append(decode(m.payload, SlipEstimate))
    first_seq = offline.first_frame_seq
    if first_seq is None:
        first_seq = live[0].frame_seq if live else 0
    retare_at = _retares(live)
    mode = offline.timeouts or ("live" if live else "recorded")
    if mode == "live" and not live:
        raise ConfigError(f"{input_path}: --timeouts live needs the live estimates ({keys.SLIP}), "
                          "and the recording has none")
    timeouts = (
        {e.frame_seq: e.reason for e in live if e.reason in TIMEOUT_REASONS} if mode == "live" else None
    )
    inputs = [(t, k, p) for t, k, p, seq in recorded if not (k == keys.FRAME and seq < first_seq)]
    if not any(k == keys.FRAME for _, k, _ in inputs):
        raise ConfigError(f"{input_path}: no {keys.FRAME} messages{f' for rig {rig}' if rig else ''}")
    assert rig is not None
    estimates: list[SlipEstimate] = []
    wall0 = time.monotonic()
    out_key = keys.full_key(rig, offline.remap)
    with InProcessBus(start_ns=inputs[0][0] - 1) as bus:
        bus.add(EstimatorService(settings, timeouts=timeouts), rig=rig)
        probe = bus.runtime("offline-probe", rig=rig)
        probe.subscribe(keys.SLIP, SlipEstimate, estimates.append)
        feeder = bus.runtime("offline-feeder", rig=rig)
        step = max(len(inputs) // 20, 1)
        for i, (log_time_ns, rest, payload) in enumerate(inputs):
            bus.run_until(max(log_time_ns, bus.now_ns))
            if rest == keys.FRAME and read_header(payload)[0] in retare_at:
                bus.query("estimator/template", rig=rig)  # where the live one was re-tared
            feeder.publish_raw(keys.full_key(rig, rest), payload)
            if progress and i % step == 0:
                sys.stderr.write(f"\r[estimate] {100 * i / len(inputs):5.1f} %  {len(estimates)} estimates")
                sys.stderr.flush()
        bus.run_for(settings.max_wait_ms * 1e-3 * 2 + 0.01)  # let the last frames time out
    wall_s = time.monotonic() - wall0
    if progress:
        sys.stderr.write(f"\r[estimate] 100.0 %  {len(estimates)} estimates\n")
    duration_s = (inputs[-1][0] - inputs[0][0]) * 1e-9
    writer = RecordingWriter(output_path, metadata={
        "slipgrip.estimate": {"input": str(input_path), "rig": rig, "command": " ".join(sys.argv)},
    })
    try:
        for est in estimates:
            writer.write(out_key, encode(est), est.stamp_ns, est.stamp_ns, est.seq)
    finally:
        writer.close()
    if offline.csv:
        _write_csv(Path(offline.csv), estimates)
    return estimates, duration_s, wall_s


#: answers a frame taken for a new template may also get, which do not end its run
_DURING_REGISTRATION = (WAITING_FOR_UNLOADED, *TIMEOUT_REASONS, "wrench_skew_exceeded", "wrench_invalid")


def _retares(live: list[SlipEstimate]) -> set[int]:
    """The frames at which the live estimator started a new template on request (its
    queryable): the first of each run of ``re_registering_template``, a run going on
    through the other answers of a registration's frames (the contact loaded or
    moving, a late wrench, a frame the analysis refused)."""
    out, previous = set(), None
    for est in live:
        reason = est.reason or ""
        if reason in _DURING_REGISTRATION or reason.startswith("template_"):
            continue
        if reason == "re_registering_template" and previous != "re_registering_template":
            out.add(est.frame_seq)
        previous = reason
    return out


def _write_csv(path: Path, estimates: list[SlipEstimate]) -> None:
    with path.open("w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(CSV_FIELDS)
        for e in estimates:
            w.writerow([
                e.stamp_ns, e.frame_seq, int(e.valid), e.reason or "", e.phi, e.gamma, e.alpha,
                e.contact_radius_m, e.eccentricity[0], e.eccentricity[1], e.displacement_m,
                e.tangential_force_n, e.normal_force_n, e.wrench_skew_ns,
            ])


def live_estimates(path: str, rig: str | None = None) -> list[bytes]:
    """The payloads of the estimates recorded live, in log-time order (for comparison)."""
    out = []
    for m in iter_messages(path):
        try:
            msg_rig, rest = keys.split_key(m.key)
        except ValueError:
            continue
        if rest == keys.SLIP and (rig is None or msg_rig == rig):
            try:
                decode(m.payload, SlipEstimate)
            except MessageError:
                continue
            out.append(m.payload)
    return out


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        estimates, duration_s, wall_s = run_offline(args.input, args.output, args)
    except (ConfigError, RecordingError, SlipgripError) as err:
        print(f"slipgrip estimate: {err}", file=sys.stderr)
        return 2
    valid = sum(1 for e in estimates if e.valid)
    speed = duration_s / wall_s if wall_s > 0 else math.inf
    print(f"{len(estimates)} estimates ({valid} valid) over {duration_s:.1f} s of recording "
          f"in {wall_s:.2f} s ({speed:.0f}x real time) -> {args.output}")
    return 0

"""``slipgrip status``: the live services of a rig and their latest Status, as a table.

A service is live while its liveliness token ``slipgrip/<rig>/alive/<service>`` is
declared; every service publishes a Status on ``slipgrip/<rig>/<service>/status``
once a second (rates per key, rejected payloads, last error). ``slipgrip status``
connects (as a zenoh client, to ``tcp/127.0.0.1:7447`` unless ``--connect`` says
otherwise), asks for the tokens, listens to the statuses until every live service
has sent one (or ``--wait-s`` has passed), and prints::

    rig rig0: 2 services alive (via tcp/127.0.0.1:7447)
    SERVICE    ALIVE  AGE_S  REJECTED  RATES_HZ                 LAST_ERROR
    estimator  yes    0.4    0         in:camera/frame 30.0     -
                                       out:estimator/slip 30.0
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import zenoh

from common import keys
from common.errors import ConfigError, MessageError
from common.messages import Status, decode
from common.transport import DEFAULT_ROUTER_LISTEN, add_common_args, zenoh_config_from_args

log = logging.getLogger(__name__)

CLEAR = "\033[H\033[J"


@dataclass
class ServiceView:
    """What is known of one service: whether its token is seen, its latest Status and
    when it arrived (CLOCK_REALTIME ns)."""

    name: str
    alive: bool = False
    status: Status | None = None
    received_ns: int | None = None
    rates_hz: dict[str, float] = field(default_factory=dict)


@dataclass
class RigView:
    """The services of one rig, by name."""

    rig: str
    services: dict[str, ServiceView] = field(default_factory=dict)

    def service(self, name: str) -> ServiceView:
        return self.services.setdefault(name, ServiceView(name))

    @property
    def alive(self) -> list[str]:
        return sorted(n for n, s in self.services.items() if s.alive)


class StatusCollector:
    """Follows the tokens and statuses of ``rig`` on an open session. The zenoh
    callbacks only store what arrived (under a lock); ``snapshot()`` copies it."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.rig = rig
        self._lock = threading.Lock()
        self._view = RigView(rig)
        base = keys.prefix(rig)
        self._status_sub = session.declare_subscriber(f"{base}/*/{keys.STATUS_SUFFIX}", self._on_status)
        self._token_sub = session.liveliness().declare_subscriber(
            f"{base}/{keys.ALIVE}/*", self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            self._view.service(name).alive = sample.kind == zenoh.SampleKind.PUT

    def _on_status(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            status = decode(sample.payload.to_bytes(), Status)
        except MessageError as err:
            log.debug("bad status on %s: %s", key, err.reason)
            return
        name = key.split("/")[-2]
        with self._lock:
            view = self._view.service(name)
            view.status, view.received_ns = status, time.time_ns()
            view.rates_hz = dict(status.rates_hz)

    def snapshot(self) -> RigView:
        """A copy of what is known now."""
        with self._lock:
            return RigView(
                self.rig,
                {
                    n: ServiceView(s.name, s.alive, s.status, s.received_ns, dict(s.rates_hz))
                    for n, s in self._view.services.items()
                },
            )

    def wait_complete(self, timeout_s: float) -> RigView:
        """Wait until every live service has sent a Status (at least one service being
        live), at most ``timeout_s`` s; the snapshot at that moment."""
        deadline = time.monotonic() + timeout_s
        while True:
            view = self.snapshot()
            complete = view.alive and all(view.services[n].status is not None for n in view.alive)
            if complete or time.monotonic() >= deadline:
                return view
            time.sleep(0.02)

    def close(self) -> None:
        self._status_sub.undeclare()
        self._token_sub.undeclare()


def format_table(view: RigView, now_ns: int | None = None, via: str = "") -> str:
    """The table of ``view``: one row per service (live ones first, then those that
    sent a status but hold no token), one line per rate key."""
    now_ns = time.time_ns() if now_ns is None else now_ns
    alive = view.alive
    via_text = f" (via {via})" if via else ""
    lines = [f"rig {view.rig}: {len(alive)} service{'s' if len(alive) != 1 else ''} alive{via_text}"]
    if not view.services:
        lines.append("no services seen: is anything running on this rig and connected?")
        return "\n".join(lines)
    rows: list[list[str]] = []
    order = alive + sorted(n for n in view.services if n not in alive)
    for name in order:
        s = view.services[name]
        st = s.status
        age = f"{(now_ns - s.received_ns) / 1e9:.1f}" if s.received_ns is not None else "-"
        rates = [f"{k} {v:.1f}" for k, v in sorted(s.rates_hz.items())] or ["-"]
        error = (st.last_error or "-") if st is not None else "(no status yet)"
        rejected = str(st.rejected) if st is not None else "-"
        rows.append([name, "yes" if s.alive else "no", age, rejected, rates[0], error])
        rows += [["", "", "", "", rate, ""] for rate in rates[1:]]
    header = ["SERVICE", "ALIVE", "AGE_S", "REJECTED", "RATES_HZ", "LAST_ERROR"]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header) - 1)]
    for row in [header, *rows]:
        cells = [c.ljust(w) for c, w in zip(row[:-1], widths, strict=True)] + [row[-1]]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slipgrip status",
        description="The live services of a rig (liveliness tokens) and their latest Status. "
        f"Connects as a zenoh client to {DEFAULT_ROUTER_LISTEN} unless --connect says otherwise.",
    )
    add_common_args(parser)
    parser.set_defaults(mode="client")
    parser.add_argument("--watch", action="store_true", help="refresh every --interval-s until Ctrl-C")
    parser.add_argument("--interval-s", type=float, default=1.0, help="refresh period of --watch (%(default)s s)")
    parser.add_argument("--wait-s", type=float, default=2.5,
                        help="how long to wait for a Status of every live service (%(default)s s; "
                        "statuses come at 1 Hz)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """``slipgrip status``; 0 once the table is printed (also when nothing is alive),
    1 if the router cannot be reached, 2 on bad flags."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level if args.log_level != "INFO" else "WARNING")
    if not args.connect and args.zenoh_config is None:
        args.connect = [DEFAULT_ROUTER_LISTEN]
    try:
        conf = zenoh_config_from_args(args)
    except ConfigError as err:
        print(f"slipgrip status: {err}", file=sys.stderr)
        return 2
    via = ", ".join(args.connect)
    try:
        session = zenoh.open(conf)
    except Exception as err:  # zenoh.ZError: nothing listens on the endpoint
        print(
            f"slipgrip status: cannot reach {via}: {err}\n"
            "is a router running (python -m common.transport, or slipgrip up)?",
            file=sys.stderr,
        )
        return 1
    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    with session:
        collector = StatusCollector(session, args.rig)
        try:
            view = collector.wait_complete(args.wait_s)
            if not args.watch:
                print(format_table(view, via=via))
                return 0
            tty = sys.stdout.isatty()
            while True:
                print((CLEAR if tty else "") + format_table(collector.snapshot(), via=via), flush=True)
                if not tty:
                    print()
                time.sleep(args.interval_s)
        except KeyboardInterrupt:
            return 0
        finally:
            collector.close()


if __name__ == "__main__":
    sys.exit(main())

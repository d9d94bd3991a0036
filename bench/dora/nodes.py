"""The dora-rs nodes of the peer chain: ``python bench/dora/nodes.py ROLE [flags]``.

Each role is one dora node of ``bench/dora/dataflow.py``'s dataflow (README.md beside
this file has each node's inputs and outputs):

- ``camera``: waits for ``ready`` from the estimator and the controller, then sends
  the latency bench's frames (the ten neutral frames, then the loaded one again and
  again) at ``--fps``, each stamped with the clock just before it is sent, as
  ``bench/test_pipeline_latency.py``'s frame publisher does; then ``done``.
- ``wrench``: the constant wrench of that loaded frame at ``--rate-hz``, sample k
  stamped start + k periods (the samples owed after a stall go out at once, as the
  pipeline tests' wrench publisher does), sleeping between samples and looking
  for ``done`` every POLL_EVERY samples; stops 0.3 s after ``done``.
- ``estimator``, ``controller``: ``EstimatorService`` and ``ControllerService`` with
  the services' default flags, on ``DoraRuntime``; ``ready`` once attached. The
  controller notes each CurrentCommand it sends (``--probe-out``).
- ``sink``: notes when each SlipEstimate and CurrentCommand arrived (``--out``), the
  dora counterpart of the bench process's subscribers.

Needs the dora-rs Python package (bench/dora/.venv, made by ``make bench``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import pyarrow as pa  # noqa: E402
from dora import Node  # noqa: E402

from bench.dora.runtime import DoraRuntime, as_array, frame_metadata  # noqa: E402
from bench.pacing import paced  # noqa: E402
from common import keys  # noqa: E402
from common.messages import Wrench, encode  # noqa: E402
from common.runtime import Service  # noqa: E402
from tests.services.pipeline import case  # noqa: E402

RIG = "dora"
WRENCH_GRACE_S = 0.3  # the wrench runs on after the last frame: its stamp is waited for
POLL_EVERY = 10  # samples between two looks for ``done``
POLL_TIMEOUT_S = 1e-5



def camera(args: argparse.Namespace) -> None:
    neutral = [case.render_frame(k) for k in range(case.NEUTRAL_FRAMES)]
    loaded = case.render_frame(args.loaded_k)
    node = Node()
    ready: set[str] = set()
    while ready != {"ready_estimator", "ready_controller"}:
        event = node.next(timeout=1.0)
        if event is None or event["type"] == "STOP":
            raise SystemExit("camera: stopped before the estimator and the controller were ready")
        if event["type"] == "INPUT":
            ready.add(event["id"])
    height, width = loaded.shape
    for i in paced(args.fps, args.count):
        image = neutral[i] if i < len(neutral) else loaded
        stamp_ns = time.time_ns()  # stamped at publication, as the zenoh chain's frames
        node.send_output("frame", pa.array(image.ravel()), frame_metadata(i, stamp_ns, width, height))
    node.send_output("done", pa.array([1], type=pa.uint8()))


def wrench(args: argparse.Namespace) -> None:
    node = Node()
    period_ns = round(1e9 / args.rate_hz)
    force_n = case.wrench_force(args.constant_scene_s)
    start_mono_ns, start_rt_ns = time.monotonic_ns(), time.time_ns()
    seq = polled = 0
    stop_at_ns: int | None = None
    while stop_at_ns is None or time.monotonic_ns() < stop_at_ns:
        elapsed_ns = time.monotonic_ns() - start_mono_ns
        due = elapsed_ns // period_ns
        if due - seq > 200:  # as the zenoh chain's wrench publisher: at most 200 owed
            seq = due - 200
        while seq <= due:
            msg = Wrench(seq=seq, stamp_ns=start_rt_ns + seq * period_ns, force_n=force_n,
                         torque_nm=(0.0, 0.0, 0.0), status=0, valid=True)
            node.send_output("wrench", as_array(encode(msg)))
            seq += 1
        if stop_at_ns is None and seq >= polled + POLL_EVERY:  # about every 20 ms at 500 Hz
            polled = seq
            event = node.next(timeout=POLL_TIMEOUT_S)
            if event is not None and event["type"] == "INPUT" and event["id"] == "done":
                stop_at_ns = time.monotonic_ns() + int(WRENCH_GRACE_S * 1e9)
            elif event is None or event["type"] == "STOP":
                break
        # slept, not waited in node.next(): here each next() with a timeout costs about
        # 40 us of CPU more than a sleep (measured), a cost of this node, not of dora's transport
        wait_ns = period_ns - (time.monotonic_ns() - start_mono_ns) % period_ns
        time.sleep(wait_ns / 1e9)


def _serve(service: Service, node: Node, rt: DoraRuntime) -> None:
    """Attach ``service`` to ``rt``, tell the dataflow this node is ready, run it until
    its inputs end, and close the service (also after an error)."""
    service.attach(rt)
    node.send_output("ready", pa.array([1], type=pa.uint8()))
    try:
        rt.run()
    finally:
        service.close()


def estimator(args: argparse.Namespace) -> None:
    from common.config import rig_settings
    from services.estimator.__main__ import build_parser
    from services.estimator.service import EstimatorService, estimator_settings

    flags = build_parser().parse_args(["--rig", RIG, "--log-level", "WARNING"])  # the defaults
    service = EstimatorService(estimator_settings(flags, rig_settings(flags)))
    node = Node()
    rt = DoraRuntime(node, "estimator", RIG, inputs={"frame": keys.FRAME, "wrench": keys.WRENCH},
                     outputs={keys.SLIP: "slip"})
    _serve(service, node, rt)


def controller(args: argparse.Namespace) -> None:
    from services.controller.__main__ import build_parser
    from services.controller.service import ControllerService, controller_settings

    flags = build_parser().parse_args(["--rig", RIG, "--log-level", "WARNING"])  # the defaults
    service = ControllerService(controller_settings(flags))
    node = Node()
    rt = DoraRuntime(node, "controller", RIG, inputs={"slip": keys.SLIP, "wrench": keys.WRENCH},
                     outputs={keys.CURRENT_CMD: "current_cmd", keys.GRIP: "grip"},
                     probe_key=keys.CURRENT_CMD)
    try:
        _serve(service, node, rt)
    finally:
        rt.write_probe(args.probe_out)


def sink(args: argparse.Namespace) -> None:
    node = Node()
    noted: list[tuple[str, int, bytes]] = []
    for event in node:
        if event["type"] == "INPUT":
            noted.append((event["id"], time.time_ns(), event["value"].to_numpy(zero_copy_only=True).tobytes()))
        elif event["type"] == "STOP":
            break
    with open(args.out, "w") as f:
        f.writelines(f"{name} {t} {p.hex()}\n" for name, t, p in noted)


ROLES = {"camera": camera, "wrench": wrench, "estimator": estimator, "controller": controller, "sink": sink}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=ROLES)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--count", type=int, default=300)
    parser.add_argument("--loaded-k", type=int, default=case.NEUTRAL_FRAMES + 30)
    parser.add_argument("--rate-hz", type=float, default=500.0)
    parser.add_argument("--constant-scene-s", type=float, default=0.0)
    parser.add_argument("--probe-out", default="published.txt")
    parser.add_argument("--out", default="received.txt")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    ROLES[args.role](args)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

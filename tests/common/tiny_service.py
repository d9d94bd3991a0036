"""A tiny service for the runtime tests: echoes wrenches and answers queries.

- subscribes ``tiny/in`` (Wrench) and republishes each as ``tiny/out`` (same stamp),
- queryable ``tiny/echo``: replies b"echo:" + payload,
- queryable ``tiny/fail``: always raises (the querier gets an error reply),
- queryable ``tiny/stop``: asks the runtime to stop with exit code 3.

Run as ``python -m tests.common.tiny_service [common flags]``.
"""

from __future__ import annotations

import argparse
import logging
import sys

from common.messages import Wrench
from common.runtime import Runtime, run_service
from common.transport import add_common_args

log = logging.getLogger(__name__)


class TinyService:
    name = "tiny"

    def __init__(self) -> None:
        self.rt: Runtime | None = None
        self.received: list[Wrench] = []
        self.closed = False

    def attach(self, rt: Runtime) -> None:
        self.rt = rt
        rt.subscribe("tiny/in", Wrench, self.on_wrench)
        rt.queryable("tiny/echo", lambda payload: b"echo:" + (payload or b""))
        rt.queryable("tiny/fail", self.fail)
        rt.queryable("tiny/stop", self.stop)

    def on_wrench(self, msg: Wrench) -> None:
        assert self.rt is not None
        self.received.append(msg)
        out = Wrench(stamp_ns=msg.stamp_ns, force_n=msg.force_n, torque_nm=msg.torque_nm, status=msg.seq, valid=True)
        self.rt.publish("tiny/out", out)

    def fail(self, payload: bytes | None) -> bytes:
        raise RuntimeError("tiny/fail always fails")

    def stop(self, payload: bytes | None) -> bytes:
        assert self.rt is not None
        self.rt.request_stop(3)
        return b"stopping"

    def close(self) -> None:
        self.closed = True
        log.info("tiny closed")


def main(argv: list[str] | None = None) -> int:
    parser = add_common_args(argparse.ArgumentParser(prog="tiny"))
    return run_service(TinyService(), parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

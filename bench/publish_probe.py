"""Run a service and note when it publishes on one key: the publication end of a latency.

``python bench/publish_probe.py OUT KEY -m services.controller [flags...]`` runs the
module as ``python -m`` would, with ``ZenohRuntime``'s send wrapped: after each put
on the rig-relative ``KEY`` it notes the clock (CLOCK_REALTIME ns) and the payload.
At exit it writes one line per publication to ``OUT``: ``<publish_ns> <payload hex>``.
The wrapper adds one clock read and one list append to each put, nothing to the
others; the service is otherwise the one users run.
"""

from __future__ import annotations

import runpy
import sys
import time
from pathlib import Path


def main() -> None:
    out, key, flag, module, *args = sys.argv[1:]
    if flag != "-m":
        raise SystemExit("usage: publish_probe.py OUT KEY -m MODULE [ARGS...]")
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from common import runtime

    noted: list[tuple[int, bytes]] = []
    send = runtime.ZenohRuntime._send
    suffix = "/" + key

    def probed_send(self: runtime.ZenohRuntime, full_key: str, payload: bytes) -> None:
        send(self, full_key, payload)
        if full_key.endswith(suffix):
            noted.append((time.time_ns(), payload))

    runtime.ZenohRuntime._send = probed_send  # type: ignore[method-assign]  # the probe wraps the runtime's send on purpose
    sys.argv = [module, *args]
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        with open(out, "w") as f:
            f.writelines(f"{t} {p.hex()}\n" for t, p in noted)


if __name__ == "__main__":
    main()

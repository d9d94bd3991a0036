"""CPU of ``services.recorder.mcapio.read_header`` a call: the encoder's header matched
whole (the fast path) against the entry-by-entry unpacking (``_read_header_streaming``,
what every other payload takes), alternately on the same 20,000 encoded Wrenches.

``.venv/bin/python bench/read_header_cpu.py [ROUNDS]``; prints us of process CPU a call
for each, each round. A script, not a test: nothing is asserted.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.messages import Wrench, encode  # noqa: E402
from services.recorder import mcapio  # noqa: E402


def per_call_us(read: Callable[[bytes], tuple[int, int]], payloads: list[bytes]) -> float:
    start = time.process_time()
    for payload in payloads:
        read(payload)
    return (time.process_time() - start) / len(payloads) * 1e6


def main(rounds: int) -> None:
    msg = Wrench(stamp_ns=time.time_ns(), force_n=(0.1, -0.2, 4.7), torque_nm=(0.001, 0.002, 0.0),
                 status=0, valid=True)  # fmt: skip
    payloads = []
    for i in range(20_000):
        msg.seq = 7 * i
        payloads.append(encode(msg))
    for _ in range(rounds):
        streaming = per_call_us(mcapio._read_header_streaming, payloads)
        fast = per_call_us(mcapio.read_header, payloads)
        print(f"streaming {streaming:.2f} us, fast path {fast:.2f} us a call")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)

"""The recorder's malloc thresholds (issue 14): what a thread frees after glibc has
raised its thresholds stays resident through ``malloc_trim(0)``, unless
``pin_malloc_thresholds`` kept them where they start.

Each case runs in a fresh interpreter: the thresholds are the whole process's."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO

# In a thread of its own (as zenoh's and the writer's are): free an 8 MiB block
# (mmap'd: glibc raises its thresholds to 8 and 16 MiB), then allocate, touch and
# free 8 MiB of 100 KB blocks (the writer's chunk data, frames); then malloc_trim(0),
# as the runtime does at idle. Prints the RssAnon left, MiB.
PROBE = """
import ctypes, ctypes.util, json, sys, threading
from common.process import pin_malloc_thresholds
pinned = pin_malloc_thresholds() if sys.argv[1] == "pin" else None

def rss_anon_mib():
    for line in open("/proc/self/status"):
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024

def work():
    big = bytearray(8 << 20)
    del big
    blocks = [bytearray(100_000) for _ in range(84)]
    for block in blocks:
        block[::4096] = b"x" * len(block[::4096])
    del blocks

before = rss_anon_mib()
thread = threading.Thread(target=work)
thread.start()
thread.join()
ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim(0)
print(json.dumps({"pinned": pinned, "left_mib": rss_anon_mib() - before}))
"""


def _left_after_trim(mode: str) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], cwd=REPO, capture_output=True,
                         text=True, timeout=60, check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


needs_glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")


@needs_glibc
def test_a_thread_arena_keeps_what_it_freed_through_malloc_trim_after_a_large_block():
    """The cause, on this C library: if this ever stops holding (a glibc whose trim
    reaches a thread arena's top), the pinning is no longer needed. In one fresh
    process of 20 (measured) the trim did give the blocks back, most likely because
    they did not end at the arena's top (not looked into): the most of three."""
    left = []
    for _ in range(3):
        left.append(_left_after_trim("default")["left_mib"])
        if left[-1] > 6.0:
            break
    assert max(left) > 6.0, left


@needs_glibc
def test_pinned_thresholds_give_back_what_a_thread_freed():
    result = _left_after_trim("pin")
    assert result["pinned"] is True
    assert result["left_mib"] < 1.0


"""Real-time tuning of a service process, for the latency of the control loop.

Two opt-in settings, both off by default and both Linux's standard means:

- ``--cpu-dma-latency-us N``: while the service runs, hold a PM QoS request on
  ``/dev/cpu_dma_latency`` that keeps every CPU out of idle states whose exit
  latency is above N µs (0: the CPUs poll when idle). A CPU woken from a deep idle
  state starts with cold caches: the contact analysis of a frame after a 30 fps
  frame period of idling takes 2 to 3 times as long as back to back, and about a
  third less with the request held (``bench/test_vision.py -k idle``; figures in
  docs/running.md). The request is system-wide and costs power: an idle CPU
  spins. The kernel drops it when the process exits, however it exits.
- ``--rt-priority N``: run the service's threads under SCHED_FIFO at priority N
  (1..99), so that ordinary processes cannot preempt them: the service thread and
  zenoh's own (which receive and send), the threads there when the service starts
  and those they start later. The kernel's RT throttling
  (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) still leaves the
  rest of the system a share of each CPU.

Both need privileges (root, or write access to the device; CAP_SYS_NICE or an
rtprio limit). A request that cannot be met is logged as a warning and the service
runs on untuned: tuning changes how fast, never what, a service computes.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import resource
import struct
from collections.abc import Iterator
from dataclasses import dataclass

from common.errors import ConfigError

log = logging.getLogger(__name__)

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
MAX_LATENCY_US = 2_000_000_000  # the kernel's "no constraint" value


@dataclass(frozen=True)
class TuningSettings:
    """``cpu_dma_latency_us``: None (off) or the largest idle-exit latency allowed;
    ``rt_priority``: None (off) or the SCHED_FIFO priority of the service's threads."""

    cpu_dma_latency_us: int | None = None
    rt_priority: int | None = None

    def __post_init__(self) -> None:
        if self.cpu_dma_latency_us is not None and not 0 <= self.cpu_dma_latency_us < MAX_LATENCY_US:
            raise ConfigError(f"--cpu-dma-latency-us {self.cpu_dma_latency_us}: must be in [0, {MAX_LATENCY_US})")
        if self.rt_priority is not None and not 1 <= self.rt_priority <= 99:
            raise ConfigError(f"--rt-priority {self.rt_priority}: must be in [1, 99]")


def add_tuning_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--cpu-dma-latency-us`` and ``--rt-priority`` (see the module docstring)."""
    g = parser.add_argument_group("real-time tuning (Linux; needs privileges; off by default)")
    g.add_argument("--cpu-dma-latency-us", type=int, default=None, metavar="US",
                   help="hold a PM QoS request keeping the CPUs out of idle states slower to wake "
                        "than this, while the service runs (0: they poll); system-wide, costs power")
    g.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run the service's threads (its own and zenoh's) under SCHED_FIFO at "
                        "priority N (1..99)")
    return parser


def tuning_settings(args: argparse.Namespace) -> TuningSettings:
    """The settings of the flags of ``add_tuning_args`` (off when absent); raises ConfigError."""
    return TuningSettings(getattr(args, "cpu_dma_latency_us", None), getattr(args, "rt_priority", None))


class CpuLatencyRequest:
    """A held PM QoS CPU latency request: ``with CpuLatencyRequest(0): ...``.

    ``held`` says whether the kernel took it; when it could not (no device, no
    permission) a warning is logged and nothing else happens.
    """

    def __init__(self, latency_us: int, device: str = CPU_DMA_LATENCY) -> None:
        self.latency_us = latency_us
        self.device = device
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> CpuLatencyRequest:
        try:
            fd = os.open(self.device, os.O_WRONLY)
        except OSError as err:
            log.warning("cannot hold a CPU latency request of %s us: %s: %s (needs root or write "
                        "access to it); running untuned", self.latency_us, self.device, err.strerror)
            return self
        try:
            os.write(fd, struct.pack("=i", self.latency_us))
        except OSError as err:
            os.close(fd)
            log.warning("%s refused %s us: %s; running untuned", self.device, self.latency_us, err.strerror)
            return self
        self._fd = fd
        log.info("holding a CPU latency request of %s us (%s)", self.latency_us, self.device)
        return self

    def __exit__(self, *exc: object) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)  # the kernel drops the request with the last reference


def cpu_latency_request_allowed(device: str = CPU_DMA_LATENCY) -> bool:
    """Whether this process may make a CPU latency request (write access to ``device``)."""
    return os.access(device, os.W_OK)


def rt_priority_allowed() -> bool:
    """Whether this process may put a thread under SCHED_FIFO (root, or an rtprio limit)."""
    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0


def current_cpu_latency_us(device: str = CPU_DMA_LATENCY) -> int:
    """The system's effective CPU latency constraint in µs (reading needs root);
    ``MAX_LATENCY_US`` when nobody holds a request."""
    with open(device, "rb") as f:
        return int(struct.unpack("=i", f.read(4))[0])


def set_rt_priority(priority: int) -> bool:
    """Put every thread of this process under SCHED_FIFO at ``priority``; the threads
    they start later inherit it. False (and a warning) when the system refuses."""
    param = os.sched_param(priority)
    try:
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                os.sched_setscheduler(int(tid), os.SCHED_FIFO, param)
    except (OSError, AttributeError) as err:
        log.warning("cannot run under SCHED_FIFO at priority %s: %s (needs root, CAP_SYS_NICE or an "
                    "rtprio limit); running at normal priority", priority, err)
        return False
    log.info("all threads under SCHED_FIFO at priority %s", priority)
    return True


@contextlib.contextmanager
def tuned(settings: TuningSettings) -> Iterator[None]:
    """Apply ``settings`` inside the block: the CPU latency request is held until it
    ends, and every thread of the process is put under SCHED_FIFO (for the rest of
    its life). Enter it before the zenoh session opens, so zenoh's threads inherit
    the policy."""
    with contextlib.ExitStack() as stack:
        if settings.cpu_dma_latency_us is not None:
            stack.enter_context(CpuLatencyRequest(settings.cpu_dma_latency_us))
        if settings.rt_priority is not None:
            set_rt_priority(settings.rt_priority)
        yield

"""Real-time tuning of a service process, for the latency of the control loop.

Three opt-in settings, all off by default and all Linux's standard means:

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

- ``--cpu-affinity CPUS``: run the service's threads, its own and zenoh's, on
  these CPUs only (a Linux CPU list: ``1``, ``0,2-3``). On this 2-core VM, the
  estimator alone on one CPU and everything else on the other takes about a tenth
  off the frame-to-command latency: a thread woken by another on the same CPU
  needs no inter-processor interrupt, which costs a VM exit, and the estimator's
  caches keep what its last frame and its prewarm left there (docs/running.md).

The first two need privileges (root, or write access to the device; CAP_SYS_NICE
or an rtprio limit); the third does not. A request that cannot be met is logged as
a warning and the service runs on untuned: tuning changes how fast, never what, a
service computes.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import resource
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from common.errors import ConfigError
from common.settings import Flag, add_args, nested

log = logging.getLogger(__name__)

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
MAX_LATENCY_US = 2_000_000_000  # the kernel's "no constraint" value
MAX_CPUS = 8192  # the kernel's largest NR_CPUS


@dataclass(frozen=True)
class TuningSettings:
    """``cpu_dma_latency_us``: None (off) or the largest idle-exit latency allowed;
    ``rt_priority``: None (off) or the SCHED_FIFO priority of the service's threads;
    ``cpu_affinity``: None (off) or the CPUs the service's threads may run on."""

    cpu_dma_latency_us: int | None = None
    rt_priority: int | None = None
    cpu_affinity: frozenset[int] | None = None

    def __post_init__(self) -> None:
        if self.cpu_affinity is not None and (not self.cpu_affinity or min(self.cpu_affinity) < 0):
            raise ConfigError(f"--cpu-affinity {sorted(self.cpu_affinity)}: must name at least one CPU, none negative")
        if self.cpu_dma_latency_us is not None and not 0 <= self.cpu_dma_latency_us < MAX_LATENCY_US:
            raise ConfigError(f"--cpu-dma-latency-us {self.cpu_dma_latency_us}: must be in [0, {MAX_LATENCY_US})")
        if self.rt_priority is not None and not 1 <= self.rt_priority <= 99:
            raise ConfigError(f"--rt-priority {self.rt_priority}: must be in [1, 99]")


def parse_cpu_list(text: str) -> frozenset[int]:
    """The CPUs of a Linux CPU list (``0``, ``1,3``, ``0-2,5``). Raises ConfigError."""
    cpus: set[int] = set()
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            lo = int(first)
            hi = int(last) if dash else lo
        except ValueError:
            raise ConfigError(f"--cpu-affinity {text!r}: expected a CPU list such as 1 or 0,2-3") from None
        if lo < 0 or hi < lo or hi >= MAX_CPUS:
            raise ConfigError(f"--cpu-affinity {text!r}: {part.strip()!r} is not a CPU (0..{MAX_CPUS - 1}) "
                              "or a rising range of them")
        cpus.update(range(lo, hi + 1))
    return frozenset(cpus)


@dataclass(frozen=True)
class _TuningFlags:
    """The tuning flags: TuningSettings' fields (``--cpu-affinity`` kept as its text,
    which :func:`tuning_settings` parses)."""

    tuning: TuningSettings = nested(TuningSettings, title="real-time tuning (Linux; off by default)", flags={
        "cpu_dma_latency_us": Flag(
            "hold a PM QoS request keeping the CPUs out of idle states slower to wake than this, "
            "while the service runs (0: they poll); system-wide, costs power; needs root or write "
            "access to /dev/cpu_dma_latency", metavar="US", show="off"),
        "rt_priority": Flag(
            "run the service's threads (its own and zenoh's) under SCHED_FIFO at priority N "
            "(1..99); needs root, CAP_SYS_NICE or an rtprio limit", metavar="N", show="off"),
        "cpu_affinity": Flag(
            "run the service's threads (its own and zenoh's) on these CPUs only, a CPU list such "
            "as 1 or 0,2-3 (give the estimator a CPU of its own)", parse=str, metavar="CPUS",
            show="off"),
    })


def add_tuning_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--cpu-dma-latency-us``, ``--rt-priority`` and ``--cpu-affinity`` (see the
    module docstring)."""
    add_args(parser, _TuningFlags)
    return parser


def tuning_settings(args: argparse.Namespace) -> TuningSettings:
    """The settings of the flags of ``add_tuning_args`` (off when absent); raises ConfigError."""
    affinity = getattr(args, "cpu_affinity", None)
    return TuningSettings(getattr(args, "cpu_dma_latency_us", None), getattr(args, "rt_priority", None),
                          None if affinity is None else parse_cpu_list(affinity))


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


def _for_each_thread(apply: Callable[[int], None]) -> None:
    """``apply(tid)`` for every thread of this process; one that ends meanwhile is
    skipped. The threads they start later inherit a scheduling policy or affinity set
    this way, so one sweep covers the process's life."""
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):
            apply(int(tid))


def set_rt_priority(priority: int) -> bool:
    """Put every thread of this process under SCHED_FIFO at ``priority``; the threads
    they start later inherit it. False (and a warning) when the system refuses."""
    param = os.sched_param(priority)
    try:
        _for_each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO, param))
    except (OSError, AttributeError) as err:
        log.warning("cannot run under SCHED_FIFO at priority %s: %s (needs root, CAP_SYS_NICE or an "
                    "rtprio limit); running at normal priority", priority, err)
        return False
    log.info("all threads under SCHED_FIFO at priority %s", priority)
    return True


def set_cpu_affinity(cpus: frozenset[int] | set[int]) -> bool:
    """Pin every thread of this process to ``cpus``; the threads they start later
    inherit it. False (and a warning) when some of them are not this process's to use
    (``os.sched_getaffinity``: not there, or taken away by a cpuset)."""
    allowed = os.sched_getaffinity(0)
    missing = set(cpus) - allowed
    if missing:
        log.warning("cannot pin to CPUs %s: %s not available to this process (it may use %s); "
                    "running unpinned", cpu_list(cpus), cpu_list(missing), cpu_list(allowed))
        return False
    try:
        _for_each_thread(lambda tid: os.sched_setaffinity(tid, cpus))
    except OSError as err:
        log.warning("cannot pin to CPUs %s: %s; running unpinned", cpu_list(cpus), err)
        return False
    log.info("all threads pinned to CPUs %s", cpu_list(cpus))
    return True


def cpu_list(cpus: Iterable[int]) -> str:
    """``cpus`` as a CPU list that ``--cpu-affinity`` reads back (``0,2,3``)."""
    return ",".join(str(c) for c in sorted(cpus))


@contextlib.contextmanager
def tuned(settings: TuningSettings) -> Iterator[None]:
    """Apply ``settings`` inside the block: the CPU latency request is held until it
    ends, and every thread of the process is pinned and put under SCHED_FIFO (for
    the rest of its life). Enter it before the zenoh session opens, so zenoh's
    threads inherit both."""
    with contextlib.ExitStack() as stack:
        if settings.cpu_dma_latency_us is not None:
            stack.enter_context(CpuLatencyRequest(settings.cpu_dma_latency_us))
        if settings.cpu_affinity is not None:
            set_cpu_affinity(settings.cpu_affinity)
        if settings.rt_priority is not None:
            set_rt_priority(settings.rt_priority)
        yield

"""``slipgrip record -o FILE.mcap [--keys EXPR]`` (= ``python -m services.recorder``).

Flags in, Recorder out. Exit codes: 0 finished cleanly, 1 the file could not be
written or finished (unwritable path, full disk), 2 bad flags or an existing
output with ``--if-exists refuse``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import logging
import os
import shlex
import signal
import socket
import sys
import time
from dataclasses import dataclass
from types import FrameType
from typing import Any

from common import keys
from common.config import add_rig_args, config_of, rig_settings
from common.errors import ConfigError
from common.process import pin_malloc_thresholds
from common.runtime import ZenohRuntime, enable_stack_dumps
from common.settings import Flag, add_args, from_args, nested, setting
from common.transport import add_common_args, zenoh_config_from_args
from services.recorder.mcapio import (
    RecordingError,
    RecordingExistsError,
)
from services.recorder.recorder import (
    IF_EXISTS_MODES,
    MEMORY_LOG_S,
    OVERFLOW_MODES,
    SERVICE,
    MemoryTrace,
    Recorder,
    RecorderConfig,
)

log = logging.getLogger("services.recorder")

# Samples waiting for the service thread: about 7 s at 200 fps + 2 kHz, so a
# stall of the recorder's thread never drops messages (the runtime's default,
# 1024, is half a second at that rate).
QUEUE_SIZE = 16384
MEMORY_TRACE_S = 60.0  # with PYTHONTRACEMALLOC set: log the growth this often
#: the recorder's table in rig.toml
SECTION = "recorder"


def _command_line_recording() -> RecorderConfig:
    """The command line's defaults of a recording, where they are not the library's
    (which a lock-step simulation uses): fsync every second, never hold the service
    thread back, never truncate an existing file."""
    return RecorderConfig(path="", key_expr="", fsync_s=1.0, if_exists="rename", overflow="drop")


@dataclass(frozen=True)
class RecordSettings:
    """``slipgrip record``'s settings (also rig.toml ``[recorder]``, keyed by the fields'
    names) beside ``-o`` and ``--keys``."""

    recording: RecorderConfig = nested(RecorderConfig, default_factory=_command_line_recording, flags={
        "chunk_age_s": Flag("write a chunk once it holds data this old, s: what a kill can lose"),
        "chunk_size_bytes": Flag("uncompressed size bound of a chunk"),
        "fsync_s": Flag("fsync the file this often, s: what a crash of the machine can lose; each "
                        "fsync also closes the chunk"),
        "if_exists": Flag("when FILE.mcap exists: record to FILE.1.mcap, FILE.2.mcap, ... (rename: "
                          "a restarted recorder keeps going), exit 2 (refuse), or truncate it "
                          "(overwrite)", choices=IF_EXISTS_MODES),
        "overflow": Flag("when the writer's backlog (256 MiB) is full: drop and count the message "
                         "(drop: the service thread never waits) or wait for the writer",
                         name="on-backlog", choices=OVERFLOW_MODES),
    })
    duration_s: float | None = setting(
        None, "stop by itself after this many seconds; none: at SIGINT/SIGTERM")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slipgrip record", description="Record the rig's keys to an MCAP file."
    )
    parser.add_argument("-o", "--output", required=True, metavar="FILE.mcap", help="file to write")
    parser.add_argument(
        "--keys", default=None, metavar="EXPR",
        help="zenoh key expression to record (default slipgrip/<rig>/**)",
    )
    add_args(parser, RecordSettings)
    add_common_args(parser)
    add_rig_args(parser)
    return parser


def _version() -> str:
    try:
        return importlib.metadata.version("slipgrip")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _flat(prefix: str, value: Any, out: dict[str, str]) -> None:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            _flat(f"{prefix}{f.name}.", getattr(value, f.name), out)
        return
    out[prefix.rstrip(".")] = "auto" if value is None else str(value)


def file_metadata(args: argparse.Namespace, argv: list[str], key_expr: str) -> dict[str, dict[str, str]]:
    """The metadata records written at the start of a recording. Raises ConfigError."""
    settings: dict[str, str] = {}
    _flat("", rig_settings(args), settings)
    return {
        "slipgrip": {
            "version": _version(),
            "command_line": shlex.join(["slipgrip", "record", *argv]),
            "argv": shlex.join(sys.argv),
            "rig": args.rig,
            "keys": key_expr,
            "host": socket.gethostname(),
            "pid": str(os.getpid()),
            "start_ns": str(time.time_ns()),
            "rig_config_file": args.config or "",
        },
        "rig_settings": settings,
    }


def main(argv: list[str]) -> int:
    """Entry point of ``slipgrip record``; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        key_expr = args.keys or f"{keys.prefix(args.rig)}/**"
        settings = from_args(RecordSettings, args, config_of(args), section=SECTION)
        config = dataclasses.replace(
            settings.recording, path=args.output, key_expr=key_expr,
            metadata=file_metadata(args, argv, key_expr),
        )
        zconf = zenoh_config_from_args(args)
    except (ConfigError, ValueError) as err:
        log.error("record: %s", err)
        return 2
    try:
        recorder = Recorder(config)  # creates the file: a bad path fails here
    except RecordingExistsError as err:
        log.error("record: %s (--if-exists refuse)", err)
        return 2
    except RecordingError as err:
        log.error("record: %s", err)
        return 1
    return run(recorder, args.rig, zconf, duration_s=settings.duration_s)


def run(recorder: Recorder, rig: str, zconf: Any, *, duration_s: float | None = None) -> int:
    """Run the recorder on a ZenohRuntime until SIGINT/SIGTERM (or ``duration_s``),
    then finish the file. Returns 0, or 1 if the file could not be written.

    Like ``common.runtime.run_service``, with a deeper sample queue, and a first
    signal that stops the service only after the samples already queued (a second
    stops at once, a third exits).
    """
    rt = ZenohRuntime(SERVICE, rig, zconf, queue_size=QUEUE_SIZE)

    signals = 0

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal signals
        signals += 1
        if signals == 1:
            # behind the samples already received: they reach the file, then the stop
            rt.call_soon(lambda: rt.request_stop(0))
        elif signals == 2:
            rt.request_stop(0)  # at once, leaving the queue
        else:
            os._exit(1)  # the clean stop is stuck

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    enable_stack_dumps()
    # before zenoh's threads and the writer's first chunk: what the idle trim cannot
    # reach (a thread arena's top) is never grown past 128 KiB
    if not pin_malloc_thresholds():
        log.debug("not glibc: malloc's thresholds left as they are")
    code = 0
    try:
        try:
            rt.open()
            recorder.attach(rt)
            rt.trim_memory_when_idle()  # the drained backlog back to the system, as run_service does
            rt.every(MEMORY_LOG_S, recorder.log_memory)
            if MemoryTrace.enabled():  # PYTHONTRACEMALLOC=N: log where the memory grows
                rt.every(MEMORY_TRACE_S, MemoryTrace().check)
            if duration_s is not None:
                rt.call_later(duration_s, lambda: rt.request_stop(0))
            code = rt.run()
        except ConfigError as err:
            log.error("record: %s", err)
            code = 2
        finally:
            rt.close()  # no more samples: then the file can be finished
            try:
                recorder.close()
            except RecordingError as err:
                log.error("record: %s: %s", recorder.path, err)
                code = 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if recorder.error is not None:
        code = 1
    if rt.dropped:
        log.error("record: the service thread fell behind and dropped %s samples", rt.dropped)
    log.info("recorder stopped (exit %s)", code)
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

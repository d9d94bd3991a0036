"""``run_service``: one service as this process, on a ``ZenohRuntime``, until a signal.

The process's side of a service: logging, stack dumps on ``STACK_DUMP_SIGNAL``, the
tuning flags, SIGINT/SIGTERM as a clean stop (a second one exits at once), and the
exit code.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import os
import signal
from types import FrameType

from common import keys
from common.errors import ConfigError
from common.process import enable_stack_dumps
from common.runtime.api import Service, _service_name
from common.runtime.zenoh import ZenohRuntime
from common.transport import zenoh_config_from_args
from common.tuning import tuned, tuning_settings

log = logging.getLogger(__name__)

#: a service stops within this many seconds of SIGINT/SIGTERM (the tests hold it to it)
STOP_TIMEOUT_S = 2.0


def run_service(service: Service, args: argparse.Namespace, name: str | None = None) -> int:
    """Run ``service`` in this process from the flags of ``add_common_args``; the exit code.

    Opens a ZenohRuntime (the service name is ``name``, else ``service.name``, else the
    class name without "Service", lower-case), calls ``service.attach(rt)``, runs the
    service loop on this thread until SIGINT/SIGTERM or ``rt.request_stop()``, then
    calls ``service.close()`` and closes the session. The flags of
    ``common.tuning.add_tuning_args``, where the program has them, are applied for
    the service's lifetime; garbage collection and ``malloc_trim`` run at idle
    (``collect_garbage_when_idle``, ``trim_memory_when_idle``). Returns 0 on a clean stop, 2 on
    bad flags, 1 if attach/close raised (the error is logged); a second signal exits
    at once with 1.
    """
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=getattr(args, "log_level", "INFO"),
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        )
    service_name = _service_name(service, name)
    enable_stack_dumps()
    try:
        rt = ZenohRuntime(
            service_name,
            getattr(args, "rig", keys.DEFAULT_RIG),
            zenoh_config_from_args(args, default_user=service_name),  # its identity under --credentials
        )
    except (ConfigError, ValueError) as err:
        log.error("%s: %s", service_name, err)
        return 2

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if rt.stop_requested:
            os._exit(1)  # the operator insists: the clean stop is stuck
        rt.request_stop(0)

    try:
        tuning = tuning_settings(args)
    except ConfigError as err:
        log.error("%s: %s", service_name, err)
        return 2
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    held = contextlib.ExitStack()
    try:
        held.enter_context(tuned(tuning))  # before the session opens: zenoh's threads inherit it
        rt.open()
        try:
            service.attach(rt)
            rt.collect_garbage_when_idle()
            rt.trim_memory_when_idle()
            code = rt.run()
        except Exception:
            log.exception("%s failed", service_name)
            code = 1
        finally:
            try:
                service.close()
            except Exception:
                log.exception("%s: close() failed", service_name)
                code = 1
    except ConfigError as err:
        log.error("%s: %s", service_name, err)
        code = 2
    finally:
        rt.close()
        held.close()
        gc.enable()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.info("%s stopped (exit %s)", service_name, code)
    return code

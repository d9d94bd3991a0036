"""Running slipgrip services as local processes: ``ProcessGroup`` and ``slipgrip up``.

One job a module:

- ``group``: ``ProcessGroup``, a zenoh router, services and loopback CAN buses as
  child processes of one rig (start, liveliness, restart, stop in reverse order);
- ``plan``: compose.yaml (read with PyYAML) as the launch plan, ``ComposeService``
  entries in start order;
- ``up``: the ``slipgrip up`` command, the plan run through a group until
  SIGINT/SIGTERM; the restart policies are ``services.supervision``'s.

Every name below is importable from ``services.launcher``, and ``main`` is what
``slipgrip up`` runs (``services.cli``).
"""

from __future__ import annotations

from services.launcher.group import ROUTER, ProcessGroup, ServiceStartError, log_tail
from services.launcher.plan import (
    DEFAULT_COMPOSE,
    PROFILES,
    ROLES,
    ComposeError,
    ComposeService,
    compose_services,
    load_compose,
    select_services,
)
from services.launcher.up import main

__all__ = [
    "DEFAULT_COMPOSE",
    "PROFILES",
    "ROLES",
    "ROUTER",
    "ComposeError",
    "ComposeService",
    "ProcessGroup",
    "ServiceStartError",
    "compose_services",
    "load_compose",
    "log_tail",
    "main",
    "select_services",
]

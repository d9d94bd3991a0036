"""Compose's ``restart:`` policy for the processes of a ``ProcessGroup`` (``slipgrip up``).

``RestartPolicy.parse`` reads compose's values: ``no`` (the default), ``always``,
``unless-stopped`` and ``on-failure[:N]``. ``Supervisor.poll()``, called from the
launcher's loop, looks at every supervised process; one that has exited is
restarted (``ProcessGroup.restart``) if its policy says so, after a back-off, or
left down with a line saying why.

As docker does: the back-off starts at ``BackOff.first_s`` (0.1 s, docker's 100 ms)
and doubles with each failure in a row up to ``max_s`` (8 s; docker's is a minute);
a process that ran at least ``reset_after_s`` (10 s) before it exited counts as
having started well, and the back-off starts again at ``first_s``: a service that
fails after a healthy run is back as soon as it can start (the estimator's valid
estimates within 2 s of its kill, issue 13), one that keeps failing waits longer
each time. ``always`` and ``unless-stopped`` restart
whatever the exit code, without a limit (they are the same here: nothing stops a
service of ``slipgrip up`` but the end of ``slipgrip up``). ``on-failure``
restarts on a non-zero exit (a signal included) at most ``N`` times
(default ``DEFAULT_MAX_RESTARTS``, 5) within ``BackOff.window_s`` (60 s), then
gives up: docker counts ``N`` over the container's life, here a service that
fails once a day is still restarted, one that keeps failing is not.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from common.errors import SlipgripError

MODES = ("no", "always", "unless-stopped", "on-failure")
DEFAULT_MAX_RESTARTS = 5
#: the longest poll interval of ``Supervisor.poll``'s caller (s): how late an exit can
#: be seen (0.2 s added up to 0.2 s to every restart; a poll is a waitpid per process)
POLL_S = 0.05


class RestartPolicyError(SlipgripError, ValueError):
    """A ``restart:`` value compose does not have; the message names it."""


@dataclass(frozen=True)
class RestartPolicy:
    """One service's ``restart:``. ``max_restarts``: the limit within the window
    (None: no limit)."""

    mode: str = "no"
    max_restarts: int | None = None

    @classmethod
    def parse(cls, value: object, where: str = "restart") -> RestartPolicy:
        """``no`` | ``always`` | ``unless-stopped`` | ``on-failure`` | ``on-failure:N``
        (N >= 0), or None (``no``). Raises RestartPolicyError."""
        if value is None or value is False:  # YAML reads a bare `no` as false
            return cls("no")
        text = str(value).strip()
        mode, _, count = text.partition(":")
        if mode not in MODES or (count and mode != "on-failure"):
            raise RestartPolicyError(
                f"{where}: {text!r}: one of no, always, unless-stopped, on-failure[:N]"
            )
        if mode != "on-failure":
            return cls(mode)
        if not count:
            return cls(mode, DEFAULT_MAX_RESTARTS)
        try:
            n = int(count)
        except ValueError:
            n = -1
        if n < 0:
            raise RestartPolicyError(f"{where}: {text!r}: N in on-failure:N must be an integer >= 0")
        return cls(mode, n)

    def restarts(self, exit_code: int) -> bool:
        """Whether this policy restarts a process that exited with ``exit_code``."""
        if self.mode == "no":
            return False
        if self.mode == "on-failure":
            return exit_code != 0
        return True

    def __str__(self) -> str:
        if self.mode == "on-failure" and self.max_restarts != DEFAULT_MAX_RESTARTS:
            return f"on-failure:{self.max_restarts}"
        return self.mode


@dataclass(frozen=True)
class BackOff:
    """The delays between restarts (s); see the module docstring."""

    first_s: float = 0.1
    max_s: float = 8.0
    window_s: float = 60.0
    reset_after_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("first_s", "max_s", "window_s", "reset_after_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} = {value!r}: must be a finite number >= 0")
        if self.max_s < self.first_s:
            raise ValueError(f"max_s = {self.max_s!r}: must be >= first_s ({self.first_s!r})")

    def delay_s(self, failures_in_a_row: int) -> float:
        """The delay before restart number ``failures_in_a_row`` (1, 2, ...) of a run
        of quick failures: first_s, 2 first_s, 4 first_s, ... up to max_s."""
        return min(self.first_s * 2.0 ** max(failures_in_a_row - 1, 0), self.max_s)


class Supervised(Protocol):
    """What the supervisor needs of a ProcessGroup."""

    def returncode(self, name: str) -> int | None: ...

    def restart(self, name: str, note: str = "") -> int: ...

    def log_path(self, name: str) -> Path: ...


@dataclass
class _State:
    policy: RestartPolicy
    started_s: float
    restarts: deque[float] = field(default_factory=deque)  # times of the restarts in the window
    in_a_row: int = 0
    due_s: float | None = None  # a restart waits until then
    last_code: int | None = None
    done: bool = False  # exited and left down


class Supervisor:
    """Applies restart policies to the processes of ``group``.

    ``policies``: ``{process name: policy}`` of the processes to watch (each already
    started). ``report(line)`` gets one line per event (an exit, a restart, giving
    up). Call ``poll()`` from one thread; it returns the seconds until it wants to
    be called again. ``clock``: a monotonic clock in s (tests may give their own).
    """

    def __init__(
        self,
        group: Supervised,
        policies: dict[str, RestartPolicy],
        report: Callable[[str], None],
        backoff: BackOff | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._group = group
        self._report = report
        self.backoff = backoff or BackOff()
        self._clock = clock
        now = clock()
        self._states = {name: _State(policy, now) for name, policy in policies.items()}
        #: processes left down after a failure (a non-zero exit or giving up)
        self.failed: set[str] = set()
        #: processes that exited and were left down, whatever the reason
        self.down: set[str] = set()
        #: restarts made, per process
        self.restart_counts: dict[str, int] = dict.fromkeys(policies, 0)

    def poll(self) -> float:
        """Restart what is due, handle new exits; seconds until the next call is due
        (at most POLL_S)."""
        now = self._clock()
        wait = POLL_S
        for name, st in self._states.items():
            if st.done:
                continue
            if st.due_s is not None:
                if now >= st.due_s:
                    self._restart(name, st, now)
                else:
                    wait = min(wait, st.due_s - now)
                continue
            code = self._group.returncode(name)
            if code is None:
                continue
            self._on_exit(name, st, code, now)
            if st.due_s is not None:
                wait = min(wait, max(st.due_s - now, 0.0))
        return max(wait, 0.0)

    def _on_exit(self, name: str, st: _State, code: int, now: float) -> None:
        ran_s = now - st.started_s
        log = self._group.log_path(name)
        what = f"  {name:<12} exited with code {code} after {ran_s:.1f} s"
        if not st.policy.restarts(code):
            st.done = True
            self.down.add(name)
            if code != 0:
                self.failed.add(name)
            self._report(f"{what}; not restarted (restart: {st.policy}); see {log}")
            return
        b = self.backoff
        while st.restarts and now - st.restarts[0] > b.window_s:
            st.restarts.popleft()
        limit = st.policy.max_restarts
        if limit is not None and len(st.restarts) >= limit:
            st.done = True
            self.down.add(name)
            self.failed.add(name)
            self._report(
                f"{what}; giving up: restarted {len(st.restarts)} times within {b.window_s:g} s "
                f"(restart: {st.policy}, limit {limit}); see {log}"
            )
            return
        st.in_a_row = 1 if ran_s >= b.reset_after_s else st.in_a_row + 1
        delay = b.delay_s(st.in_a_row)
        st.due_s = now + delay
        st.last_code = code
        number = len(st.restarts) + 1
        of = f" of {limit} within {b.window_s:g} s" if limit is not None else ""
        self._report(
            f"{what}; restart {number}{of} in {delay:g} s (restart: {st.policy}); see {log}"
        )

    def _restart(self, name: str, st: _State, now: float) -> None:
        st.due_s = None
        st.restarts.append(now)
        self.restart_counts[name] += 1
        note = f"restart {self.restart_counts[name]} after exit code {st.last_code}"
        try:
            pid = self._group.restart(name, note)
        except Exception as err:  # it cannot even be started again: left down
            st.done = True
            self.down.add(name)
            self.failed.add(name)
            self._report(f"  {name:<12} could not be restarted: {err}")
            return
        st.started_s = self._clock()
        self._report(f"  {name:<12} restarted (pid {pid}, {note})")

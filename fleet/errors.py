"""Errors of the fleet service: one base class and leaves that carry the facts.

:class:`FleetError` is the fleet service's base, as :class:`gateway.errors.GatewayError` is
the gateway's; both are :class:`armada.contract.errors.ArmadaError`. A program that wants "anything
the fleet service raised on purpose" catches :class:`FleetError`.
"""

from __future__ import annotations

from pathlib import Path

from armada.contract.errors import ArmadaError
from armada.runtime import errors as runtime_errors
from armada.runtime.errors import ConfigProblem


class FleetError(ArmadaError):
    """Base class of every error the fleet service raises on purpose."""


class ConfigError(FleetError, runtime_errors.ConfigError):
    """The fleet configuration cannot be used; lists every problem found, one per line.

    The shared runtime's :class:`armada.runtime.errors.ConfigError` (same ``source``,
    ``problems``, ``key``, ``problem`` and message: ``"<source>: <key>: <problem>"`` per
    line), as the gateway's is, and a :class:`FleetError`; not a ``GatewayError``.
    """


class JournalError(FleetError):
    """The journal cannot be opened, read or written.

    ``path`` is the journal file, ``operation`` what was being done (``open``, ``append``,
    ``mark_published``, ``read``), ``reason`` SQLite's or the OS's words.
    """

    def __init__(self, path: Path, operation: str, reason: str) -> None:
        super().__init__(f"journal {str(path)!r}: cannot {operation}: {reason}")
        self.path = path
        self.operation = operation
        self.reason = reason


class UnknownAlarmError(FleetError):
    """No active alarm has this id (never raised, or already cleared)."""

    def __init__(self, alarm_id: str) -> None:
        super().__init__(f"no active alarm with id {alarm_id!r}")
        self.alarm_id = alarm_id


class UnknownArmError(FleetError):
    """The fleet service knows no arm with this id (never seen, or already forgotten)."""

    def __init__(self, arm_id: str) -> None:
        super().__init__(f"no arm {arm_id!r} is known to the fleet service")
        self.arm_id = arm_id


class UnreachableError(FleetError):
    """No router, or no fleet service, answered within the timeout."""


class RefusedError(FleetError):
    """The fleet service answered with an error."""


class IncidentsDirError(FleetError):
    """The incident directory cannot be made or read (the service does not start)."""


class ServiceConflictError(FleetError):
    """A fleet service of the same fleet id already runs on this key prefix."""


class FleetServiceError(FleetError):
    """The service cannot start (Zenoh, metrics listen address)."""


__all__ = [
    "ConfigError",
    "ConfigProblem",
    "FleetError",
    "FleetServiceError",
    "IncidentsDirError",
    "JournalError",
    "RefusedError",
    "ServiceConflictError",
    "UnknownAlarmError",
    "UnknownArmError",
    "UnreachableError",
]


class ConsoleError(FleetError):
    """The operator's console cannot start (listen address, web config)."""


class LoginsRefusedError(FleetError):
    """A console client failed to log in too often: 429, retry after ``retry_after_s``."""

    def __init__(self, retry_after_s: int) -> None:
        super().__init__(f"too many failed logins; retry in {retry_after_s} s")
        self.retry_after_s = retry_after_s


class JournalReadError(FleetError):
    """The console could not read the journal (the page says so; nothing else is affected)."""

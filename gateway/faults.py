"""Logging a failure once per change of state, not once per occurrence.

A fault that repeats (every datagram of one arm failing to publish, every reconnect of a
dead controller) is counted by the caller and logged here only when it starts, when its
kind changes, and when it ends: a 200 Hz failure stays one log line, not 200 a second.
"""

from __future__ import annotations

import logging


class FaultLatch:
    """The failing state of one operation of one arm, for logging."""

    __slots__ = ("_failing", "_logger", "_what")

    def __init__(self, logger: logging.Logger, what: str) -> None:
        self._logger = logger
        self._what = what
        self._failing: str | None = None

    @property
    def failing(self) -> bool:
        return self._failing is not None

    def failed(self, exc: BaseException) -> None:
        """Log ``exc`` (with its traceback) if the operation was not failing this way already."""
        kind = type(exc).__name__
        if kind != self._failing:
            self._logger.warning("%s failed: %s: %s", self._what, kind, exc, exc_info=exc)
            self._failing = kind

    def ok(self) -> None:
        """The operation succeeded: log the recovery once."""
        if self._failing is not None:
            self._logger.info("%s works again (after %s)", self._what, self._failing)
            self._failing = None

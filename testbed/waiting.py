"""The tests' one way to wait: poll a condition until it holds, with a deadline.

A test never sleeps for a fixed time to let something happen; it waits until it has
happened. (A test that checks that something does *not* happen still watches for a fixed
time: that time is the check.)
"""

from __future__ import annotations

import time
from collections.abc import Callable

#: How often a condition is polled.
POLL_S = 0.02


def wait_until(
    predicate: Callable[[], object],
    timeout_s: float = 10.0,
    what: str = "",
    poll_s: float = POLL_S,
) -> float:
    """Poll until ``predicate()`` is true; the seconds it took. AssertionError, saying
    ``what`` it waited for, after ``timeout_s``."""
    start = time.monotonic()
    deadline = start + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g}s waiting for {what or predicate}")
        time.sleep(poll_s)
    return time.monotonic() - start


def poll_until(predicate: Callable[[], object], timeout_s: float, poll_s: float = POLL_S) -> bool:
    """Like :func:`wait_until`, but False instead of an error at the deadline."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True

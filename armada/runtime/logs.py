"""The log of every ``armada`` program: records handed to a thread that writes them.

    a logger call (the event loop, a receive thread)  format the message, put it on a
        bounded queue (MAX_QUEUED_RECORDS); never a write, never a wait
    the ``armada-log`` thread  writes each record to stderr

Why: a log line written on the fleet service's loop cost tens of µs (a burst of 200 raises
logs 200 lines), and a stderr that does not drain (a pipe nobody reads, a stalled log
collector) blocked the loop in ``write``: the alarm path waited on the log. Now a full
queue drops the record and counts it; when the queue has room again one WARNING says how
many were dropped. :func:`stop` (at the program's end) writes what is queued.
"""

from __future__ import annotations

import atexit
import logging
import logging.handlers
import queue
import sys
import threading
from typing import Final, TextIO

#: Records waiting for the writer thread; beyond: dropped and counted.
MAX_QUEUED_RECORDS: Final = 10_000
FORMAT: Final = "%(asctime)s %(levelname)s %(name)s: %(message)s"

_listener: logging.handlers.QueueListener | None = None


class _DroppingQueueHandler(logging.handlers.QueueHandler):
    """A QueueHandler that drops (and counts) a record when the queue is full."""

    def __init__(self, records: queue.Queue[logging.LogRecord]) -> None:
        super().__init__(records)
        self._lock_dropped = threading.Lock()
        self.dropped = 0
        self._reported = 0

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            with self._lock_dropped:
                self.dropped += 1
            return
        if self.dropped != self._reported:  # room again: say what was lost, once
            with self._lock_dropped:
                lost, self._reported = self.dropped - self._reported, self.dropped
            note = logging.LogRecord(
                "armada.runtime.logs", logging.WARNING, __file__, 0,
                "%d log record(s) dropped: stderr did not keep up", (lost,), None,
            )  # fmt: skip
            self.queue.put_nowait(self.prepare(note))


def start(level: int | str, stream: TextIO | None = None) -> _DroppingQueueHandler:
    """The root logger at ``level``, written by the ``armada-log`` thread to ``stream``
    (stderr); what is queued is written at :func:`stop` (also at exit)."""
    global _listener
    stop()
    records: queue.Queue[logging.LogRecord] = queue.Queue(MAX_QUEUED_RECORDS)
    writer = logging.StreamHandler(stream or sys.stderr)
    writer.setFormatter(logging.Formatter(FORMAT))
    handler = _DroppingQueueHandler(records)
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    _listener = logging.handlers.QueueListener(records, writer)
    _listener.start()
    atexit.register(stop)
    if _listener._thread is not None:  # (named for py-spy and thread listings)
        _listener._thread.name = "armada-log"
    return handler


def stop() -> None:
    """Write what is queued and stop the writer thread (idempotent)."""
    global _listener
    listener, _listener = _listener, None
    if listener is not None:
        listener.stop()

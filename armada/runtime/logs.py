"""The log of every ``armada`` program: records handed to a thread that writes them.

    a logger call (the event loop, a receive thread)  format the message, put it on a
        bounded queue (MAX_QUEUED_RECORDS); never a write, never a wait
    the ``armada-log`` thread  writes each record to stderr

Why: a stderr that does not drain (a pipe nobody reads, a stalled log collector, a
terminal paused with Ctrl-S) blocked the fleet service's loop in ``write``: the alarm path
waited on the log. And a line costs its caller less: 10 µs of CPU against 24-26 µs written
inline (the format of the time, the write), measured side by side in one process (a burst
of 200 raises logs 200 lines on the loop). Now a full
queue drops the record and counts it; when the queue has room again one WARNING says how
many were dropped. :func:`stop` (at the program's end) writes what is queued.
"""

from __future__ import annotations

import atexit
import logging
import logging.handlers
import sys
import threading
from queue import SimpleQueue
from typing import Final, TextIO

#: Records waiting for the writer thread; beyond: dropped and counted.
MAX_QUEUED_RECORDS: Final = 10_000
FORMAT: Final = "%(asctime)s %(levelname)s %(name)s: %(message)s"

_listener: logging.handlers.QueueListener | None = None


class _DroppingQueueHandler(logging.handlers.QueueHandler):
    """A QueueHandler that drops (and counts) a record when MAX_QUEUED_RECORDS wait."""

    queue: SimpleQueue[logging.LogRecord]

    def __init__(self, records: SimpleQueue[logging.LogRecord], bound: int) -> None:
        super().__init__(records)
        self._bound = bound
        self._lock_dropped = threading.Lock()
        self.dropped = 0
        self._reported = 0

    def prepare(self, record: logging.LogRecord) -> logging.LogRecord:
        """The message made now (its arguments may change later), the rest left to the
        writer: no copy of the record (QueueHandler's own copies it and formats it twice)."""
        record.msg = record.getMessage()
        record.args = None
        return record

    def enqueue(self, record: logging.LogRecord) -> None:
        if self.queue.qsize() >= self._bound:
            with self._lock_dropped:
                self.dropped += 1
            return
        self.queue.put_nowait(record)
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
    records: SimpleQueue[logging.LogRecord] = SimpleQueue()  # (C: no Condition)
    writer = logging.StreamHandler(stream or sys.stderr)
    writer.setFormatter(logging.Formatter(FORMAT))
    handler = _DroppingQueueHandler(records, MAX_QUEUED_RECORDS)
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

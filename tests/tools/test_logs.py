"""armada.runtime.logs: every program's log, written by a thread of its own (unit tier)."""

from __future__ import annotations

import io
import logging
import re
import threading
import time
from collections.abc import Iterator

import pytest

from armada.runtime import logs


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    logs.stop()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    for handler in handlers:
        root.addHandler(handler)
    root.setLevel(level)


class _Stream(io.StringIO):
    """Records which thread writes; ``gate`` (when set up) holds every write."""

    def __init__(self) -> None:
        super().__init__()
        self.writers: set[str] = set()
        self.gate: threading.Event | None = None

    def write(self, text: str) -> int:
        self.writers.add(threading.current_thread().name)
        if self.gate is not None:
            self.gate.wait(10)
        return super().write(text)


def test_records_are_written_in_order_by_the_log_thread_and_all_of_them_at_stop() -> None:
    stream = _Stream()
    logs.start("INFO", stream)
    log = logging.getLogger("armada.test")
    for n in range(1000):
        log.info("line %d", n)
    log.debug("not at INFO")
    logs.stop()
    lines = stream.getvalue().splitlines()
    assert [int(line.rsplit(" ", 1)[1]) for line in lines] == list(range(1000))
    assert re.fullmatch(r"\d{4}-\d\d-\d\d [\d:,]+ INFO armada\.test: line 0", lines[0])
    assert stream.writers == {"armada-log"}  # never the caller's thread


def test_a_stderr_that_does_not_drain_never_blocks_the_caller_and_the_loss_is_said(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A pipe nobody reads: the caller (the alarm loop) goes on; beyond the queue's bound
    records are dropped and counted, and once there is room one WARNING says how many."""
    monkeypatch.setattr(logs, "MAX_QUEUED_RECORDS", 10)
    stream = _Stream()
    stream.gate = threading.Event()
    handler = logs.start("INFO", stream)
    log = logging.getLogger("armada.test")
    started = time.monotonic()
    for n in range(100):
        log.warning("record %d", n)
    assert time.monotonic() - started < 1.0  # (a blocked write would hold it 10 s)
    dropped = handler.dropped
    assert 80 <= dropped <= 90
    stream.gate.set()
    deadline = time.monotonic() + 10
    while handler.queue.qsize() and time.monotonic() < deadline:
        time.sleep(0.01)
    log.warning("after")
    logs.stop()
    text = stream.getvalue()
    kept = re.findall(r"record (\d+)", text)
    assert len(kept) == 100 - dropped and kept == sorted(kept, key=int)
    # said once per return of room: once, or twice when the log thread took its first
    # record only after the queue had filled (room for one more, then full again)
    said = re.findall(r"WARNING armada\.runtime\.logs: (\d+) log record\(s\) dropped", text)
    assert 1 <= len(said) <= 2 and sum(map(int, said)) == dropped
    assert "armada.test: after" in text

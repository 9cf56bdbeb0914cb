"""The outbox: alarm transitions committed, published and marked in groups, off the loop's back.

    AlarmEngine.drain  --submit (on the loop)-->  pending
    a group is everything pending when the last group has been published:
        Journal.append_many     writer thread, one transaction, one fsync (FULL); it also
                                carries the marks that are due (below)
        publish, in seq order   on the loop (a Zenoh put does not wait for the disk)
        the next group's commit starts now, on the writer, while the loop goes on:
        notify, delivered       on the loop: Alertmanager's update, the service's count and log
        the submitters' futures resolve with the committed events (``seq`` set)
    the group's marks           ``MARK_AFTER_S`` after its publication: in the next append,
                                or in a commit of their own on the writer
                                (Journal.mark_published_many, NORMAL: no fsync)

Why: a burst of transitions (a site-wide e-stop: 50 arms at once) used to cost one fsync
and a second commit each, one after another on the event loop; now it costs one fsync per
group, and while a slow disk (an industrial PC's flash) commits, the loop goes on taking
samples in (they form the next group). The journal's writes all run on one thread, one
after another, in the order the transitions were made.

Exactly once across a crash is the journal's: a transition is published only after its
group is committed; a row committed but not marked is republished at the next start
(:meth:`Outbox.republish`, same ``id`` and ``seq``). Why the marks wait: a Zenoh ``put``
returns when the sample is queued, not sent; a mark written at once and a SIGKILL before
Zenoh's threads sent the sample lost that transition for good (the reliability run caught
it). Marked ``MARK_AFTER_S`` later, a kill in that window costs a repeat (same ``id`` and
``seq``, which consumers drop, docs/fleet.md "Delivery"), never a loss, unless Zenoh held the
sample longer than that. A group the journal refuses is still published, with ``seq`` 0
(counted by the service, as one transition the journal refused was).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import logging
from collections import deque
from collections.abc import Callable, Sequence
from typing import Final, Protocol

from armada.contract.payloads import AlarmEvent
from fleet.errors import JournalError
from fleet.journal import Journal

_logger = logging.getLogger(__name__)

#: The most transitions one group commits (a backlog after a slow commit goes in chunks,
#: so publishing starts after the first, and one transaction stays a few MB at most).
MAX_GROUP_TRANSITIONS: Final = 5000
#: How long after its publication a transition is marked published: longer than Zenoh
#: holds a queued sample on a working link, short enough that a restart republishes little.
MARK_AFTER_S: Final = 0.5
#: The writer thread's name (one thread: the journal's writes stay in submission order).
WRITER_THREAD: Final = "armada-journal"


class Publisher(Protocol):
    """Where the outbox publishes (``fleet.publisher.AlarmPublisher``)."""

    def publish(self, event: AlarmEvent) -> None:
        """Publish one transition; counts and logs its own failures, never raises."""


class Notifier(Protocol):
    """Who the outbox notifies after publishing (``fleet.alertmanager.AlertmanagerNotifier``)."""

    def update(self, event: AlarmEvent) -> None:
        """Take the alarm's new state; never blocks, never raises."""


class Outbox:
    """Commit, publish, mark and notify transitions in groups; see the module docstring.

    Every method is called on the event loop's thread. What it calls runs there too:
    ``publisher.publish`` (one event), then ``notifier.update`` (Alertmanager, when there is
    one) and ``delivered`` (the service's count and log, after the event is published),
    ``journal_failed`` / ``journal_ok`` (after each journal write).
    """

    def __init__(
        self,
        journal: Journal,
        *,
        publisher: Publisher,
        notifier: Notifier | None = None,
        delivered: Callable[[AlarmEvent], None],
        journal_failed: Callable[[JournalError], None],
        journal_ok: Callable[[], None],
    ) -> None:
        self._journal = journal
        self._publisher = publisher
        self._notifier = notifier
        self._delivered = delivered
        self._journal_failed = journal_failed
        self._journal_ok = journal_ok
        self._writer = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=WRITER_THREAD)
        self._pending: _Batch = []
        self._worker: asyncio.Task[None] | None = None
        #: published, not yet marked: (when the marks are due, on the loop's clock; seqs)
        self._unmarked: deque[tuple[float, list[int]]] = deque()
        self._marker: asyncio.Task[None] | None = None

    def submit(self, events: Sequence[AlarmEvent]) -> asyncio.Future[list[AlarmEvent]]:
        """Queue transitions (in the engine's order); the future gives them committed.

        The future always gets a result, never an exception: an event the journal did not
        take comes back with ``seq`` 0, as it was published.
        """
        loop = asyncio.get_running_loop()
        future: asyncio.Future[list[AlarmEvent]] = loop.create_future()
        if not events:
            future.set_result([])
            return future
        self._pending.append((list(events), future))
        if self._worker is None or self._worker.done():
            self._worker = loop.create_task(self._run(), name="armada.fleet.outbox")
        return future

    def republish(self, events: Sequence[AlarmEvent]) -> None:
        """Publish transitions committed by an earlier run but never marked; mark them
        ``MARK_AFTER_S`` later, as every publication."""
        for event in events:
            self._publisher.publish(event)
        self._marks_due([e.seq for e in events if e.seq])

    async def drain(self) -> None:
        """Wait until everything submitted is published and every mark is written (up to
        ``MARK_AFTER_S`` after the last publication)."""
        while self._worker is not None and not self._worker.done():
            await asyncio.shield(self._worker)
        while self._marker is not None and not self._marker.done():
            await asyncio.shield(self._marker)
        await asyncio.get_running_loop().run_in_executor(self._writer, lambda: None)

    def close(self) -> None:
        """Wait for the journal write in progress (the journal closes after this)."""
        self._writer.shutdown(wait=True)

    # --- inside -------------------------------------------------------------------------

    async def _run(self) -> None:
        """Groups until nothing is pending. A group published, its marks are due
        ``MARK_AFTER_S`` later (:meth:`_marks_due`); the next group's commit starts on the
        writer at once, with the marks due by then, while the loop delivers."""
        commit: asyncio.Task[_Committed] | None = self._commit(self._take())
        while commit is not None:
            batch, committed = await commit
            commit = None
            try:
                for event in committed:
                    self._publisher.publish(event)
                self._marks_due([e.seq for e in committed if e.seq])
                if self._pending:
                    commit = self._commit(self._take())
                for event in committed:
                    if self._notifier is not None:
                        self._notifier.update(event)
                    self._delivered(event)
            except Exception:  # a bug here must not leave an ack waiting for ever
                _logger.exception("the outbox failed on a group of %d", len(committed))
            finally:
                _resolve(batch, committed)  # published: the acks and forgets get their replies
            if commit is None and self._pending:
                commit = self._commit(self._take())

    def _marks_due(self, seqs: list[int]) -> None:
        """Published just now: mark these ``MARK_AFTER_S`` from now (the marker task, or
        the next append if it comes after that)."""
        if not seqs:
            return
        loop = asyncio.get_running_loop()
        self._unmarked.append((loop.time() + MARK_AFTER_S, seqs))
        if self._marker is None or self._marker.done():
            self._marker = loop.create_task(self._mark_when_due(), name="armada.fleet.marks")

    def _take_due(self) -> list[int]:
        """The seqs whose marks are due now (taken: the caller writes them)."""
        now = asyncio.get_running_loop().time()
        seqs: list[int] = []
        while self._unmarked and self._unmarked[0][0] <= now:
            seqs.extend(self._unmarked.popleft()[1])
        return seqs

    async def _mark_when_due(self) -> None:
        """Until nothing is unmarked: sleep until the oldest marks are due, write them."""
        loop = asyncio.get_running_loop()
        while self._unmarked:
            await asyncio.sleep(max(0.0, self._unmarked[0][0] - loop.time()))
            await self._mark(self._take_due())  # an append may have taken them meanwhile

    def _take(self) -> _Batch:
        """The next group: what is pending, up to ``MAX_GROUP_TRANSITIONS`` (whole
        submissions; at least one)."""
        count = 0
        for taken, (submitted, _) in enumerate(self._pending):
            count += len(submitted)
            if count >= MAX_GROUP_TRANSITIONS:
                batch, self._pending = self._pending[: taken + 1], self._pending[taken + 1 :]
                return batch
        batch, self._pending = self._pending, []
        return batch

    def _commit(self, batch: _Batch) -> asyncio.Task[_Committed]:
        """Start the group's commit on the writer, with the marks due by now."""
        events = [event for submitted, _ in batch for event in submitted]
        return asyncio.ensure_future(self._append(batch, events, self._take_due()))

    async def _append(
        self, batch: _Batch, events: list[AlarmEvent], marks: list[int]
    ) -> _Committed:
        loop = asyncio.get_running_loop()
        append = functools.partial(self._journal.append_many, events, published=marks)
        try:
            committed = await loop.run_in_executor(self._writer, append)
        except JournalError as exc:
            self._journal_failed(exc)
            await self._mark(marks)  # the last group's marks may still go in
            return batch, events
        except Exception:  # a bug: the events still go out, unjournaled, and nothing waits
            _logger.exception("the journal failed on a group of %d", len(events))
            return batch, events
        self._journal_ok()
        return batch, committed

    async def _mark(self, seqs: list[int]) -> None:
        """Mark published transitions in a commit of their own; a failure is counted."""
        if not seqs:
            return
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(self._writer, self._journal.mark_published_many, seqs)
        except JournalError as exc:
            self._journal_failed(exc)


#: What was submitted: each submitter's events and its future.
_Batch = list[tuple[list[AlarmEvent], "asyncio.Future[list[AlarmEvent]]"]]
#: A batch and its events as committed (``seq`` 0 where the journal refused them).
_Committed = tuple[_Batch, list[AlarmEvent]]


def _resolve(batch: _Batch, committed: list[AlarmEvent]) -> None:
    """Each submitter gets its own events back, committed."""
    start = 0
    for submitted, future in batch:
        if not future.done():
            future.set_result(committed[start : start + len(submitted)])
        start += len(submitted)

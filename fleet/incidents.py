"""Incidents: for every raised alarm of the kinds ``[incidents]`` names, the arm's seconds
before (and after) it, in an MCAP file named by the alarm id.

    FleetService._flush (on the loop)  annotate: a raised alarm of a named kind gets
        ``detail.incident`` (state pending, file, key) before it is journaled and published;
        its later transitions carry the reference too
    FleetService._delivered (on the loop, after publish and Alertmanager)  raised:
        a capture task, unless MAX_QUEUED_CAPTURES are not finished (skipped, said why)
    the capture task: journal "pending" (a thread) --> sleep until raise + after + margin
        --> on one of MAX_CONCURRENT_CAPTURES threads: query the arm's gateway
            ``arm/<id>/history?since=raise-before;until=raise+after`` (armada.contract.keys),
            then in a writer process (``write_answer``, off this process's GIL) decode it
            and write ``<dir>/<alarm id>.mcap`` (as ``<id>.mcap.part``, renamed once
            complete); evict the oldest files beyond ``max_files`` / ``max_bytes``
        --> journal "written", "partial" (the gaps said) or "failed: reason"

What the file holds, how it is written and read, and the directory's bounds:
``fleet.incident_files``. No answer is a failed incident.

Bounds: at most MAX_CONCURRENT_CAPTURES answers (each at most
``payloads.MAX_HISTORY_ANSWER_BYTES``) in memory at once, MAX_QUEUED_CAPTURES captures not
finished, MAX_TRACKED_INCIDENTS references kept in memory (the journal keeps them all).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import multiprocessing
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import zenoh

from armada.contract import keys, payloads
from fleet.config import IncidentsConfig
from fleet.errors import IncidentsDirError, JournalError
from fleet.incident_files import (
    FILE_SUFFIX,
    METADATA_NAME,
    PART_SUFFIX,
    RAW_SCHEMA,
    RAW_TOPIC_PREFIX,
    IncidentFiles,
    describe_incident,
    file_name,
    gaps_of,
    incident_metadata,
    raw_topic,
    read_channels,
    read_incident,
    write_answer,
    write_incident,
)
from fleet.journal import IncidentRow, IncidentState, Journal

#: The file's names stay importable from here (``fleet.incident_files`` holds them).
__all__ = [
    "ALARM_ID",
    "CAPTURE_MARGIN_S",
    "FILE_SUFFIX",
    "MAX_ANSWERS_TRIED",
    "MAX_CONCURRENT_CAPTURES",
    "MAX_INCIDENT_FILE_BYTES",
    "MAX_QUEUED_CAPTURES",
    "MAX_REASON_CHARS",
    "MAX_TRACKED_INCIDENTS",
    "METADATA_NAME",
    "PARENT_CHECK_S",
    "PART_SUFFIX",
    "QUERY_TIMEOUT_S",
    "RAW_SCHEMA",
    "RAW_TOPIC_PREFIX",
    "WRITER_PROCESSES",
    "IncidentFiles",
    "IncidentStats",
    "Incidents",
    "describe_incident",
    "file_name",
    "gaps_of",
    "incident_metadata",
    "raw_topic",
    "read_channels",
    "read_incident",
    "watch_parent",
    "write_answer",
    "write_incident",
]

_logger = logging.getLogger(__name__)

#: Captures that query and write at once (each holds one history answer in memory).
MAX_CONCURRENT_CAPTURES: Final = 4
#: Captures not finished (waiting for their window's end or a slot); beyond: skipped.
#: A site-wide e-stop of 50 arms fits.
MAX_QUEUED_CAPTURES: Final = 256
#: Processes that decode the answers and write the files (one at a time each).
WRITER_PROCESSES: Final = 1
#: How often a writer process checks that the service that started it still runs.
PARENT_CHECK_S: Final = 1.0
#: Answers of one query tried at most (one gateway owns an arm; others are refused).
MAX_ANSWERS_TRIED: Final = 4
#: Waited after ``raise + after`` before the query: the gateway's last datagrams of the
#: window reach its history (and clocks of one site differ by this much at most).
CAPTURE_MARGIN_S: Final = 1.0
#: How long the gateway's answer is waited for.
QUERY_TIMEOUT_S: Final = 10.0
#: Incident references kept in memory for the alarms' events and answers.
MAX_TRACKED_INCIDENTS: Final = 10_000
#: The largest incident file the fleet service sends on ``fleet/incident``.
MAX_INCIDENT_FILE_BYTES: Final = payloads.MAX_HISTORY_ANSWER_BYTES + 1024 * 1024
#: Characters of a gateway's error reply kept in the reason.
MAX_REASON_CHARS: Final = 300
#: An alarm id that may name a file (the engine's are 16 hex digits).
ALARM_ID: Final = re.compile(r"[A-Za-z0-9_-]{1,128}")


class _CaptureError(Exception):
    """The window could not be had (no answer, a refusal, an answer that does not decode)."""


@dataclass
class IncidentStats:
    """What the metrics show (``armada_fleet_incidents_*``)."""

    written: int = 0
    partial: int = 0
    failed: int = 0
    skipped: int = 0
    files: int = 0
    bytes: int = 0


class Incidents:
    """The captures of one fleet service; every method but the captures' work runs on the
    event loop's thread."""

    def __init__(
        self,
        config: IncidentsConfig,
        *,
        directory: Path,
        journal: Journal,
        session: zenoh.Session,
        prefix: str,
        clock: Callable[[], float],
        changed: Callable[[str], None] = lambda alarm_id: None,
    ) -> None:
        """``changed(alarm_id)``: on the loop, once an incident's state changed (the
        service refreshes the alarm's Alertmanager annotations)."""
        self.config = config
        self.files = IncidentFiles(
            directory, max_files=config.max_files, max_bytes=config.max_bytes
        )
        self.stats = IncidentStats()
        self._journal = journal
        self._session = session
        self._prefix = prefix
        self._clock = clock
        self._changed = changed
        self._pool = concurrent.futures.ThreadPoolExecutor(
            MAX_CONCURRENT_CAPTURES, thread_name_prefix="armada-incident"
        )
        #: the files are written in processes of their own (``write_answer``), started
        #: on the first capture (spawned: never a fork of a process with a Zenoh session)
        self._writers = concurrent.futures.ProcessPoolExecutor(
            WRITER_PROCESSES,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=watch_parent,
            initargs=(os.getpid(),),
        )
        #: alarm id -> its incident now (bounded; the journal keeps every one)
        self._rows: collections.OrderedDict[str, IncidentRow] = collections.OrderedDict()
        #: alarms annotated at their raise, waiting for their delivery to start a capture
        self._annotated: set[str] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        #: captures queued and not finished (what MAX_QUEUED_CAPTURES bounds)
        self._capturing = 0
        self._journal_failing = False
        #: incident states waiting for their commit (one per alarm: the latest), and the
        #: future their savers wait on (``_save``)
        self._unsaved: dict[str, IncidentRow] = {}
        self._unsaved_saved: asyncio.Future[None] | None = None
        self._committing = asyncio.Lock()

    # --- lifecycle ------------------------------------------------------------------------

    async def start(self, active: Iterable[payloads.AlarmEvent]) -> None:
        """Scan the directory; load the active alarms' references. An incident the last run
        left pending is captured again (the gateway's answer states what it no longer
        holds); one of an alarm no longer active is failed (its capture stopped with the
        service, and its raise time is not at hand)."""
        try:
            await asyncio.to_thread(self.files.scan)
        except OSError as exc:
            raise IncidentsDirError(
                f"[incidents] dir {str(self.files.directory)!r}: {exc.strerror or exc}"
            ) from exc
        raised = {e.id: e for e in active if e.state != "cleared"}
        rows = await asyncio.to_thread(self._read_rows, list(raised))
        rows += [r for r in await asyncio.to_thread(self._pending_rows) if r.alarm_id not in raised]
        for row in rows:
            self._track(row)
            if row.state != "pending":
                continue
            event = raised.get(row.alarm_id)
            if event is not None and self._capturing < MAX_QUEUED_CAPTURES:
                _logger.info("incident of alarm %s: captured again after a restart", event.id)
                self._capturing += 1
                self._spawn(self._capture(event))
            else:
                failed = replace(row, state="failed", reason="the fleet service stopped first")
                self._track(failed)
                await self._save(failed)

    def close(self) -> None:
        """Cancel the captures waiting; wait for the ones writing (a file is whole or gone)."""
        for task in list(self._tasks):
            task.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._writers.shutdown(wait=True, cancel_futures=True)

    # --- on the alarm path ----------------------------------------------------------------

    def annotate(self, events: Sequence[payloads.AlarmEvent]) -> list[payloads.AlarmEvent]:
        """The events with their incident reference in ``detail.incident`` (a new raise of a
        named kind gets one, pending)."""
        out: list[payloads.AlarmEvent] = []
        for event in events:
            if (
                event.state == "raised"
                and event.id not in self._rows
                and self.config.captures(event.kind, event.severity)
                and ALARM_ID.fullmatch(event.id)
            ):
                path = str(self.files.path_of(event.id))
                row = IncidentRow(event.id, event.arm, "pending", path, None, 0, self._clock())
                self._track(row)
                self._annotated.add(event.id)
            out.append(self.decorate(event))
        return out

    def raised(self, event: payloads.AlarmEvent) -> None:
        """After the raise is journaled, published and sent: its capture, or why not."""
        if event.state != "raised" or event.id not in self._annotated:
            return
        self._annotated.discard(event.id)
        if self._capturing >= MAX_QUEUED_CAPTURES:
            self.stats.skipped += 1
            reason = f"skipped: {self._capturing} captures not finished ({MAX_QUEUED_CAPTURES})"
            _logger.warning("incident of alarm %s %s", event.id, reason)
            self._spawn(self._finish(self._failed(event.id, reason)))
            return
        self._capturing += 1
        self._spawn(self._capture(event))

    # --- views ------------------------------------------------------------------------------

    def decorate(
        self, event: payloads.AlarmEvent, row: IncidentRow | None = None
    ) -> payloads.AlarmEvent:
        """The event with its incident's reference as it is now (unchanged if it has none)."""
        row = row or self._rows.get(event.id)
        if row is None:
            return event
        return event.model_copy(update={"detail": {**(event.detail or {}), "incident": _ref(row)}})

    def decorate_journaled(
        self, events: Sequence[payloads.AlarmEvent]
    ) -> list[payloads.AlarmEvent]:
        """Journaled transitions with their incidents as they are now: the ones no longer in
        memory are read from the journal (their events say what they were when journaled)."""
        missing = [
            e.id for e in events if e.id not in self._rows and "incident" in (e.detail or {})
        ]
        found = {r.alarm_id: r for r in self._read_rows(list(dict.fromkeys(missing)))}
        return [self.decorate(e, found.get(e.id)) for e in events]

    def tracked(self, alarm_id: str) -> IncidentRow | None:
        """The incident of an alarm as the loop knows it (recent ones)."""
        return self._rows.get(alarm_id)

    def stored(self, alarm_id: str) -> IncidentRow | None:
        """The incident of an alarm as the journal keeps it (any thread)."""
        rows = self._read_rows([alarm_id])
        return rows[0] if rows else None

    def counts(self) -> IncidentStats:
        files, size = self.files.counts()
        return replace(self.stats, files=files, bytes=size)

    # --- the capture -------------------------------------------------------------------------

    async def _capture(self, event: payloads.AlarmEvent) -> None:
        try:
            await self._capture_window(event)
        finally:
            self._capturing -= 1

    async def _capture_window(self, event: payloads.AlarmEvent) -> None:
        pending = self._rows.get(event.id)
        if pending is not None:
            await self._save(pending)
        since = event.raised_at - self.config.before_s
        until = event.raised_at + self.config.after_s
        await asyncio.sleep(max(0.0, until + CAPTURE_MARGIN_S - self._clock()))
        loop = asyncio.get_running_loop()
        failed = self._failed(event.id, "")
        done, evicted = await loop.run_in_executor(
            self._pool, self._capture_now, event, since, until, failed
        )
        for alarm_id in evicted:
            await self._evicted(alarm_id)
        await self._finish(done)

    def _capture_now(
        self, event: payloads.AlarmEvent, since: float, until: float, failed: IncidentRow
    ) -> tuple[IncidentRow, list[str]]:
        """On a capture thread: the query, the file (written by a writer process), the
        eviction; the incident's new row and the alarm ids whose files were evicted for it."""
        path = self.files.path_of(event.id)
        try:
            size, gaps = self._write(event, path, self._query(event.arm, since, until))
        except _CaptureError as exc:
            return replace(failed, reason=str(exc)), []
        evicted = [name.removesuffix(FILE_SUFFIX) for name in self.files.added(path.name, size)]
        state: IncidentState = "partial" if gaps else "written"
        reason = "; ".join(gaps) or None
        done = IncidentRow(event.id, event.arm, state, str(path), reason, size, self._clock())
        return done, evicted

    def _write(
        self, event: payloads.AlarmEvent, path: Path, answers: list[bytes]
    ) -> tuple[int, list[str]]:
        """The first answer that decodes and is about the arm, written by a writer process
        (this thread waits); its size and gaps, or _CaptureError saying why none."""
        errors: list[str] = []
        for answer in answers:
            job = self._writers.submit(
                write_answer, str(path), event.encode(), answer, self._prefix
            )
            error, size, gaps = job.result()
            if not error:
                return size, gaps
            errors.append(error)
        raise _CaptureError(f"the gateway refused: {'; '.join(errors)}"[:MAX_REASON_CHARS])

    def _query(self, arm: str, since: float, until: float) -> list[bytes]:
        """The gateway's answers for the window, undecoded (a writer process decodes them,
        ``write_answer``); _CaptureError saying why there are none."""
        selector = (
            f"{keys.arm_history_key(arm, self._prefix)}?{keys.history_parameters(since, until)}"
        )
        errors: list[str] = []
        answers: list[bytes] = []
        try:
            replies = self._session.get(selector, timeout=QUERY_TIMEOUT_S)
            for reply in replies:
                if reply.ok is None:
                    text = reply.err.payload.to_bytes()[:MAX_REASON_CHARS] if reply.err else b""
                    errors.append(text.decode(errors="replace"))
                    continue
                if len(reply.ok.payload) > payloads.MAX_HISTORY_ANSWER_BYTES:
                    errors.append(f"an answer over {payloads.MAX_HISTORY_ANSWER_BYTES} bytes")
                    continue
                answers.append(reply.ok.payload.to_bytes())
                if len(answers) >= MAX_ANSWERS_TRIED:
                    break
        except zenoh.ZError as exc:
            raise _CaptureError(f"the history query failed: {exc}") from exc
        if answers:
            return answers
        if errors:
            raise _CaptureError(f"the gateway refused: {'; '.join(errors)}"[:MAX_REASON_CHARS])
        raise _CaptureError(f"no answer from arm {arm}'s gateway within {QUERY_TIMEOUT_S:g} s")

    def _failed(self, alarm_id: str, reason: str) -> IncidentRow:
        old = self._rows.get(alarm_id)
        arm = old.arm if old is not None else ""
        return IncidentRow(alarm_id, arm, "failed", None, reason, 0, self._clock())

    async def _evicted(self, alarm_id: str) -> None:
        """An older incident's file is gone: its row says so."""
        row = self._rows.get(alarm_id)
        if row is None:
            rows = await asyncio.to_thread(self._read_rows, [alarm_id])
            if not rows:
                return
            row = rows[0]
        reason = (
            f"evicted: the directory was over [incidents] max_files ({self.config.max_files})"
            f" or max_bytes ({self.config.max_bytes})"
        )
        row = replace(row, state="evicted", path=None, reason=reason)
        _logger.info("incident of alarm %s %s", alarm_id, reason)
        self._track(row)
        self._changed(alarm_id)
        await self._save(row)

    async def _finish(self, row: IncidentRow) -> None:
        """Count the outcome, journal it, and show it in the alarm's reference."""
        if row.state in ("written", "partial", "failed") and not _skipped(row):
            setattr(self.stats, row.state, getattr(self.stats, row.state) + 1)
        level = logging.INFO if row.state == "written" else logging.WARNING
        _logger.log(
            level, "incident of alarm %s %s: %s", row.alarm_id, row.state, row.reason or row.path
        )
        self._track(row)
        self._changed(row.alarm_id)
        await self._save(row)

    # --- inside ----------------------------------------------------------------------------

    def _spawn(self, work: Any) -> None:
        task = asyncio.ensure_future(work)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _track(self, row: IncidentRow) -> None:
        self._rows[row.alarm_id] = row
        self._rows.move_to_end(row.alarm_id)
        while len(self._rows) > MAX_TRACKED_INCIDENTS:
            self._rows.popitem(last=False)

    async def _save(self, row: IncidentRow) -> None:
        """Journal an incident's state, off the loop. The states asked for meanwhile go in
        one commit, one commit at a time: a burst of 50 critical alarms made 50 commits on
        as many threads, racing the alarms' own commits for the journal (a whole burst of
        alarm events came 150 ms late)."""
        self._unsaved[row.alarm_id] = row
        if self._unsaved_saved is None:
            self._unsaved_saved = asyncio.get_running_loop().create_future()
            self._spawn(self._commit_unsaved())
        await asyncio.shield(self._unsaved_saved)

    async def _commit_unsaved(self) -> None:
        async with self._committing:
            rows, saved = list(self._unsaved.values()), self._unsaved_saved
            self._unsaved, self._unsaved_saved = {}, None
            try:
                await asyncio.to_thread(self._store, rows)
            finally:
                if saved is not None and not saved.done():
                    saved.set_result(None)

    def _store(self, rows: list[IncidentRow]) -> None:
        try:
            self._journal.set_incidents(rows)
        except JournalError as exc:
            if not self._journal_failing:  # the service says ERROR once for the journal
                _logger.warning("%s; the incident's state is kept in memory only", exc)
            self._journal_failing = True
        else:
            self._journal_failing = False

    def _pending_rows(self) -> list[IncidentRow]:
        try:
            return self._journal.incidents(state="pending")
        except JournalError as exc:
            _logger.error("%s", exc)
            return []

    def _read_rows(self, ids: list[str]) -> list[IncidentRow]:
        try:
            return self._journal.incidents(ids)
        except JournalError as exc:
            _logger.error("%s", exc)
            return []


def watch_parent(parent: int, period_s: float = PARENT_CHECK_S) -> None:
    """In a writer process, first: exit once the service that started it is gone.

    A pool's worker holds both ends of its own call queue's pipe, so the service's death
    (SIGKILL, OOM) never reaches it as an end of file: without this, every killed service
    left its writer process behind for good (found orphaned after the reliability runs).
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os._exit(0)  # a file half-written stays a .part, removed at the next start

    threading.Thread(target=watch, name="armada-incident-parent", daemon=True).start()


def _skipped(row: IncidentRow) -> bool:
    return row.state == "failed" and (row.reason or "").startswith("skipped")


def _ref(row: IncidentRow) -> dict[str, Any]:
    """The reference an alarm carries: where its incident is and how to fetch it."""
    ref: dict[str, Any] = {
        "state": row.state,
        "file": file_name(row.alarm_id),
        "fetch": f"armada incident {row.alarm_id} --out {file_name(row.alarm_id)}",
    }
    if row.path:
        ref["path"] = row.path
    if row.reason:
        ref["reason"] = row.reason
    return ref

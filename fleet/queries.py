"""The fleet service's queryables, answered on the event loop.

    fleet/alarms[?arm=ID][;since=UNIX_S][;all][;limit=N]   the active alarms, or the journal's
    fleet/arms                                             every arm the engine knows
    fleet/ack?id=<alarm id>;by=<name>                      an AckReply, once committed
    fleet/forget?arm=<arm id>|offline;by=<name>[;reason=]  a ForgetReply, once committed
    fleet/incident?id=<alarm id>                           the incident's MCAP file

Every parameter from outside is bounded and checked; a bad one gets an error reply
(``_BadQueryError``), never an exception in the service. An ack's or a forget's reply waits
for its transitions to be committed and published by the outbox (the loop goes on).

Inside the service (the console), :meth:`FleetQueries.ack` and :meth:`FleetQueries.forget`
take the same acknowledgement and forget as typed arguments, through the same checks and
the same engine steps as ``fleet/ack`` and ``fleet/forget``, and give the reply itself
(a note with ``;by=someone`` in it stays a note: nothing is parsed from text).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable
from typing import Any, Final

import zenoh

from armada.contract import keys, payloads
from fleet.config import MAX_ARM_ID_CHARS, valid_arm_id
from fleet.errors import JournalError, UnknownAlarmError, UnknownArmError
from fleet.incidents import ALARM_ID, MAX_INCIDENT_FILE_BYTES, Incidents
from fleet.journal import IncidentRow, Journal
from fleet.publisher import JSON, AlarmPublisher
from fleet.rules import (
    MAX_ACK_NOTE_CHARS,
    MAX_ACKED_BY_CHARS,
    MAX_FORGET_REASON_CHARS,
    AlarmEngine,
)

_logger = logging.getLogger(__name__)

MAX_HISTORY_ROWS: Final = 1000
MAX_ALARM_ID_CHARS: Final = 128
#: Characters of a query parameter shown back in its error reply.
MAX_SHOWN_PARAMETER_CHARS: Final = 32
#: fleet/incident answers read at once (each up to MAX_INCIDENT_FILE_BYTES); beyond: busy.
MAX_INCIDENT_FETCHES: Final = 4
BINARY: Final = zenoh.Encoding.APPLICATION_OCTET_STREAM


class _File(bytes):
    """A reply that is a file's bytes (sent as octet-stream, not JSON)."""


class _BadQueryError(Exception):
    """A query's parameters do not make sense; the message is the error reply."""


#: A queryable's answer: the reply's body, or (ack, forget) one once its commit is done.
Answer = Callable[[zenoh.Parameters], bytes | Awaitable[bytes]]


class FleetQueries:
    """The answers of the service's queryables (``answers``), and their replies.

    Runs on the event loop's thread only (the service hands every query over). ``flush``
    hands the engine's transitions to the outbox; its future gives them committed.
    """

    def __init__(
        self,
        *,
        prefix: str,
        engine: AlarmEngine,
        journal: Journal,
        publisher: AlarmPublisher,
        incidents: Incidents | None,
        flush: Callable[[], asyncio.Future[list[payloads.AlarmEvent]]],
    ) -> None:
        self._prefix = prefix
        self._engine = engine
        self._journal = journal
        self._publisher = publisher
        self._incidents = incidents
        self._flush = flush
        #: replies waiting for their transitions' commit (ack, forget)
        self._replying: set[asyncio.Task[None]] = set()
        #: fleet/incident answers being read or sent (each holds one file)
        self._incident_fetches = 0

    def answers(self) -> list[tuple[str, Answer]]:
        """(key, answer) of every queryable the service declares."""
        return [
            (keys.fleet_alarms_key(self._prefix), self._answer_alarms),
            (keys.fleet_arms_key(self._prefix), self._answer_arms),
            (keys.fleet_ack_key(self._prefix), self._answer_ack),
            (keys.fleet_forget_key(self._prefix), self._answer_forget),
            (keys.fleet_incident_key(self._prefix), self._answer_incident),
        ]

    async def ack(self, alarm_id: str, by: str, note: str = "") -> payloads.AckReply:
        """Acknowledge from inside the service (the console), as ``fleet/ack`` does: the
        reply once the transition is committed and published (``ok`` False for an unknown
        alarm); ValueError with ``fleet/ack``'s error text when an argument is refused."""
        try:
            reply = self._ack(alarm_id, by, note)
        except _BadQueryError as exc:
            raise ValueError(str(exc)) from None
        return reply if isinstance(reply, payloads.AckReply) else await reply

    async def forget(self, arm: str, by: str, reason: str = "") -> payloads.ForgetReply:
        """Forget an arm from inside the service (the console), as ``fleet/forget?arm=``
        does: the reply once its clears are committed and published; ValueError with
        ``fleet/forget``'s error text when an argument is refused."""
        try:
            reply = self._forget(arm, False, by, reason)
        except _BadQueryError as exc:
            raise ValueError(str(exc)) from None
        return reply if isinstance(reply, payloads.ForgetReply) else await reply

    def reply(self, key: str, answer: Answer, query: zenoh.Query) -> None:
        """Answer one query (on the loop): at once, or once its commit is done."""
        try:
            body = answer(query.parameters)
        except _BadQueryError as exc:
            self._send_reply(key, query, exc)
            return
        except BaseException:
            with contextlib.suppress(zenoh.ZError):
                query.drop()  # the querier gets its final answer (none) now, not at its timeout
            raise
        if isinstance(body, bytes):
            self._send_reply(key, query, body)
            return
        task = asyncio.ensure_future(self._reply_when_committed(key, query, body))
        self._replying.add(task)  # the loop keeps only a weak reference
        task.add_done_callback(self._replying.discard)

    async def _reply_when_committed(
        self, key: str, query: zenoh.Query, body: Awaitable[bytes]
    ) -> None:
        """An ack's or a forget's reply, once the outbox has committed and published its
        transitions (the loop goes on meanwhile)."""
        try:
            result: bytes | _BadQueryError = await body
        except _BadQueryError as exc:
            result = exc
        except BaseException:
            with contextlib.suppress(zenoh.ZError):
                query.drop()
            raise
        self._send_reply(key, query, result)

    def _send_reply(self, key: str, query: zenoh.Query, result: bytes | _BadQueryError) -> None:
        try:
            with query:
                if isinstance(result, _BadQueryError):
                    query.reply_err(str(result))
                elif isinstance(result, _File):
                    query.reply(key, result, encoding=BINARY)
                else:
                    query.reply(key, result, encoding=JSON)
        except zenoh.ZError as exc:  # the querier went away
            _logger.debug("cannot reply on %s: %s", key, exc)

    def _answer_alarms(self, parameters: zenoh.Parameters) -> bytes:
        """``fleet/alarms[?arm=ID][;since=UNIX_S][;all][;limit=N]``."""
        arm = parameters.get("arm") or None
        if arm is not None and not valid_arm_id(arm):
            raise _BadQueryError(
                f"arm must be an arm id (1..{MAX_ARM_ID_CHARS} of A-Z a-z 0-9 _ -)"
            )
        since = _float_parameter(parameters, "since")
        limit = _limit_parameter(parameters)
        if "all" in parameters:
            try:
                events = self._journal.history(arm=arm, since=since, limit=limit)
            except JournalError as exc:
                raise _BadQueryError(str(exc)) from exc
        else:
            events = [
                a
                for a in self._engine.active()
                if (arm is None or a.arm == arm) and (since is None or _last_change(a) >= since)
            ][:limit]
        if self._incidents is not None and "all" in parameters:
            events = self._incidents.decorate_journaled(events)
        elif self._incidents is not None:
            events = [self._incidents.decorate(e) for e in events]
        return _json_list(events)

    def _answer_arms(self, parameters: zenoh.Parameters) -> bytes:
        return _json_list(self._engine.arms())

    def _answer_ack(self, parameters: zenoh.Parameters) -> bytes | Awaitable[bytes]:
        """``fleet/ack?id=<alarm id>;by=<name>[;note=<text>]``: an AckReply, ok or not."""
        reply = self._ack(parameters.get("id"), parameters.get("by"), parameters.get("note"))
        return reply.encode() if isinstance(reply, payloads.AckReply) else _encoded(reply)

    def _ack(
        self, alarm_id: str | None, by: str | None, note: str | None
    ) -> payloads.AckReply | Awaitable[payloads.AckReply]:
        """The ack of ``fleet/ack`` and :meth:`ack`: checked, then the engine's step; its
        reply at once (an unknown alarm) or once committed."""
        alarm_id = alarm_id or ""
        usage = f"need id (1..{MAX_ALARM_ID_CHARS} chars) and by (up to {MAX_ACKED_BY_CHARS})"
        try:
            by = _text(by, "by", MAX_ACKED_BY_CHARS) or "unknown"
            note = _text(note, "note", MAX_ACK_NOTE_CHARS) or ""
        except _BadQueryError as exc:
            raise _BadQueryError(f"{usage}: {exc}") from None
        if not alarm_id or len(alarm_id) > MAX_ALARM_ID_CHARS:
            raise _BadQueryError(usage)
        try:
            acked = self._engine.ack(alarm_id, by, note=note)
        except UnknownAlarmError as exc:
            return payloads.AckReply(ok=False, error=str(exc))
        return self._ack_reply(acked, self._flush())

    async def _ack_reply(
        self, acked: payloads.AlarmEvent, committing: Awaitable[list[payloads.AlarmEvent]]
    ) -> payloads.AckReply:
        """The ack's reply, with its committed transition (its ``seq``), once published."""
        committed = await committing
        mine = [e for e in committed if e.id == acked.id and e.state == "acknowledged"]
        return payloads.AckReply(ok=True, alarm=mine[-1] if mine else acked)

    def _answer_forget(self, parameters: zenoh.Parameters) -> bytes | Awaitable[bytes]:
        """``fleet/forget?arm=<arm id>;by=<name>[;reason=<text>]``: a ForgetReply, ok or not;
        ``fleet/forget?offline;by=<name>[;reason=<text>]``: every arm offline now, at once
        (an operator undoes a flood of arms in one call, not one per arm).

        The clears are committed and published (as any clear, all of them in one group)
        before the reply; then the arms' publishers go. A clear the journal did not take
        makes the reply's ``warning``. The reply lists at most ``MAX_HISTORY_ROWS`` clears
        (``cleared_total``: all).
        """
        bulk = "offline" in parameters
        reply = self._forget(
            parameters.get("arm"), bulk, parameters.get("by"), parameters.get("reason")
        )
        return reply.encode() if isinstance(reply, payloads.ForgetReply) else _encoded(reply)

    def _forget(
        self, arm: str | None, bulk: bool, by: str | None, reason: str | None
    ) -> payloads.ForgetReply | Awaitable[payloads.ForgetReply]:
        """The forget of ``fleet/forget`` and :meth:`forget`: checked, then the engine's
        steps; its reply at once (an unknown arm) or once committed."""
        arm = arm or ""
        usage = (
            f"need arm (an arm id: 1..{MAX_ARM_ID_CHARS} of A-Z a-z 0-9 _ -) or offline "
            f"(every arm offline now), by (up to {MAX_ACKED_BY_CHARS} chars) and "
            f"optionally reason (up to {MAX_FORGET_REASON_CHARS})"
        )
        try:
            by = _text(by, "by", MAX_ACKED_BY_CHARS) or "unknown"
            reason = _text(reason, "reason", MAX_FORGET_REASON_CHARS) or ""
        except _BadQueryError as exc:
            raise _BadQueryError(f"{usage}: {exc}") from None
        if bulk == bool(arm) or (arm and not valid_arm_id(arm)):
            raise _BadQueryError(usage)
        self._flush()  # what the engine made before this belongs to the arm's last life
        targets = self._engine.offline_arms() if bulk else [arm]
        for target in targets:
            try:
                self._engine.forget(target, by=by, reason=reason)
            except UnknownArmError as exc:  # (a bulk forget's targets are known)
                return payloads.ForgetReply(ok=False, arm=arm, error=str(exc))
        return self._forget_reply(arm, targets, by, reason, self._flush())

    async def _forget_reply(
        self,
        arm: str,
        targets: list[str],
        by: str,
        reason: str,
        committing: Awaitable[list[payloads.AlarmEvent]],
    ) -> payloads.ForgetReply:
        """The forget's reply once its clears are committed and published; then the arms'
        publishers go."""
        cleared = await committing
        for target in targets:
            self._publisher.forget(target)
        _logger.info(
            "%s forgotten by %s (%s): %d alarm(s) cleared",
            f"arm {arm}" if arm else f"{len(targets)} offline arm(s)",
            by,
            reason or "-",
            len(cleared),
        )
        warning = None
        if any(not e.seq for e in cleared):
            warning = (
                "the journal did not take every clear: the arm's alarms come back from the "
                "journal after a restart of the fleet service"
            )
        return payloads.ForgetReply(
            ok=True,
            arm=arm,
            arms=targets,
            cleared=cleared[:MAX_HISTORY_ROWS],
            cleared_total=len(cleared),
            warning=warning,
        )

    def _answer_incident(self, parameters: zenoh.Parameters) -> Awaitable[bytes]:
        """``fleet/incident?id=<alarm id>``: the incident's MCAP file (at most
        ``MAX_INCIDENT_FILE_BYTES``), or an error reply saying its state and why."""
        alarm_id = parameters.get("id") or ""
        if not ALARM_ID.fullmatch(alarm_id):
            raise _BadQueryError("need id: an alarm id (1..128 of A-Z a-z 0-9 _ -)")
        assert self._incidents is not None
        if self._incident_fetches >= MAX_INCIDENT_FETCHES:
            raise _BadQueryError(f"busy: {MAX_INCIDENT_FETCHES} incident fetches at once; retry")
        known = self._incidents.tracked(alarm_id)
        return asyncio.ensure_future(self._fetch_incident(alarm_id, known))

    async def _fetch_incident(self, alarm_id: str, known: IncidentRow | None) -> bytes:
        """At most MAX_INCIDENT_FETCHES files in memory at once (a reader may ask often)."""
        self._incident_fetches += 1
        try:
            return await asyncio.to_thread(self._incident_file, alarm_id, known)
        finally:
            self._incident_fetches -= 1

    def _incident_file(self, alarm_id: str, known: IncidentRow | None) -> bytes:
        """On a thread: the file's bytes, or _BadQueryError with the incident's state."""
        assert self._incidents is not None
        row = known or self._incidents.stored(alarm_id)
        if row is None:
            raise _BadQueryError(f"alarm {alarm_id} has no incident")
        if row.state not in ("written", "partial") or row.path is None:
            raise _BadQueryError(f"incident of alarm {alarm_id} is {row.state}: {row.reason or ''}")
        try:
            with open(row.path, "rb") as stream:
                data = stream.read(MAX_INCIDENT_FILE_BYTES + 1)
        except OSError as exc:
            raise _BadQueryError(f"incident of alarm {alarm_id}: {exc.strerror}") from None
        if len(data) > MAX_INCIDENT_FILE_BYTES:
            raise _BadQueryError(f"incident of alarm {alarm_id} is over {MAX_INCIDENT_FILE_BYTES}")
        return _File(data)


def _float_parameter(parameters: zenoh.Parameters, name: str) -> float | None:
    """A finite number, or None when absent; NaN, Inf and 1e400 get an error reply (they
    compared false with everything: ``since=nan`` answered ``[]``, ``limit=nan`` nothing)."""
    text = parameters.get(name)
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        shown = text[:MAX_SHOWN_PARAMETER_CHARS]
        raise _BadQueryError(f"{name} must be a finite number, got {shown!r}")
    return value


def _limit_parameter(parameters: zenoh.Parameters) -> int:
    """``limit``: a whole number 1..MAX_HISTORY_ROWS (absent: MAX_HISTORY_ROWS). ``limit=0``
    is refused, not taken as 'no limit'."""
    value = _float_parameter(parameters, "limit")
    if value is None and parameters.get("limit") is None:
        return MAX_HISTORY_ROWS
    if value is None or value != int(value) or not 1 <= value <= MAX_HISTORY_ROWS:
        shown = (parameters.get("limit") or "")[:MAX_SHOWN_PARAMETER_CHARS]
        raise _BadQueryError(f"limit must be a whole number 1..{MAX_HISTORY_ROWS}, got {shown!r}")
    return int(value)


def _text(text: str | None, name: str, max_chars: int) -> str | None:
    """A name or reason a person typed (parameter or argument ``name``): printable, at most
    ``max_chars``; else refused.

    It is journaled, published and shown by the tools: a control character (an ANSI escape
    sequence in ``by``) would reach every operator's terminal as is.
    """
    if not text:
        return None
    if len(text) > max_chars:
        raise _BadQueryError(f"{name} must be at most {max_chars} characters")
    if not text.isprintable():
        raise _BadQueryError(f"{name} must be printable text, without control characters")
    return text


def _last_change(alarm: payloads.AlarmEvent) -> float:
    return max(t for t in (alarm.raised_at, alarm.acked_at, alarm.cleared_at) if t is not None)


async def _encoded(reply: Awaitable[payloads.AckReply | payloads.ForgetReply]) -> bytes:
    return (await reply).encode()


def _json_list(items: list[Any]) -> bytes:
    return b"[" + b",".join(item.encode() for item in items) + b"]"

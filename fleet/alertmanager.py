"""Alarm transitions to Alertmanager (v2 API, ``POST /api/v2/alerts``).

    update(event) / resync(active) / set_offline(arm, offline)     (any thread, never block)
        -> one entry per alarm id (the latest state wins), dirty until delivered
    run():  deliver loop   batches dirty entries into POSTs; re-sends every firing alert
                           every ``resend_interval_s``; capped exponential back-off on failure
            probe loop     ``GET /api/v2/status`` every ``probe_interval_s``: Alertmanager
                           back after an outage, or restarted (its ``uptime`` changed), gets
                           every firing alert again at once (it keeps alerts only in memory)

A firing alert is sent with ``endsAt = now + ENDS_AT_RESENDS x resend_interval_s``: while the
fleet service runs it is re-sent long before that, and if the service dies Alertmanager
resolves its alerts by itself. A cleared alarm is sent with ``endsAt = cleared_at``.

Bounds: at most ``queue_limit`` alarms are tracked (firing, plus cleared ones not yet
delivered); the table holds each alarm's state, not its history. A firing alarm once tracked
is never dropped for a newer one: dropping it would stop its re-sends and Alertmanager would
resolve, by its ``endsAt``, an alarm the fleet still holds. When a new alarm arrives at the
limit, in this order (``dropped_total`` counts what goes):

1. a resolution of an alarm the notifier does not track (Alertmanager never had it from us)
   is dropped;
2. else the oldest pending resolution is dropped (Alertmanager resolves it by its ``endsAt``);
3. else the new firing alarm waits, up to ``queue_limit`` of them (the newest of a flood is
   dropped beyond that), and is tracked, oldest first, as soon as there is room.

A cleared alarm is final: later firing states of the same id (late or replayed) are ignored
(``ignored_total``), so a resolution is never lost to them.

Every exchange with Alertmanager has one deadline, ``timeout_s``, for all of it (connect,
send, every byte of the answer): an answer trickling at a byte a second is a failure after
``timeout_s``, not a stall. Answers are streamed, uncompressed (``accept-encoding:
identity``), and read up to ``MAX_ANSWER_BYTES``: a POST's answer is cut there (only its
status counts), a status answer over it fails the probe.

Labels are the alert's identity in Alertmanager and never change while an alarm lives; if
one does (a severity change), the old label set is resolved and the new one fires. What an
alert says (labels, annotations) is ``fleet.alerts``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Final

import httpx
import orjson

from armada.contract.payloads import AlarmEvent
from fleet.alerts import (  # what an alert says; its names importable from here as before
    ALERT_NAMES,
    ANNOTATION_MAX_CHARS,
    HELD_LABEL,
    alert_annotations,
    alert_labels,
    encode_alerts,
    iso_time,
)

__all__ = [
    "ALERTS_PATH",
    "ALERT_NAMES",
    "ANNOTATION_MAX_CHARS",
    "ENDS_AT_RESENDS",
    "HELD_LABEL",
    "MAX_ANSWER_BYTES",
    "RETIRED_MAX",
    "STATUS_PATH",
    "AlertmanagerHealth",
    "AlertmanagerNotifier",
    "alert_annotations",
    "alert_labels",
]

_logger = logging.getLogger(__name__)

#: A firing alert's ``endsAt`` is this many resend intervals ahead.
ENDS_AT_RESENDS: Final = 3
#: Label sets of one alarm waiting to be resolved after its labels changed.
RETIRED_MAX: Final = 4
#: Bound of the part of an answer read (bytes): Alertmanager's status answer, its largest,
#: is its config (a few KB to some hundred KB); a POST's answer is empty or an error line.
MAX_ANSWER_BYTES: Final = 1024 * 1024
#: Characters of an error answer kept for the log.
ERROR_TEXT_CHARS: Final = 200
ALERTS_PATH: Final = "/api/v2/alerts"
STATUS_PATH: Final = "/api/v2/status"


@dataclass(frozen=True)
class AlertmanagerHealth:
    """A snapshot of the notifier's state (read at scrape time)."""

    #: the last probe answered and no delivery failed since
    up: bool = False
    #: wall-clock time of the last successful POST
    last_success_ts: float | None = None
    #: alerts delivered (one per alert in each successful POST)
    sent_total: int = 0
    #: failed POST attempts (connection error, timeout, non-2xx other than 400)
    failed_total: int = 0
    #: alarms waiting for delivery
    queued: int = 0
    #: alarms tracked: firing, plus cleared ones not yet delivered (bounded by queue_limit)
    tracked: int = 0
    #: alarms dropped because the queue was full
    dropped_total: int = 0
    #: new firing alarms waiting for room in the full queue (not yet sent)
    waiting: int = 0
    #: updates merged into an undelivered state of the same alarm
    coalesced_total: int = 0
    #: firing states of an alarm already cleared (late or replayed), ignored
    ignored_total: int = 0
    #: POSTs answered 400 (Alertmanager keeps the valid alerts of the batch)
    rejected_total: int = 0
    #: Alertmanager restarts seen by the probe (its uptime changed)
    restarts_seen_total: int = 0
    #: status probes that failed (no answer within timeout_s, not 2xx, over MAX_ANSWER_BYTES,
    #: not JSON)
    probe_failed_total: int = 0


@dataclass
class _Entry:
    event: AlarmEvent
    labels: dict[str, str]
    version: int = 0
    #: its labels went out in a POST (delivered, or in flight): Alertmanager may have them,
    #: so a label change must resolve them (a change during the POST included)
    sent: bool = False
    #: (labels, startsAt, endsAt) of label sets this alarm had before, to resolve
    retired: list[tuple[dict[str, str], float, float]] = field(default_factory=list)


@dataclass(frozen=True)
class _Item:
    alarm_id: str
    version: int
    event: AlarmEvent
    labels: dict[str, str]
    retired: tuple[tuple[dict[str, str], float, float], ...]
    held: bool


class AlertmanagerNotifier:
    """Keeps Alertmanager's view of the fleet's alarms right, whatever Alertmanager does."""

    def __init__(
        self,
        *,
        url: str,
        fleet_id: str,
        key_prefix: str = "",
        resend_interval_s: float = 60.0,
        timeout_s: float = 5.0,
        queue_limit: int = 10000,
        clock: Callable[[], float] = time.time,
        probe_interval_s: float = 5.0,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 10.0,
        max_batch: int = 1000,
        final_flush_s: float = 2.0,
    ) -> None:
        if resend_interval_s <= 0 or timeout_s <= 0 or probe_interval_s <= 0:
            raise ValueError("resend_interval_s, timeout_s and probe_interval_s must be > 0")
        if queue_limit < 1 or max_batch < 1:
            raise ValueError("queue_limit and max_batch must be >= 1")
        base = url.rstrip("/")
        self._alerts_url = base + ALERTS_PATH
        self._status_url = base + STATUS_PATH
        self._fleet_id = fleet_id
        self._key_prefix = key_prefix
        self._resend_interval_s = resend_interval_s
        self._timeout_s = timeout_s
        self._queue_limit = queue_limit
        self._clock = clock
        self._probe_interval_s = probe_interval_s
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._max_batch = max_batch
        self._final_flush_s = final_flush_s

        self._lock = threading.Lock()
        self._firing: OrderedDict[str, _Entry] = OrderedDict()
        self._resolving: OrderedDict[str, _Entry] = OrderedDict()
        #: ids of cleared alarms (their later firing states are ignored), bounded
        self._cleared_ids: OrderedDict[str, None] = OrderedDict()
        #: new firing alarms refused room in the full table, oldest first (bounded)
        self._waiting: OrderedDict[str, AlarmEvent] = OrderedDict()
        self._dirty: dict[str, None] = {}
        self._offline: set[str] = set()
        self._counts: dict[str, int] = dict.fromkeys(
            (
                "sent",
                "failed",
                "dropped",
                "coalesced",
                "ignored",
                "rejected",
                "restarts",
                "probe_failed",
            ),
            0,
        )
        self._last_success_ts: float | None = None
        self._probe_ok = False
        self._delivery_failing = False
        self._up = False
        self._dropping = False
        self._rejecting = False
        self._am_uptime: str | None = None

        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake_pending = False
        self._changed: asyncio.Event | None = None
        self._recovered: asyncio.Event | None = None

    # --- inputs (any thread) ----------------------------------------------------------

    def update(self, event: AlarmEvent) -> None:
        """Queue the alarm's new state; never blocks (a short lock), never raises.

        An ``arm_offline`` alarm also sets whether its arm is offline (``set_offline``):
        raised or acknowledged, the arm's other alerts are held; cleared, they are not.
        """
        try:
            with self._lock:
                changed = self._apply(event)
        except Exception:  # a bug here must not reach the caller's data path
            _logger.exception("alertmanager: cannot queue alarm %s", event.id)
            return
        if changed:
            self._wake()
        if event.kind == "arm_offline":
            self.set_offline(event.arm, event.state != "cleared")

    def resync(self, active: Iterable[AlarmEvent]) -> None:
        """The alarms active at start (from the journal): sent as firing at once."""
        for event in active:
            self.update(event)

    def set_offline(self, arm: str, offline: bool) -> None:
        """While offline, the arm's other alerts are held: still firing, annotated ``held``.

        Alertmanager inhibits them through the ``ArmadaArmOffline`` alert and the static
        ``held_while_offline`` label; this only refreshes their annotations.
        """
        with self._lock:
            if (arm in self._offline) == offline:
                return
            if offline:
                self._offline.add(arm)
            else:
                self._offline.discard(arm)
            for alarm_id, entry in self._firing.items():
                if entry.event.arm == arm:
                    self._dirty[alarm_id] = None
        self._wake()

    @property
    def health(self) -> AlertmanagerHealth:
        with self._lock:
            c = self._counts
            return AlertmanagerHealth(
                up=self._up,
                last_success_ts=self._last_success_ts,
                sent_total=c["sent"],
                failed_total=c["failed"],
                queued=len(self._dirty),
                tracked=len(self._firing) + len(self._resolving),
                dropped_total=c["dropped"],
                waiting=len(self._waiting),
                coalesced_total=c["coalesced"],
                ignored_total=c["ignored"],
                rejected_total=c["rejected"],
                restarts_seen_total=c["restarts"],
                probe_failed_total=c["probe_failed"],
            )

    def tracked(self) -> list[AlarmEvent]:
        """The latest state of every alarm tracked (firing, and cleared not yet delivered)."""
        with self._lock:
            return [e.event for e in (*self._firing.values(), *self._resolving.values())]

    def _apply(self, event: AlarmEvent) -> bool:
        """Merge one state into the table (lock held); False when nothing changed."""
        alarm_id = event.id
        cleared = event.state == "cleared"
        if not cleared and alarm_id in self._cleared_ids:
            self._counts["ignored"] += 1
            return False
        if alarm_id in self._waiting:  # never sent: its latest state waits, a clear ends it
            self._counts["coalesced"] += 1
            if cleared:
                del self._waiting[alarm_id]
                self._remember_cleared(alarm_id)
            else:
                self._waiting[alarm_id] = event
            return False
        entry = self._firing.pop(alarm_id, None) or self._resolving.pop(alarm_id, None)
        if entry is None and not self._make_room(alarm_id, event):
            return False
        labels = alert_labels(event, self._fleet_id, self._key_prefix)
        if entry is None:
            entry = _Entry(event=event, labels=labels)
        else:
            if alarm_id in self._dirty:
                self._counts["coalesced"] += 1
            if labels != entry.labels and entry.sent:
                ended = event.cleared_at if event.cleared_at is not None else self._clock()
                entry.retired.append((entry.labels, entry.event.raised_at, ended))
                del entry.retired[:-RETIRED_MAX]
                entry.sent = False
            entry.event, entry.labels = event, labels
            entry.version += 1
        if cleared:
            self._resolving[alarm_id] = entry
            self._remember_cleared(alarm_id)
        else:
            self._firing[alarm_id] = entry
        self._dirty[alarm_id] = None
        return True

    def _remember_cleared(self, alarm_id: str) -> None:
        self._cleared_ids[alarm_id] = None
        self._cleared_ids.move_to_end(alarm_id)
        while len(self._cleared_ids) > self._queue_limit:
            self._cleared_ids.popitem(last=False)

    def _make_room(self, alarm_id: str, event: AlarmEvent) -> bool:
        """Room for a new alarm in the table (lock held), by the module's drop order.

        False when the new alarm is not tracked: an untracked resolution is dropped, a
        firing alarm waits (or, with the waiting room full too, is dropped).
        """
        if len(self._firing) + len(self._resolving) < self._queue_limit:
            return True
        if event.state == "cleared":
            self._remember_cleared(alarm_id)
            self._drop("a resolution of an alarm not tracked")
            return False
        if self._resolving:
            dropped_id, _ = self._resolving.popitem(last=False)
            self._dirty.pop(dropped_id, None)
            self._drop("the oldest pending resolution")
            return True
        if len(self._waiting) < self._queue_limit:
            self._waiting[alarm_id] = event
            self._full("new firing alarms wait")
        else:
            self._drop("the newest firing alarm (the waiting room is full too)")
        return False

    def _drop(self, what: str) -> None:
        self._counts["dropped"] += 1
        self._full(f"dropping {what}")

    def _full(self, what: str) -> None:
        if not self._dropping:
            self._dropping = True
            _logger.warning(
                "alertmanager: queue full (%d alarms): %s; tracked firing alarms are kept",
                self._queue_limit,
                what,
            )

    def _admit_waiting(self) -> None:
        """Track waiting alarms, oldest first, while there is room (lock held)."""
        while self._waiting and len(self._firing) + len(self._resolving) < self._queue_limit:
            alarm_id, event = self._waiting.popitem(last=False)
            labels = alert_labels(event, self._fleet_id, self._key_prefix)
            self._firing[alarm_id] = _Entry(event=event, labels=labels)
            self._dirty[alarm_id] = None
        room = len(self._firing) + len(self._resolving) < self._queue_limit
        if self._dropping and not self._waiting and room:
            self._dropping = False
            _logger.info("alertmanager: queue has room again")

    def _wake(self) -> None:
        with self._lock:
            loop = self._loop
            if loop is None or self._wake_pending:
                return
            self._wake_pending = True
        with contextlib.suppress(RuntimeError):  # the loop closed under us
            loop.call_soon_threadsafe(self._woken)

    def _woken(self) -> None:
        with self._lock:
            self._wake_pending = False
        if self._changed is not None:
            self._changed.set()

    # --- the loops ----------------------------------------------------------------------

    async def run(self) -> None:
        """Deliver and re-send until cancelled; on cancel, one bounded last delivery."""
        self._changed, self._recovered = asyncio.Event(), asyncio.Event()
        with self._lock:
            self._loop = asyncio.get_running_loop()
            self._wake_pending = False
            if self._dirty:
                self._changed.set()
        timeout = httpx.Timeout(self._timeout_s)
        try:
            async with (
                httpx.AsyncClient(timeout=timeout, trust_env=False) as client,
                asyncio.TaskGroup() as tasks,
            ):
                name = f"alertmanager[{self._fleet_id}]"
                tasks.create_task(self._deliver_loop(client), name=f"{name}.deliver")
                tasks.create_task(self._probe_loop(client), name=f"{name}.probe")
        finally:
            with self._lock:
                self._loop = None

    async def _deliver_loop(self, client: httpx.AsyncClient) -> None:
        assert self._changed is not None and self._recovered is not None
        loop = asyncio.get_running_loop()
        next_resend = loop.time() + self._resend_interval_s
        backoff_s = self._backoff_initial_s
        try:
            while True:
                if loop.time() >= next_resend:
                    self._mark_firing_dirty()
                    next_resend = loop.time() + self._resend_interval_s
                # Both wake-ups are consumed here: the batch below sees what they announced.
                self._changed.clear()
                self._recovered.clear()
                items = self._take_batch()
                if not items:
                    await _wait_any((self._changed, self._recovered), next_resend - loop.time())
                    continue
                delivered = await self._post(client, items)
                del items  # the table holds the latest states; a batch is not kept waiting
                if delivered:
                    backoff_s = self._backoff_initial_s
                    continue
                delay_s = backoff_s * random.uniform(0.8, 1.0)
                backoff_s = min(backoff_s * 2, self._backoff_max_s)
                await _wait_any((self._recovered,), delay_s)
        except asyncio.CancelledError:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._flush(client), self._final_flush_s)
            raise

    async def _flush(self, client: httpx.AsyncClient) -> None:
        """Deliver what is dirty, batch after batch, until done or a POST fails."""
        while items := self._take_batch():
            if not await self._post(client, items):
                return

    async def _probe_loop(self, client: httpx.AsyncClient) -> None:
        while True:
            await self._probe(client)
            await asyncio.sleep(self._probe_interval_s)

    async def _probe(self, client: httpx.AsyncClient) -> None:
        try:
            status, body, complete = await self._exchange(client, "GET", self._status_url)
            if not 200 <= status < 300:
                raise _AnswerError(f"HTTP {status}")
            if not complete:
                raise _AnswerError(f"answer over {MAX_ANSWER_BYTES} bytes")
            uptime = str(orjson.loads(body).get("uptime", ""))
        except (_AnswerError, httpx.HTTPError, TimeoutError, ValueError, AttributeError) as exc:
            with self._lock:
                self._counts["probe_failed"] += 1
                self._probe_ok = False
                self._set_up(f"status probe failed: {_reason(exc, self._timeout_s)}")
            return
        with self._lock:
            restarted = self._am_uptime is not None and uptime != self._am_uptime
            back = not self._probe_ok
            self._am_uptime, self._probe_ok = uptime, True
            if restarted:
                self._counts["restarts"] += 1
            if restarted or back:
                self._mark_firing_dirty_locked()
            self._set_up("")
        if restarted:
            _logger.info("alertmanager: restarted (up since %s), re-sending every alert", uptime)
        if (restarted or back) and self._recovered is not None and self._changed is not None:
            self._recovered.set()
            self._changed.set()

    def _mark_firing_dirty(self) -> None:
        with self._lock:
            self._mark_firing_dirty_locked()

    def _mark_firing_dirty_locked(self) -> None:
        for alarm_id in self._firing:
            self._dirty[alarm_id] = None

    def _take_batch(self) -> list[_Item]:
        with self._lock:
            items: list[_Item] = []
            for alarm_id in self._dirty:
                entry = self._firing.get(alarm_id) or self._resolving[alarm_id]
                event = entry.event
                held = event.held or (event.kind != "arm_offline" and event.arm in self._offline)
                retired = tuple(entry.retired)
                entry.sent = True
                items.append(
                    _Item(alarm_id, entry.version, entry.event, entry.labels, retired, held)
                )
                if len(items) >= self._max_batch:
                    break
            return items

    # --- one delivery ---------------------------------------------------------------------

    async def _post(self, client: httpx.AsyncClient, items: list[_Item]) -> bool:
        alerts = self._alerts_body(items)
        try:
            status, body, _complete = await self._exchange(
                client, "POST", self._alerts_url, encode_alerts(alerts)
            )
        except (httpx.HTTPError, TimeoutError) as exc:
            self._failed(_reason(exc, self._timeout_s), unreachable=True)
            return False
        text = body[:ERROR_TEXT_CHARS].decode(errors="replace")
        if status == httpx.codes.BAD_REQUEST:
            # Alertmanager stores the valid alerts of the batch and names the invalid ones:
            # sending them again would not help.
            self._rejected(text)
        elif not 200 <= status < 300:
            self._failed(f"HTTP {status}: {text}", unreachable=False)
            return False
        self._delivered(items, sent=len(alerts))
        return True

    async def _exchange(
        self, client: httpx.AsyncClient, method: str, url: str, content: bytes | None = None
    ) -> tuple[int, bytes, bool]:
        """One request under one deadline for all of it: (status, body, complete).

        The answer is streamed raw (we ask for no compression, so nothing is inflated) and
        read up to ``MAX_ANSWER_BYTES``; ``complete`` is False when it was cut there (the
        connection is then closed, not drained). TimeoutError after ``timeout_s``, however
        slowly the bytes come.
        """
        headers = {"accept-encoding": "identity"}
        if content is not None:
            headers["content-type"] = "application/json"
        async with asyncio.timeout(self._timeout_s):
            request = client.build_request(method, url, content=content, headers=headers)
            reply = await client.send(request, stream=True)
            try:
                body = bytearray()
                async for chunk in reply.aiter_raw():
                    body += chunk
                    if len(body) > MAX_ANSWER_BYTES:
                        return reply.status_code, bytes(body[:MAX_ANSWER_BYTES]), False
                return reply.status_code, bytes(body), True
            finally:
                await reply.aclose()

    def _alerts_body(self, items: list[_Item]) -> list[dict[str, Any]]:
        ends_firing = self._clock() + ENDS_AT_RESENDS * self._resend_interval_s
        alerts: list[dict[str, Any]] = []
        for item in items:
            event = item.event
            ends_at = event.cleared_at if event.state == "cleared" else ends_firing
            notes = alert_annotations(event, held=item.held)
            alerts.append(
                {
                    "labels": item.labels,
                    "annotations": notes,
                    "startsAt": iso_time(event.raised_at),
                    "endsAt": iso_time(ends_at if ends_at is not None else self._clock()),
                }
            )
            alerts.extend(
                {
                    "labels": labels,
                    "annotations": notes,
                    "startsAt": iso_time(starts),
                    "endsAt": iso_time(ends),
                }
                for labels, starts, ends in item.retired
            )
        return alerts

    def _delivered(self, items: list[_Item], *, sent: int) -> None:
        with self._lock:
            for item in items:
                entry = self._firing.get(item.alarm_id) or self._resolving.get(item.alarm_id)
                if entry is None or entry.version != item.version:
                    continue  # changed (or dropped) while the POST was in flight
                self._dirty.pop(item.alarm_id, None)
                del entry.retired[: len(item.retired)]
                if entry.event.state == "cleared":
                    del self._resolving[item.alarm_id]
            self._admit_waiting()
            self._counts["sent"] += sent
            self._last_success_ts = self._clock()
            self._delivery_failing = False
            self._probe_ok = True
            self._rejecting = False
            self._set_up("")

    def _failed(self, reason: str, *, unreachable: bool) -> None:
        with self._lock:
            self._counts["failed"] += 1
            self._delivery_failing = True
            if unreachable:  # the probe's next answer is then a recovery: re-send everything
                self._probe_ok = False
            self._set_up(f"cannot deliver to {self._alerts_url}: {reason}")

    def _rejected(self, reason: str) -> None:
        with self._lock:
            self._counts["rejected"] += 1
            first = not self._rejecting
            self._rejecting = True
        if first:
            _logger.warning("alertmanager: rejected some alerts of a batch: %s", reason)

    def _set_up(self, reason: str) -> None:
        """Recompute ``up`` (lock held); log once per change."""
        up = self._probe_ok and not self._delivery_failing
        if up == self._up:
            return
        self._up = up
        if up:
            _logger.info("alertmanager: reachable at %s", self._alerts_url)
        else:
            _logger.warning("alertmanager: down (%s); alerts queue until it is back", reason)


class _AnswerError(Exception):
    """Alertmanager's answer is not one the notifier can use."""


def _reason(exc: BaseException, timeout_s: float) -> str:
    if isinstance(exc, TimeoutError):
        return f"no complete answer within {timeout_s:g} s"
    if isinstance(exc, _AnswerError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


async def _wait_any(events: Iterable[asyncio.Event], timeout_s: float) -> None:
    """Until one of the events is set, or ``timeout_s`` passed."""
    waits = [asyncio.ensure_future(event.wait()) for event in events]
    try:
        await asyncio.wait(waits, timeout=max(timeout_s, 0.0), return_when=asyncio.FIRST_COMPLETED)
    finally:
        for wait in waits:
            wait.cancel()

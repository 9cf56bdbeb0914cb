"""The console's pages and routes (aiohttp, Jinja2 templates rendered on the server).

    GET  /                          fleet: one row per arm, worst first; ?site= &state= &sort=
    GET  /alarms                    active alarms (?arm= &kind= &site= &sort=) and the
                                    journal's history (?since= &until= &before= &limit=)
    GET  /alarms/{arm}/{id}         one alarm: timeline, vendor text, meaning; ack form
    POST /alarms/{arm}/{id}/ack     operators only: csrf, note
    GET  /arms/{arm}                one arm: push link, joints with trend, alarms; forget
    POST /arms/{arm}/forget         operators only: csrf, reason
    GET  /events                    server-sent events: which arms changed
    GET  /static/...                htmx, the page script and style (vendored)

Every parameter is checked (unknown, repeated, too long or malformed: 400 and nothing
done); an unknown arm or alarm is 404. Pages render from a snapshot taken on the loop
(a few list copies) on the console's one render thread; journal reads run on the reader's
own thread.

Why one render thread, and one render per page and change: a render holds the GIL, and a
thread that holds it keeps the loop (the alarm path) waiting up to the interpreter's
switch interval (5 ms) each time the loop wants it back. Screens told of the same change
ask for the same page at about the same time; those that came while the first render ran
missed the page cache and rendered it again, on the default executor's threads side by
side (a profile of the service with 10 consoles saw renders on six of them). Now requests
for a page (identity and URL) that is being rendered for the same state wait for that
render, and renders run one at a time on a thread of their own, so the loop waits for at
most one (docs/benchmarks.md, "Where the time goes with consoles open": the renders were
about 2 a second for 10 screens before, 15-20 % fewer now; what 10 screens cost the loop is
mostly serving their requests).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Coroutine, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final, TypeVar

import jinja2
import orjson
from aiohttp import web

from armada.contract import payloads
from armada.contract.payloads import AlarmEvent, ArmSummary
from armada.contract.protocol.meanings import LIST_VERSION, meaning
from fleet.config import valid_arm_id
from fleet.console.auth import REALM, Guard, Identity
from fleet.console.journal_reader import (
    MAX_PAGE_ROWS,
    HistoryQuery,
    JournalReader,
)
from fleet.console.live import COALESCE_S, MIN_NOTICE_INTERVAL_S, LiveState
from fleet.errors import JournalReadError, LoginsRefusedError

_logger = logging.getLogger(__name__)

HERE: Final = Path(__file__).parent
#: A query parameter's value is at most this long (an arm id is 64, a time 32).
MAX_PARAMETER_CHARS: Final = 128
#: A POST body at most (a note is MAX_NOTE_CHARS; a megabyte is refused with 413).
MAX_BODY_BYTES: Final = 8 * 1024
#: An acknowledgement's note and a forget's reason (as ``armada forget --reason``).
MAX_NOTE_CHARS: Final = 256
#: An event stream's keep-alive comment (a dead browser is noticed within this).
KEEPALIVE_S: Final = 15.0
#: The browser retries a dropped event stream after this long.
RETRY_MS: Final = 1000
#: A fleet or alarms page rendered for one identity and URL is served again, without a new
#: render, while nothing changed and it is younger than this (ten wall screens refreshing on
#: the same notice cost one render), and at most this many pages are kept.
PAGE_CACHE_S: Final = 1.0
PAGE_CACHE_ENTRIES: Final = 64
ALARM_KINDS: Final = frozenset(payloads.AlarmKind.__args__)  # type: ignore[attr-defined]
PUSH_STATES: Final = frozenset(payloads.PushState.__args__)  # type: ignore[attr-defined]
FLEET_STATES: Final = frozenset({"online", "offline", "alarmed", "quiet", *PUSH_STATES})
SEVERITY_RANK: Final = {"critical": 2, "warning": 1}

#: (alarm id, by, note) -> the reply, as fleet/ack; ValueError when an argument is refused
Ack = Callable[[str, str, str], Coroutine[Any, Any, payloads.AckReply]]
#: (arm, by, reason) -> the reply, as fleet/forget?arm=; ValueError likewise
Forget = Callable[[str, str, str], Coroutine[Any, Any, payloads.ForgetReply]]
_PageKey = tuple[str | None, bool, str]
_Reply = TypeVar("_Reply", payloads.AckReply, payloads.ForgetReply)
Joints = Callable[[str], Awaitable[payloads.Joints | None]]


@dataclass(frozen=True)
class Sources:
    """What the console reads, given by the fleet service (fleet/service.py)."""

    fleet_id: str
    key_prefix: str
    #: the engine's arms and active alarms, as now (called on the loop)
    arms: Callable[[], list[ArmSummary]]
    active: Callable[[], list[AlarmEvent]]
    #: ack / forget through the service's own handlers (FleetQueries.ack, .forget: the
    #: checks and steps of fleet/ack, fleet/forget)
    ack: Ack
    forget: Forget
    #: the arm's latest joints sample from its gateway, or None
    joints: Joints


@dataclass(frozen=True)
class _AlarmsQuery:
    """The alarms page's parameters, checked."""

    arm: str | None
    kind: str | None
    sort: str
    site: str | None
    since: float | None
    until: float | None
    before: int | None
    limit: int
    shown_since: str
    shown_until: str


class _BadParameterError(web.HTTPBadRequest):
    def __init__(self, message: str) -> None:
        super().__init__(text=f"400 bad request: {message}\n")


def build_app(pages: Pages) -> web.Application:
    app = web.Application(client_max_size=MAX_BODY_BYTES, middlewares=[_security_headers])
    app.router.add_get("/", pages.fleet)
    app.router.add_get("/alarms", pages.alarms)
    app.router.add_get("/alarms/{arm}/{alarm_id}", pages.alarm)
    app.router.add_post("/alarms/{arm}/{alarm_id}/ack", pages.ack)
    app.router.add_get("/arms/{arm}", pages.arm)
    app.router.add_post("/arms/{arm}/forget", pages.forget)
    app.router.add_get("/events", pages.events)
    app.router.add_static("/static", HERE / "static", append_version=False)
    return app


@web.middleware
async def _security_headers(
    request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
) -> web.StreamResponse:
    response = await handler(request)
    response.headers.setdefault("X-Frame-Options", "DENY")
    response.headers.setdefault("X-Content-Type-Options", "nosniff")
    response.headers.setdefault("Referrer-Policy", "same-origin")
    response.headers.setdefault(
        "Content-Security-Policy",
        "default-src 'self'; img-src 'self' data:; style-src 'self'; frame-ancestors 'none'",
    )
    return response


class Pages:
    """The route handlers."""

    def __init__(
        self, sources: Sources, live: LiveState, guard: Guard, reader: JournalReader
    ) -> None:
        self._sources = sources
        self._live = live
        self._guard = guard
        self._reader = reader
        self._templates = jinja2.Environment(
            loader=jinja2.FileSystemLoader(HERE / "templates"),
            autoescape=True,
            undefined=jinja2.StrictUndefined,
            trim_blocks=True,
            lstrip_blocks=True,
            auto_reload=False,  # shipped files: no stat of each template per page
        )
        self._templates.filters["when"] = _when
        self._templates.filters["ago"] = _ago
        self._templates.filters["number"] = _number
        self._templates.globals["site"] = sources.key_prefix or "default"
        #: (identity, operator, URL) -> (live changes, monotonic time, page)
        self._pages: OrderedDict[_PageKey, tuple[int, float, str]] = OrderedDict()
        #: pages being built: (identity, operator, URL) -> (live changes, the build); at most
        #: one entry per request in progress (an entry goes when its build ends)
        self._building: dict[_PageKey, tuple[int, asyncio.Future[str]]] = {}
        #: the one thread pages render on (see the module's docstring)
        self._render_thread = ThreadPoolExecutor(1, thread_name_prefix="armada-console-render")
        #: pages rendered since the start
        self.renders = 0
        #: the service's loop, where its state is read and its commands run (None: this one)
        self.service_loop: asyncio.AbstractEventLoop | None = None

    def close(self) -> None:
        self._render_thread.shutdown(wait=False, cancel_futures=True)

    # --- pages --------------------------------------------------------------------------

    async def fleet(self, request: web.Request) -> web.StreamResponse:
        identity = await self._who(request)
        query = _parameters(request, {"site", "state", "sort"})
        state = _choice(query, "state", FLEET_STATES)
        sort = _choice(query, "sort", {"worst", "name", "seen"}) or "worst"
        site = query.get("site") or None
        return await self._shared(
            request, identity, lambda: self._fleet(identity, state, sort, site)
        )

    async def _fleet(
        self, identity: Identity, state: str | None, sort: str, site: str | None
    ) -> str:
        arms, active = await self._state()
        rows = fleet_rows(arms, active, self._live, site=site, mine=self._site, state=state)
        rows = sort_rows(rows, sort)
        return await self._render(
            "fleet.html",
            identity,
            rows=rows,
            total=len(arms),
            state=state or "",
            sort=sort,
            site_filter=site or "",
            states=sorted(FLEET_STATES),
            live_key="fleet",
        )

    async def alarms(self, request: web.Request) -> web.StreamResponse:
        identity = await self._who(request)
        query = _parameters(
            request, {"arm", "kind", "site", "sort", "since", "until", "before", "limit"}
        )
        asked = _AlarmsQuery(
            arm=_arm_parameter(query),
            kind=_choice(query, "kind", ALARM_KINDS),
            sort=_choice(query, "sort", {"severity", "time"}) or "severity",
            site=query.get("site") or None,
            since=_time(query, "since"),
            until=_time(query, "until"),
            before=_whole(query, "before", 1, 2**62),
            limit=_whole(query, "limit", 1, MAX_PAGE_ROWS) or 50,
            shown_since=query.get("since", ""),
            shown_until=query.get("until", ""),
        )
        return await self._shared(request, identity, lambda: self._alarms(identity, asked))

    async def _alarms(self, identity: Identity, asked: _AlarmsQuery) -> str:
        arm, kind, sort, site = asked.arm, asked.kind, asked.sort, asked.site
        since, until, before, limit = asked.since, asked.until, asked.before, asked.limit
        active = [
            a
            for a in (await self._state())[1]
            if (arm is None or a.arm == arm)
            and (kind is None or a.kind == kind)
            and (site is None or site == self._site)
        ]
        active = sort_alarms(active, sort)
        history: list[AlarmEvent] = []
        history_error = None
        if site is None or site == self._site:
            try:
                history = await self._reader.history(
                    HistoryQuery(arm, kind, since, until, before, limit)
                )
            except JournalReadError as exc:
                history_error = str(exc)
        more = history[-1].seq if len(history) == limit and history else None
        return await self._render(
            "alarms.html",
            identity,
            active=active,
            history=history,
            history_error=history_error,
            more=more,
            filters={"arm": arm or "", "kind": kind or "", "site": site or "", "sort": sort},
            range={"since": asked.shown_since, "until": asked.shown_until},
            limit=limit,
            kinds=sorted(ALARM_KINDS),
            live_key="alarms",
        )

    async def alarm(self, request: web.Request) -> web.StreamResponse:
        identity = await self._who(request)
        _parameters(request, {"done"})
        arm, alarm_id = _arm_path(request), _alarm_path(request)
        current = next(
            (a for a in (await self._state())[1] if a.id == alarm_id and a.arm == arm), None
        )
        try:
            timeline = await self._reader.timeline(arm, alarm_id)
        except JournalReadError as exc:
            raise web.HTTPServiceUnavailable(text=f"503: {exc}\n") from exc
        latest = current or (timeline[-1] if timeline else None)
        if latest is None:
            raise web.HTTPNotFound(text=f"404: arm {arm} has no alarm {alarm_id}\n")
        source = str((latest.detail or {}).get("source", "arm"))
        means = (
            meaning(source, latest.code) if latest.kind in ("arm_error", "joint_error") else None
        )
        page = await self._render(
            "alarm.html",
            identity,
            alarm=latest,
            active=current is not None,
            timeline=timeline,
            meaning=means,
            list_version=LIST_VERSION,
            done=request.query.get("done", ""),
            live_key=f"arm:{arm}",
        )
        return _page(page)

    async def arm(self, request: web.Request) -> web.StreamResponse:
        identity = await self._who(request)
        _parameters(request, {"done"})
        arm = _arm_path(request)
        arms, everything = await self._state()
        summary = next((a for a in arms if a.arm == arm), None)
        if summary is None:
            raise web.HTTPNotFound(text=f"404: no arm {arm} is watched\n")
        active = sort_alarms([a for a in everything if a.arm == arm], "severity")
        live = self._live.arm(arm)
        joints = await self._sources.joints(arm)
        try:
            recent = await self._reader.history(HistoryQuery(arm=arm, limit=20))
        except JournalReadError:
            recent = []
        trend = live.trend if live is not None else ()
        page = await self._render(
            "arm.html",
            identity,
            arm=summary,
            link=live.link if live is not None else None,
            joints=joint_rows(joints, list(trend)),
            active=active,
            recent=recent,
            done=request.query.get("done", ""),
            live_key=f"arm:{arm}",
        )
        return _page(page)

    # --- actions ------------------------------------------------------------------------

    async def ack(self, request: web.Request) -> web.StreamResponse:
        arm, alarm_id = _arm_path(request), _alarm_path(request)
        identity, form = await self._action(request, {"csrf", "note"})
        if not any(a.id == alarm_id and a.arm == arm for a in (await self._state())[1]):
            raise web.HTTPNotFound(text=f"404: arm {arm} has no active alarm {alarm_id}\n")
        note = form.get("note", "").strip()
        reply = await _refused_as_400(
            self._on_service(self._sources.ack(alarm_id, identity.shown, note))
        )
        if not reply.ok:
            raise web.HTTPConflict(text=f"409: {reply.error}\n")
        raise web.HTTPSeeOther(f"/alarms/{arm}/{alarm_id}?done=acknowledged")

    async def forget(self, request: web.Request) -> web.StreamResponse:
        arm = _arm_path(request)
        identity, form = await self._action(request, {"csrf", "reason"})
        if not any(a.arm == arm for a in (await self._state())[0]):
            raise web.HTTPNotFound(text=f"404: no arm {arm} is watched\n")
        reason = form.get("reason", "").strip()
        reply = await _refused_as_400(
            self._on_service(self._sources.forget(arm, identity.shown, reason))
        )
        if not reply.ok:
            raise web.HTTPConflict(text=f"409: {reply.error}\n")
        self._live.forget(arm)
        raise web.HTTPSeeOther(f"/?done=forgot+{arm}")

    async def _action(
        self, request: web.Request, fields: set[str]
    ) -> tuple[Identity, dict[str, str]]:
        """An operator's POST with a valid token; otherwise 403 (400, 413 for bad forms)."""
        identity = await self._who(request)
        if not identity.operator:  # before the body is read
            raise web.HTTPForbidden(text="403: only an operator may\n")
        _parameters(request, set())
        form = await _form(request, fields)
        if not self._guard.allowed(request, identity, form.get("csrf", "")):
            raise web.HTTPForbidden(text="403: only an operator may, from the console's page\n")
        return identity, form

    # --- live ---------------------------------------------------------------------------

    async def events(self, request: web.Request) -> web.StreamResponse:
        """``text/event-stream``: ``change`` with the arms that changed (coalesced)."""
        await self._who(request)
        _parameters(request, set())
        subscriber = self._live.subscribe()
        if subscriber is None:
            raise web.HTTPServiceUnavailable(
                text=f"503: {self._live.max_clients} live clients already\n",
                headers={"Retry-After": "5"},
            )
        try:
            response = web.StreamResponse(
                headers={
                    "Content-Type": "text/event-stream",
                    "Cache-Control": "no-store",
                    "X-Accel-Buffering": "no",
                }
            )
            await response.prepare(request)
            await response.write(f"retry: {RETRY_MS}\nevent: hello\ndata: {{}}\n\n".encode())
            sent = 0.0
            while True:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(KEEPALIVE_S):
                        await subscriber.wake.wait()
                if not subscriber.wake.is_set():
                    await response.write(b": keep-alive\n\n")
                    continue
                # a burst (a site-wide e-stop) is one notice; at most one a MIN_NOTICE_INTERVAL_S
                wait = max(COALESCE_S, sent + MIN_NOTICE_INTERVAL_S - time.monotonic())
                await asyncio.sleep(wait)
                sent = time.monotonic()
                data = orjson.dumps({"arms": subscriber.take()}).decode()
                await response.write(f"event: change\ndata: {data}\n\n".encode())
        except ConnectionResetError:
            pass  # the browser went away
        finally:  # (cancelled too: the console stops, or aiohttp saw the peer go)
            self._live.unsubscribe(subscriber)
        return response

    # --- inside -------------------------------------------------------------------------

    async def _state(self) -> tuple[list[ArmSummary], list[AlarmEvent]]:
        """The engine's arms and active alarms as now, taken on the service's loop."""
        loop = self.service_loop
        if loop is None or loop is asyncio.get_running_loop():
            return self._sources.arms(), self._sources.active()
        taken: concurrent.futures.Future[tuple[list[ArmSummary], list[AlarmEvent]]] = (
            concurrent.futures.Future()
        )

        def take() -> None:
            try:
                taken.set_result((self._sources.arms(), self._sources.active()))
            except Exception as exc:
                taken.set_exception(exc)

        loop.call_soon_threadsafe(take)
        return await asyncio.wrap_future(taken)

    async def _on_service(self, step: Coroutine[Any, Any, _Reply]) -> _Reply:
        """An ack or forget, run on the service's loop (its engine and outbox live there)."""
        loop = self.service_loop
        if loop is None or loop is asyncio.get_running_loop():
            return await step
        return await asyncio.wrap_future(asyncio.run_coroutine_threadsafe(step, loop))

    @property
    def _site(self) -> str:
        return self._sources.key_prefix or "default"

    async def _who(self, request: web.Request) -> Identity:
        try:
            identity = await self._guard.identify(request)
        except LoginsRefusedError as exc:
            raise web.HTTPTooManyRequests(
                text=f"429: {exc}\n", headers={"Retry-After": str(exc.retry_after_s)}
            ) from None
        if identity is None:
            raise web.HTTPUnauthorized(
                text="401: log in (basic auth)\n",
                headers={"WWW-Authenticate": f'Basic realm="{REALM}", charset="UTF-8"'},
            )
        return identity

    async def _shared(
        self, request: web.Request, identity: Identity, build: Callable[[], Awaitable[str]]
    ) -> web.Response:
        """The page of this identity and URL for the state as now: the one rendered less
        than PAGE_CACHE_S ago if nothing changed since, else the one being built for this
        state (ten screens told of the same change wait for one render), else a new one.

        ``build`` is called with the parameters already checked: it raises no HTTP error
        (aiohttp answers a raised HTTPException by sending that very object, which one
        build shared by several requests must not be)."""
        key = (identity.name, identity.operator, request.path_qs)
        changes = self._live.changes
        found = self._pages.get(key)
        if (
            found is not None
            and found[0] == changes
            and time.monotonic() - found[1] <= PAGE_CACHE_S
        ):
            return _page(found[2])
        building = self._building.get(key)
        if building is None or building[0] != changes:
            future = asyncio.ensure_future(build())
            building = self._building[key] = (changes, future)
            future.add_done_callback(functools.partial(self._built, key, changes))
        # shielded: a browser that goes away does not cancel the render the others wait for
        return _page(await asyncio.shield(building[1]))

    def _built(self, key: _PageKey, changes: int, future: asyncio.Future[str]) -> None:
        building = self._building.get(key)
        if building is not None and building[1] is future:
            del self._building[key]
        if future.cancelled() or future.exception() is not None:
            return  # (each waiter got the error; nothing kept)
        self._pages[key] = (changes, time.monotonic(), future.result())
        self._pages.move_to_end(key)
        while len(self._pages) > PAGE_CACHE_ENTRIES:
            self._pages.popitem(last=False)

    async def _render(self, name: str, identity: Identity, **context: Any) -> str:
        """The page, rendered on the render thread."""
        template = self._templates.get_template(name)
        context.update(
            me=identity,
            csrf=self._guard.token(identity) if identity.operator else "",
            fleet_id=self._sources.fleet_id,
            now=time.time(),
            live_clients=self._live.clients,
        )
        loop = asyncio.get_running_loop()
        render = functools.partial(template.render, **context)
        self.renders += 1
        return await loop.run_in_executor(self._render_thread, render)


async def _refused_as_400(reply: Awaitable[_Reply]) -> _Reply:
    try:
        return await reply
    except ValueError as exc:  # the service's own check of the arguments
        raise _BadParameterError(str(exc)) from exc


def _page(body: str) -> web.Response:
    return web.Response(text=body, content_type="text/html", headers={"Cache-Control": "no-store"})


# --- the fleet page's rows ------------------------------------------------------------------


@dataclass(frozen=True)
class FleetRow:
    arm: ArmSummary
    site: str
    critical: int
    warning: int
    link: payloads.Link | None

    @property
    def worst(self) -> str:
        if self.critical:
            return "critical"
        if self.warning:
            return "warning"
        if not self.arm.online or self.arm.push_state not in (None, "streaming"):
            return "degraded"
        return "ok"


def fleet_rows(
    arms: list[ArmSummary],
    active: list[AlarmEvent],
    live: LiveState,
    *,
    site: str | None,
    mine: str,
    state: str | None,
) -> list[FleetRow]:
    counts: dict[tuple[str, str], int] = {}
    for alarm in active:
        counts[(alarm.arm, alarm.severity)] = counts.get((alarm.arm, alarm.severity), 0) + 1
    if site is not None and site != mine:
        return []
    rows = []
    for arm in arms:
        found = live.arm(arm.arm)
        row = FleetRow(
            arm,
            mine,
            counts.get((arm.arm, "critical"), 0),
            counts.get((arm.arm, "warning"), 0),
            found.link if found is not None else None,
        )
        if state is None or _in_state(row, state):
            rows.append(row)
    return rows


def _in_state(row: FleetRow, state: str) -> bool:
    if state == "online":
        return row.arm.online
    if state == "offline":
        return not row.arm.online
    if state == "alarmed":
        return bool(row.critical or row.warning)
    if state == "quiet":
        return not (row.critical or row.warning)
    return row.arm.push_state == state


def sort_rows(rows: list[FleetRow], sort: str) -> list[FleetRow]:
    if sort == "name":
        return sorted(rows, key=lambda r: r.arm.arm)
    if sort == "seen":
        return sorted(rows, key=lambda r: -(r.arm.last_seen or 0.0))
    rank = {"critical": 3, "warning": 2, "degraded": 1, "ok": 0}
    return sorted(rows, key=lambda r: (-rank[r.worst], -r.critical, -r.warning, r.arm.arm))


def sort_alarms(alarms: list[AlarmEvent], sort: str) -> list[AlarmEvent]:
    if sort == "time":
        return sorted(alarms, key=lambda a: -a.raised_at)
    return sorted(
        alarms,
        key=lambda a: (-SEVERITY_RANK.get(a.severity, 0), a.state == "acknowledged", -a.raised_at),
    )


# --- the arm page's joints ------------------------------------------------------------------


@dataclass(frozen=True)
class JointRow:
    joint: int
    temperature_c: float | None
    current_ma: float | None
    error_code: int
    errors: list[str]
    #: SVG polyline points of the temperature over the trend window (100 x 24 box)
    spark: str


def joint_rows(
    joints: payloads.Joints | None, trend: list[tuple[float, tuple[float, ...]]]
) -> list[JointRow]:
    from armada.contract.protocol.codes import joint_errors  # noqa: PLC0415

    count = max(
        len(joints.temperature_c) if joints is not None else 0,
        max((len(t) for _, t in trend), default=0),
    )
    rows = []
    for index in range(count):
        series = [(ts, temps[index]) for ts, temps in trend if index < len(temps)]
        temperature = series[-1][1] if series else None
        current = None
        code = 0
        if joints is not None and index < len(joints.temperature_c):
            temperature = joints.temperature_c[index]
            current = joints.current_ma[index] if index < len(joints.current_ma) else None
            code = joints.error_code[index] if index < len(joints.error_code) else 0
        texts = [e.text for e in joint_errors("joint", code, index + 1)]
        rows.append(JointRow(index + 1, temperature, current, code, texts, _spark(series)))
    return rows


def _spark(series: list[tuple[float, float]]) -> str:
    values = [(t, v) for t, v in series if math.isfinite(v)]
    if len(values) < 2:
        return ""
    t0, t1 = values[0][0], values[-1][0]
    low = min(v for _, v in values)
    high = max(v for _, v in values)
    span_t = (t1 - t0) or 1.0
    if high - low < 0.5:  # a steady joint: a level line mid-box, not noise blown up
        low, high = low - 0.5, high + 0.5
    span_v = high - low
    step = max(1, len(values) // 100)
    return " ".join(
        f"{100 * (t - t0) / span_t:.1f},{22 - 20 * (v - low) / span_v:.1f}"
        for t, v in values[::step]
    )


# --- parameters -----------------------------------------------------------------------------


def _parameters(request: web.Request, allowed: set[str]) -> Mapping[str, str]:
    """The query's parameters: each known, given once, not too long, printable."""
    query = request.query
    for name in query:
        if name not in allowed:
            known = ", ".join(sorted(allowed)) or "none"
            raise _BadParameterError(f"unknown parameter {name[:32]!r} (known: {known})")
        values = query.getall(name)
        if len(values) > 1:
            raise _BadParameterError(f"{name} given {len(values)} times")
        if len(values[0]) > MAX_PARAMETER_CHARS or not values[0].isprintable():
            raise _BadParameterError(
                f"{name} must be printable, at most {MAX_PARAMETER_CHARS} chars"
            )
    return query


def _choice(query: Mapping[str, str], name: str, choices: set[str] | frozenset[str]) -> str | None:
    value = query.get(name) or None
    if value is not None and value not in choices:
        raise _BadParameterError(f"{name} must be one of {', '.join(sorted(choices))}")
    return value


def _arm_parameter(query: Mapping[str, str]) -> str | None:
    value = query.get("arm") or None
    if value is not None and not valid_arm_id(value):
        raise _BadParameterError("arm must be an arm id (1..64 of A-Z a-z 0-9 _ -)")
    return value


def _whole(query: Mapping[str, str], name: str, low: int, high: int) -> int | None:
    text = query.get(name) or None
    if text is None:
        return None
    if not text.isdigit() or not low <= int(text) <= high:
        raise _BadParameterError(f"{name} must be a whole number {low}..{high}")
    return int(text)


def _time(query: Mapping[str, str], name: str) -> float | None:
    """A time: seconds since the epoch, or ISO 8601 (``2026-12-21T22:00``, UTC if no zone)."""
    text = query.get(name) or None
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        try:
            parsed = datetime.fromisoformat(text)
        except ValueError:
            raise _BadParameterError(
                f"{name} must be a time: seconds since 1970 or ISO 8601 (2026-12-21T22:00)"
            ) from None
        if parsed.tzinfo is None:
            parsed = parsed.replace(tzinfo=UTC)
        value = parsed.timestamp()
    if not math.isfinite(value) or not 0 <= value < 2**33:
        raise _BadParameterError(f"{name} is out of range")
    return value


def _arm_path(request: web.Request) -> str:
    arm = request.match_info["arm"]
    if not valid_arm_id(arm):
        raise web.HTTPNotFound(text="404: not an arm id\n")
    return arm


def _alarm_path(request: web.Request) -> str:
    from fleet.incidents import ALARM_ID  # noqa: PLC0415

    alarm_id = request.match_info["alarm_id"]
    if not ALARM_ID.fullmatch(alarm_id):
        raise web.HTTPNotFound(text="404: not an alarm id\n")
    return alarm_id


async def _form(request: web.Request, fields: set[str]) -> dict[str, str]:
    if request.content_length is not None and request.content_length > MAX_BODY_BYTES:
        raise web.HTTPRequestEntityTooLarge(MAX_BODY_BYTES, request.content_length)
    if request.content_type not in ("application/x-www-form-urlencoded", "multipart/form-data"):
        return {}  # no form, no token: refused (403) as any forged POST
    posted = await request.post()  # 413 beyond client_max_size
    form: dict[str, str] = {}
    for name in posted:
        if name not in fields:
            raise _BadParameterError(f"unknown field {name[:32]!r}")
        values = posted.getall(name)
        value = values[0]
        if len(values) > 1 or not isinstance(value, str):
            raise _BadParameterError(f"{name} must be given once, as text")
        if len(value) > MAX_NOTE_CHARS or not value.replace("\n", " ").isprintable():
            raise _BadParameterError(f"{name} must be printable text of at most {MAX_NOTE_CHARS}")
        form[name] = value.replace("\r", "").replace("\n", " ")
    return form


# --- template filters ------------------------------------------------------------------------


def _when(value: float | None) -> str:
    if value is None:
        return "-"
    return datetime.fromtimestamp(value, UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _ago(value: float | None, now: float | None = None) -> str:
    if value is None:
        return "never"
    seconds = max(0.0, (now or time.time()) - value)
    if seconds < 90:
        return f"{seconds:.0f} s ago"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min ago"
    if seconds < 172800:
        return f"{seconds / 3600:.0f} h ago"
    return f"{seconds / 86400:.0f} d ago"


def _number(value: float | None, digits: int = 1) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.{digits}f}"

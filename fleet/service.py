"""The fleet service: every arm's stream in, alarm transitions out. The composition root.

    Zenoh subscribers  arm/*/errors|status|link|thermal (zenoh.ext advanced: a sample lost on
        the way comes back from the gateway's cache, or is counted), liveliness arm/*/alive
        (with history)
        --loop.call_soon_threadsafe-->  PayloadInputs.decode (fleet/inputs.py: bounded,
        counted, never raises)  -->  AlarmEngine.on_*   and, 10 times a second, .tick
    AlarmEngine.drain  -->  Outbox (fleet/outbox.py), in groups of what is ready:
        Journal.append_many (one fsync, writer thread)  -->  AlarmPublisher.publish
        (fleet/publisher.py)  -->  Journal.mark_published_many (writer thread)
        -->  AlertmanagerNotifier.update  -->  the service's count and log
    queryables fleet/alarms, fleet/arms, fleet/ack, fleet/forget, fleet/incident
        --call_soon_threadsafe-->  FleetQueries (fleet/queries.py), answered on the loop
    a raised alarm of an [incidents] kind  -->  Incidents (fleet/incidents.py): annotated
        before the outbox, captured after delivery, on its own bounded workers
    /metrics  -->  FleetCollector  -->  snapshot() taken on the loop

Everything that touches the engine runs on the event loop's thread; the journal's writes run
on the outbox's writer thread, so a slow disk never stalls the loop; Zenoh's threads only
hand samples and queries over. Nothing imports this module except the CLI's
runner and the tests.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import zenoh
from pydantic import ValidationError
from zenoh import ext

from armada.contract import keys, payloads
from armada.runtime.bridge import ServiceThread
from armada.runtime.errors import ServiceError, ZenohSessionError
from armada.runtime.http import MetricsServer
from armada.runtime.session import open_session, warn_if_exposed
from fleet.alertmanager import AlertmanagerNotifier
from fleet.config import FleetConfig
from fleet.errors import (
    FleetServiceError,
    JournalError,
)
from fleet.incidents import Incidents
from fleet.inputs import MAX_PAYLOAD_BYTES, MAX_TRACKED_KEYS, WATCHED_KEYS, PayloadInputs
from fleet.journal import Journal
from fleet.metrics import FleetSnapshot, start_metrics_server
from fleet.outbox import Outbox
from fleet.presence import ServicePresence
from fleet.publisher import AlarmPublisher
from fleet.queries import Answer, FleetQueries
from fleet.rules import AlarmEngine

if TYPE_CHECKING:
    from fleet.console import Console

_logger = logging.getLogger(__name__)

#: How often the engine's time-driven work runs (offline, clear_after, predictions).
TICK_S: Final = 0.1
#: At the start, how long the gateways' latest samples are asked for (``_baseline``); the
#: stream is held meanwhile, at most ``MAX_HELD_SAMPLES`` (then fed as it comes).
BASELINE_TIMEOUT_S: Final = 2.0
MAX_HELD_SAMPLES: Final = 100_000
#: Replies to the start's ask for the latest samples read at most, per key.
MAX_BASELINE_REPLIES: Final = 4 * MAX_TRACKED_KEYS
#: Pause between two attempts to open a client session while its router is down.
OPEN_RETRY_S: Final = 0.5
SNAPSHOT_TIMEOUT_S: Final = 2.0
#: How long the console's arm page waits for the gateway's latest joints sample.
CONSOLE_JOINTS_TIMEOUT_S: Final = 0.5


@dataclass
class _Health:
    """Failures counted on the loop and logged once per change of state."""

    journal_up: bool = True
    journal_write_errors: int = 0
    engine_failing: bool = False


class FleetService:
    """Runs until ``stop()``; ``ready`` is set once it watches the stream."""

    def __init__(self, config: FleetConfig, *, clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.ready = threading.Event()
        #: The bound Prometheus port (``[metrics] listen`` may ask for 0), once ready.
        self.metrics_port: int | None = None
        #: The console's URL (``[console] enabled``), once ready.
        self.console_url: str | None = None
        self._clock = clock
        self._prefix = config.zenoh.key_prefix
        self._inputs = PayloadInputs(prefix=self._prefix)
        self._health = _Health()
        self._transitions: Counter[tuple[str, str]] = Counter()
        #: gateway samples lost for good, by key name (zenoh.ext miss detection)
        self.samples_missed: Counter[str] = Counter()  # only WATCHED_KEYS: bounded
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._engine: AlarmEngine | None = None
        #: key name -> the engine's input for it
        self._feed: dict[str, Callable[[Any], None]] = {}
        self._journal: Journal | None = None
        self._outbox: Outbox | None = None
        self._publisher: AlarmPublisher | None = None
        self._notifier: AlertmanagerNotifier | None = None
        self._incidents: Incidents | None = None
        #: the queryables' answers (fleet/queries.py), once the engine and the outbox exist
        self._queries: FleetQueries | None = None
        #: one service per fleet id and prefix: its token, the others seen (fleet/presence.py)
        self._presence = ServicePresence(prefix=self._prefix, fleet_id=config.fleet.id)
        #: True between set-up and tear-down: handed-over work runs only then
        self._serving = False
        #: samples held while the start asks for the gateways' latest (``_baseline``)
        self._held: list[tuple[str, payloads.Sample]] | None = None
        #: the operator's console ([console], fleet/console/), while it serves
        self._console: Console | None = None

    # --- lifecycle -------------------------------------------------------------------------

    def stop(self) -> None:
        """Thread-safe: ask ``run`` to finish."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            with contextlib.suppress(RuntimeError):  # the loop already closed
                loop.call_soon_threadsafe(stop.set)

    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        cfg = self.config
        async with contextlib.AsyncExitStack() as stack:
            journal = await asyncio.to_thread(  # the integrity check reads the whole file
                Journal.open, cfg.journal.path, max_rows=cfg.journal.max_rows
            )
            stack.callback(journal.close)
            self._journal = journal
            self._engine = engine = AlarmEngine(
                rules=cfg.rules, fleet_id=cfg.fleet.id, clock=self._clock
            )
            self._feed = {
                "errors": engine.on_errors,
                "status": engine.on_status,
                "link": engine.on_link,
                "thermal": engine.on_thermal,
            }
            session = await self._open_session()
            if session is None:
                return  # stopped while waiting for the router
            stack.callback(session.close)
            stack.callback(self._presence.close)
            await self._presence.claim(session)  # ServiceConflictError: this fleet runs already
            self._publisher = AlarmPublisher(session=session, prefix=self._prefix)
            stack.callback(self._publisher.close)
            if cfg.alertmanager.url:
                self._notifier = AlertmanagerNotifier(
                    url=cfg.alertmanager.url,
                    fleet_id=cfg.fleet.id,
                    key_prefix=self._prefix,
                    resend_interval_s=cfg.alertmanager.resend_interval_s,
                    timeout_s=cfg.alertmanager.timeout_s,
                    queue_limit=cfg.alertmanager.queue_limit,
                    clock=self._clock,
                )
            self._incidents = Incidents(
                cfg.incidents,
                directory=cfg.incidents_dir,
                journal=journal,
                session=session,
                prefix=self._prefix,
                clock=self._clock,
                changed=self._incident_changed,
            )
            await self._incidents.start(self._journal_read(journal.active, []))
            stack.callback(self._incidents.close)
            self._outbox = Outbox(
                journal,
                publisher=self._publisher,
                notifier=self._notifier,
                delivered=self._delivered,
                journal_failed=self._journal_failed,
                journal_ok=self._journal_ok,
            )
            stack.callback(self._outbox.close)  # before the journal closes
            self._queries = FleetQueries(
                prefix=self._prefix,
                engine=engine,
                journal=journal,
                publisher=self._publisher,
                incidents=self._incidents,
                flush=self._flush,
            )
            await self._restore(journal)
            self._serving = True  # before the inputs: the liveliness history comes at once
            stack.callback(self._end_serving)
            self._held = []
            stack.enter_context(self._declare_inputs(session))
            await self._baseline(session)
            metrics = self._start_metrics()
            stack.callback(metrics.close)
            if cfg.console.enabled:  # closed first: its pending acks are answered by then
                stack.push_async_callback(self._stop_console)
                await self._start_console(session)
            _logger.info(
                "fleet %s watching %s (zenoh %s); journal %s",
                cfg.fleet.id,
                keys.arm_selector("{" + ",".join(WATCHED_KEYS) + "}", prefix=self._prefix),
                cfg.zenoh.mode,
                cfg.journal.path,
            )
            self.ready.set()
            await self._serve()
            # stopping: nothing more is taken in (the drain waits up to MARK_AFTER_S for the
            # marks, and a clear_after that ran out meanwhile was a next run's transition)
            self._serving = False
            await self._outbox.drain()  # what the engine made is published before we go
        _logger.info("fleet %s stopped", cfg.fleet.id)

    # --- the console (fleet/console/): started, stopped, its narrow view of the service ------

    async def _start_console(self, session: zenoh.Session) -> None:
        from fleet.console import Console, ConsoleError, Sources  # noqa: PLC0415

        assert self._engine is not None and self._queries is not None
        engine = self._engine
        sources = Sources(
            fleet_id=self.config.fleet.id,
            key_prefix=self._prefix,
            arms=engine.arms,
            active=engine.active,
            ack=self._queries.ack,
            forget=self._queries.forget,
            joints=lambda arm: asyncio.to_thread(self._latest_joints, session, arm),
        )
        try:
            console = Console(
                self.config.console,
                journal_path=self.config.journal.path,
                sources=sources,
                metrics_web_config=self.config.metrics.web_config,
            )
            await console.start()
        except ConsoleError as exc:
            raise FleetServiceError(str(exc)) from exc
        self._console = console
        self.console_url = console.url

    async def _stop_console(self) -> None:
        console, self._console = self._console, None
        if console is not None:
            await console.close()

    def _latest_joints(self, session: zenoh.Session, arm: str) -> payloads.Joints | None:
        """On a thread: the gateway's latest joints sample of the arm (its queryable)."""
        key = keys.arm_key(arm, "joints", self._prefix)
        try:
            for reply in session.get(key, timeout=CONSOLE_JOINTS_TIMEOUT_S):
                sample = reply.ok
                if sample is not None and len(sample.payload) <= MAX_PAYLOAD_BYTES:
                    with contextlib.suppress(ValidationError):
                        return payloads.Joints.decode(sample.payload.to_bytes())
        except zenoh.ZError as exc:
            _logger.debug("cannot ask %s: %s", key, exc)
        return None

    def _end_serving(self) -> None:
        self._serving = False  # what Zenoh still hands over is dropped from now on

    async def _open_session(self) -> zenoh.Session | None:
        """The Zenoh session; a client waits (interruptibly) until its router is up."""
        assert self._stop is not None
        cfg = self.config.zenoh
        warn_if_exposed(cfg, f"fleet {self.config.fleet.id}")
        stopping = threading.Event()  # the session's retries end with the service's stop
        waiter = asyncio.create_task(self._stop.wait())
        waiter.add_done_callback(lambda _: stopping.set())
        try:
            return await asyncio.to_thread(
                open_session,
                cfg,
                stopping=stopping,
                retry_initial_s=OPEN_RETRY_S,
                retry_max_s=OPEN_RETRY_S,
            )
        except ZenohSessionError as exc:
            if self._stop.is_set():
                return None
            raise FleetServiceError(str(exc)) from exc
        finally:
            waiter.cancel()

    async def _restore(self, journal: Journal) -> None:
        """Publish what the last run committed but did not publish; hand the engine its alarms."""
        assert self._engine is not None and self._outbox is not None
        self._outbox.republish(self._journal_read(journal.unpublished, []))
        active = self._journal_read(journal.active, [])
        self._engine.restore(active)
        if self._notifier is not None:
            self._notifier.resync(active)
        if active:
            _logger.info("restored %d active alarm(s) from the journal", len(active))

    @contextlib.contextmanager
    def _declare_inputs(self, session: zenoh.Session) -> Iterator[None]:
        """Subscribers, the liveliness subscriber and the queryables, undeclared on exit."""
        declared: list[Any] = []
        try:
            for name in WATCHED_KEYS:
                subscriber = ext.declare_advanced_subscriber(
                    session,
                    keys.arm_selector(name, prefix=self._prefix),
                    self._sample_handler(name),
                    recovery=ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                )
                declared.append(subscriber)
                declared.append(subscriber.sample_miss_listener(self._miss_handler(name)))
            declared.append(
                session.liveliness().declare_subscriber(
                    keys.alive_selector(self._prefix), self._on_alive_sample, history=True
                )
            )
            assert self._queries is not None
            for key, answer in self._queries.answers():
                declared.append(
                    session.declare_queryable(key, self._query_handler(key, answer), complete=True)
                )
            yield
        finally:
            for entity in reversed(declared):
                with contextlib.suppress(zenoh.ZError):
                    entity.undeclare()

    def _start_metrics(self) -> MetricsServer:
        m = self.config.metrics
        try:
            server = start_metrics_server(
                self.snapshot, host=m.listen_host, port=m.listen_port, web_config=m.web_config
            )
        except ServiceError as exc:
            raise FleetServiceError(str(exc)) from exc
        self.metrics_port = server.port
        return server

    async def _serve(self) -> None:
        assert self._stop is not None
        async with asyncio.TaskGroup() as tasks:
            runners = [tasks.create_task(self._tick_loop(), name="armada.fleet.tick")]
            if self._notifier is not None:
                runners.append(
                    tasks.create_task(self._notifier.run(), name="armada.fleet.alertmanager")
                )
            await self._stop.wait()
            for task in runners:
                task.cancel()

    # --- inputs (Zenoh threads hand over; the loop decodes and feeds the engine) -------------

    def _hand_over(self, handler: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed while Zenoh still delivered
                loop.call_soon_threadsafe(self._run_handed_over, handler, args)

    def _run_handed_over(self, handler: Callable[..., None], args: tuple[Any, ...]) -> None:
        if self._serving:
            handler(*args)
        else:  # set-up not done or torn down: a query still gets its final answer (none)
            for arg in args:
                if isinstance(arg, zenoh.Query):
                    with contextlib.suppress(zenoh.ZError):
                        arg.drop()

    def _sample_handler(self, name: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            self._hand_over(self._on_payload, name, str(sample.key_expr), sample.payload.to_bytes())

        return on_sample

    def _miss_handler(self, name: str) -> Callable[[ext.Miss], None]:
        """Samples of key ``name`` that neither arrived nor came back from the gateway's
        cache (they were dropped on a full queue, then evicted before recovery)."""

        def on_miss(miss: ext.Miss) -> None:
            self._hand_over(self._on_miss, name, miss.nb)

        return on_miss

    def _on_miss(self, name: str, missed: int) -> None:
        first = not self.samples_missed[name]
        self.samples_missed[name] += missed
        level = logging.WARNING if first else logging.DEBUG
        _logger.log(
            level,
            "%d %s sample(s) missed and not recovered (%d so far); the next one, due within "
            "a second, carries the arm's current state",
            missed,
            name,
            self.samples_missed[name],
        )

    def _on_alive_sample(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        self._hand_over(self._on_alive, str(sample.key_expr), alive)

    def _on_payload(self, name: str, key: str, data: bytes) -> None:
        message = self._inputs.decode(name, key, data)
        if message is None:
            return
        if self._console is not None:
            self._console.sample(name, message)
        if self._held is not None and len(self._held) < MAX_HELD_SAMPLES:
            self._held.append((name, message))
            return
        self._guarded(self._feed[name], message)
        self._flush()

    async def _baseline(self, session: zenoh.Session) -> None:
        """The gateways' latest sample of every watched key first, then what the stream
        brought meanwhile, in order; the engine ignores a sample older than the last it
        took of its key (``AlarmEngine._datagram``).

        Why: a new advanced subscriber is answered by every gateway's event cache with up
        to 16 past samples of each key, oldest first (at the gateway's first heartbeat):
        the time before this service ran, which its journal already holds. Fed one by one,
        a code long cleared was raised again and cleared (a SIGKILLed service, restarted,
        raised every earlier round's error anew). With the latest sample taken first, that
        past is older and ignored, whenever it comes. A stream without a gateway behind it
        (``armada replay``) answers nothing here and is taken as it comes, all of it.
        """
        try:
            replies = await asyncio.to_thread(self._latest_samples, session)
        finally:
            held, self._held = self._held or [], None
        latest = [
            (name, message)
            for name, key, data in replies
            if (message := self._inputs.decode(name, key, data)) is not None
        ]
        for name, message in [*latest, *held]:
            self._guarded(self._feed[name], message)
        self._flush()

    def _latest_samples(self, session: zenoh.Session) -> list[tuple[str, str, bytes]]:
        """On a thread: ``get`` of every watched key (the gateways' latest-sample queryable);
        (key name, key, payload) of each reply, bounded (decoded on the loop, as the
        stream's samples are)."""
        found: list[tuple[str, str, bytes]] = []
        for name in WATCHED_KEYS:
            selector = keys.arm_selector(name, prefix=self._prefix)
            try:
                for count, reply in enumerate(session.get(selector, timeout=BASELINE_TIMEOUT_S)):
                    if count >= MAX_BASELINE_REPLIES:
                        break
                    sample = reply.ok
                    if sample is not None and len(sample.payload) <= MAX_PAYLOAD_BYTES:
                        found.append((name, str(sample.key_expr), sample.payload.to_bytes()))
            except zenoh.ZError as exc:
                _logger.warning("cannot ask the gateways' latest %s: %s", name, exc)
        return found

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = keys.parse_arm_key(key, self._prefix)
        if parsed is None or parsed[1] != keys.ALIVE:
            return
        assert self._engine is not None
        self._guarded(self._engine.on_alive, parsed[0], alive)
        self._flush()

    def _guarded(self, step: Callable[..., None], *args: Any) -> None:
        """Run one engine step; an exception is logged once per change of state, not raised."""
        try:
            step(*args)
        except Exception:
            if not self._health.engine_failing:
                _logger.exception("alarm engine failed in %s; going on", step.__name__)
            self._health.engine_failing = True
        else:
            self._health.engine_failing = False

    async def _tick_loop(self) -> None:
        assert self._engine is not None
        while True:
            await asyncio.sleep(TICK_S)
            self._guarded(self._engine.tick)
            self._flush()

    # --- outputs ------------------------------------------------------------------------------

    def _flush(self) -> asyncio.Future[list[payloads.AlarmEvent]]:
        """Hand every transition the engine has made to the outbox (committed, published,
        delivered in groups, off the loop's back); the future gives them committed."""
        assert self._engine is not None and self._outbox is not None
        events = self._engine.drain()
        if self._incidents is not None and events:
            events = self._incidents.annotate(events)  # detail.incident: a reference only
        return self._outbox.submit(events)

    def _delivered(self, event: payloads.AlarmEvent) -> None:
        """After the outbox published the event and notified Alertmanager: count it, start
        its incident's capture, log it."""
        assert self._engine is not None
        self._engine.committed(event)  # fleet/alarms shows the journal's seq
        self._transitions[(event.kind, event.state)] += 1
        if self._incidents is not None:
            self._incidents.raised(event)  # its capture starts now, after all of the above
        if self._console is not None:
            self._console.transition(event)
        _logger.info(
            "alarm %s %s: %s %s (%s) %s",
            event.id,
            event.state,
            event.arm,
            event.kind,
            event.severity,
            event.text,
        )

    def _incident_changed(self, alarm_id: str) -> None:
        """An incident was written (or failed): Alertmanager's annotations say so."""
        if self._notifier is None or self._engine is None or self._incidents is None:
            return
        alarm = self._engine.alarm(alarm_id)  # (a storm of 200 captures ending together
        if alarm is not None:  # looked each up in all 200 active: 40,000 views on the loop)
            self._notifier.update(self._incidents.decorate(alarm))

    def _journal_failed(self, exc: JournalError) -> None:
        self._health.journal_write_errors += 1
        if self._health.journal_up:
            _logger.error("%s; events are still published", exc)
        self._health.journal_up = False

    def _journal_ok(self) -> None:
        if not self._health.journal_up:
            _logger.info("journal %s takes writes again", self.config.journal.path)
        self._health.journal_up = True

    def _journal_read(self, read: Callable[[], list[payloads.AlarmEvent]], default: Any) -> Any:
        try:
            return read()
        except JournalError as exc:
            _logger.error("%s", exc)
            return default

    # --- queryables (answered on the loop) ----------------------------------------------------

    def _query_handler(self, key: str, answer: Answer) -> Callable[[zenoh.Query], None]:
        assert self._queries is not None
        reply = self._queries.reply

        def on_query(query: zenoh.Query) -> None:
            self._hand_over(reply, key, answer, query)

        return on_query

    # --- metrics --------------------------------------------------------------------------

    def snapshot(self) -> FleetSnapshot | None:
        """The service's state, from any thread (taken on the loop, waited for a bounded time).

        None while the service is not running (or its loop does not answer in time).
        """
        loop = self._loop
        if loop is None or loop.is_closed() or not self.ready.is_set():
            return None
        try:
            if asyncio.get_running_loop() is loop:
                return self._snapshot_now()
        except RuntimeError:
            pass  # no loop in this thread
        future: concurrent.futures.Future[FleetSnapshot | None] = concurrent.futures.Future()

        def take() -> None:
            try:
                future.set_result(self._snapshot_now())
            except Exception as exc:
                future.set_exception(exc)

        try:
            loop.call_soon_threadsafe(take)
            return future.result(SNAPSHOT_TIMEOUT_S)
        except (RuntimeError, concurrent.futures.TimeoutError):
            return None

    def _snapshot_now(self) -> FleetSnapshot | None:
        engine = self._engine
        if engine is None:
            return None
        h = self._health
        return FleetSnapshot(
            active=engine.active(),
            arms=engine.arms(),
            transitions=dict(self._transitions),
            bad_payloads=dict(self._inputs.bad_total),
            journal_up=h.journal_up,
            journal_write_errors=h.journal_write_errors,
            publish_errors=0 if self._publisher is None else self._publisher.errors,
            refused={
                "arm": engine.stats.arms_refused,
                "alarm": engine.stats.alarms_refused,
                "tentative": engine.stats.tentative_dropped,  # arms never seen streaming
            },
            alertmanager=None if self._notifier is None else self._notifier.health,
            key_prefix=self._prefix,
            duplicate_services=self._presence.others,
            samples_missed=dict(self.samples_missed),
            incidents=None if self._incidents is None else self._incidents.counts(),
            console_logins_refused=None if self._console is None else self._console.logins_refused,
        )


class FleetThread(ServiceThread[FleetService]):
    """A FleetService on its own event loop in a background thread (tests)."""

    def __init__(self, config: FleetConfig, *, clock: Callable[[], float] = time.time) -> None:
        super().__init__(FleetService(config, clock=clock), name="armada-fleet")

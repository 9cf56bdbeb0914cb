"""The composition root: one process, every configured arm.

    per port: UdpPort (one UDP socket: one arm's, or the arms sharing a udp_port, told
              apart by source address) hands each datagram to its arm
    per arm:  ArmReceiver        --decode-->  ArmMonitor  -->  ArmPublisher (Zenoh)
                                                         -->  ArmHistory ([history]: the
                                                              raw datagram, for the
                                                              arm/<id>/history queryable)
              PushOwner (TCP)  keeps the controller pushing to the receiver's port
              EventSender thread: the arm's reliable puts (errors, status, link, thermal)
    shared:   the Zenoh session, a freshness ticker (100 ms) and a periodic publisher (1 s)

Failure stays with its arm: a push owner catches whatever its link throws, counts it and
backs off; the shared loops guard each arm separately. A stop (``stop()``, SIGTERM) ends
``run`` within ``STOP_GRACE_S`` in every state, start-up included: blocking steps (opening
the Zenoh session, resolving host names) run on daemon threads that are abandoned if
the stop comes first.

Nothing imports this module except the CLI and the tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TypeVar

import zenoh

from armada.contract.payloads import PushState
from armada.runtime import native
from armada.runtime.bridge import ServiceThread
from armada.runtime.errors import ZenohSessionError
from armada.runtime.http import MetricsServer
from armada.runtime.rawlog import RawRecorder
from armada.runtime.session import describe_endpoints, open_session, warn_if_exposed
from gateway import eventloop
from gateway.config import ArmConfig, GatewayConfig, port_groups
from gateway.errors import GatewayError
from gateway.faults import FaultLatch
from gateway.history import HistoryService
from gateway.metrics import start_metrics_server
from gateway.monitor import ArmMonitor
from gateway.publisher import CLOSE_FLUSH_S, ArmPublisher
from gateway.push import PushOwner, PushPolicy, PushRequest
from gateway.receiver import ArmReceiver, UdpPort

_logger = logging.getLogger(__name__)

FRESHNESS_TICK_S = 0.1
PERIODIC_PUBLISH_S = 1.0
#: The periodic publish runs a slice of the arms every PERIODIC_PUBLISH_S / this.
PERIODIC_SLICES = 10
#: How long ``run`` waits for its tasks to finish after a stop before it closes anyway.
STOP_GRACE_S = 1.0
#: The receive socket listens on every local address; the controller only knows report_ip.
UDP_BIND_HOST = "0.0.0.0"
#: How long another Python thread may hold the GIL while the event loop waits for it
#: (Python's default is 5 ms). A scrape renders on a metrics thread for tens of ms; at
#: 5 ms slices it stalls the receive path by up to 5 ms each time the loop gives up the GIL
#: in a syscall (p99 of datagram latency 24 ms with a 100-arm scrape every second, against
#: 1.3 ms at 0.5 ms: benchmarks/scrape_stall.py), so the loop takes it back sooner.
GIL_SWITCH_INTERVAL_S = 0.0005

_T = TypeVar("_T")


@dataclass
class ArmRuntime:
    config: ArmConfig
    monitor: ArmMonitor
    publisher: ArmPublisher
    receiver: ArmReceiver
    #: the socket it pushes to (shared with other arms where they share ``udp_port``)
    port: UdpPort
    udp_port: int
    owner: PushOwner
    #: failures of this arm in the shared loops, logged once per change
    faults: FaultLatch


def _policy_from(config: GatewayConfig, base: PushPolicy | None) -> PushPolicy:
    """The timing constants of ``base`` (tests shorten them) with the configured ones."""
    return replace(
        base or PushPolicy(),
        check_interval_s=config.gateway.check_interval_s,
        connect_timeout_s=config.gateway.connect_timeout_s,
        reply_timeout_s=config.gateway.reply_timeout_s,
    )


async def in_daemon_thread(
    work: Callable[[], _T], *, name: str, abandoned: Callable[[_T], None] | None = None
) -> _T:
    """Run blocking ``work`` on a daemon thread; cancelling the await abandons it.

    Unlike ``asyncio.to_thread``, an abandoned call holds up neither the event loop's
    shutdown nor the interpreter's exit. ``abandoned`` receives a result that arrived
    after the caller gave up (e.g. to close a session nobody will use).
    """
    loop = asyncio.get_running_loop()
    future: asyncio.Future[_T] = loop.create_future()

    def deliver_result(value: _T) -> None:
        if future.done():
            if abandoned is not None:
                abandoned(value)
        else:
            future.set_result(value)

    def deliver_error(exc: BaseException) -> None:
        if not future.done():
            future.set_exception(exc)

    def target() -> None:
        try:
            value = work()
        except BaseException as exc:
            with contextlib.suppress(RuntimeError):  # the loop is gone: nobody waits
                loop.call_soon_threadsafe(deliver_error, exc)
            return
        try:
            loop.call_soon_threadsafe(deliver_result, value)
        except RuntimeError:
            if abandoned is not None:
                abandoned(value)

    threading.Thread(target=target, name=name, daemon=True).start()
    return await future


async def _resolve_sources(host: str) -> set[str]:
    """The addresses datagrams from this controller may come from (IPv4).

    A name that does not resolve now is not fatal: the push owner adds the address of
    the TCP link to the controller once it connects.
    """
    try:
        infos = await in_daemon_thread(
            lambda: socket.getaddrinfo(host, None, family=socket.AF_INET, type=socket.SOCK_DGRAM),
            name=f"armada.resolve[{host}]",
        )
    except OSError as exc:
        _logger.warning("cannot resolve %s yet (%s); accepting its TCP peer address", host, exc)
        return set()
    return {str(info[4][0]) for info in infos}


class Gateway:
    """Runs until ``stop()``; ``ready`` is set once every socket is bound."""

    def __init__(
        self, config: GatewayConfig, *, policy: PushPolicy | None = None, serve_metrics: bool = True
    ) -> None:
        self.config = config
        self.policy = _policy_from(config, policy)
        #: False in a worker process: its supervisor serves ``[metrics]`` (gateway.supervisor)
        self.serve_metrics = serve_metrics
        self.arms: dict[str, ArmRuntime] = {}
        #: every UDP socket, once bound (one per arm, or per shared ``udp_port``)
        self.ports: list[UdpPort] = []
        self.ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._metrics: MetricsServer | None = None
        #: The bound Prometheus port (``[metrics] listen`` may ask for 0), once ready.
        self.metrics_port: int | None = None
        self._raw: RawRecorder | None = None
        #: ``[history]``: every arm's recent datagrams and their queryables (None: off)
        self.history: HistoryService | None = None
        #: set when a stop was asked for before ``run`` had its loop
        self._stop_early = threading.Event()

    def stop(self) -> None:
        """Thread-safe: ask ``run`` to finish."""
        self._stop_early.set()
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            with contextlib.suppress(RuntimeError):  # the loop already closed
                loop.call_soon_threadsafe(stop.set)

    async def run(self) -> None:
        """Serve until stopped; a stop ends this within ``STOP_GRACE_S`` plus closing."""
        if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S:  # process-wide; never raised
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self._stop_early.is_set():
            self._stop.set()
        main = asyncio.create_task(self._run_until_cancelled(), name="armada.gateway")
        stopped = asyncio.create_task(self._stop.wait(), name="armada.stop")
        try:
            await asyncio.wait({main, stopped}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopped.cancel()
            await _cancel_within(main, STOP_GRACE_S)
        if not main.cancelled() and main.exception() is not None:
            raise main.exception()  # type: ignore[misc]

    async def _run_until_cancelled(self) -> None:
        try:
            session = await in_daemon_thread(
                lambda: open_session(self.config.zenoh, stopping=self._stop_early),
                name="armada.zenoh-open",
                abandoned=lambda late: late.close(),
            )
        except ZenohSessionError:
            if self._stop_early.is_set():  # stopped while waiting for the router: not a failure
                _logger.info("gateway %s stopped before Zenoh opened", self.config.gateway.id)
                return
            raise
        _logger.info(
            "event loop %s",
            eventloop.describe(asyncio.get_running_loop(), self.config.gateway.event_loop),
        )
        hot_path = native.status()
        stale = any(module.state == "stale" for module in hot_path)
        _logger.log(
            logging.WARNING if stale else logging.INFO, "hot path %s", native.describe(hot_path)
        )
        _logger.info("zenoh %s", describe_endpoints(self.config.zenoh))
        warn_if_exposed(self.config.zenoh, f"gateway {self.config.gateway.id}")
        try:
            await self._serve(session)
        finally:
            self._close(session)

    def _open_recording(self) -> RawRecorder | None:
        """``[recording]``: the raw datagram recorder, or None when it is off."""
        rec = self.config.recording
        if rec.dir is None:
            return None
        try:
            recorder = RawRecorder.open(
                rec.dir, rec.max_bytes, rec.max_age_s, max_files=rec.max_files
            )
        except (OSError, ValueError) as exc:
            raise GatewayError(f"cannot record raw datagrams in {rec.dir}: {exc}") from exc
        _logger.info("recording raw datagrams in %s", rec.dir)
        return recorder

    def _close(self, session: zenoh.Session) -> None:
        if self._metrics is not None:
            self._metrics.close()
        for port in self.ports:
            port.close()
        for arm in self.arms.values():
            with contextlib.suppress(zenoh.ZError):
                arm.publisher.request_close()
        if self._raw is not None:
            self._raw.close(timeout_s=1.0)  # finishes the file (within the stop bound)
        if self.history is not None:
            self.history.close()
        deadline = time.monotonic() + CLOSE_FLUSH_S
        for arm in self.arms.values():
            with contextlib.suppress(zenoh.ZError):
                arm.publisher.close(max(0.0, deadline - time.monotonic()))
        session.close()
        _logger.info("gateway %s stopped", self.config.gateway.id)

    async def _serve(self, session: zenoh.Session) -> None:
        assert self._loop is not None
        self._raw = self._open_recording()
        if self.config.history.enabled:
            self.history = HistoryService(loop=self._loop, key_prefix=self.config.zenoh.key_prefix)
            self.history.start()
        for group in port_groups(self.config.arms):
            for arm in await self._start_port([self.config.arms[i] for i in group], session):
                self.arms[arm.config.id] = arm
        self._check_receive_buffers()
        metrics = self.config.metrics
        if self.serve_metrics:
            self._metrics = start_metrics_server(
                [arm.monitor for arm in self.arms.values()],
                ports=self.ports,
                host=metrics.listen_host,
                port=metrics.listen_port,
                web_config=metrics.web_config,
                key_prefix=self.config.zenoh.key_prefix,
            )
            self.metrics_port = self._metrics.port
        _logger.info(
            "gateway %s serving %d arm(s): %s",
            self.config.gateway.id,
            len(self.arms),
            ", ".join(f"{a.config.id}<-udp:{a.udp_port}" for a in self.arms.values()),
        )
        self.ready.set()
        async with asyncio.TaskGroup() as tasks:
            for arm_id, arm in self.arms.items():
                tasks.create_task(arm.owner.run(), name=f"armada[{arm_id}].push_owner")
            tasks.create_task(self._freshness_loop(), name="armada.freshness")
            tasks.create_task(self._periodic_loop(), name="armada.periodic")

    async def _start_port(
        self, configs: list[ArmConfig], session: zenoh.Session
    ) -> list[ArmRuntime]:
        """The arms that push to one UDP port (one, or several sharing it), its socket bound."""
        assert self._loop is not None
        parts = [await self._arm_path(cfg, session) for cfg in configs]
        port = UdpPort([receiver for _, _, receiver in parts])
        if port.ambiguous:  # two host names of one address, no source_port to tell them
            source, arm_ids = next(iter(port.ambiguous.items()))
            raise GatewayError(
                f"arms {', '.join(arm_ids)} share UDP port {configs[0].udp_port} and each "
                f"expects datagrams from {source} (their hosts resolve to it): set "
                "source_port on each, or give each its own udp_port"
            )
        for _, publisher, _ in parts:
            publisher.open()
        cfg = configs[0]
        try:
            udp_port = port.open(bind_host=UDP_BIND_HOST, port=cfg.udp_port)
        except OSError as exc:
            for _, publisher, _ in parts:
                publisher.request_close()
                publisher.close(0.0)
            arms = ", ".join(c.id for c in configs)
            raise GatewayError(
                f"arm {arms}: cannot receive on UDP port {cfg.udp_port}: {exc.strerror or exc}"
            ) from exc
        self.ports.append(port)
        runtimes = []
        for arm_cfg, (monitor, publisher, receiver) in zip(configs, parts, strict=True):
            request = PushRequest(
                host=arm_cfg.host,
                port=arm_cfg.port,
                udp_port=udp_port,
                cycle=arm_cfg.cycle,
                report_ip=arm_cfg.report_ip,
                force_coordinate=arm_cfg.force_coordinate,
                custom=dict(arm_cfg.custom),
            )
            owner = PushOwner(monitor=monitor, request=request, policy=self.policy)
            faults = FaultLatch(_logger, f"arm {arm_cfg.id}: link publishing")
            monitor.on_transition(self._on_transition(publisher, faults))
            runtimes.append(
                ArmRuntime(arm_cfg, monitor, publisher, receiver, port, udp_port, owner, faults)
            )
        return runtimes

    async def _arm_path(
        self, cfg: ArmConfig, session: zenoh.Session
    ) -> tuple[ArmMonitor, ArmPublisher, ArmReceiver]:
        """One arm's monitor, publisher (not open yet) and receiver."""
        assert self._loop is not None
        monitor = ArmMonitor(
            arm_id=cfg.id,
            host=cfg.host,
            stale_after_s=cfg.stale_after_s,
            push_period_s=cfg.push_period_s,
            sources=await _resolve_sources(cfg.host),
            source_port=cfg.source_port,
        )
        publisher = ArmPublisher(
            session=session,
            key_prefix=self.config.zenoh.key_prefix,
            express=self.config.zenoh.express,
            monitor=monitor,
            loop=self._loop,
        )
        history = None
        if self.history is not None:
            limits = self.config.history
            history = self.history.add_arm(
                session,
                arm_id=cfg.id,
                push_period_s=cfg.push_period_s,
                seconds=limits.seconds,
                max_bytes=limits.max_bytes_per_arm,
            )
        receiver = ArmReceiver(
            monitor=monitor,
            sink=publisher,
            relays=list(cfg.relay),
            raw=self._raw,
            history=history,
        )
        return monitor, publisher, receiver

    def _check_receive_buffers(self) -> None:
        """One warning when the kernel granted a socket less receive buffer than asked
        (``net.core.rmem_max``): a pause then drops datagrams sooner."""
        short = [p for p in self.ports if p.receive_buffer < p.receive_buffer_wanted]
        if short:
            worst = min(short, key=lambda p: p.receive_buffer / p.receive_buffer_wanted)
            _logger.warning(
                "%d UDP socket(s) got less receive buffer than asked, e.g. %d KiB for %s "
                "(asked %d KiB): raise net.core.rmem_max (sysctl) to keep a pause from "
                "dropping datagrams",
                len(short),
                worst.receive_buffer // 1024,
                ", ".join(worst.arm_ids),
                worst.receive_buffer_wanted // 1024,
            )

    @staticmethod
    def _on_transition(
        publisher: ArmPublisher, faults: FaultLatch
    ) -> Callable[[ArmMonitor, PushState, str], None]:
        def changed(monitor: ArmMonitor, old: PushState, reason: str) -> None:
            try:
                publisher.set_alive(monitor.push_state == "streaming")
                publisher.publish_link()
            except Exception as exc:  # never into the receive path or the push owner
                monitor.counters.publish_errors += 1
                faults.failed(exc)

        return changed

    async def _freshness_loop(self) -> None:
        while True:
            await asyncio.sleep(FRESHNESS_TICK_S)
            for arm in self.arms.values():
                _guarded(arm, _refresh)

    async def _periodic_loop(self) -> None:
        """Each arm once per ``PERIODIC_PUBLISH_S``, spread over ``PERIODIC_SLICES`` ticks:
        a hundred arms' link/errors/status/thermal at once (and their senders waking
        together) held the receive loop for milliseconds once a second."""
        arms = list(self.arms.values())
        tick = 0
        while True:
            await asyncio.sleep(PERIODIC_PUBLISH_S / PERIODIC_SLICES)
            for arm in arms[tick % PERIODIC_SLICES :: PERIODIC_SLICES]:
                _guarded(arm, _publish_periodic)
            tick += 1


def _guarded(arm: ArmRuntime, step: Callable[[ArmRuntime], object]) -> None:
    """One arm's share of a shared loop: its failure is counted and logged once."""
    try:
        step(arm)
    except Exception as exc:
        arm.monitor.counters.publish_errors += 1
        arm.faults.failed(exc)
    else:
        arm.faults.ok()


def _refresh(arm: ArmRuntime) -> None:
    arm.monitor.refresh(f"no datagram for {arm.monitor.stale_after_s:g}s")


def _publish_periodic(arm: ArmRuntime) -> None:
    arm.monitor.sample_rate()
    arm.publisher.publish_periodic()


async def _cancel_within(task: asyncio.Task[None], grace_s: float) -> None:
    """Cancel ``task`` and wait up to ``grace_s``, cancelling again if a cancel was lost."""
    deadline = time.monotonic() + grace_s
    while not task.done():
        task.cancel()
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            _logger.error("gateway tasks did not stop within %.1fs", grace_s)
            return
        await asyncio.wait({task}, timeout=min(0.1, remaining))


class GatewayThread(ServiceThread[Gateway]):
    """A Gateway on its own event loop in a background thread (tests, demo)."""

    def __init__(self, config: GatewayConfig, *, policy: PushPolicy | None = None) -> None:
        super().__init__(
            Gateway(config, policy=policy),
            name="armada-gateway",
            loop_factory=eventloop.loop_factory(config.gateway.event_loop),
        )

    @property
    def gateway(self) -> Gateway:
        return self.service

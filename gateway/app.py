"""The composition root: one process, every configured arm.

    per arm:  ArmReceiver (UDP)  --decode-->  ArmMonitor  -->  ArmPublisher (Zenoh)
              PushOwner (TCP)  keeps the controller pushing to the receiver's port
    shared:   the Zenoh session, one ReliableSender thread, a freshness ticker (100 ms)
              and a periodic publisher (1 s)

Nothing imports this module except the CLI and the tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace

import zenoh

from gateway.config import ArmConfig, GatewayConfig
from gateway.errors import GatewayError
from gateway.metrics import MetricsServer, start_metrics_server
from gateway.monitor import ArmMonitor, PushState
from gateway.publisher import ArmPublisher, ReliableSender
from gateway.push import PushOwner, PushPolicy, PushRequest
from gateway.receiver import ArmReceiver
from gateway.session import open_session

_logger = logging.getLogger(__name__)

FRESHNESS_TICK_S = 0.1
PERIODIC_PUBLISH_S = 1.0
#: The receive socket listens on every local address; the controller only knows report_ip.
UDP_BIND_HOST = "0.0.0.0"


@dataclass
class ArmRuntime:
    config: ArmConfig
    monitor: ArmMonitor
    publisher: ArmPublisher
    receiver: ArmReceiver
    udp_port: int
    owner: PushOwner


def _policy_from(config: GatewayConfig, base: PushPolicy | None) -> PushPolicy:
    """The timing constants of ``base`` (tests shorten them) with the configured ones."""
    return replace(
        base or PushPolicy(),
        check_interval_s=config.gateway.check_interval_s,
        connect_timeout_s=config.gateway.connect_timeout_s,
        reply_timeout_s=config.gateway.reply_timeout_s,
    )


async def _resolve_sources(host: str) -> set[str]:
    """The addresses datagrams from this controller may come from (IPv4).

    A name that does not resolve now is not fatal: the push owner adds the address of
    the TCP link to the controller once it connects.
    """
    loop = asyncio.get_running_loop()
    try:
        infos = await loop.getaddrinfo(host, None, family=socket.AF_INET, type=socket.SOCK_DGRAM)
    except OSError as exc:
        _logger.warning("cannot resolve %s yet (%s); accepting its TCP peer address", host, exc)
        return set()
    return {str(info[4][0]) for info in infos}


class Gateway:
    """Runs until ``stop()``; ``ready`` is set once every socket is bound."""

    def __init__(self, config: GatewayConfig, *, policy: PushPolicy | None = None) -> None:
        self.config = config
        self.policy = _policy_from(config, policy)
        self.arms: dict[str, ArmRuntime] = {}
        self.ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._metrics: MetricsServer | None = None
        #: The bound Prometheus port (``[metrics] listen`` may ask for 0), once ready.
        self.metrics_port: int | None = None

    def stop(self) -> None:
        """Thread-safe: ask ``run`` to finish."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            loop.call_soon_threadsafe(stop.set)

    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        session = await asyncio.to_thread(open_session, self.config.zenoh)
        sender = ReliableSender()
        try:
            await self._serve(session, sender)
        finally:
            if self._metrics is not None:
                self._metrics.close()
            for arm in self.arms.values():
                arm.receiver.close()
                with contextlib.suppress(zenoh.ZError):
                    arm.publisher.close()
            sender.close()
            session.close()
            _logger.info("gateway %s stopped", self.config.gateway.id)

    async def _serve(self, session: zenoh.Session, sender: ReliableSender) -> None:
        assert self._loop is not None and self._stop is not None
        for arm_config in self.config.arms:
            self.arms[arm_config.id] = await self._start_arm(arm_config, session, sender)
        metrics = self.config.metrics
        self._metrics = start_metrics_server(
            [arm.monitor for arm in self.arms.values()],
            host=metrics.listen_host,
            port=metrics.listen_port,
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
            runners = [
                tasks.create_task(arm.owner.run(), name=f"armada[{arm_id}].push_owner")
                for arm_id, arm in self.arms.items()
            ]
            runners.append(tasks.create_task(self._freshness_loop(), name="armada.freshness"))
            runners.append(tasks.create_task(self._periodic_loop(), name="armada.periodic"))
            await self._stop.wait()
            for task in runners:
                task.cancel()

    async def _start_arm(
        self, cfg: ArmConfig, session: zenoh.Session, sender: ReliableSender
    ) -> ArmRuntime:
        assert self._loop is not None
        monitor = ArmMonitor(
            arm_id=cfg.id,
            host=cfg.host,
            stale_after_s=cfg.stale_after_s,
            push_period_s=cfg.push_period_s,
            sources=await _resolve_sources(cfg.host),
        )
        publisher = ArmPublisher(
            session=session,
            key_prefix=self.config.zenoh.key_prefix,
            express=self.config.zenoh.express,
            monitor=monitor,
            sender=sender,
            loop=self._loop,
        )
        receiver = ArmReceiver(
            monitor=monitor,
            sink=publisher,
            relays=list(cfg.relay),
        )
        try:
            udp_port = receiver.open(bind_host=UDP_BIND_HOST, port=cfg.udp_port)
        except OSError as exc:
            raise GatewayError(
                f"arm {cfg.id}: cannot receive on UDP port {cfg.udp_port}: {exc.strerror or exc}"
            ) from exc
        request = PushRequest(
            host=cfg.host,
            port=cfg.port,
            udp_port=udp_port,
            cycle=cfg.cycle,
            report_ip=cfg.report_ip,
            force_coordinate=cfg.force_coordinate,
            custom=dict(cfg.custom),
        )
        owner = PushOwner(monitor=monitor, request=request, policy=self.policy)
        monitor.on_transition(self._on_transition(publisher))
        return ArmRuntime(cfg, monitor, publisher, receiver, udp_port, owner)

    @staticmethod
    def _on_transition(publisher: ArmPublisher) -> Callable[[ArmMonitor, PushState, str], None]:
        def changed(monitor: ArmMonitor, old: PushState, reason: str) -> None:
            publisher.set_alive(monitor.push_state == "streaming")
            publisher.publish_link()

        return changed

    async def _freshness_loop(self) -> None:
        while True:
            await asyncio.sleep(FRESHNESS_TICK_S)
            for arm in self.arms.values():
                arm.monitor.refresh(f"no datagram for {arm.monitor.stale_after_s:g}s")

    async def _periodic_loop(self) -> None:
        while True:
            await asyncio.sleep(PERIODIC_PUBLISH_S)
            for arm in self.arms.values():
                arm.monitor.sample_rate()
                arm.publisher.publish_periodic()


class GatewayThread:
    """Runs a Gateway on its own event loop in a background thread (tests, demo)."""

    def __init__(self, config: GatewayConfig, *, policy: PushPolicy | None = None) -> None:
        self.gateway = Gateway(config, policy=policy)
        self._thread = threading.Thread(target=self._run, name="armada-gateway", daemon=True)
        self._error: BaseException | None = None

    def _run(self) -> None:
        try:
            asyncio.run(self.gateway.run())
        except BaseException as exc:  # reported by __enter__/__exit__
            self._error = exc
            self.gateway.ready.set()

    def __enter__(self) -> Gateway:
        self._thread.start()
        if not self.gateway.ready.wait(15):
            raise TimeoutError("gateway did not start within 15 s")
        if self._error is not None:
            raise self._error
        return self.gateway

    def __exit__(self, *exc: object) -> None:
        self.gateway.stop()
        self._thread.join(5)
        if self._error is not None:
            raise self._error

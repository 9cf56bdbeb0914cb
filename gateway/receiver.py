"""The UDP socket of one arm: source filter -> relay -> decode -> state -> publish.

``datagram_received`` stays thin: no awaits, no logging per datagram, no tasks. A refused
datagram is counted (per reason) and kept in a small ring for ``--debug`` dumps.
"""

from __future__ import annotations

import asyncio
import socket
from typing import Protocol, cast

from armada.protocol import ArmState, DecodeError, decode_datagram
from gateway.monitor import ArmMonitor

#: Kernel receive buffer asked for: ~2 s of a 1.7 KB datagram every 5 ms, plus bursts.
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


class TelemetrySink(Protocol):
    """Where decoded datagrams go (the Zenoh publisher)."""

    def publish_datagram(self, monitor: ArmMonitor, state: ArmState, ts: float) -> None: ...


class ArmReceiver(asyncio.DatagramProtocol):
    def __init__(
        self,
        *,
        monitor: ArmMonitor,
        sink: TelemetrySink,
        sources: frozenset[str],
        relays: list[tuple[str, int]],
    ) -> None:
        self._monitor = monitor
        self._sink = sink
        self._sources = sources
        self._relays = relays
        self._transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | bytes | int, ...]) -> None:
        monitor = self._monitor
        if addr[0] not in self._sources:
            monitor.counters.rejected += 1
            return
        if self._relays:
            self._relay(data)
        try:
            state = decode_datagram(data)
        except DecodeError as exc:
            monitor.reject_undecodable(data, exc)
            return
        ts = monitor.accept(state)
        self._sink.publish_datagram(monitor, state, ts)

    def _relay(self, data: bytes) -> None:
        transport = self._transport
        assert transport is not None
        for target in self._relays:
            try:
                transport.sendto(data, target)
            except OSError:
                self._monitor.counters.relay_errors += 1

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a relay target that is not listening, typically.
        self._monitor.counters.relay_errors += 1


async def open_receiver(
    receiver: ArmReceiver, *, bind_host: str, port: int
) -> tuple[asyncio.DatagramTransport, int]:
    """Bind the arm's UDP socket; return the transport and the bound port."""
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        sock.bind((bind_host, port))
    except OSError:
        sock.close()
        raise
    transport, _ = await loop.create_datagram_endpoint(lambda: receiver, sock=sock)
    return transport, sock.getsockname()[1]

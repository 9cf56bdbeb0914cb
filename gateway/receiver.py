"""The UDP sockets of the arms: one datagram, read top to bottom.

    socket --> which arm? --> source filter --> relay --> decode --> state --> publish
    (UdpPort)  (shared port:   (monitor.accepts)           |        (monitor    (sink: the
               its source                                  v         .accept)    Zenoh
               address)                             refused: counted             publisher)
                                                    per reason, kept                 |
                                                                                     v
                                                       push state due? -> refreshed after
                                                       the batch, as its own loop callback

A ``UdpPort`` is one bound socket: one arm's (its own ``udp_port``, or 0), or several
arms' that share a ``udp_port`` (``[[arms]] udp_port``, gateway.config). On a shared
port each datagram is given to the arm whose expected source it comes from: one of the
arm's controller addresses (``host`` resolved, and the peer of each TCP link to it) and,
where ``source_port`` is set, that source port (arms behind one address are told apart
by the port their controller sends from). The routes are two dicts rebuilt when an arm
learns an address, so the lookup is two dict reads a datagram. A datagram from no arm's
source, or from an address two arms claim (two host names that resolve to one address),
is counted on the port (``UdpPort.rejected``, in ``armada_udp_rejected_total``) and
dropped, never given to an arm.

State changes flow one way, down the path: the receiver writes the arm's state once per
datagram and hands the decoded datagram to the publisher; nothing it calls publishes
``link`` or toggles liveliness. When the first datagram after a pause makes the push
state due for a change, the refresh (and what it publishes) runs as a separate event
loop callback once the receive is done.

The socket is non-blocking and registered with the event loop's selector; each time it
is readable the port drains up to ``MAX_BATCH`` datagrams (asyncio's datagram
transport reads one per wake-up, which costs a selector round per datagram). With many
arms on one port a wake-up reads the datagrams of many arms, up to ``MAX_BATCH`` per
arm (at most ``MAX_SHARED_BATCH`` datagrams, ``MAX_SHARED_BATCH_BYTES`` held): one
selector round per batch, where one socket per arm costs one per datagram when the arms
push in phase. Past one datagram per arm (the loop fell behind) a shared port hands each
arm its datagrams in a run, as separate sockets do (``UdpPort._read_shared``). The
path stays thin: no awaits, no logging per datagram, no tasks. A refused datagram is
counted (per reason) and kept in a small ring for ``--debug`` dumps.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import sys
import time
from collections.abc import Sequence
from typing import Protocol

from armada.contract.protocol import ArmState, DecodeError, decode_datagram
from gateway.faults import FaultLatch
from gateway.monitor import ArmMonitor

_logger = logging.getLogger(__name__)

#: Kernel receive buffer asked for per arm of a socket (Linux doubles it): ~1 s of 1.7 KB
#: datagrams every 5 ms with the kernel's per-datagram overhead, enough for pauses like a
#: metrics scrape, small enough that a gateway that fell behind drops old data rather
#: than lag for long. A shared port asks for this times its arms, up to
#: ``MAX_RECEIVE_BUFFER_BYTES``; the kernel caps what it grants at ``net.core.rmem_max``
#: (``UdpPort.open`` says when it granted less).
RECEIVE_BUFFER_BYTES = 1024 * 1024
#: What one shared socket asks for at most (64 arms' worth).
MAX_RECEIVE_BUFFER_BYTES = 64 * RECEIVE_BUFFER_BYTES
#: Datagrams read per wake-up at most, so one busy socket cannot starve the others nor
#: the loop's other work (push owners, the freshness and periodic loops).
MAX_BATCH = 64
#: A shared port reads up to ``MAX_BATCH`` per arm a wake-up (what as many sockets of one
#: arm each would), at most this many datagrams ...
MAX_SHARED_BATCH = 4096
#: ... and, of those it holds to hand on in runs (``UdpPort._read_shared``), at most this
#: many bytes (4096 datagrams of 1.7 KB are 7 MB; of 64 KB, a flood's, 256 MB).
MAX_SHARED_BATCH_BYTES = 8 * 1024 * 1024
_MAX_DATAGRAM = 65536
#: Linux's SO_RCVBUFFORCE (asm-generic/socket.h), which Python's socket module lacks.
_SO_RCVBUFFORCE: int | None = 33 if sys.platform == "linux" else None


class TelemetrySink(Protocol):
    """Where decoded datagrams go (the Zenoh publisher): ``seq`` is the arm's counter."""

    def publish_datagram(self, state: ArmState, ts: float, seq: int) -> None: ...


class RawSink(Protocol):
    """Where accepted raw datagrams are recorded (``armada.runtime.rawlog.RawRecorder``);
    never blocks."""

    def write(self, arm_id: str, ts: float, data: bytes) -> None: ...


class HistorySink(Protocol):
    """Where accepted datagrams are kept for the history queryable (``gateway.history``)."""

    def append(self, ts: float, data: bytes, seq: int) -> None: ...


class ArmReceiver:
    """One arm's share of the path, from its source check to the publish (``UdpPort``
    reads the socket and hands each datagram to the arm it comes from)."""

    def __init__(
        self,
        *,
        monitor: ArmMonitor,
        sink: TelemetrySink,
        relays: list[tuple[str, int]],
        raw: RawSink | None = None,
        history: HistorySink | None = None,
    ) -> None:
        self.monitor = monitor
        self._sink = sink
        self.relays = relays
        self._raw = raw
        self._history = history
        #: the socket of the arm's port (relays are sent from it), while it is open
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._refresh_pending = False
        self._faults = FaultLatch(_logger, f"arm {monitor.arm_id}: publishing a datagram")

    def attach(self, sock: socket.socket | None, loop: asyncio.AbstractEventLoop | None) -> None:
        """The port's socket and loop (None, None: the port closed)."""
        self._sock = sock
        self._loop = loop

    def datagram_received(self, data: bytes, addr: tuple[str, int], ts: float) -> None:
        """One datagram, ``ts`` the wall-clock time it was read from the socket."""
        if not self.monitor.accepts(addr[0], addr[1]):
            self.monitor.counters.rejected += 1
            return
        self.handle(data, ts)

    def handle(self, data: bytes, ts: float) -> None:
        """A datagram from one of the arm's sources (a shared port's route already chose
        the arm by them: the check is not made twice)."""
        monitor = self.monitor
        if self.relays:
            self._relay(data)
        if self._raw is not None:  # before decoding: undecodable datagrams are kept too
            self._raw.write(monitor.arm_id, ts, data)
        try:
            state = decode_datagram(data)
        except DecodeError as exc:
            monitor.reject_undecodable(data, exc)
            return
        refresh_due = monitor.accept(state, ts)
        if self._history is not None:  # accepted ones only: what the history answers
            self._history.append(ts, data, monitor.seq)
        try:
            self._sink.publish_datagram(state, ts, monitor.seq)
        except Exception as exc:  # counted and logged once; the next datagram tries again
            monitor.counters.publish_errors += 1
            self._faults.failed(exc)
        else:
            if self._faults.failing:
                self._faults.ok()
        if refresh_due and not self._refresh_pending and self._loop is not None:
            self._refresh_pending = True
            self._loop.call_soon(self._refresh)

    def _refresh(self) -> None:
        """After the receive: the push state catches up with the data (listeners run here)."""
        self._refresh_pending = False
        self.monitor.refresh("datagrams arriving")

    def _relay(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            return
        for target in self.relays:
            try:
                sock.sendto(data, target)
            except OSError:  # full send buffer, or a target that refused the last one
                self.monitor.counters.relay_errors += 1


class UdpPort:
    """One bound UDP socket and the arms that push to it: one arm, or several sharing it.

    With one arm every datagram goes to that arm, whose source check counts a stranger
    as the arm's ``rejected``. With several, ``_route`` finds the arm from the source
    address, and a datagram no arm expects is counted here (``rejected``).
    """

    def __init__(self, receivers: Sequence[ArmReceiver]) -> None:
        if not receivers:
            raise ValueError("a UDP port needs at least one arm")
        self.receivers = tuple(receivers)
        self.shared = len(self.receivers) > 1
        #: shared port: datagrams from no arm's source (or from one two arms claim)
        self.rejected = 0
        #: the receive buffer asked for and what the kernel granted (bytes, ``SO_RCVBUF``
        #: as Linux reads it back: twice what was set, for its bookkeeping), once open
        self.receive_buffer_wanted = 2 * min(
            RECEIVE_BUFFER_BYTES * len(self.receivers), MAX_RECEIVE_BUFFER_BYTES
        )
        self.receive_buffer = 0
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        #: datagrams to read at the next wake-up (adapts to how many are queued), at most
        self._batch = 1
        self._max_batch = min(MAX_BATCH * len(self.receivers), MAX_SHARED_BATCH)
        #: every read lands here and is copied out at its own size: ``recvfrom(65536)``
        #: allocates 64 KiB per datagram and shrinks it in place, and the history keeps a
        #: second of them alive per arm, pinning the rest of each block in the heap
        self._buffer = memoryview(bytearray(_MAX_DATAGRAM))
        #: shared port: (ip, port) -> the arm with that source_port; ip -> the arm without
        #: one (None: claimed by two arms); (ip, port) claimed by two arms with that port
        self._exact: dict[tuple[str, int], ArmReceiver] = {}
        self._by_ip: dict[str, ArmReceiver | None] = {}
        self._refused: set[tuple[str, int]] = set()
        #: shared port: each source two or more arms expect (``ip`` or ``ip:port``) -> their
        #: ids; its datagrams are refused (the gateway refuses to start with one)
        self.ambiguous: dict[str, list[str]] = {}
        self._ambiguous_logged: set[str] = set()
        if self.shared:
            self._rebuild_routes()
            for receiver in self.receivers:
                receiver.monitor.on_sources_changed(self._rebuild_routes)

    @property
    def arm_ids(self) -> list[str]:
        return [r.monitor.arm_id for r in self.receivers]

    def open(self, *, bind_host: str, port: int) -> int:
        """Bind the socket and start reading; return the bound port."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._size_receive_buffer(sock)
            sock.bind((bind_host, port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._loop = asyncio.get_running_loop()
        for receiver in self.receivers:
            receiver.attach(sock, self._loop)
        self._loop.add_reader(sock.fileno(), self._on_readable)
        bound: int = sock.getsockname()[1]
        return bound

    def _size_receive_buffer(self, sock: socket.socket) -> None:
        """``SO_RCVBUF``; above ``net.core.rmem_max`` ``SO_RCVBUFFORCE`` where the process
        may (CAP_NET_ADMIN), else what the kernel granted (``receive_buffer`` says)."""
        asked = self.receive_buffer_wanted // 2
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, asked)
        granted: int = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if granted < self.receive_buffer_wanted and _SO_RCVBUFFORCE is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, asked)
            except PermissionError:
                pass
            else:
                granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.receive_buffer = granted

    def close(self) -> None:
        if self._sock is not None and self._loop is not None:
            self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
            for receiver in self.receivers:
                receiver.attach(None, None)

    def _rebuild_routes(self) -> None:
        """The routes from the arms' sources; an address two arms claim routes nowhere."""
        claims: dict[tuple[str, int | None], list[ArmReceiver]] = {}
        for receiver in self.receivers:
            monitor = receiver.monitor
            for ip in monitor.sources:
                claims.setdefault((ip, monitor.source_port), []).append(receiver)
        exact: dict[tuple[str, int], ArmReceiver] = {}
        by_ip: dict[str, ArmReceiver | None] = {}
        refused: set[tuple[str, int]] = set()
        ambiguous: dict[str, list[str]] = {}
        for (ip, port), claimants in claims.items():
            found = claimants[0] if len(claimants) == 1 else None
            if port is None:
                by_ip[ip] = found
            elif found is None:
                refused.add((ip, port))
            else:
                exact[(ip, port)] = found
            if found is not None:
                continue
            source = ip if port is None else f"{ip}:{port}"
            ambiguous[source] = [r.monitor.arm_id for r in claimants]
            if self._sock is not None and source not in self._ambiguous_logged:
                self._ambiguous_logged.add(source)  # learned while running: a TCP peer
                _logger.warning(
                    "arms %s share a UDP port and each expects datagrams from %s: those are "
                    "refused (counted as rejected); give each arm its source_port",
                    ", ".join(ambiguous[source]),
                    source,
                )
        self._exact, self._by_ip, self._refused = exact, by_ip, refused
        self.ambiguous = ambiguous

    def _route(self, addr: tuple[str, int]) -> ArmReceiver | None:
        """The arm a shared port's datagram from ``addr`` belongs to (None: no arm's)."""
        found = self._exact.get(addr)
        if found is None and addr not in self._refused:
            found = self._by_ip.get(addr[0])
        return found

    def _on_readable(self) -> None:
        """Read up to ``_batch`` datagrams: as many as were queued last time, doubled when
        all of them were there (up to ``MAX_BATCH``). A read that finds the queue empty
        costs a syscall and an exception; at one datagram per wake-up (many arms, each at
        200 Hz, each on its own socket) this reads one and stops, and the selector wakes
        us again if more came."""
        sock = self._sock
        assert sock is not None
        limit = self._batch
        if self.shared:
            self._read_shared(sock, limit)
            return
        buffer = self._buffer
        receiver = self.receivers[0]
        for count in range(limit):
            try:
                size, addr = sock.recvfrom_into(buffer)
                data = buffer[:size].tobytes()
            except (BlockingIOError, InterruptedError):
                self._batch = max(1, count)
                return
            except OSError:  # ICMP errors of relay sends surface here (ECONNREFUSED)
                self._relay_error()
                continue
            receiver.datagram_received(data, addr, time.time())
        self._batch = min(2 * limit, MAX_BATCH)

    def _read_shared(self, sock: socket.socket, limit: int) -> None:
        """As ``_on_readable``, each datagram to the arm it comes from, up to
        ``MAX_BATCH`` per arm. The first datagram per arm's worth of a wake-up is handed on
        as it is read; past that the loop fell behind, and the rest are handed on after the
        read, each arm's in a row, in their order. A socket per arm that fell behind gives
        each arm a run of datagrams at a time, and a run costs less a datagram than the
        arms interleaved (each arm's objects stay in the CPU's caches): without the runs, a
        shared port that fell behind stayed behind at a load that separate sockets caught
        up from (docs/benchmarks.md, "One socket for many arms")."""
        buffer = self._buffer
        route = self._route
        arms = len(self.receivers)
        runs: dict[ArmReceiver, list[tuple[bytes, float]]] | None = None
        held = 0
        for count in range(limit):
            try:
                size, addr = sock.recvfrom_into(buffer)
            except (BlockingIOError, InterruptedError):
                self._batch = max(1, count)
                break
            except OSError:  # ICMP errors of relay sends surface here (ECONNREFUSED)
                self._relay_error()
                continue
            ts = time.time()
            receiver = route(addr)
            if receiver is None:
                self.rejected += 1
                continue
            data = buffer[:size].tobytes()
            if count < arms:
                try:
                    receiver.handle(data, ts)  # (the route is the arm's source check)
                except Exception as exc:  # a fault of one arm's path: the others' go on
                    self._run_failed(receiver, exc)
                continue
            if runs is None:
                runs = {}
            run = runs.get(receiver)
            if run is None:
                runs[receiver] = [(data, ts)]
            else:
                run.append((data, ts))
            held += size
            if held >= MAX_SHARED_BATCH_BYTES:  # the rest stays queued for the next wake-up
                break
        else:
            self._batch = min(2 * limit, self._max_batch)
        if runs is not None:
            for receiver, run in runs.items():
                try:
                    for data, ts in run:
                        receiver.handle(data, ts)
                except Exception as exc:  # a fault of one arm's path: the others' runs go on
                    self._run_failed(receiver, exc)

    def _run_failed(self, receiver: ArmReceiver, exc: Exception) -> None:
        """What the loop does with an exception out of a reader (logged by its handler),
        without ending the batch of the other arms on the port."""
        assert self._loop is not None
        self._loop.call_exception_handler(
            {
                "message": f"arm {receiver.monitor.arm_id}: handing on a datagram",
                "exception": exc,
            }
        )

    def _relay_error(self) -> None:
        """An ICMP error of a relay send: the socket does not say whose, so the first arm
        with relays counts it (on a port of one arm: that arm)."""
        for receiver in self.receivers:
            if receiver.relays:
                receiver.monitor.counters.relay_errors += 1
                return
        self.receivers[0].monitor.counters.relay_errors += 1

"""Per-arm runtime state: the latest decoded datagram, link health and counters.

One ``ArmMonitor`` per configured arm. The receiver writes it once per datagram
(``accept``, which records and notifies nobody); the push owner writes the TCP link
phase and the sources it learns; the publisher and the metrics collector read it.
Transition listeners run from ``refresh`` only, never inside ``accept``: the receiver
calls ``refresh`` after its receive when ``accept`` says one is due. Everything runs on
the gateway's event loop except the metrics collector, which reads plain attributes (a
consistent-enough snapshot for a scrape).

Push states (``push_state``), derived from the link phase and the data flow::

    connecting   opening the TCP link to the controller
    configuring  sending set_realtime_push, verifying it with get_realtime_push, and
                 waiting (up to stale_after) for the first datagram
    streaming    fresh datagrams arrive (within stale_after)
    stale        the push is configured but no datagram for stale_after seconds
    conflict     another tool keeps taking the push over; re-asserting slowly
    down         no TCP link to the controller and no data
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final, Literal

from armada.contract.payloads import PushState
from armada.contract.protocol import ArmState, DecodeError
from armada.contract.protocol.errors import DECODE_REASONS, DecodeReason

_logger = logging.getLogger(__name__)

#: Every push state, in the order of the metrics' label values (``get_args(PushState)``).
PUSH_STATES: tuple[PushState, ...] = (
    "connecting",
    "configuring",
    "streaming",
    "stale",
    "conflict",
    "down",
)
LinkPhase = Literal["connecting", "configuring", "asserted", "down"]
ReassertReason = Literal["stale", "takeover", "reconnect", "wrong_config"]
REASSERT_REASONS: tuple[ReassertReason, ...] = ("stale", "takeover", "reconnect", "wrong_config")

#: How many refused datagrams each arm keeps for ``--debug`` dumps.
BAD_DATAGRAM_RING = 8
#: The receive rate is measured over this window (seconds).
RATE_WINDOW_S = 10.0
#: ``loss_ratio`` is known once the arm has streamed for this long within the rate
#: window (seconds): over a shorter span the +-1 datagram at either end and a push just
#: begun would read as loss.
LOSS_MIN_WINDOW_S: Final = 5.0


@dataclass(slots=True)
class BadDatagram:
    ts: float
    reason: DecodeReason
    detail: str
    data: bytes


@dataclass(slots=True)
class ControllerInfo:
    """What the read-only queries told us about the controller."""

    model: str = ""
    push_target: str = ""


@dataclass(slots=True)
class LinkCounters:
    datagrams: int = 0
    decode_errors: dict[DecodeReason, int] = field(
        default_factory=lambda: dict.fromkeys(DECODE_REASONS, 0)
    )
    rejected: int = 0
    relay_errors: int = 0
    reassertions: dict[ReassertReason, int] = field(
        default_factory=lambda: dict.fromkeys(REASSERT_REASONS, 0)
    )
    tcp_lines_too_long: int = 0
    takeovers: int = 0
    #: reliable payloads replaced by a newer one of the same key before they were sent
    events_coalesced: int = 0
    #: Zenoh puts or publish steps that failed (the datagram itself was accepted)
    publish_errors: int = 0
    #: unexpected errors in this arm's link handling, caught so that other arms go on
    internal_errors: int = 0


class ArmMonitor:
    """The gateway's view of one arm."""

    def __init__(
        self,
        *,
        arm_id: str,
        host: str,
        stale_after_s: float,
        push_period_s: float,
        sources: set[str] | None = None,
        source_port: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.arm_id = arm_id
        self.host = host
        self.stale_after_s = stale_after_s
        self.push_period_s = push_period_s
        #: source addresses whose datagrams are accepted: ``host`` resolved, plus the
        #: peer address of every TCP link to the controller
        self.sources: set[str] = set() if sources is None else sources
        #: ``[[arms]] source_port``: the UDP port the controller sends from (None: any)
        self.source_port = source_port
        self._sources_listeners: list[Callable[[], None]] = []
        self._clock = clock
        self._wall_clock = wall_clock
        self.latest: ArmState | None = None
        self.seq = 0
        self.last_datagram_ts = 0.0  # wall clock, for payloads and metrics
        self._last_datagram_mono = -1e18
        self._asserted_mono = -1e18
        self.counters = LinkCounters()
        self.info = ControllerInfo()
        self.controller_connected = False
        self.in_conflict = False
        self.phase: LinkPhase = "connecting"
        self.push_state: PushState = "connecting"
        self.bad_datagrams: collections.deque[BadDatagram] = collections.deque(
            maxlen=BAD_DATAGRAM_RING
        )
        self._rate_marks: collections.deque[tuple[float, int]] = collections.deque()
        self.rate_hz = 0.0
        #: the first rate mark taken while streaming; None while not streaming
        self._streaming_mark: tuple[float, int] | None = None
        #: 1 - received / expected over ``loss_window_s``; None until known
        self.loss_ratio: float | None = None
        self.loss_window_s: float | None = None
        self._listeners: list[Callable[[ArmMonitor, PushState, str], None]] = []

    # --- written by the receiver, once per datagram --------------------------------------

    def accepts(self, source_ip: str, source_port: int) -> bool:
        """Datagrams from ``(source_ip, source_port)`` belong to this arm."""
        return source_ip in self.sources and self.source_port in (None, source_port)

    def accept(self, state: ArmState, ts: float) -> bool:
        """Record one decoded datagram read from the socket at ``ts`` (wall clock).

        Returns True when the push state is due for a ``refresh`` (data arrives while
        it is not ``streaming``); the caller refreshes once its receive is done.
        """
        self.latest = state
        self.seq += 1
        self.counters.datagrams += 1
        self.last_datagram_ts = ts
        self._last_datagram_mono = self._clock()
        return self.push_state != "streaming" and not self.in_conflict

    def reject_undecodable(self, data: bytes, error: DecodeError) -> None:
        self.counters.decode_errors[error.reason] += 1
        self.bad_datagrams.append(
            BadDatagram(self._wall_clock(), error.reason, error.detail, data[:2048])
        )

    # --- written by the push owner ---------------------------------------------------------

    def add_source(self, source_ip: str) -> None:
        """Accept datagrams from ``source_ip`` too (the peer of a TCP link to the controller);
        the listeners of ``on_sources_changed`` run when it is new."""
        if source_ip in self.sources:
            return
        self.sources.add(source_ip)
        for listener in self._sources_listeners:
            listener()

    def on_sources_changed(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after ``add_source`` added an address (a shared port's routes)."""
        self._sources_listeners.append(listener)

    def set_phase(self, phase: LinkPhase, reason: str) -> None:
        if phase == "asserted" and self.push_state != "stale":
            self._asserted_mono = self._clock()  # a re-assert while stale stays stale
        self.phase = phase
        self.controller_connected = phase in ("configuring", "asserted")
        self.refresh(reason)

    def set_conflict(self, in_conflict: bool, reason: str) -> None:
        self.in_conflict = in_conflict
        self.refresh(reason)

    # --- derived state --------------------------------------------------------------------

    @property
    def fresh(self) -> bool:
        """A datagram arrived within ``stale_after_s``."""
        return self._clock() - self._last_datagram_mono <= self.stale_after_s

    @property
    def silent_for_s(self) -> float:
        return self._clock() - self._last_datagram_mono

    def refresh(self, reason: str) -> PushState:
        """Re-derive ``push_state``; log and notify a transition once."""
        new = self._derive()
        old = self.push_state
        if new != old:
            self.push_state = new
            if new != "streaming":  # the transition's link says no loss, as the next ones
                self._forget_loss()
            _logger.info("arm %s: push %s -> %s (%s)", self.arm_id, old, new, reason)
            for listener in self._listeners:
                listener(self, old, reason)
        return new

    def on_transition(self, listener: Callable[[ArmMonitor, PushState, str], None]) -> None:
        """Call ``listener(monitor, old_state, reason)`` after each push-state change."""
        self._listeners.append(listener)

    def _derive(self) -> PushState:
        if self.in_conflict:
            return "conflict"
        if self.fresh:
            return "streaming"
        if self.phase == "asserted":
            # Just asserted: the first datagram gets stale_after to arrive.
            waited_s = self._clock() - self._asserted_mono
            return "stale" if waited_s > self.stale_after_s else "configuring"
        return self.phase

    def sample_rate(self) -> float:
        """Update ``rate_hz`` and the loss from the datagram counter; call about once a
        second (the counter is all the receive path pays: both are derived here)."""
        now = self._clock()
        count = self.counters.datagrams
        marks = self._rate_marks
        marks.append((now, count))
        while len(marks) > 2 and now - marks[1][0] >= RATE_WINDOW_S:
            marks.popleft()
        first_t, first_n = marks[0]
        elapsed = now - first_t
        self.rate_hz = (count - first_n) / elapsed if elapsed > 0 else 0.0
        self._sample_loss(now, count)
        return self.rate_hz

    def _sample_loss(self, now: float, count: int) -> None:
        """``loss_ratio``: the share of the datagrams the configured cycle makes expected
        that were not accepted, over the rate window, counted only from the first mark
        taken while streaming (a push that is starting, stale or taken over is not loss:
        ``push_state`` says so). Clamped at 0; None until it covers ``LOSS_MIN_WINDOW_S``.
        The controller numbers no datagram (docs/protocol.md), so it is rate-based."""
        if self.push_state != "streaming":
            self._forget_loss()
            return
        if self._streaming_mark is None:
            self._streaming_mark = (now, count)
        start_t, start_n = self._streaming_mark
        first_t, first_n = self._rate_marks[0]
        if first_t > start_t:  # streaming for longer than the window: the window's start
            start_t, start_n = first_t, first_n
        window_s = now - start_t
        if window_s < LOSS_MIN_WINDOW_S:
            self.loss_ratio = self.loss_window_s = None
            return
        expected = window_s / self.push_period_s
        self.loss_ratio = max(0.0, 1.0 - (count - start_n) / expected)
        self.loss_window_s = window_s

    def _forget_loss(self) -> None:
        """Not streaming: no loss figure, and the next streaming starts a new window."""
        self._streaming_mark = None
        self.loss_ratio = self.loss_window_s = None


def link_body(monitor: ArmMonitor) -> dict[str, Any]:
    """The body of ``arm/<id>/link`` (``armada.contract.payloads.LinkPayload``): the
    gateway's link to the arm, from its monitor."""
    counters = monitor.counters
    loss, window_s = monitor.loss_ratio, monitor.loss_window_s
    return {
        "push_state": monitor.push_state,
        "controller_connected": monitor.controller_connected,
        "push_target": monitor.info.push_target,
        "last_datagram_ts": monitor.last_datagram_ts or None,
        "rate_hz": round(monitor.rate_hz, 2),
        "loss_ratio": None if loss is None else round(loss, 4),
        "loss_window_s": None if window_s is None else round(window_s, 1),
        "datagrams": counters.datagrams,
        "decode_errors": sum(counters.decode_errors.values()),
        "decode_errors_by_reason": {k: v for k, v in counters.decode_errors.items() if v},
        "rejected": counters.rejected,
        "reassertions": sum(counters.reassertions.values()),
        "reassertions_by_reason": {k: v for k, v in counters.reassertions.items() if v},
        "takeovers": counters.takeovers,
        "publish_errors": counters.publish_errors,
        "events_coalesced": counters.events_coalesced,
        "internal_errors": counters.internal_errors,
    }

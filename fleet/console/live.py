"""What the console keeps of the stream, and the feed that tells open pages to refresh.

The fleet service calls :meth:`LiveState.sample` with every decoded ``link`` and
``thermal`` message and :meth:`LiveState.transition` with every delivered alarm
transition, on the event loop; both are a few dict and deque operations, and neither
renders, reads the journal nor awaits. Pages read the state when they are asked for.

Bounds: at most ``MAX_ARMS`` arms (the engine's own bound; the oldest entry goes), a
thermal trend of ``TREND_SAMPLES`` samples per arm, and ``max_clients`` event streams,
each a flag and an event (a slow browser costs nothing: changes coalesce into one
notice per ``COALESCE_S``).
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Final

from armada.contract import payloads
from fleet.rules import MAX_ARMS

#: Thermal samples kept per arm for the arm page's trend (10 minutes at 1 Hz).
TREND_SAMPLES: Final = 600
#: Changes within this window reach an open page as one notice.
COALESCE_S: Final = 0.15
#: A page gets at most one notice per this long (so at most one refresh: a fleet that
#: alarms ten times a second costs each open page one render a second, not ten).
MIN_NOTICE_INTERVAL_S: Final = 1.0


@dataclass(slots=True)
class ArmLive:
    """The latest link report and the recent temperatures of one arm."""

    link: payloads.Link | None = None
    trend: deque[tuple[float, tuple[float, ...]]] = field(
        default_factory=lambda: deque(maxlen=TREND_SAMPLES)
    )


class Subscriber:
    """One open event stream: the arms changed since its last notice."""

    def __init__(self) -> None:
        self.changed: set[str] = set()
        self.wake = asyncio.Event()

    def note(self, arm: str) -> None:
        if len(self.changed) < MAX_ARMS:
            self.changed.add(arm)
        self.wake.set()

    def take(self) -> list[str]:
        arms, self.changed = sorted(self.changed), set()
        self.wake.clear()
        return arms


class LiveState:
    """The console's view of the stream and its subscribers (the console's loop only: the
    service hands its samples and transitions over, ``Console.sample``)."""

    def __init__(self, *, max_clients: int) -> None:
        self.max_clients = max_clients
        self._arms: OrderedDict[str, ArmLive] = OrderedDict()
        self._subscribers: set[Subscriber] = set()
        #: transitions and push-state changes seen (the pages show it as a version)
        self.changes = 0

    # --- from the service ---------------------------------------------------------------

    def sample(self, name: str, message: payloads.Sample) -> None:
        """A decoded ``link`` or ``thermal`` message (other keys are ignored)."""
        if isinstance(message, payloads.Link):
            live = self._arm(message.arm)
            before = live.link.push_state if live.link is not None else None
            live.link = message
            if before != message.push_state:
                self._changed(message.arm)
        elif isinstance(message, payloads.Thermal):
            self._arm(message.arm).trend.append((message.ts, tuple(message.temperature_c)))

    def transition(self, event: payloads.AlarmEvent) -> None:
        """An alarm transition, once delivered (journaled and published)."""
        self._changed(event.arm)

    def forget(self, arm: str) -> None:
        self._arms.pop(arm, None)
        self._changed(arm)

    # --- for the pages ------------------------------------------------------------------

    def arm(self, arm: str) -> ArmLive | None:
        return self._arms.get(arm)

    def subscribe(self) -> Subscriber | None:
        """A new event stream, or None when ``max_clients`` are open."""
        if len(self._subscribers) >= self.max_clients:
            return None
        subscriber = Subscriber()
        self._subscribers.add(subscriber)
        return subscriber

    def unsubscribe(self, subscriber: Subscriber) -> None:
        self._subscribers.discard(subscriber)

    @property
    def clients(self) -> int:
        return len(self._subscribers)

    # --- inside -------------------------------------------------------------------------

    def _arm(self, arm: str) -> ArmLive:
        live = self._arms.get(arm)
        if live is None:
            live = self._arms[arm] = ArmLive()
            while len(self._arms) > MAX_ARMS:
                self._arms.popitem(last=False)
        return live

    def _changed(self, arm: str) -> None:
        self.changes += 1
        for subscriber in self._subscribers:
            subscriber.note(arm)

"""What ``armada watch`` knows and shows, without Zenoh: a row per arm (``ArmRow``), the
active alarms and the alarm feed (``Board``, fed with raw samples it decodes with
``armada.contract.payloads``), each row's text, and the rich table (``render``).
``armada.tools.watch`` feeds it from the bus.

Which arms have a row (``docs/fleet.md``, "armada watch"):

- a row appears with the first gateway sample of the arm, or with an active alarm of it
  (an arm the fleet service alarms on that no gateway serves any more: ``no data``);
- a gateway publishes ``link`` once a second for every arm it serves, streaming or not, so
  a row with no sample for ``SILENT_AFTER_S`` is shown ``silent`` (the gateway dropped the
  arm, or is gone), whatever its last push state said;
- a row goes when the fleet service forgets the arm (a clear with
  ``detail.forgotten_by``: the row and the arm's alarms at once), or once it has had no
  sample for ``DROP_AFTER_S`` and has no active alarm. An active alarm (``arm_offline``
  for an arm gone silent) keeps the row until the alarm clears or the arm is forgotten.
  Data of the arm again makes it a row again.

Bounds on what the bus can make the board hold: ``MAX_ARMS`` rows, ``MAX_ALARMS`` active
alarms, ``FEED_LIMIT`` transitions in the feed; a sample over ``MAX_SAMPLE_BYTES`` or on a
key over ``MAX_KEY_CHARS`` is refused as it comes (``armada.tools.watch.Inbox``) and
counted bad here.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import ValidationError

from armada.contract import keys, payloads
from armada.runtime.display import clean, clock_text

#: A sample larger than this, or on a key longer than ``MAX_KEY_CHARS``, is refused as it
#: comes (counted bad): the largest the view takes (an errors list, an alarm event) are a
#: few kB, and ``INBOX_LIMIT`` samples must fit in memory whatever a peer publishes.
MAX_SAMPLE_BYTES = 64 * 1024
MAX_KEY_CHARS = 1024
#: Alarm transitions the feed shows.
FEED_LIMIT = 12
#: Arms the view tracks at most (a bound on what the bus can make it hold).
MAX_ARMS = 1000
#: Active alarms the view tracks at most (the fleet service has at most 1000 arms of at most
#: 259 alarms, but anyone on the bus can publish on fleet/alarms); further ones are refused.
MAX_ALARMS = 10_000
#: A row with no sample of its arm for this long is shown silent (gateways publish ``link``
#: once a second for every arm they serve).
SILENT_AFTER_S = 3.0
#: A row with no sample for this long and no active alarm is dropped.
DROP_AFTER_S = 60.0
#: A ``fleet/alarms`` reply lists at most this many alarms (``fleet.service.MAX_HISTORY_ROWS``):
#: a reply that long may be cut short, so it adds alarms but removes none.
FLEET_REPLY_LIMIT = 1000
_MODELS: dict[str, type[payloads.Sample]] = {
    "link": payloads.Link,
    "status": payloads.Status,
    "errors": payloads.Errors,
    "thermal": payloads.Thermal,
}


@dataclass
class ArmRow:
    """What the view knows of one arm."""

    arm: str
    #: when the row was made (the board's clock)
    created: float = 0.0
    #: when the last gateway sample of the arm came (the board's clock); None: none yet
    last_data: float | None = None
    link: payloads.Link | None = None
    status: str | None = None
    errors: list[payloads.ErrorEntry] = field(default_factory=list)
    thermal: payloads.Thermal | None = None

    def quiet_s(self, now: float) -> float:
        """Seconds without a gateway sample of the arm (since the row was made if none)."""
        return now - (self.last_data if self.last_data is not None else self.created)

    def push_text(self, now: float) -> str:
        """The push state, unless the gateways say nothing of the arm (``silent``)."""
        if self.last_data is None:
            return "no data"
        quiet = self.quiet_s(now)
        if quiet >= SILENT_AFTER_S:
            return f"silent {quiet:.0f}s"
        return self.link.push_state if self.link else "?"


@dataclass
class Board:
    """The latest of every arm and the alarm feed; fed from decoded samples.

    ``clock`` (monotonic seconds) times the samples for ``silent`` and :meth:`expire`.
    """

    prefix: str = ""
    clock: Callable[[], float] = time.monotonic
    arms: dict[str, ArmRow] = field(default_factory=dict)
    active: dict[str, payloads.AlarmEvent] = field(default_factory=dict)
    feed: collections.deque[payloads.AlarmEvent] = field(
        default_factory=lambda: collections.deque(maxlen=FEED_LIMIT)
    )
    bad_samples: int = 0
    #: samples of arms and alarms beyond MAX_ARMS / MAX_ALARMS
    refused: int = 0
    #: active alarms a resync found cleared, and alarms it found that the feed had missed
    resync_removed: int = 0
    resync_added: int = 0
    #: when the board last took a transition of each active alarm (the board's clock)
    _taken_at: dict[str, float] = field(default_factory=dict)
    #: the ``seq`` of the clear of recently cleared alarms (at most MAX_ALARMS, oldest go)
    _cleared: collections.OrderedDict[str, int] = field(default_factory=collections.OrderedDict)

    def feed_sample(self, key: str, data: bytes) -> payloads.AlarmEvent | None:
        """Take one sample; returns it when it is an alarm transition (for plain mode)."""
        try:
            if key.startswith(keys.fleet_alarms_key(self.prefix) + "/"):
                event = payloads.AlarmEvent.decode(data)
                self.take_alarm(event)
                return event
            parsed = keys.parse_arm_key(key, self.prefix)
            if parsed is not None:
                self._take_arm(*parsed, data)
        except ValidationError:
            self.bad_samples += 1
        return None

    def take_alarm(self, event: payloads.AlarmEvent, *, announce: bool = True) -> None:
        if event.state == "cleared":
            self._drop_alarm(event.id)
            self._cleared[event.id] = event.seq
            self._cleared.move_to_end(event.id)
            if len(self._cleared) > MAX_ALARMS:
                self._cleared.popitem(last=False)
            if (event.detail or {}).get("forgotten_by") is not None:
                self.forget(event.arm)  # the fleet service forgot the arm: it is gone
        elif event.id in self.active or len(self.active) < MAX_ALARMS:
            if self._row(event.arm) is None:
                return
            self.active[event.id] = event  # keeps (or makes) the arm's row
            self._taken_at[event.id] = self.clock()
        else:
            self.refused += 1
            return
        if announce:
            self.feed.append(event)

    def resync(self, requested_at: float, replies: list[list[payloads.AlarmEvent]]) -> None:
        """Put the active alarms right from the fleet service's answer to an ask made at
        ``requested_at`` (the board's clock), one list per reply.

        The answer was taken after the ask, and transitions that came meanwhile may be
        older or newer than it, so: an active alarm the answer lacks is removed only if the
        board had it before the ask (its clear was missed); an alarm of the answer is taken
        unless the board has seen a later transition of it (its ``seq``). A reply that may
        have been cut short (``FLEET_REPLY_LIMIT``) removes nothing.
        """
        if not replies:  # nobody answered: nothing is known
            return
        listed = {alarm.id: alarm for reply in replies for alarm in reply}
        if all(len(reply) < FLEET_REPLY_LIMIT for reply in replies):
            for alarm_id in list(self.active):
                if alarm_id not in listed and self._taken_at[alarm_id] < requested_at:
                    self._drop_alarm(alarm_id)
                    self.resync_removed += 1
        for alarm_id, alarm in listed.items():
            known = self.active.get(alarm_id)
            cleared = self._cleared.get(alarm_id)
            if (known is not None and known.seq >= alarm.seq) or (
                cleared is not None and cleared >= alarm.seq
            ):
                continue
            self.take_alarm(alarm, announce=False)
            if known is None and alarm_id in self.active:
                self.resync_added += 1

    def forget(self, arm: str) -> None:
        """Drop the arm's row and its active alarms."""
        self.arms.pop(arm, None)
        for alarm_id in [i for i, a in self.active.items() if a.arm == arm]:
            self._drop_alarm(alarm_id)

    def _drop_alarm(self, alarm_id: str) -> None:
        self.active.pop(alarm_id, None)
        self._taken_at.pop(alarm_id, None)

    def expire(self) -> list[str]:
        """Drop the rows with no sample for ``DROP_AFTER_S`` and no active alarm; their arms."""
        now = self.clock()
        alarmed = {a.arm for a in self.active.values()}
        gone = [
            arm
            for arm, row in self.arms.items()
            if arm not in alarmed and row.quiet_s(now) >= DROP_AFTER_S
        ]
        for arm in gone:
            del self.arms[arm]
        return gone

    def _row(self, arm: str) -> ArmRow | None:
        row = self.arms.get(arm)
        if row is None:
            if len(self.arms) >= MAX_ARMS:
                self.refused += 1
                return None
            row = self.arms[arm] = ArmRow(arm, created=self.clock())
        return row

    def _take_arm(self, arm: str, name: str, data: bytes) -> None:
        model = _MODELS.get(name)
        if model is None:
            return
        message = model.decode(data)  # a sample that does not decode is not a sign of life
        row = self._row(arm)
        if row is None:
            return
        row.last_data = self.clock()
        if isinstance(message, payloads.Link):
            row.link = message
        elif isinstance(message, payloads.Status):
            row.status = message.status
        elif isinstance(message, payloads.Errors):
            row.errors = message.errors
        elif isinstance(message, payloads.Thermal):
            row.thermal = message

    def alarms_of(self, arm: str) -> list[payloads.AlarmEvent]:
        return [a for a in self.active.values() if a.arm == arm]

    def alarms_by_arm(self) -> dict[str, list[payloads.AlarmEvent]]:
        found: dict[str, list[payloads.AlarmEvent]] = {}
        for alarm in self.active.values():
            found.setdefault(alarm.arm, []).append(alarm)
        return found


# --- what a row says -----------------------------------------------------------------------


def hottest_text(row: ArmRow) -> str:
    hottest = row.thermal.hottest() if row.thermal else None
    return f"J{hottest[0]} {hottest[1]:.1f}°C" if hottest else "-"


def errors_text(row: ArmRow) -> str:
    if not row.errors:
        return "none"
    return "; ".join(f"{e.source}{e.joint or ''} {e.hex} {e.text}" for e in row.errors[:3]) + (
        f" (+{len(row.errors) - 3})" if len(row.errors) > 3 else ""
    )


def alarms_text(alarms: list[payloads.AlarmEvent]) -> str:
    if not alarms:
        return "none"
    critical = sum(a.severity == "critical" for a in alarms)
    kinds = ", ".join(sorted({a.kind for a in alarms}))
    return f"{len(alarms)} ({critical} critical): {kinds}"


def event_line(event: payloads.AlarmEvent) -> str:
    at = _event_time(event)
    joint = f" J{event.joint}" if event.joint else ""
    code = f" {event.hex}" if event.hex else ""
    who = f" by {event.acked_by}" if event.state == "acknowledged" and event.acked_by else ""
    return (
        f"{clock_text(at)} {event.state.upper():12} {clean(event.arm)} {event.kind}{joint}"
        f"{clean(code)} [{event.severity}] {clean(event_text(event))}{clean(who)}"
    )


def event_text(event: payloads.AlarmEvent) -> str:
    """The alarm's text, and why it cleared when not by its condition (e.g. a forget)."""
    because = (event.detail or {}).get("cleared_because") if event.state == "cleared" else None
    return f"{event.text} ({because})" if because else event.text


def bad_text(board: Board) -> str:
    """What the view refused so far, in one line (nothing from the bus is dropped unsaid)."""
    return (
        f"refused so far: {board.bad_samples} bad samples (undecodable, over "
        f"{MAX_SAMPLE_BYTES} bytes or a key over {MAX_KEY_CHARS} characters), "
        f"{board.refused} beyond {MAX_ARMS} arms or {MAX_ALARMS} alarms"
    )


def rate_text(row: ArmRow, now: float, unit: str = "/s") -> str:
    """The push rate, while the gateways still say something of the arm."""
    if row.link is None or row.quiet_s(now) >= SILENT_AFTER_S:
        return "-"
    return f"{row.link.rate_hz:.0f}{unit}"


def loss_text(row: ArmRow, now: float) -> str:
    """The datagram loss the gateway reports (``link.loss_ratio``), while it says one."""
    if row.link is None or row.link.loss_ratio is None or row.quiet_s(now) >= SILENT_AFTER_S:
        return "-"
    return f"{100 * row.link.loss_ratio:.1f}%"


def summary_line(
    row: ArmRow, alarms: list[payloads.AlarmEvent], *, now: float | None = None
) -> str:
    """One plain line of a row; ``now`` on the board's clock (default: monotonic now)."""
    now = time.monotonic() if now is None else now
    push = row.push_text(now)
    rate = rate_text(row, now, "Hz")
    loss = loss_text(row, now)
    return (
        f"{clean(row.arm)}: status {clean(row.status or '-')}, push {push} {rate}, loss {loss}, "
        f"hottest {hottest_text(row)}, errors {clean(errors_text(row))}, "
        f"alarms {alarms_text(alarms)}"
    )


def _event_time(event: payloads.AlarmEvent) -> float:
    if event.state == "cleared" and event.cleared_at:
        return event.cleared_at
    if event.state == "acknowledged" and event.acked_at:
        return event.acked_at
    return event.raised_at


# --- rendering -----------------------------------------------------------------------------


def render(board: Board) -> Any:
    """A rich renderable of the whole board.

    Every cell is a :class:`rich.text.Text` of cleaned text, never markup: a ``[/]`` in
    a controller's status is shown as it is, not parsed (``armada.runtime.display``).
    """
    from rich.console import Group  # noqa: PLC0415 - rich loads only for a terminal view
    from rich.table import Table  # noqa: PLC0415
    from rich.text import Text  # noqa: PLC0415

    def cell(text: str, style: str = "") -> Text:
        return Text(clean(text), style=style)

    caption = bad_text(board) if board.bad_samples or board.refused else None
    arms = Table(title="Arms", caption=caption, expand=True)
    for column in ("arm", "status", "push", "rate", "loss", "hottest", "errors", "alarms"):
        arms.add_column(column)
    now = board.clock()
    alarmed = board.alarms_by_arm()
    for arm, row in sorted(board.arms.items()):
        push = row.push_text(now)
        style = "green" if push == "streaming" else "yellow" if push == "configuring" else "red"
        alarms = alarmed.get(arm, [])
        arms.add_row(
            cell(arm),
            cell(row.status or "-"),
            cell(push, style),
            cell(rate_text(row, now)),
            cell(loss_text(row, now)),
            cell(hottest_text(row)),
            cell(errors_text(row)),
            cell(alarms_text(alarms), "red") if alarms else cell("none"),
        )
    feed = Table(title="Alarm feed", expand=True)
    for column in ("time", "state", "arm", "kind", "severity", "text"):
        feed.add_column(column)
    for event in reversed(board.feed):
        color = {"raised": "red", "acknowledged": "yellow", "cleared": "green"}[event.state]
        joint = f" J{event.joint}" if event.joint else ""
        feed.add_row(
            cell(clock_text(_event_time(event))),
            cell(event.state, color),
            cell(event.arm),
            cell(event.kind + joint),
            cell(event.severity),
            cell(event_text(event)),
        )
    return Group(arms, feed)

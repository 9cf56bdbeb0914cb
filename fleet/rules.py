"""The alarm engine: the gateways' messages in, alarm transitions out. Pure logic.

No I/O, no threads, no clock of its own: ``clock`` (wall-clock seconds) stamps the events
(``raised_at``, ``last_seen``: display and journal only) and ``monotonic`` measures every
interval (offline, confirm, clear), so a step of the host's clock neither hides a silent
arm nor takes every streaming one offline. Both are injected. The service feeds it every
``errors``, ``status``, ``link`` and ``thermal`` message and every liveliness change,
calls :meth:`AlarmEngine.tick` about ten times a second, and after each call takes the
transitions with :meth:`AlarmEngine.drain` (journal, then Zenoh). What each kind is about
and says is in :mod:`fleet.conditions`; ``docs/fleet.md`` has the rules.

- A condition is *observed* on a message: present, absent, or unknown (no change).
  Present with no alarm: raised at once (``controller_link_down`` once present for
  ``offline_after``). Absent: the alarm clears once the condition has been observed absent
  on messages spanning ``clear_after``, with no present in between. A flapping condition
  stays one alarm, and an arm that falls silent clears nothing.
- An arm is offline when its liveliness token is withdrawn or no errors/status/thermal
  came for ``offline_after``. Its alarms of ``HELD_KINDS`` are then held: its data does not
  change them, and a pending clear starts afresh once it is back.
- An arm is *watched* once the service has seen it stream: its gateway's liveliness token
  (held exactly while the arm streams), or its data over at least ``offline_after``. Until
  then it is tentative: its data is kept (status, trend) but raises nothing, it is not in
  :meth:`arms`, it is dropped silently once silent for ``offline_after``, and a new arm
  takes the place of the oldest tentative one when the table is full. So a peer that sends
  one sample for each of many made-up ids neither pages nor locks real arms out.
- An arm is forgotten on an operator's word (:meth:`AlarmEngine.forget`): its alarms clear
  with the operator's reason and the arm is dropped. Data or a liveliness token of it later
  makes it a new arm; a withdrawn token of an arm not known creates nothing.
"""

from __future__ import annotations

import logging
import math
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Final

from armada.contract import payloads
from armada.contract.payloads import AlarmEvent, AlarmKind, ArmSummary, Severity
from fleet import conditions
from fleet.conditions import HELD_KINDS, Key, Spec, event_key, joint_key
from fleet.config import ArmRules, RulesConfig, valid_arm_id
from fleet.errors import UnknownAlarmError, UnknownArmError
from fleet.trend import ThermalTrend

_logger = logging.getLogger(__name__)

#: Arms tracked at most; messages of further arms are ignored (counted, logged once) once
#: every arm in the table is watched (a tentative arm gives its place to a new one).
MAX_ARMS: Final = 1000
#: Active alarms of HELD_KINDS per arm at most; further conditions are not raised (counted,
#: logged once). arm_offline and the two link kinds, one each, are always raised.
MAX_ALARMS_PER_ARM: Final = 256
#: ``acked_by`` is cut to this many characters.
MAX_ACKED_BY_CHARS: Final = 64
#: An acknowledgement's note (``detail.ack_note``) is cut to this many characters.
MAX_ACK_NOTE_CHARS: Final = 256
#: The reason of a forget is cut to this many characters.
MAX_FORGET_REASON_CHARS: Final = 256
#: A raised prediction clears only once crit is further away than horizon x this.
PREDICT_CLEAR_FACTOR: Final = 1.25


@dataclass(slots=True)
class _Alarm:
    event: AlarmEvent
    #: first observation of the condition absent since it was last present
    absent_since: float | None = None
    #: restored from the journal and not observed since
    restored: bool = False


@dataclass(slots=True)
class _Arm:
    id: str
    rules: ArmRules
    #: monotonic time the arm entered the table
    first_seen: float
    trend: ThermalTrend
    #: monotonic time of the first and the last errors/status/thermal message (each means
    #: fresh datagrams): intervals only
    first_datagram: float | None = None
    last_datagram: float | None = None
    #: wall-clock time of the last such message: display (``last_seen``) only
    last_seen: float | None = None
    #: seen streaming (a token, or data over ``offline_after``): may raise alarms
    watched: bool = False
    #: the liveliness token; None until told
    token: bool | None = None
    offline: bool = False
    status: str | None = None
    push_state: payloads.PushState | None = None
    hottest: tuple[int, float] | None = None
    alarms: dict[Key, _Alarm] = field(default_factory=dict)
    #: conditions seen present but not yet confirmed (kinds raised after a delay)
    present_since: dict[Key, float] = field(default_factory=dict)
    #: (ts, seq) of the last message per key: the same sample again is not new data
    last_sample: dict[str, tuple[float, int]] = field(default_factory=dict)
    refused_logged: bool = False


@dataclass(slots=True)
class EngineStats:
    """What the engine refused (bounds) or ignored."""

    arms_refused: int = 0
    alarms_refused: int = 0
    duplicates_ignored: int = 0
    #: tentative arms (never seen streaming) dropped: silent, or their place taken
    tentative_dropped: int = 0


class AlarmEngine:
    """Every arm's conditions and alarms; transitions queue until :meth:`drain`."""

    def __init__(
        self,
        *,
        rules: RulesConfig,
        fleet_id: str,
        clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self._rules = rules
        self._fleet_id = fleet_id
        self._clock = clock
        self._monotonic = monotonic
        self._arms: dict[str, _Arm] = {}
        #: ids of the tentative arms, oldest first
        self._tentative: dict[str, None] = {}
        self._by_id: dict[str, tuple[str, Key]] = {}
        self._pending: list[AlarmEvent] = []
        #: logged once while the table stays full: arms refused, tentative arms replaced
        self._arms_refused_logged = False
        self._table_full_logged = False
        self.stats = EngineStats()

    # --- inputs ---------------------------------------------------------------------------

    def restore(self, active: Iterable[AlarmEvent]) -> None:
        """Alarms active at the last stop, held until the live stream shows their condition.

        Present: the alarm goes on, not raised again. Absent: it clears as any alarm does
        (one transition). An arm that stays silent goes offline after ``offline_after``.
        """
        for event in sorted(active, key=lambda e: e.raised_at):
            if event.state == "cleared" or (arm := self._arm(event.arm)) is None:
                continue
            self._watch(arm)  # it raised alarms: it has streamed
            key = event_key(event)
            if (older := arm.alarms.get(key)) is not None:
                self._clear(arm, key, older, reason="a newer alarm of the same condition")
            arm.alarms[key] = _Alarm(event, restored=True)
            self._by_id[event.id] = (arm.id, key)

    def on_errors(self, msg: payloads.Errors) -> None:
        arm = self._datagram(msg, "errors")
        if arm is None or arm.offline or not arm.watched:
            return
        present: dict[Key, Spec] = {}
        for entry in msg.errors:
            spec = conditions.error_spec(entry)
            present.setdefault(spec.key, spec)
        self._observe_family(arm, ("arm_error", "joint_error"), present)

    def on_status(self, msg: payloads.Status) -> None:
        arm = self._datagram(msg, "status")
        if arm is None:
            return
        arm.status = msg.status
        if arm.offline or not arm.watched or msg.status is None:  # None: unknown, not absent
            return
        self._observe_single(arm, "emergency_stop", conditions.emergency_stop(msg.status))

    def on_thermal(self, msg: payloads.Thermal) -> None:
        arm = self._datagram(msg, "thermal")
        if arm is None:
            return
        arm.hottest = msg.hottest()
        arm.trend.add(msg.ts, msg.temperature_c)
        if arm.offline or not arm.watched:
            return
        self._observe_overtemp(arm, msg.temperature_c)
        self._observe_predicted(arm, len(msg.temperature_c))

    def on_link(self, msg: payloads.Link) -> None:
        """``link`` says how the gateway's link to the arm is, not that the arm streams: it
        comes while the arm is silent, so it adds no arm to the table (nor keeps one)."""
        arm = self._arms.get(msg.arm)
        if arm is None:
            if not valid_arm_id(msg.arm):
                self.stats.arms_refused += 1
            return
        arm.push_state = msg.push_state
        if not arm.watched:
            return
        self._observe_single(arm, "push_conflict", conditions.push_conflict(msg))
        link_down = conditions.controller_link_down(msg)
        if link_down is not None and msg.controller_connected and arm.offline:
            # TCP up, no data: the arm is offline, and that one alarm says it (one
            # condition, one alarm); the link kind is for a link lost while data flows
            link_down = None
        # a link that is changing state passes through these for a moment: confirm
        confirm_s = arm.rules.offline_after_s
        self._observe_single(arm, "controller_link_down", link_down, confirm_s=confirm_s)

    def on_alive(self, arm: str, alive: bool) -> None:
        """The gateway declared (True) or withdrew (False) the arm's liveliness token.

        A withdrawn token of an arm not known (e.g. forgotten) says nothing about it: ignored.
        """
        if not alive and arm not in self._arms and valid_arm_id(arm):
            return  # (an invalid id is counted as refused below, as any message of it)
        state = self._arm(arm)
        if state is None:
            return
        state.token = alive
        if alive:
            self._watch(state)
        self._check_offline(state, self._monotonic())

    def tick(self) -> None:
        """Time-driven work: arms that went silent go offline; silent tentative ones go."""
        now = self._monotonic()
        for arm in list(self._arms.values()):
            if arm.watched:
                self._check_offline(arm, now)
            elif arm.token is False or self._silent(arm, now):
                self._drop_tentative(arm.id)
        if len(self._arms) < MAX_ARMS and (self._arms_refused_logged or self._table_full_logged):
            _logger.info("room in the arm table again (%d arms)", len(self._arms))
            self._arms_refused_logged = self._table_full_logged = False

    def ack(self, alarm_id: str, by: str, *, note: str = "") -> AlarmEvent:
        """Acknowledge an active alarm; the transition is queued for :meth:`drain`.

        An acknowledged alarm stays as it is (no second transition) and is returned.
        ``by`` is stripped and cut to ``MAX_ACKED_BY_CHARS`` (empty: ``anonymous``); a
        ``note`` (cut to ``MAX_ACK_NOTE_CHARS``) goes into ``detail.ack_note``.
        """
        found = self._by_id.get(alarm_id)
        if found is None:
            raise UnknownAlarmError(alarm_id)
        arm = self._arms[found[0]]
        alarm = arm.alarms[found[1]]
        if alarm.event.state != "acknowledged":
            by = by.strip()[:MAX_ACKED_BY_CHARS] or "anonymous"
            changes: dict[str, Any] = {"acked_at": self._clock(), "acked_by": by}
            if note := note.strip()[:MAX_ACK_NOTE_CHARS]:
                changes["detail"] = {**(alarm.event.detail or {}), "ack_note": note}
            self._transition(arm, alarm, state="acknowledged", **changes)
        return self._view(arm, alarm)

    def forget(self, arm_id: str, *, by: str, reason: str = "") -> list[AlarmEvent]:
        """Drop a decommissioned arm: clear every alarm of it, forget its state.

        The clears are queued for :meth:`drain` like any (``detail.cleared_because`` says
        who forgot the arm and why; ``detail.forgotten_by``, who, marks a forget's clear for
        consumers such as ``armada watch``) and returned, oldest alarm first.
        ``UnknownArmError`` when no arm has this id. ``by`` and ``reason`` are stripped and
        cut as an acknowledgement's ``by`` is (``MAX_ACKED_BY_CHARS``,
        ``MAX_FORGET_REASON_CHARS``).
        """
        arm = self._arms.get(arm_id)
        if arm is None or not arm.watched:
            raise UnknownArmError(arm_id)
        by = by.strip()[:MAX_ACKED_BY_CHARS] or "anonymous"
        reason = reason.strip()[:MAX_FORGET_REASON_CHARS]
        because = f"arm forgotten by {by}" + (f": {reason}" if reason else "")
        first = len(self._pending)
        alarms = sorted(arm.alarms.items(), key=lambda item: item[1].event.raised_at)
        for key, alarm in alarms:
            self._clear(arm, key, alarm, reason=because, forgotten_by=by)
        del self._arms[arm_id]
        return self._pending[first:]

    def offline_arms(self) -> list[str]:
        """The ids of the watched arms that are offline now, sorted (a bulk forget's)."""
        return sorted(a.id for a in self._arms.values() if a.watched and a.offline)

    def committed(self, event: AlarmEvent) -> None:
        """The journal took a drained transition and gave it ``seq``: the alarm as it now
        is (``active``, ``fleet/alarms``) carries the journal's seq, not 0."""
        found = self._by_id.get(event.id)
        if found is None or not event.seq:
            return  # cleared (no longer active), or not journaled
        alarm = self._arms[found[0]].alarms[found[1]]
        if alarm.event.state == event.state:  # (not overtaken by a later transition)
            alarm.event = alarm.event.model_copy(update={"seq": event.seq})

    # --- outputs --------------------------------------------------------------------------

    def drain(self) -> list[AlarmEvent]:
        """The transitions since the last drain, in order (``seq`` 0: the journal sets it)."""
        events, self._pending = self._pending, []
        return events

    def active(self) -> list[AlarmEvent]:
        """Every alarm not cleared, as it is now (``held`` set where it applies)."""
        found = [self._view(arm, a) for arm in self._arms.values() for a in arm.alarms.values()]
        return sorted(found, key=lambda e: (e.raised_at, e.id))

    def alarm(self, alarm_id: str) -> AlarmEvent | None:
        """One active alarm as it is now (as in :meth:`active`), or None."""
        found = self._by_id.get(alarm_id)
        if found is None:
            return None
        arm = self._arms[found[0]]
        return self._view(arm, arm.alarms[found[1]])

    def arms(self) -> list[ArmSummary]:
        return [
            ArmSummary(
                arm=arm.id,
                online=not arm.offline,
                status=arm.status,
                push_state=arm.push_state,
                active_alarms=len(arm.alarms),
                hottest_joint=arm.hottest[0] if arm.hottest else None,
                hottest_c=arm.hottest[1] if arm.hottest else None,
                last_seen=arm.last_seen,
            )
            for arm in sorted(self._arms.values(), key=lambda a: a.id)
            if arm.watched
        ]

    def tentative(self) -> int:
        """Arms in the table not (yet) seen streaming."""
        return len(self._tentative)

    # --- arms and freshness ---------------------------------------------------------------

    def _arm(self, arm_id: str) -> _Arm | None:
        arm = self._arms.get(arm_id)
        if arm is not None:
            return arm
        if not valid_arm_id(arm_id):
            self.stats.arms_refused += 1
            return None
        if len(self._arms) >= MAX_ARMS:
            if not self._tentative:
                self.stats.arms_refused += 1
                if not self._arms_refused_logged:
                    _logger.warning("watching %d arms; ignoring arm %r and more", MAX_ARMS, arm_id)
                    self._arms_refused_logged = True
                return None
            if not self._table_full_logged:
                _logger.warning(
                    "%d arms in the table: new arms take the places of those never seen "
                    "streaming, oldest first (a flood of made-up ids?)",
                    MAX_ARMS,
                )
                self._table_full_logged = True
            self._drop_tentative(next(iter(self._tentative)))  # the oldest gives its place
        rules = self._rules.for_arm(arm_id)
        trend = ThermalTrend(window_s=rules.predict_window_s)
        arm = _Arm(arm_id, rules, self._monotonic(), trend)
        self._arms[arm_id] = arm
        self._tentative[arm_id] = None
        return arm

    def _watch(self, arm: _Arm) -> None:
        """The arm has been seen streaming: from now on its conditions are alarms."""
        if not arm.watched:
            arm.watched = True
            del self._tentative[arm.id]

    def _drop_tentative(self, arm_id: str) -> None:
        """A tentative arm has no alarms: it goes without a transition."""
        del self._arms[arm_id]
        del self._tentative[arm_id]
        self.stats.tentative_dropped += 1

    def _silent(self, arm: _Arm, now: float) -> bool:
        return now - (arm.last_datagram or arm.first_seen) > arm.rules.offline_after_s

    def _datagram(self, msg: payloads.Sample, name: str) -> _Arm | None:
        """An errors/status/thermal message: the arm's datagrams are fresh (is it back?)."""
        arm = self._arm(msg.arm)
        if arm is None:
            return None
        sample = (msg.ts, msg.seq)
        last = arm.last_sample.get(name)
        if last is not None and (sample == last or (msg.seq < last[1] and msg.ts <= last[0])):
            # the same sample again (a late query reply), or an older one (a gateway cache's
            # past, recovered after newer samples came): not news. A gateway restart numbers
            # from 0 again but its times go on; a clock stepping back keeps numbering.
            self.stats.duplicates_ignored += 1
            return None
        arm.last_sample[name] = sample
        now = self._monotonic()
        if arm.first_datagram is None or self._silent(arm, now):
            arm.first_datagram = now  # a tentative arm's stream must be unbroken
        arm.last_datagram = now
        arm.last_seen = self._clock()
        if not arm.watched:
            if now - arm.first_datagram < arm.rules.offline_after_s:
                return arm
            self._watch(arm)  # its data has come for offline_after: it streams
        if arm.token is not False:
            self._check_offline(arm, now)
            self._observe_absent(arm, ("arm_offline", ""))
        return arm

    def _check_offline(self, arm: _Arm, now: float) -> None:
        if not arm.watched:
            return  # a tentative arm raises nothing; tick drops it once silent
        silent = self._silent(arm, now)
        offline = arm.token is False or silent
        if offline and not arm.offline:
            for alarm in arm.alarms.values():
                if alarm.event.kind in HELD_KINDS:
                    alarm.absent_since = None  # once back, it must be seen gone afresh
        arm.offline = offline
        if offline:
            spec = conditions.arm_offline(arm.rules, silent=silent, last_seen=arm.last_seen)
            self._observe_present(arm, spec)

    # --- conditions -----------------------------------------------------------------------

    def _observe_overtemp(self, arm: _Arm, temperature_c: list[float]) -> None:
        """Warning and critical per joint; an alarm holds down to threshold - hysteresis."""
        rules = arm.rules
        thresholds: tuple[tuple[Severity, float], ...] = (
            ("warning", rules.overtemp_warn_c),
            ("critical", rules.overtemp_crit_c),
        )
        present: dict[Key, Spec] = {}
        unknown: set[Key] = set()
        for joint, value in enumerate(temperature_c, start=1):
            for severity, threshold in thresholds:
                key = joint_key("joint_overtemp", joint, severity)
                if not math.isfinite(value):
                    unknown.add(key)
                elif value >= threshold or (
                    key in arm.alarms and value >= threshold - rules.hysteresis_c
                ):
                    present[key] = conditions.overtemp(joint, value, severity, threshold, rules)
        self._observe_family(arm, ("joint_overtemp",), present, unknown)

    def _observe_predicted(self, arm: _Arm, joints: int) -> None:
        """Crit within the horizon at the fitted rate; superseded by a critical alarm."""
        rules = arm.rules
        for joint in range(1, joints + 1):
            key = joint_key("joint_overtemp_predicted", joint)
            alarm = arm.alarms.get(key)
            if joint_key("joint_overtemp", joint, "critical") in arm.alarms:
                if alarm is not None:
                    self._clear(arm, key, alarm, reason="joint_overtemp critical is raised")
                continue
            fit = arm.trend.fit(joint)
            if fit is None:
                continue  # too few samples yet: unknown
            in_s = fit.seconds_to(rules.overtemp_crit_c)
            horizon_s = rules.predict_horizon_s * (PREDICT_CLEAR_FACTOR if alarm else 1.0)
            if in_s is None or not math.isfinite(in_s) or in_s > horizon_s:
                self._observe_absent(arm, key)
            else:
                now = self._clock()  # predicted_at: a time to show, not an interval
                self._observe_present(
                    arm, conditions.overtemp_predicted(joint, fit, in_s, rules, now)
                )

    def _observe_family(
        self,
        arm: _Arm,
        kinds: tuple[AlarmKind, ...],
        present: dict[Key, Spec],
        unknown: set[Key] | None = None,
    ) -> None:
        """The conditions in ``present`` are present, the others of ``kinds`` absent."""
        for spec in present.values():
            self._observe_present(arm, spec)
        gone = [k for k in arm.alarms if k[0] in kinds and k not in present]
        for key in gone:
            if unknown is None or key not in unknown:
                self._observe_absent(arm, key)

    def _observe_single(
        self, arm: _Arm, kind: AlarmKind, spec: Spec | None, *, confirm_s: float = 0.0
    ) -> None:
        """A kind with one condition per arm: present when there is a spec."""
        if spec is None:
            arm.present_since.pop((kind, ""), None)
            self._observe_absent(arm, (kind, ""))
        else:
            self._observe_present(arm, spec, confirm_s=confirm_s)

    def _observe_present(self, arm: _Arm, spec: Spec, *, confirm_s: float = 0.0) -> None:
        """Raise, unless already raised; ``confirm_s``: only once present that long."""
        key = spec.key
        alarm = arm.alarms.get(key)
        if alarm is not None:
            alarm.absent_since = None
            alarm.restored = False
            return
        now = self._monotonic()
        if confirm_s > 0 and now - arm.present_since.setdefault(key, now) < confirm_s:
            return
        if spec.kind in HELD_KINDS and len(arm.alarms) >= MAX_ALARMS_PER_ARM:
            self.stats.alarms_refused += 1
            if not arm.refused_logged:
                _logger.warning(
                    "arm %s: %d active alarms; raising no more", arm.id, len(arm.alarms)
                )
                arm.refused_logged = True
            return
        arm.present_since.pop(key, None)
        self._raise(arm, spec)

    def _observe_absent(self, arm: _Arm, key: Key) -> None:
        alarm = arm.alarms.get(key)
        if alarm is None:
            return
        alarm.restored = False
        now = self._monotonic()
        if alarm.absent_since is None:
            alarm.absent_since = now
        if now - alarm.absent_since >= arm.rules.clear_after_s:
            self._clear(arm, key, alarm)

    # --- transitions ----------------------------------------------------------------------

    def _raise(self, arm: _Arm, spec: Spec) -> None:
        event = AlarmEvent(
            id=secrets.token_hex(8),
            arm=arm.id,
            kind=spec.kind,
            state="raised",
            severity=spec.severity,
            code=spec.code,
            hex=spec.hex,
            joint=spec.joint,
            text=spec.text,
            raised_at=self._clock(),
            fleet=self._fleet_id,
            detail=spec.detail,
        )
        arm.alarms[spec.key] = alarm = _Alarm(event)
        arm.refused_logged = False
        self._by_id[event.id] = (arm.id, spec.key)
        self._pending.append(self._view(arm, alarm))

    def _clear(
        self, arm: _Arm, key: Key, alarm: _Alarm, *, reason: str | None = None, **facts: Any
    ) -> None:
        """``reason`` (and ``facts``) go into ``detail``: why it cleared, if not by itself."""
        changes: dict[str, Any] = {"state": "cleared", "cleared_at": self._clock()}
        if reason is not None:
            detail = {**(alarm.event.detail or {}), "cleared_because": reason, **facts}
            changes["detail"] = detail
        self._transition(arm, alarm, **changes)
        del arm.alarms[key]
        del self._by_id[alarm.event.id]

    def _transition(self, arm: _Arm, alarm: _Alarm, **changes: Any) -> None:
        alarm.event = alarm.event.model_copy(update={**changes, "seq": 0, "fleet": self._fleet_id})
        self._pending.append(self._view(arm, alarm))

    def _view(self, arm: _Arm, alarm: _Alarm) -> AlarmEvent:
        """The alarm as it is now: ``held`` while restored and unseen, or its arm offline."""
        event = alarm.event
        held = event.state != "cleared" and (
            alarm.restored or (arm.offline and event.kind in HELD_KINDS)
        )
        return event if event.held == held else event.model_copy(update={"held": held})

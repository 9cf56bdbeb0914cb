"""fleet.rules: every alarm kind, the lifecycle, holding, restore, bounds (injected clock).

The engine is fed the payloads a real gateway builds: each arm here is a datagram from
tests/data decoded by armada.contract.protocol, an ``ArmMonitor`` on the test's clock, and the
bodies of ``armada.runtime.payloads``, decoded with the ``armada.contract.payloads`` models
as the fleet service decodes them. Time only moves when a test moves it.
"""

from __future__ import annotations

import copy
import json
import math
import random
import time
from collections.abc import Callable, Iterable
from typing import Any

import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armada.contract import payloads
from armada.contract.payloads import AlarmEvent
from armada.contract.protocol import ArmState, decode_datagram
from armada.contract.protocol.codes import SYSTEM_ERRORS
from armada.contract.protocol.wire import MAX_JOINTS
from armada.runtime import payloads as gateway_payloads
from fleet import conditions
from fleet.conditions import HELD_KINDS
from fleet.config import RulesConfig, parse_fleet_config
from fleet.errors import UnknownAlarmError, UnknownArmError
from fleet.rules import MAX_ALARMS_PER_ARM, MAX_ARMS, AlarmEngine
from fleet.trend import MAX_SAMPLES, RECENT_S, ThermalTrend
from gateway.monitor import ArmMonitor, link_body
from testbed.paths import DATA

START = 1_800_000_000.0
TICK_S = 0.1


class Clock:
    def __init__(self) -> None:
        self.now = START

    def __call__(self) -> float:
        return self.now


class GatewayArm:
    """One arm as a gateway sees it, publishing what ``gateway.publisher`` publishes."""

    def __init__(self, arm_id: str, clock: Clock, template: str) -> None:
        self.arm_id = arm_id
        self.clock = clock
        self.raw: dict[str, Any] = json.loads((DATA / template).read_text(encoding="utf-8"))
        self.monitor = ArmMonitor(
            arm_id=arm_id,
            host="127.0.0.1",
            stale_after_s=0.5,
            push_period_s=0.005,
            clock=clock,
            wall_clock=clock,
        )
        self.monitor.set_phase("asserted", "test")
        #: datagrams arrive (the controller pushes to the gateway)
        self.streaming = True
        #: the gateway runs (publishes link once a second)
        self.gateway_up = True

    # --- the datagram -------------------------------------------------------------------

    def set(self, **fields: Any) -> None:
        """Top-level datagram fields (``arm_err``, ``err``, ``arm_current_status``...)."""
        for name, value in fields.items():
            if value is None:
                self.raw.pop(name, None)
            else:
                self.raw[name] = value

    def set_joints(self, *, temperature_c: Iterable[float] | None = None, err: Any = None) -> None:
        joints = self.raw["joint_status"]
        if temperature_c is not None:
            joints["joint_temperature"] = [round(t * 1000) for t in temperature_c]
        if err is not None:
            joints["joint_err_code"] = list(err)

    def silence(self) -> None:
        """The controller is switched off: no datagrams, and the TCP link drops."""
        self.streaming = False
        self.monitor.set_phase("down", "test")

    def wake(self) -> None:
        self.streaming = True
        self.monitor.set_phase("asserted", "test")

    def receive(self) -> ArmState:
        state = decode_datagram(orjson.dumps(self.raw))
        self.monitor.accept(state, self.clock())
        return state

    # --- the payloads (as gateway.publisher builds them) --------------------------------

    def _header(self) -> dict[str, Any]:
        return {"arm": self.arm_id, "ts": self.monitor.last_datagram_ts, "seq": self.monitor.seq}

    def errors(self) -> payloads.Errors:
        body = {**self._header(), **gateway_payloads.errors_body(self.receive())}
        return payloads.Errors.decode(orjson.dumps(body))

    def status(self) -> payloads.Status:
        state = self.receive()
        return payloads.Status.decode(orjson.dumps({**self._header(), "status": state.status}))

    def thermal(self) -> payloads.Thermal:
        state = self.receive()
        body = {**self._header(), "temperature_c": state.joints.temperature_c}
        return payloads.Thermal.decode(orjson.dumps(body))

    def link(self) -> payloads.Link:
        self.monitor.refresh("test")
        body = {"arm": self.arm_id, "ts": self.clock(), "seq": self.monitor.seq}
        body.update(link_body(self.monitor))
        return payloads.Link.decode(orjson.dumps(body))


class Site:
    """Gateways' arms, the engine, and time: ``run`` plays the gateway's once-a-second
    publications and the service's 10 Hz ticks."""

    def __init__(
        self, *arm_ids: str, rules: dict[str, Any] | None = None, template: str = "legacy-7dof.json"
    ) -> None:
        self.clock = Clock()
        self.rules = rules_config(rules or {})
        self.engine = AlarmEngine(
            rules=self.rules, fleet_id="fleet-test", clock=self.clock, monotonic=self.clock
        )
        self.arms = {arm_id: GatewayArm(arm_id, self.clock, template) for arm_id in arm_ids}
        for arm_id in arm_ids:  # the gateway holds each streaming arm's token
            self.engine.on_alive(arm_id, True)
        self.events: list[AlarmEvent] = []
        self._next_publish = START

    def arm(self, arm_id: str = "arm1") -> GatewayArm:
        return self.arms[arm_id]

    def drain(self) -> list[AlarmEvent]:
        events = self.engine.drain()
        self.events.extend(events)
        return events

    def publish(self, arm_id: str | None = None) -> list[AlarmEvent]:
        """One periodic publication of one arm (or all): what the gateway sends each second."""
        for arm in [self.arms[arm_id]] if arm_id else list(self.arms.values()):
            if not arm.gateway_up:
                continue
            if arm.streaming:
                self.engine.on_errors(arm.errors())
                self.engine.on_status(arm.status())
                self.engine.on_thermal(arm.thermal())
            self.engine.on_link(arm.link())
        return self.drain()

    def run(self, seconds: float, step: Callable[[float], None] | None = None) -> list[AlarmEvent]:
        """Advance time in 0.1 s ticks, publishing once a second; ``step(t)`` before each."""
        before = len(self.events)
        ticks = round(seconds / TICK_S)
        for _ in range(ticks):
            self.clock.now = round(self.clock.now + TICK_S, 6)
            if step is not None:
                step(self.clock.now - START)
            for arm in self.arms.values():
                if arm.streaming:
                    arm.receive()
            if self.clock.now >= self._next_publish:
                self._next_publish += 1.0
                self.publish()
            self.engine.tick()
            self.drain()
        return self.events[before:]

    def active(self, kind: str | None = None) -> list[AlarmEvent]:
        return [e for e in self.engine.active() if kind is None or e.kind == kind]


def rules_config(rules: dict[str, Any]) -> RulesConfig:
    return parse_fleet_config({"journal": {"path": "j"}, "rules": rules}).rules


def states(events: Iterable[AlarmEvent]) -> list[tuple[str, str]]:
    return [(e.kind, e.state) for e in events]


def only(events: list[AlarmEvent]) -> AlarmEvent:
    assert len(events) == 1, states(events)
    return events[0]


# --- arm_error ---------------------------------------------------------------------------


def test_arm_err_raises_one_alarm_with_the_vendors_text() -> None:
    site = Site("arm1")
    site.run(2)
    assert site.events == []
    site.arm().set(arm_err=0x100D)
    alarm = only(site.run(10))
    assert (alarm.arm, alarm.kind, alarm.state, alarm.severity) == (
        "arm1",
        "arm_error",
        "raised",
        "critical",
    )
    assert (alarm.code, alarm.hex, alarm.joint) == (0x100D, "0x100D", None)
    assert alarm.text == SYSTEM_ERRORS[0x100D] == "collision detected"
    assert alarm.detail is not None and alarm.detail["source"] == "arm"
    assert alarm.detail["remedy"] and alarm.detail["vendor_level"] in ("general", "severe", None)
    assert (alarm.seq, alarm.fleet, alarm.held) == (0, "fleet-test", False)
    assert START + 2 < alarm.raised_at <= START + 3
    assert site.active() == [alarm]


def test_err_entries_and_sys_err_raise_one_alarm_per_code() -> None:
    site = Site("arm1", template="current-6dof-faults.json")
    site.arm().set_joints(err=[0] * 6)
    site.arm().raw["lift_state"]["err_flag"] = 0
    site.run(3)
    texts = {(e.code, e.text) for e in site.events if e.kind == "arm_error"}
    assert texts == {
        (0x1001, "joint communication error"),
        (0x5003, "controller over-temperature"),
        (30583, "unknown error code"),
    }
    assert all(
        (e.detail or {}).get("source") == "system" for e in site.events if e.kind == "arm_error"
    )
    assert len(site.events) == 4  # + the e-stop: this datagram's status is "stop"

    legacy = Site("arm1")
    legacy.arm().set(sys_err=0x1012, arm_err=0x1012)  # the same code twice is one condition
    alarm = only(legacy.run(3))
    assert (alarm.code, alarm.text) == (0x1012, "self-collision")


def test_an_error_that_ends_clears_after_clear_after() -> None:
    site = Site("arm1", rules={"clear_after": 2})
    site.arm().set(arm_err=0x1007)
    raised = only(site.run(3))
    site.arm().set(arm_err=0)
    site.engine.on_errors(site.arm().errors())  # the gateway's publication on change
    assert site.drain() == []
    events = site.run(1.5)
    assert events == []  # seen gone on messages spanning 1.5 s only
    cleared = only(site.run(1))
    assert (cleared.id, cleared.state, cleared.raised_at) == (
        raised.id,
        "cleared",
        raised.raised_at,
    )
    assert cleared.cleared_at is not None and cleared.cleared_at - raised.raised_at > 2
    assert site.active() == []


def test_clear_after_zero_clears_at_the_first_message_without_the_code() -> None:
    site = Site("arm1", rules={"clear_after": 0})
    site.arm().set(arm_err=0x1007)
    site.run(2)
    site.arm().set(arm_err=0)
    site.engine.on_errors(site.arm().errors())
    assert states(site.drain()) == [("arm_error", "cleared")]


def test_a_flapping_error_stays_one_alarm() -> None:
    site = Site("arm1")

    def flap(t: float) -> None:
        site.arm().set(arm_err=0x100D if int(t * 2) % 2 == 0 else 0)
        site.engine.on_errors(site.arm().errors())  # published on every change

    events = site.run(20, flap)
    assert states(events) == [("arm_error", "raised")]
    site.arm().set(arm_err=0)
    assert states(site.run(3)) == [("arm_error", "cleared")]


# --- joint_error -------------------------------------------------------------------------


def test_joint_lift_and_expand_bits_raise_one_alarm_per_joint_and_bit() -> None:
    site = Site("arm1", template="current-6dof-faults.json")
    site.arm().set(err=[0], arm_current_status="idle")
    site.run(3)
    found = {(e.joint, e.code, e.text, e.detail["source"]) for e in site.events if e.detail}
    assert found == {
        (2, 0x0008, "over-temperature", "joint"),
        (4, 0xF000, "communication frame loss", "joint"),
        (5, 0x0001, "FOC error", "joint"),
        (5, 0x0040, "over-current", "joint"),
        (None, 0x0004, "under-voltage", "lift"),
        (None, 0x0200, "position limit", "lift"),
    }
    assert {e.kind for e in site.events} == {"joint_error"}
    assert {e.hex for e in site.events} >= {"0x0008", "0xF000", "0x0200"}

    expand = Site("arm1", template="current-7dof-err-int.json")
    alarm = only(expand.run(3))
    assert (alarm.joint, alarm.code) == (None, 0x0010)
    assert alarm.detail is not None and alarm.detail["source"] == "expand"
    assert alarm.text == "start-up failed"

    # one bit of joint 5 ends: only that alarm clears
    site.arm().set_joints(err=[0, 8, 0, 61440, 1, 0])
    cleared = only(site.run(3))
    assert (cleared.state, cleared.joint, cleared.code) == ("cleared", 5, 0x0040)


# --- joint_overtemp ----------------------------------------------------------------------


def set_temp(arm: GatewayArm, joint: int, value_c: float) -> None:
    temps = [30.0] * 7
    temps[joint - 1] = value_c
    arm.set_joints(temperature_c=temps)


def test_overtemp_warning_and_critical_are_two_alarms_with_hysteresis() -> None:
    site = Site("arm1")  # warn 60, crit 70, hysteresis 3
    arm = site.arm()
    steps: list[tuple[float, list[tuple[str, str, str]]]] = [
        (59.9, []),
        (60.0, [("joint_overtemp", "warning", "raised")]),
        (69.9, []),
        (70.0, [("joint_overtemp", "critical", "raised")]),
        (67.0, []),  # not below crit - hysteresis
        (66.9, [("joint_overtemp", "critical", "cleared")]),
        (69.9, []),  # below crit: no new critical alarm
        (57.0, []),
        (56.9, [("joint_overtemp", "warning", "cleared")]),
    ]
    for value, expected in steps:
        set_temp(arm, 3, value)
        events = [e for e in site.run(3) if e.kind == "joint_overtemp"]  # steps rise fast:
        assert [(e.kind, e.severity, e.state) for e in events] == expected, value  # predicted too
        assert all(e.joint == 3 for e in events)
    overtemp = [e for e in site.events if e.kind == "joint_overtemp"]
    warning = overtemp[0]
    assert warning.text == "joint 3 at 60.0 °C, at or above the warning threshold 60 °C"
    assert warning.detail == {"temperature_c": 60.0, "threshold_c": 60.0, "clears_below_c": 57.0}
    critical = overtemp[1]
    assert critical.id != warning.id


def test_a_temperature_hovering_at_the_threshold_stays_one_alarm() -> None:
    site = Site("arm1", rules={"clear_after": 0})
    events = site.run(30, lambda t: set_temp(site.arm(), 1, 60.2 if int(t) % 2 else 59.8))
    assert states(events) == [("joint_overtemp", "raised")]


def test_per_arm_rules_apply_to_their_arm_only() -> None:
    site = Site("arm1", "arm2", rules={"arms": {"arm1": {"overtemp_warn_c": 50}}})
    for arm in site.arms.values():
        set_temp(arm, 2, 55)
    alarm = only(site.run(3))
    assert (alarm.arm, alarm.severity, alarm.detail and alarm.detail["threshold_c"]) == (
        "arm1",
        "warning",
        50,
    )


# --- joint_overtemp_predicted ------------------------------------------------------------


def ramp(site: Site, joint: int, start_c: float, rate_c_per_s: float) -> Callable[[float], None]:
    def step(t: float) -> None:
        set_temp(site.arm(), joint, start_c + rate_c_per_s * t)

    return step


def test_a_rising_joint_is_predicted_with_when_then_superseded_by_critical() -> None:
    site = Site("arm1")  # window 60 s, horizon 300 s, crit 70
    events = site.run(6, ramp(site, 4, 45.0, 0.1))  # 6 °C/min
    assert events == []  # a fit needs MIN_SPAN_S of samples
    events = site.run(10, ramp(site, 4, 45.0, 0.1))
    predicted = only(events)
    assert (predicted.kind, predicted.severity, predicted.joint) == (
        "joint_overtemp_predicted",
        "warning",
        4,
    )
    detail = predicted.detail or {}
    temperature_c = 45.0 + 0.1 * (predicted.raised_at - START)
    assert detail["rate_c_per_min"] == pytest.approx(6.0, abs=0.05)
    assert detail["in_s"] == pytest.approx((70 - temperature_c) / 0.1, abs=12)
    assert detail["predicted_at"] == pytest.approx(predicted.raised_at + detail["in_s"], abs=0.1)
    assert predicted.text.startswith("joint 4 will reach 70 °C in ")
    assert "+6.00 °C/min" in predicted.text

    events = site.run(279, ramp(site, 4, 45.0, 0.1))  # to 71 °C
    assert [(e.kind, e.severity, e.state) for e in events] == [
        ("joint_overtemp", "warning", "raised"),
        ("joint_overtemp", "critical", "raised"),
        ("joint_overtemp_predicted", "warning", "cleared"),
    ]
    cleared = events[2]
    assert cleared.id == predicted.id
    assert cleared.cleared_at == events[1].raised_at
    assert (cleared.detail or {})["cleared_because"] == "joint_overtemp critical is raised"


def test_a_prediction_clears_when_the_joint_stops_rising() -> None:
    site = Site("arm1")
    site.run(40, ramp(site, 2, 50.0, 0.1))
    assert states(site.events) == [("joint_overtemp_predicted", "raised")]
    events = site.run(120, lambda t: set_temp(site.arm(), 2, 54.0))
    assert states(events) == [("joint_overtemp_predicted", "cleared")]


def test_a_prediction_near_the_horizon_stays_one_alarm() -> None:
    """Approaching crit exponentially keeps the time to crit about constant (tau, less
    half the window for the fit's lag): below the horizon, between it and 1.25 x, beyond."""
    site = Site("arm1")  # horizon 300 s: clears only beyond 375 s
    temperature = [30.0]

    def approach(tau_s: float) -> Callable[[float], None]:
        def step(t: float) -> None:
            temperature[0] += TICK_S * (70.0 - temperature[0]) / tau_s
            set_temp(site.arm(), 1, temperature[0])

        return step

    assert states(site.run(90, approach(250))) == [("joint_overtemp_predicted", "raised")]
    assert site.run(150, approach(365)) == []
    assert states(site.run(150, approach(650))) == [("joint_overtemp_predicted", "cleared")]


def test_a_steady_noisy_temperature_is_not_predicted() -> None:
    site = Site("arm1")
    events = site.run(180, lambda t: set_temp(site.arm(), 1, 67.0 + 0.3 * math.sin(t * 1.7)))
    assert [(e.kind, e.severity) for e in events] == [("joint_overtemp", "warning")]


def test_a_slow_rise_beyond_the_horizon_is_not_predicted() -> None:
    site = Site("arm1", rules={"predict_horizon": 60})
    events = site.run(90, ramp(site, 1, 40.0, 0.05))  # 70 °C some 500 s away
    assert events == []


# --- emergency_stop ----------------------------------------------------------------------


def test_emergency_stop_is_status_stop_only() -> None:
    site = Site("arm1")
    site.arm().set(arm_current_status="slow_stop")
    assert site.run(3) == []
    site.arm().set(arm_current_status="stop")
    alarm = only(site.run(3))
    assert (alarm.kind, alarm.severity) == ("emergency_stop", "critical")
    assert alarm.text == "emergency stop (status 'stop')"
    site.arm().set(arm_current_status=None)  # no longer pushed: unknown, not gone
    assert site.run(5) == []
    site.arm().set(arm_current_status="idle")
    assert states(site.run(3)) == [("emergency_stop", "cleared")]


# --- arm_offline -------------------------------------------------------------------------


def test_a_silent_arm_goes_offline_after_offline_after_and_comes_back_as_one_alarm() -> None:
    site = Site("arm1")  # offline_after 2 s
    site.run(3)
    site.arm().silence()
    offline = only(site.run(5))
    assert (offline.kind, offline.severity, offline.state) == ("arm_offline", "critical", "raised")
    assert offline.text == "no data from the arm for 2 s"
    detail = offline.detail or {}
    assert (detail["reason"], detail["last_seen"]) == ("silent", START + 3)
    assert 2 < offline.raised_at - detail["last_seen"] <= 2 + TICK_S + 1e-6
    [summary] = site.engine.arms()
    assert not summary.online
    site.arm().wake()
    cleared = only(site.run(3))
    assert (cleared.id, cleared.state) == (offline.id, "cleared")
    assert site.engine.arms()[0].online


def test_an_arm_that_blinks_back_for_a_moment_stays_one_offline_alarm() -> None:
    site = Site("arm1")
    site.run(2)
    site.arm().silence()
    site.run(5)

    def blink(t: float) -> None:
        site.arm().streaming = int(t) % 4 == 0  # one publication every 4 s

    assert [e for e in site.run(20, blink) if e.kind == "arm_offline"] == []
    assert len(site.active("arm_offline")) == 1


def test_a_withdrawn_liveliness_token_is_offline_at_once() -> None:
    site = Site("arm1", rules={"clear_after": 0})
    site.run(2)
    site.engine.on_alive("arm1", False)
    offline = only(site.drain())
    assert offline.kind == "arm_offline"
    assert offline.raised_at == site.clock.now
    assert (offline.detail or {})["reason"] == "token_withdrawn"
    assert "liveliness token" in offline.text
    assert site.run(5) == []  # data without the token does not bring it back
    site.engine.on_alive("arm1", True)
    assert states(site.run(3)) == [("arm_offline", "cleared")]


def test_an_arm_heard_only_on_link_is_offline() -> None:
    site = Site("arm1")
    site.arm().silence()
    site.arm().monitor.set_phase("down", "test")
    events = site.run(4)
    assert states(events) == [("arm_offline", "raised")]


def test_an_offline_arm_holds_its_other_alarms() -> None:
    site = Site("arm1")
    arm = site.arm()
    arm.set(arm_err=0x100D, arm_current_status="stop")
    set_temp(arm, 6, 71)
    raised = site.run(3)
    assert len(raised) == 4  # arm_error, emergency_stop, warning, critical
    arm.set(arm_err=0, arm_current_status="idle")
    set_temp(arm, 6, 30)
    site.engine.on_errors(arm.errors())  # the change is seen once, then the arm falls silent
    arm.silence()
    events = site.run(60)
    assert states(events) == [("arm_offline", "raised")]
    held = [e for e in site.engine.active() if e.kind != "arm_offline"]
    assert len(held) == 4
    assert all(e.held and e.state == "raised" for e in held)
    assert {e.kind for e in held} <= HELD_KINDS

    arm.wake()
    back_at = site.clock.now
    events = site.run(4)
    assert sorted(states(events)) == sorted(
        [("arm_offline", "cleared")] + [(e.kind, "cleared") for e in held]
    )
    for event in events:  # seen gone afresh: first publication 1 s after, clear_after later
        assert event.cleared_at is not None and event.cleared_at - back_at >= 2.0


def test_data_while_the_token_is_withdrawn_changes_no_held_alarm() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D, arm_current_status="stop")
    raised = site.run(2)
    site.engine.on_alive("arm1", False)  # e.g. the gateway is in conflict
    assert states(site.drain()) == [("arm_offline", "raised")]
    site.arm().set(arm_err=0, arm_current_status="idle")
    assert site.run(10) == []
    assert {e.id for e in site.engine.active() if e.held} == {e.id for e in raised}
    # one alarm looked up by id is the view active() gives (held too)
    assert all(site.engine.alarm(e.id) == e for e in site.engine.active())
    site.engine.on_alive("arm1", True)
    site.run(10)
    cleared = [e for e in site.drain() + site.events if e.state == "cleared"]
    assert cleared and all(site.engine.alarm(e.id) is None for e in cleared)
    assert site.engine.alarm("no-such-alarm") is None


def test_an_offline_arm_whose_conditions_remain_raises_nothing_again() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    [raised] = site.run(3)
    site.arm().silence()
    site.run(10)
    site.arm().wake()
    events = site.run(5)
    assert states(events) == [("arm_offline", "cleared")]
    [still] = site.active()
    assert (still.id, still.held) == (raised.id, False)


# --- push_conflict, controller_link_down -------------------------------------------------


def test_push_conflict_from_the_link() -> None:
    site = Site("arm1")
    site.run(2)
    site.arm().monitor.set_conflict(True, "test")
    site.engine.on_link(site.arm().link())
    conflict = only(site.drain())
    assert (conflict.kind, conflict.severity) == ("push_conflict", "warning")
    assert "another tool" in conflict.text
    site.arm().monitor.set_conflict(False, "test")
    assert states(site.run(3)) == [("push_conflict", "cleared")]


def test_controller_link_down_either_way() -> None:
    site = Site("arm1")
    site.run(2)
    site.arm().monitor.set_phase("down", "test")  # TCP lost, datagrams still flow
    assert site.run(1.5) == []  # confirmed over offline_after: a link that is changing
    lost = only(site.run(2))
    assert lost.raised_at - (START + 2) >= 2
    assert (lost.kind, lost.severity) == ("controller_link_down", "warning")
    assert "lost its TCP link" in lost.text
    assert lost.detail == {"controller_connected": False, "push_state": "streaming"}
    site.arm().monitor.set_phase("asserted", "test")
    assert states(site.run(3)) == [("controller_link_down", "cleared")]

    site.arm().streaming = False  # TCP up, push configured, nothing arrives: stale
    events = site.run(5)  # the arm is offline: that is the one alarm of this condition
    assert states(events) == [("arm_offline", "raised")]


def test_link_up_without_data_is_a_link_alarm_while_the_arm_is_not_offline() -> None:
    link = payloads.Link(
        arm="arm1", ts=1.0, seq=1, push_state="stale", controller_connected=True,
        push_target="", rate_hz=0.0, datagrams=0, decode_errors=0,
        decode_errors_by_reason={}, rejected=0, reassertions=0,
        reassertions_by_reason={}, takeovers=0,
    )  # fmt: skip
    down = conditions.controller_link_down(link)
    assert down is not None and "up but no data" in down.text


# --- acknowledge -------------------------------------------------------------------------


def test_ack_is_one_transition_and_kept_until_cleared() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    [raised] = site.run(2)
    site.clock.now += 0.5
    acked = site.engine.ack(raised.id, "  operator-7 ")
    assert (acked.id, acked.state, acked.acked_by) == (raised.id, "acknowledged", "operator-7")
    assert acked.acked_at == site.clock.now
    assert site.drain() == [acked]
    assert site.engine.ack(raised.id, "someone else") == acked  # no second transition
    assert site.drain() == []
    assert site.engine.ack(raised.id, "x" * 500).acked_by == "operator-7"
    site.arm().set(arm_err=0)
    cleared = only(site.run(3))
    assert (cleared.state, cleared.acked_by, cleared.acked_at) == (
        "cleared",
        "operator-7",
        acked.acked_at,
    )
    with pytest.raises(UnknownAlarmError) as info:
        site.engine.ack(raised.id, "late")
    assert info.value.alarm_id == raised.id
    with pytest.raises(UnknownAlarmError):
        site.engine.ack("no-such-alarm", "me")


def test_ack_by_is_bounded_and_never_empty() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    [raised] = site.run(2)
    assert site.engine.ack(raised.id, "y" * 500).acked_by == "y" * 64
    site2 = Site("arm1")
    site2.arm().set(arm_err=0x100D)
    [raised2] = site2.run(2)
    assert site2.engine.ack(raised2.id, "   ").acked_by == "anonymous"


# --- forgetting an arm ---------------------------------------------------------------------


def test_forget_clears_every_alarm_of_the_arm_with_who_and_why_and_drops_it() -> None:
    site = Site("arm1", "arm2")
    site.arm("arm1").set(arm_err=0x100D, arm_current_status="stop")
    site.arm("arm2").set(arm_err=0x100D)
    site.run(2)
    mine = [e for e in site.engine.active() if e.arm == "arm1"]
    site.engine.ack(mine[0].id, "bob")
    site.drain()
    site.arm("arm1").silence()  # decommissioned: the arm falls silent, goes offline
    site.run(5)
    active = {e.id: e for e in site.engine.active() if e.arm == "arm1"}
    assert {e.kind for e in active.values()} == {"arm_error", "emergency_stop", "arm_offline"}
    site.clock.now += 0.25
    cleared = site.engine.forget("arm1", by="  alice ", reason=" decommissioned ")
    assert site.drain() == cleared  # queued for the journal like any transition
    assert sorted(e.id for e in cleared) == sorted(active)
    assert [e.raised_at for e in cleared] == sorted(e.raised_at for e in cleared)
    for event in cleared:
        assert (event.state, event.cleared_at, event.held) == ("cleared", site.clock.now, False)
        assert (event.detail or {})["cleared_because"] == "arm forgotten by alice: decommissioned"
        assert (event.detail or {})["forgotten_by"] == "alice"  # marks a forget's clear
    (acked,) = [e for e in cleared if e.id == mine[0].id]
    assert acked.acked_by == "bob"  # what it was stays
    assert [a.arm for a in site.engine.arms()] == ["arm2"]
    assert {e.arm for e in site.engine.active()} == {"arm2"}
    with pytest.raises(UnknownAlarmError):  # its alarm ids are gone too
        site.engine.ack(mine[0].id, "bob")
    site.arm("arm1").gateway_up = False  # out of its gateway's config: nothing of it comes
    site.arm("arm2").set(arm_err=0)
    later = site.run(10)
    assert states(later) == [("arm_error", "cleared")] and later[0].arm == "arm2"
    assert [a.arm for a in site.engine.arms()] == ["arm2"]


def test_forget_of_an_unknown_arm_changes_nothing() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    [raised] = site.run(2)
    with pytest.raises(UnknownArmError) as info:
        site.engine.forget("arm9", by="alice")
    assert info.value.arm_id == "arm9" and "arm9" in str(info.value)
    assert site.drain() == []
    assert [e.id for e in site.engine.active()] == [raised.id]
    cleared = site.engine.forget("arm1", by="   ", reason="x" * 1000)
    because = (only(cleared).detail or {})["cleared_because"]
    assert because == "arm forgotten by anonymous: " + "x" * 256  # bounded, never empty
    with pytest.raises(UnknownArmError):  # forgotten: unknown now
        site.engine.forget("arm1", by="alice")


def test_a_forgotten_arm_heard_again_is_a_new_arm_but_a_withdrawn_token_creates_nothing() -> None:
    site = Site("arm1", rules={"clear_after": 0})
    site.arm().set(arm_err=0x100D)
    [first] = site.run(2)
    site.arm().gateway_up = False  # the gateway stops publishing the arm
    site.engine.on_alive("arm1", False)
    site.drain()
    site.engine.forget("arm1", by="alice")
    site.drain()
    site.engine.on_alive("arm1", False)  # e.g. the gateway's token withdrawn late
    site.run(10)
    assert site.engine.arms() == [] and site.engine.active() == []
    assert site.drain() == []
    site.arm().gateway_up = True  # its data and token again: a new arm, alarmed on as usual
    site.engine.on_alive("arm1", True)
    again = site.run(2)
    assert states(again) == [("arm_error", "raised")]
    assert again[0].id != first.id
    assert [a.arm for a in site.engine.arms()] == ["arm1"]
    site.engine.forget("arm1", by="alice")
    site.drain()
    site.engine.on_alive("arm1", True)  # a token declared again: a new arm too
    assert [a.arm for a in site.engine.arms()] == ["arm1"]


# --- restore after a restart -------------------------------------------------------------


def restarted(site: Site) -> Site:
    """A new engine (a restarted service) restored from the old one's active alarms."""
    active = site.engine.active()
    site.engine = AlarmEngine(
        rules=site.rules, fleet_id="fleet-test", clock=site.clock, monotonic=site.clock
    )
    site.engine.restore(active)
    site.events = []
    return site


def test_a_restored_alarm_whose_condition_is_present_is_not_raised_again() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    [raised] = site.run(3)
    site = restarted(site)
    [restored] = site.engine.active()
    assert restored.held and restored.id == raised.id
    assert site.run(10) == []
    [still] = site.engine.active()
    assert (still.id, still.held, still.state) == (raised.id, False, "raised")


def test_a_restored_alarm_whose_condition_is_gone_clears_once() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    set_temp(site.arm(), 2, 65)
    raised = site.run(3)
    acked = site.engine.ack(raised[0].id, "op")
    site.drain()
    site.arm().set(arm_err=0)
    set_temp(site.arm(), 2, 30)
    site = restarted(site)
    events = site.run(5)
    assert sorted(states(events)) == [("arm_error", "cleared"), ("joint_overtemp", "cleared")]
    assert {e.id for e in events} == {e.id for e in raised}
    cleared_error = next(e for e in events if e.kind == "arm_error")
    assert (cleared_error.acked_by, cleared_error.acked_at) == ("op", acked.acked_at)
    assert site.run(10) == []


def test_a_restored_arm_that_stays_silent_goes_offline_and_holds() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    [raised] = site.run(3)
    site.arm().silence()
    site = restarted(site)
    events = site.run(10)
    assert states(events) == [("arm_offline", "raised")]
    held = next(e for e in site.engine.active() if e.kind == "arm_error")
    assert (held.id, held.held) == (raised.id, True)


def test_a_restored_offline_alarm_is_kept_while_the_arm_stays_silent() -> None:
    site = Site("arm1")
    site.run(2)
    site.arm().silence()
    [offline] = site.run(5)
    site = restarted(site)
    assert site.run(10) == []
    site.arm().wake()
    cleared = only(site.run(3))
    assert (cleared.id, cleared.state) == (offline.id, "cleared")


def test_restoring_two_alarms_of_one_condition_keeps_the_newer() -> None:
    site = Site("arm1")
    site.arm().set(arm_err=0x100D)
    [first] = site.run(2)
    twin = first.model_copy(update={"id": "twin", "raised_at": first.raised_at + 1})
    engine = AlarmEngine(
        rules=site.rules, fleet_id="fleet-test", clock=site.clock, monotonic=site.clock
    )
    engine.restore([twin, first])
    cleared = only(engine.drain())
    assert (cleared.id, cleared.state) == (first.id, "cleared")
    assert [e.id for e in engine.active()] == ["twin"]


# --- bounds and odd input ----------------------------------------------------------------


def test_arms_beyond_the_bound_and_bad_ids_are_ignored() -> None:
    clock = Clock()
    engine = AlarmEngine(rules=rules_config({}), fleet_id="f", clock=clock, monotonic=clock)
    for index in range(MAX_ARMS + 5):  # arms seen streaming (a token each)
        engine.on_alive(f"arm{index}", True)
    for bad in ("", "a b", "a/b", "x" * 65, "*"):
        engine.on_alive(bad, False)
    assert len(engine.arms()) == MAX_ARMS
    assert engine.stats.arms_refused == 5 + 5


def test_alarms_per_arm_are_bounded_but_offline_is_always_raised() -> None:
    site = Site("arm1")
    site.run(1)
    # more codes than a gateway sends (it decodes at most 32): a publisher of its own
    entries = [payloads.ErrorEntry(source="system", code=c, hex="", text="") for c in range(300)]
    many = payloads.Errors(arm="arm1", ts=site.clock.now, seq=10**6, ok=False, errors=entries)
    site.engine.on_errors(many)
    assert len(site.drain()) == len(site.engine.active()) == MAX_ALARMS_PER_ARM
    assert site.engine.stats.alarms_refused == 300 - MAX_ALARMS_PER_ARM
    site.arm().silence()
    assert states(site.run(4)) == [("arm_offline", "raised")]


def test_a_repeated_sample_is_not_new_data() -> None:
    site = Site("arm1", rules={"clear_after": 0})
    site.arm().set(arm_err=0x100D)
    site.run(2)
    site.arm().set(arm_err=0)
    stale = site.arm().errors()  # an old sample, then replayed (e.g. a late query reply)
    site.arm().set(arm_err=0x100D)
    fresh = site.arm().errors()
    site.engine.on_errors(fresh)
    site.engine.on_errors(fresh)
    assert site.engine.stats.duplicates_ignored == 1
    site.engine.on_errors(stale)  # older (lower seq, earlier ts): the past, not news
    assert site.engine.stats.duplicates_ignored == 2
    assert states(site.drain()) == []


def test_odd_thermal_payloads() -> None:
    site = Site("arm1")
    site.run(2)
    engine = site.engine
    for temps in ([], [math.nan] * 7, [math.inf, 20.0], [30.0] * 6, [200.0] * 8):
        header = {"arm": "arm1", "ts": site.clock.now, "seq": 10**6 + len(temps)}
        engine.on_thermal(payloads.Thermal.model_validate({**header, "temperature_c": temps}))
        site.clock.now += 0.01
    assert {(e.kind, e.severity) for e in site.drain()} == {
        ("joint_overtemp", "warning"),
        ("joint_overtemp", "critical"),
    }


error_entries = st.builds(
    payloads.ErrorEntry,
    source=st.sampled_from(["arm", "system", "joint", "lift", "expand"]),
    code=st.integers(min_value=-(2**31), max_value=2**32 - 1),
    hex=st.text(max_size=8),
    text=st.text(max_size=20),
    joint=st.none() | st.integers(min_value=1, max_value=MAX_JOINTS),
)
arm_ids = st.sampled_from(["arm1", "arm2", "", "a b", "x" * 70])
stamps = st.floats(allow_nan=False, allow_infinity=False)  # NaN, Inf: refused at decode
temperatures = st.lists(
    st.floats(allow_nan=True, allow_infinity=True, width=32), max_size=MAX_JOINTS
)
messages = st.one_of(
    st.builds(payloads.Errors, arm=arm_ids, ts=stamps, seq=st.integers(), ok=st.booleans(),
              errors=st.lists(error_entries, max_size=5)),
    st.builds(payloads.Status, arm=arm_ids, ts=stamps, seq=st.integers(),
              status=st.none() | st.sampled_from(["stop", "idle", "", "weird"])),
    st.builds(payloads.Thermal, arm=arm_ids, ts=stamps, seq=st.integers(),
              temperature_c=temperatures),
    st.tuples(arm_ids, st.booleans()),
    st.floats(min_value=0, max_value=30),
)  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(st.lists(messages, max_size=40))
def test_odd_but_valid_input_never_raises(inputs: list[Any]) -> None:
    clock = Clock()
    engine = AlarmEngine(
        rules=rules_config({"clear_after": 0}), fleet_id="f", clock=clock, monotonic=clock
    )
    for item in inputs:
        if isinstance(item, payloads.Errors):
            engine.on_errors(item)
        elif isinstance(item, payloads.Status):
            engine.on_status(item)
        elif isinstance(item, payloads.Thermal):
            engine.on_thermal(item)
        elif isinstance(item, tuple):
            engine.on_alive(*item)
        else:
            clock.now += item
            engine.tick()
    for event in engine.drain() + engine.active():
        AlarmEvent.decode(event.encode())  # every event survives its own JSON
    for alarm in engine.active():
        engine.ack(alarm.id, "fuzz")
    engine.arms()


# --- the outputs -------------------------------------------------------------------------


def test_drain_gives_every_transition_once_in_order() -> None:
    site = Site("arm1", rules={"clear_after": 0})
    site.arm().set(arm_err=0x100D)
    site.run(2)
    raised = site.events[0]
    site.engine.ack(raised.id, "op")
    site.arm().set(arm_err=0)
    site.run(2)
    assert [(e.id, e.state) for e in site.events] == [
        (raised.id, "raised"),
        (raised.id, "acknowledged"),
        (raised.id, "cleared"),
    ]
    assert site.engine.drain() == []
    assert all(e.seq == 0 and e.fleet == "fleet-test" for e in site.events)


def test_alarm_ids_are_unique() -> None:
    site = Site("arm1", rules={"clear_after": 0})
    ids = set()
    for _ in range(50):
        site.arm().set(arm_err=0x100D)
        site.run(1)
        site.arm().set(arm_err=0)
        site.run(1)
    ids = {e.id for e in site.events}
    assert len(ids) == 50
    assert all(len(i) == 16 for i in ids)


def test_arm_summaries() -> None:
    site = Site("arm2", "arm1")
    set_temp(site.arm("arm1"), 5, 61.5)
    site.run(2)
    arm1, arm2 = site.engine.arms()
    assert (arm1.arm, arm1.online, arm1.status, arm1.push_state) == (
        "arm1",
        True,
        "idle",
        "streaming",
    )
    assert (arm1.active_alarms, arm1.hottest_joint, arm1.hottest_c) == (1, 5, 61.5)
    assert arm1.last_seen is not None and site.clock.now - arm1.last_seen < 1
    assert (arm2.arm, arm2.active_alarms) == ("arm2", 0)


def test_each_input_costs_microseconds() -> None:
    """A loose guard against a slow path (figures in docs/fleet.md)."""
    site = Site("arm1")
    arm = site.arm()
    arm.set(arm_err=0x100D)
    set_temp(arm, 3, 50)
    site.run(61, ramp(site, 3, 40.0, 0.01))  # a full prediction window
    samples = [(arm.errors(), arm.status(), arm.thermal()) for _ in range(200)]
    started = time.perf_counter()
    for errors, status, thermal in samples:
        site.engine.on_errors(errors)
        site.engine.on_status(status)
        site.engine.on_thermal(thermal)
        site.engine.tick()
    per_round_s = (time.perf_counter() - started) / len(samples)
    assert per_round_s < 2e-3
    assert copy.copy(site.engine.drain()) == []


# --- the fit -----------------------------------------------------------------------------


def test_a_joint_that_turned_and_cools_is_not_predicted() -> None:
    trend = ThermalTrend(window_s=60)
    for second in range(40):  # rising 1 °C/s for 40 s, then cooling for 8 s
        trend.add(START + second, [30.0 + second])
    for second in range(40, 48):
        trend.add(START + second, [69.0 - 2 * (second - 39)])
    fit = trend.fit(1)
    assert fit is not None and fit.rate_c_per_s > 0  # the window as a whole still rose
    assert fit.recent_rate_c_per_s is not None and fit.recent_rate_c_per_s < 0
    assert fit.seconds_to(70) is None


def test_the_fit_is_least_squares_over_the_window() -> None:
    trend = ThermalTrend(window_s=60)
    for second in range(100):
        noise = 0.5 if second % 2 else -0.5
        trend.add(START + second, [40 + 0.2 * second + noise, math.nan, 50.0])
    fit = trend.fit(1)
    assert fit is not None
    assert fit.samples == 61  # the last 60 s, both ends in
    assert fit.rate_c_per_s == pytest.approx(0.2, abs=0.002)
    assert fit.fitted_c == pytest.approx(40 + 0.2 * 99, abs=0.1)
    assert fit.latest_c == 40 + 0.2 * 99 + 0.5  # from the newest measured value
    assert fit.seconds_to(70) == pytest.approx((70 - fit.latest_c) / fit.rate_c_per_s)
    assert trend.fit(2) is None  # never a finite sample
    flat = trend.fit(3)
    assert flat is not None and flat.rate_c_per_s == 0 and flat.seconds_to(70) is None
    assert flat.seconds_to(50) == 0.0
    assert trend.fit(0) is None and trend.fit(4) is None
    trend.add(START + 100, [40.0] * 6)  # another joint count: starts afresh
    assert trend.fit(1) is None


def test_the_fit_waits_for_a_few_seconds_of_samples_and_thins_a_fast_feed() -> None:
    trend = ThermalTrend(window_s=60)
    for tenth in range(79):
        trend.add(START + tenth / 10, [30.0 + tenth / 100])
    assert trend.fit(1) is None  # 7.8 s of samples, under MIN_SPAN_S
    for tenth in range(79, 2000):
        trend.add(START + tenth / 10, [30.0 + tenth / 100])
    fit = trend.fit(1)
    assert fit is not None and fit.samples <= MAX_SAMPLES
    assert fit.rate_c_per_s == pytest.approx(0.1)


def test_the_kept_sums_fit_what_a_fresh_fit_of_the_samples_gives() -> None:
    """The sums are kept as samples come and go (and re-anchored): after hours of a noisy,
    gappy feed at changing rates, every fit is the one computed afresh from the samples."""
    rng = random.Random(7)
    trend = ThermalTrend(window_s=60.0)
    ts, checked = 1.7e9, 0
    for step in range(20_000):
        ts += rng.choice([0.05, 0.5, 1.0, 3.0])  # faster than window / MAX_SAMPLES, too
        values = [40 + 10 * math.sin(step / 500 + j) + rng.gauss(0, 0.3) for j in range(3)]
        if rng.random() < 0.05:
            values[1] = math.nan  # a gap in joint 2
        trend.add(ts, values)
        if step % 97:
            continue
        for joint in (1, 2, 3):
            fit = trend.fit(joint)
            series = list(trend._joints[joint - 1].samples)
            line = _least_squares(series) if len(series) >= 2 else None
            if fit is None:
                continue
            assert line is not None
            rate, at_first = line
            assert fit.rate_c_per_s == pytest.approx(rate, rel=1e-6, abs=1e-9)
            at_last = at_first + rate * (series[-1][0] - series[0][0])
            assert fit.fitted_c == pytest.approx(at_last, rel=1e-9, abs=1e-6)
            recent = [(t, y) for t, y in series if t >= series[-1][0] - RECENT_S]
            recent_line = _least_squares(recent) if len(recent) >= 3 else None
            if recent_line is None:
                assert fit.recent_rate_c_per_s is None
            else:
                assert fit.recent_rate_c_per_s == pytest.approx(recent_line[0], abs=1e-6)
            checked += 1
    assert checked > 300


def _least_squares(series: list[tuple[float, float]]) -> tuple[float, float] | None:
    """(rate, value at the first sample): the line computed afresh, as a reference."""
    n, t0 = len(series), series[0][0]
    sum_t = sum(t - t0 for t, _ in series)
    sum_y = sum(y for _, y in series)
    sum_tt = sum((t - t0) ** 2 for t, _ in series)
    sum_ty = sum((t - t0) * y for t, y in series)
    denominator = n * sum_tt - sum_t * sum_t
    if denominator <= 0:
        return None
    rate = (n * sum_ty - sum_t * sum_y) / denominator
    return rate, (sum_y - rate * sum_t) / n


def test_a_trend_starts_afresh_when_the_gateways_time_steps_back() -> None:
    """A future-dated sample (or the gateway's clock stepping back) is a new time base: the
    samples start again, and the ramp after it is fitted as any (it stopped it for good)."""
    trend = ThermalTrend(window_s=60.0)
    trend.add(1e9 + 1e6, [40.0])  # one sample from the future
    for i in range(15):
        trend.add(1e9 + i, [40.0 + i])
    fit = trend.fit(1)
    assert fit is not None and fit.samples == 15
    assert fit.rate_c_per_s == pytest.approx(1.0)


# --- arms never seen streaming (tentative) ------------------------------------------------


def test_an_arm_never_seen_streaming_raises_nothing_and_goes_once_silent() -> None:
    """One errors sample with a code from a made-up id: no alarm, no arm_offline, no row."""
    clock = Clock()
    engine = AlarmEngine(rules=rules_config({}), fleet_id="f", clock=clock, monotonic=clock)
    entry = payloads.ErrorEntry(source="arm", code=0x100D, hex="0x100D", text="collision")
    engine.on_errors(payloads.Errors(arm="fake1", ts=1.0, seq=1, ok=False, errors=[entry]))
    for _ in range(50):  # 5 s, over offline_after (2 s)
        clock.now += 0.1
        engine.tick()
    assert engine.drain() == [] and engine.arms() == [] and engine.tentative() == 0
    assert engine.stats.tentative_dropped == 1


def test_data_over_offline_after_makes_an_arm_watched_without_a_token() -> None:
    site = Site("arm1")
    site.engine = AlarmEngine(
        rules=site.rules, fleet_id="fleet-test", clock=site.clock, monotonic=site.clock
    )  # no token this time: the arm is watched from its data alone
    site.arm().set(arm_err=0x100D)
    assert site.run(1.5) == []  # tentative: 1 s of data
    assert states(site.run(2)) == [("arm_error", "raised")]  # data over 2 s: watched
    assert [a.arm for a in site.engine.arms()] == ["arm1"]


def test_a_full_table_gives_the_oldest_tentative_place_to_a_new_arm() -> None:
    clock = Clock()
    engine = AlarmEngine(rules=rules_config({}), fleet_id="f", clock=clock, monotonic=clock)
    for index in range(MAX_ARMS - 1):
        engine.on_status(payloads.Status(arm=f"fake{index}", ts=1.0, seq=1, status="idle"))
    engine.on_alive("real1", True)  # the table is full: 999 tentative, one watched
    engine.on_alive("real2", True)  # takes fake0's place
    assert [a.arm for a in engine.arms()] == ["real1", "real2"]
    assert engine.tentative() == MAX_ARMS - 2 and engine.stats.arms_refused == 0

"""The fleet service end to end: simulator -> gateway -> ``armada router`` -> fleet service.

One stack per module (a router process, simulated arms, a gateway and a fleet service in
threads, all Zenoh clients of the router); each test works on its own arm, so the tests do
not see each other's alarms. The rules are short (offline after 1.5 s, clear after 0.3 s).
"""

from __future__ import annotations

import functools
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from armada.contract import keys, payloads
from armada.contract.protocol.codes import SYSTEM_ERRORS
from fleet.cli import EXIT_CONFIG, EXIT_REFUSED
from fleet.journal import Journal
from fleet.service import FleetService, FleetThread
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.alertmanager import alertmanager_with_webhook
from testbed.configs import write_toml
from testbed.fleet import (
    AlarmWatcher,
    SyntheticArms,
    active_alarms,
    alarm_watcher,
    fleet_config,
    fleet_raw_config,
    forget,
    known_arms,
    measure_fleet_cpu,
    query_errors,
    zenoh_clients,
)
from testbed.gateway import free_tcp_port
from testbed.processes import ArmadaProcess, RouterProcess, run_armada
from testbed.threads import ThreadStack, thread_stack
from testbed.waiting import wait_until

FAST_PUSH = PushPolicy(check_interval_s=0.5, backoff_initial_s=0.1, backoff_max_s=0.5)
#: Push every 10 x 5 ms: enough for the fleet service, light on a shared machine.
CYCLE = 10
THREAD_FLEET = "fleet-test"


@dataclass(frozen=True)
class Fault:
    """One injected fault and the alarm it must raise."""

    arm: str
    spec: ArmSpec
    inject: dict[str, Any]
    kind: str
    text: str
    code: int | None = None
    joint: int | None = None
    severity: str = "critical"
    clear: dict[str, Any] = field(default_factory=lambda: {"fault": "clear"})
    #: other conditions the same fault is (also one alarm each, raised and cleared with it)
    also: tuple[str, ...] = ()


STILL = {"motion": False}
FAULTS = [
    Fault(
        "e1",
        ArmSpec(firmware="current", **STILL),  # type: ignore[arg-type]
        {"fault": "arm_err", "code": 0x100D},
        "arm_error",
        "collision detected",
        code=0x100D,
    ),
    Fault(
        "s1",
        ArmSpec(firmware="legacy", **STILL),  # type: ignore[arg-type]
        {"fault": "sys_err", "code": 0x5003},
        "arm_error",
        "controller over-temperature",
        code=0x5003,
    ),
    Fault(
        "l1",
        ArmSpec(firmware="current", **STILL),  # type: ignore[arg-type]
        {"fault": "err", "codes": [0x2003]},
        "arm_error",
        "six-axis force sensor error",
        code=0x2003,
    ),
    Fault(
        "j1",
        ArmSpec(dof=7, **STILL),  # type: ignore[arg-type]
        {"fault": "joint_err", "joint": 3, "bits": 0x0008},
        "joint_error",
        "over-temperature",
        code=0x0008,
        joint=3,
    ),
    Fault(
        "t1",
        ArmSpec(**STILL),  # type: ignore[arg-type]
        {"fault": "temp_ramp", "joint": 2, "to_c": 65.0, "over_s": 0.5},
        "joint_overtemp",
        "",
        joint=2,
        severity="warning",
    ),
    Fault("x1", ArmSpec(), {"fault": "estop"}, "emergency_stop", ""),
    Fault(
        "q1",
        ArmSpec(**STILL),  # type: ignore[arg-type]
        {"fault": "stop_push"},
        "arm_offline",
        "",
        clear={"fault": "resume_push"},
    ),
]
#: Arms for the other tests: ack, metrics, bad payloads, restarts, forget.
OTHER_ARMS = ["k1", "m1", "b1", "r1", "r2", "g1"]
ARMS = [f.arm for f in FAULTS] + OTHER_ARMS
SPECS = [f.spec for f in FAULTS] + [ArmSpec(motion=False)] * len(OTHER_ARMS)
#: The temperature arm raises on its threshold, not on a prediction (ramps are fast here).
RULES = {"arms": {"t1": {"predict_horizon": 0.001}}}


@dataclass
class Stack:
    sim: SimulatorThread
    router: RouterProcess
    fleet: FleetService
    journal_path: Path
    session: zenoh.Session
    watcher: AlarmWatcher
    running: ThreadStack

    def inject(self, arm: str, request: dict[str, Any]) -> None:
        params = dict(request)
        self.sim.inject(ARMS.index(arm), params.pop("fault"), **params)

    def events(self, arm: str) -> list[payloads.AlarmEvent]:
        return [e for e in self.watcher.of(arm) if e.fleet == THREAD_FLEET]

    def journal(self, arm: str) -> list[payloads.AlarmEvent]:
        """The journal's transitions of this arm, read by the service (it locks the file)."""
        return [e for e in active_alarms(self.session, f"all;arm={arm}") if e.fleet == THREAD_FLEET]

    def seen_after(self, arm: str, ts: float) -> bool:
        """Whether the service has a datagram-borne sample of the arm newer than ``ts``."""
        return self.running.seen_after(arm, ts)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("fleet")
    with (
        thread_stack(
            SPECS,
            arms=ARMS,
            # e-stop needs the status
            every_arm={"cycle": CYCLE, "custom": {"arm_current_status": True}},
            policy=FAST_PUSH,
            gateway={"id": "gw-fleet-test"},
            fleet={"rules": RULES},
            journal=tmp / "journal.sqlite3",
        ) as running,
        alarm_watcher(running.session) as watcher,
    ):
        assert running.journal is not None
        yield Stack(
            running.sim,
            running.router,
            running.fleet,
            running.journal,
            running.session,
            watcher,
            running,
        )


def once_each(events: list[payloads.AlarmEvent]) -> Counter[tuple[str, str]]:
    return Counter((e.id, e.state) for e in events)


def journal_history(path: Path, *arms: str) -> list[payloads.AlarmEvent]:
    """The journal's history of each of ``arms`` in turn, read after the service stopped."""
    journal = Journal.open(path)
    try:
        return [event for arm in arms for event in journal.history(arm=arm)]
    finally:
        journal.close()


@pytest.mark.parametrize("fault", FAULTS, ids=[f"{f.kind}-{f.inject['fault']}" for f in FAULTS])
def test_a_fault_raises_one_alarm_that_clears_when_it_ends(stack: Stack, fault: Fault) -> None:
    stack.inject(fault.arm, fault.inject)
    raised = stack.watcher.wait_for(fault.arm, fault.kind, "raised")
    assert raised.fleet == THREAD_FLEET
    assert (raised.severity, raised.code, raised.joint) == (fault.severity, fault.code, fault.joint)
    if fault.code is not None:
        assert raised.hex == f"0x{fault.code:04X}"
    assert fault.text in raised.text
    snapshot = stack.fleet.snapshot()
    assert snapshot is not None
    active = [a.id for a in snapshot.active if a.arm == fault.arm and a.kind == fault.kind]
    assert active == [raised.id]

    stack.inject(fault.arm, fault.clear)
    cleared = stack.watcher.wait_for(fault.arm, fault.kind, "cleared")
    assert cleared.id == raised.id and cleared.cleared_at is not None
    later = cleared.cleared_at + 1.0  # one periodic publication after the clear: nothing new
    wait_until(lambda: stack.seen_after(fault.arm, later), 10, "a later sample")

    events = stack.events(fault.arm)
    mine = [(e.id, e.state) for e in events if e.kind == fault.kind]
    assert mine == [(raised.id, "raised"), (raised.id, "cleared")]
    for kind in {e.kind for e in events} - {fault.kind}:
        assert kind in fault.also, f"{fault.inject} also raised {kind}"
        others = [e for e in events if e.kind == kind]
        assert [e.state for e in others] == ["raised", "cleared"], others
        assert others[0].id == others[1].id
    journal = stack.journal(fault.arm)
    assert [(e.id, e.state) for e in journal] == [(e.id, e.state) for e in events]
    assert [e.seq for e in journal] == [e.seq for e in events]


def test_ack_from_the_cli_is_journaled_and_published(stack: Stack) -> None:
    stack.inject("k1", {"fault": "arm_err", "code": 0x1001})
    raised = stack.watcher.wait_for("k1", "arm_error", "raised")
    done = run_armada("ack", raised.id, "--by", "oncall", "--connect", stack.router.endpoint)
    assert done.returncode == 0, done.stderr
    acked = stack.watcher.wait_for("k1", "arm_error", "acknowledged")
    assert (acked.id, acked.acked_by, acked.text) == (raised.id, "oncall", raised.text)
    assert [e.state for e in stack.journal("k1")] == ["raised", "acknowledged"]
    again = run_armada("ack", raised.id, "--connect", stack.router.endpoint)
    assert again.returncode == 0, again.stderr  # as it is: no second transition (below)
    stack.inject("k1", {"fault": "clear"})
    stack.watcher.wait_for("k1", "arm_error", "cleared")
    assert [e.state for e in stack.journal("k1")] == ["raised", "acknowledged", "cleared"]


def scrape(fleet: FleetService) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    body = httpx.get(f"http://127.0.0.1:{fleet.metrics_port}/metrics", timeout=5).text
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(body)
        for s in family.samples
    }


def test_metrics_show_active_alarms_arms_and_transitions(stack: Stack) -> None:
    before = scrape(stack.fleet)
    raised_key = (
        "armada_fleet_alarm_transitions_total",
        (("kind", "arm_error"), ("state", "raised")),
    )
    stack.inject("m1", {"fault": "arm_err", "code": 0x100D})
    stack.watcher.wait_for("m1", "arm_error", "raised")
    during = scrape(stack.fleet)
    active = (("arm", "m1"), ("kind", "arm_error"), ("severity", "critical"))
    assert during[("armada_fleet_alarms_active", active)] == 1
    assert during[raised_key] == before.get(raised_key, 0) + 1
    assert during[("armada_fleet_arms_online", ())] >= len(ARMS) - 1
    assert during[("armada_fleet_journal_up", ())] == 1
    assert during[("armada_fleet_journal_write_errors_total", ())] == 0
    assert during[("armada_fleet_up", ())] == 1
    watched = {dict(labels)["arm"] for name, labels in during if name == "armada_fleet_arm_watched"}
    assert watched >= set(ARMS) - {"g1"}  # one series per arm known (g1 may be forgotten)
    assert during[("armada_fleet_arm_watched", (("arm", "m1"),))] == 1
    assert during[("armada_fleet_arm_online", (("arm", "m1"),))] == 1  # it streams
    stack.inject("m1", {"fault": "clear"})
    stack.watcher.wait_for("m1", "arm_error", "cleared")
    assert ("armada_fleet_alarms_active", active) not in scrape(stack.fleet)


def test_metrics_pass_promtool(stack: Stack, tmp_path: Path) -> None:
    body = httpx.get(f"http://127.0.0.1:{stack.fleet.metrics_port}/metrics", timeout=5).text
    done = subprocess.run(
        ["promtool", "check", "metrics"], input=body, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stdout + done.stderr


GARBAGE: list[tuple[str, bytes]] = [
    ("arm/b1/errors", b"not json"),
    ("arm/b1/errors", b'{"arm": "b1", "ts": 1, "seq": 1, "ok": false, "errors": [{"code": 1}]}'),
    ("arm/b1/status", b"[1, 2, 3]"),
    ("arm/b1/link", b"{}"),
    ("arm/b1/thermal", b'{"arm": "b1", "ts": 1, "seq": 1, "temperature_c": "hot"}'),
    (
        "arm/b1/thermal",
        b'{"arm": "b1", "ts": 1, "seq": 1, "temperature_c": [' + b"9" * 70000 + b"]}",
    ),
    ("arm/ghost/errors", b'{"arm": "b1", "ts": 1, "seq": 1, "ok": false, "errors": []}'),
    ("arm/ghost/status", b"\xff\xfe"),
]


def test_malformed_payloads_are_counted_and_never_alarm(stack: Stack) -> None:
    before = scrape(stack.fleet)
    sent_at = time.time()
    for key, data in GARBAGE:
        stack.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)

    def counted() -> bool:
        now = scrape(stack.fleet)
        want = Counter(key for key, _ in GARBAGE)
        return all(
            now.get(("armada_fleet_bad_payloads_total", (("key", k),)), 0)
            - before.get(("armada_fleet_bad_payloads_total", (("key", k),)), 0)
            >= n
            for k, n in want.items()
        )

    wait_until(counted, 10, "every bad payload counted")
    refused = ("armada_fleet_refused_total", (("what", "arm"),))
    untracked = payloads.Errors(
        arm="bad.id", ts=time.time(), seq=1, ok=False, errors=[payloads.ErrorEntry(
            source="arm", code=0x100D, hex="0x100D", text="collision detected")]
    )  # fmt: skip
    stack.session.put("arm/bad.id/errors", untracked.encode())  # decodes; not a valid arm id
    wait_until(lambda: scrape(stack.fleet)[refused] > before.get(refused, 0), 10, "refused")
    last = stack.fleet.snapshot()
    assert last is not None
    assert not [a for a in last.active if a.arm in ("b1", "ghost", "bad.id")]
    assert not {"ghost", "bad.id"} & {a.arm for a in last.arms}
    wait_until(lambda: stack.seen_after("b1", sent_at + 1.0), 10, "b1's real payloads go on")
    assert not stack.events("b1") and not stack.events("ghost")


# --- restarts: the journal and the events show each transition once ---------------------------


def fleet_process(tmp: Path, router: RouterProcess, fleet_id: str) -> tuple[Path, Path]:
    journal = tmp / "proc-journal.sqlite3"
    raw = fleet_raw_config(journal, connect=[router.endpoint], fleet={"id": fleet_id})
    return write_toml(tmp / "fleet-proc.toml", raw), journal


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_restart_while_one_alarm_is_active_and_one_clears(
    stack: Stack, tmp_path: Path, sig: signal.Signals
) -> None:
    fleet_id = f"fleet-proc-{sig.name.lower()}"  # each test tells its own events apart
    config, journal_path = fleet_process(tmp_path, stack.router, fleet_id)

    def mine(arm: str) -> list[payloads.AlarmEvent]:
        return [e for e in stack.watcher.of(arm) if e.fleet == fleet_id]

    def wait_mine(arm: str, state: str) -> payloads.AlarmEvent:
        wait_until(lambda: any(e.state == state for e in mine(arm)), 15, f"{arm} {state}")
        return next(e for e in mine(arm) if e.state == state)

    first = ArmadaProcess(["fleet", "--config", str(config)])
    try:
        first.stderr.wait_for("watching")
        stack.inject("r1", {"fault": "arm_err", "code": 0x1002})
        stack.inject("r2", {"fault": "arm_err", "code": 0x1003})
        active = wait_mine("r1", "raised")
        clearing = wait_mine("r2", "raised")
        stack.inject("r2", {"fault": "clear"})  # clears within clear_after: stop in between
        if sig == signal.SIGKILL:
            first.kill()
        else:
            assert first.stop(sig) == 0
    finally:
        first.kill()
    # its clear is the next process's work (a SIGKILL within MARK_AFTER_S of the raise's
    # publication republishes it at the start: a repeat, same id and seq, docs/fleet.md)
    assert [e.state for e in mine("r2")] == ["raised"]
    second = ArmadaProcess(["fleet", "--config", str(config)])
    try:
        second.stderr.wait_for("watching")
        wait_mine("r2", "cleared")

        def reconciled() -> bool:  # the restored r1 alarm seen present again: no longer held
            found = [a for a in active_alarms(stack.session) if a.fleet == fleet_id]
            return [(a.id, a.held) for a in found] == [(active.id, False)]

        wait_until(reconciled, 10, "r1's restored alarm seen present")
        # neither raised again nor cleared: a SIGKILL's repeat is the same event again
        assert {(e.id, e.state, e.seq) for e in mine("r1")} == {(active.id, "raised", active.seq)}
        if sig == signal.SIGTERM:
            assert len(mine("r1")) == 1  # a stop marks everything: no repeat
        stack.inject("r1", {"fault": "clear"})
        wait_mine("r1", "cleared")
        assert second.stop() == 0, second.stderr.text()
    finally:
        second.kill()

    rows = journal_history(journal_path, "r1", "r2")
    expected = {
        (active.id, "raised"),
        (active.id, "cleared"),
        (clearing.id, "raised"),
        (clearing.id, "cleared"),
    }
    assert once_each(rows) == Counter(expected)
    events = mine("r1") + mine("r2")
    if sig == signal.SIGTERM:
        assert once_each(events) == Counter(expected)
    else:  # a repeat is the same event (id, state and seq): what consumers drop
        distinct = {(e.id, e.state, e.seq) for e in events}
        assert Counter((i, state) for i, state, _ in distinct) == Counter(expected)


def test_alarm_events_reach_a_late_joiner_from_the_cache(stack: Stack) -> None:
    stack.inject("e1", {"fault": "arm_err", "code": 0x1007})
    raised = stack.watcher.wait_for("e1", "arm_error", "raised", code=0x1007)
    stack.inject("e1", {"fault": "clear"})
    stack.watcher.wait_for("e1", "arm_error", "cleared", code=0x1007)
    published = once_each(stack.events("e1"))
    assert (raised.id, "cleared") in published
    with zenoh_clients(stack.router.endpoint) as (late,), alarm_watcher(late) as watcher:

        def history() -> Counter[tuple[str, str]]:
            return once_each([e for e in watcher.of("e1") if e.fleet == THREAD_FLEET])

        wait_until(lambda: history() == published, 10, "every earlier transition of e1")
        assert watcher.misses == 0


def test_cpu_at_50_arms_is_under_a_tenth_of_a_core(tmp_path: Path) -> None:
    """``armada fleet`` as its own process, 50 arms' low-rate keys at the gateway's rates."""
    figures = measure_fleet_cpu(tmp_path, arms=50, seconds=5.0, toggles_per_s=2.0)
    assert figures.samples_per_s > 190  # 50 arms x 4 keys, once a second
    assert figures.transitions >= 8  # the toggled codes were raised and cleared
    assert figures.fleet_pct < 10.0, figures


# --- the service with Alertmanager, and with a router that goes away -------------------------


def test_transitions_reach_alertmanager_through_the_service(stack: Stack, tmp_path: Path) -> None:
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        config = fleet_config(
            tmp_path / "am-journal.sqlite3",
            connect=[stack.router.endpoint],
            fleet={"id": "fleet-am"},
            alertmanager={"url": manager.url, "resend_interval": 1},
        )
        with (
            FleetThread(config) as fleet,
            SyntheticArms(stack.session, ["am1"], period_s=0.5) as arms,
        ):
            arms.set_errors("am1", 0x100D)

            def raised_here() -> list[payloads.AlarmEvent]:  # the module's service raises too
                return [e for e in stack.watcher.of("am1") if e.fleet == "fleet-am"]

            wait_until(raised_here, 10, "the alarm of this service")
            raised = raised_here()[0]
            wait_until(lambda: manager.alert(raised.id) is not None, 10, "the alert")
            alert = manager.stored(raised.id)
            assert alert["labels"]["alertname"] == "ArmadaArmError"
            assert (alert["labels"]["arm"], alert["labels"]["fleet"]) == ("am1", "fleet-am")
            arms.set_errors("am1")
            wait_until(lambda: webhook.last_status(raised.id) == "resolved", 15, "resolved")
            assert raised.id not in manager.active_ids()
            metrics = scrape(fleet)
            assert metrics[("armada_fleet_alertmanager_up", ())] == 1
            assert metrics[("armada_fleet_alertmanager_sent_total", ())] >= 2
            assert metrics[("armada_fleet_alertmanager_failed_total", ())] == 0


def test_the_service_waits_for_its_router_and_goes_on_after_it_restarts(tmp_path: Path) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    raw = fleet_raw_config(tmp_path / "journal.sqlite3", connect=[endpoint])
    fleet = ArmadaProcess(["fleet", "--config", str(write_toml(tmp_path / "fleet.toml", raw))])
    try:
        fleet.stderr.wait_for("router not reachable yet")  # started before its router
        router = RouterProcess(port)
        try:
            fleet.stderr.wait_for("watching")
            with (
                zenoh_clients(endpoint) as (session,),
                alarm_watcher(session) as watcher,
                SyntheticArms(session, ["w1"], period_s=0.5) as arms,
            ):
                arms.set_errors("w1", 0x1001)
                first = watcher.wait_for("w1", "arm_error", "raised")
                router.kill()  # the router dies; it comes back on the same endpoint
                router = RouterProcess(port)
                wait_until(lambda: active_alarms(session), 15, "the service answering again")
                arms.set_errors("w1", 0x1001, 0x1002)

                def second() -> list[payloads.AlarmEvent]:
                    events = watcher.of("w1", "arm_error")
                    return [e for e in events if e.code == 0x1002 and e.state == "raised"]

                wait_until(second, 15, "an alarm raised after the router came back")
                active = active_alarms(session, "arm=w1")
                assert {(a.id, a.code) for a in active if a.kind == "arm_error"} == {
                    (first.id, 0x1001),
                    (second()[0].id, 0x1002),
                }
            assert fleet.stop() == 0, fleet.stderr.text()
        finally:
            router.kill()
    finally:
        fleet.kill()


def test_a_full_disk_is_counted_and_events_are_still_published(tmp_path: Path) -> None:
    port, metrics_port = free_tcp_port(), free_tcp_port()
    raw = fleet_raw_config(
        tmp_path / "journal.sqlite3",
        mode="peer",
        listen=[f"tcp/127.0.0.1:{port}"],
        metrics={"listen": f"127.0.0.1:{metrics_port}"},
    )
    config = write_toml(tmp_path / "fleet.toml", raw)
    fleet = ArmadaProcess(["fleet", "--config", str(config)], max_file_bytes=256 * 1024)
    try:
        fleet.stderr.wait_for("watching")
        with (
            zenoh_clients(f"tcp/127.0.0.1:{port}") as (session,),
            alarm_watcher(session) as watcher,
            SyntheticArms(session, ["d1"], period_s=0.2) as arms,
        ):
            codes = sorted(SYSTEM_ERRORS)
            for round_number in range(200):  # until the journal's files hit the limit
                arms.set_errors("d1", codes[round_number % len(codes)])
                seen = round_number + 1
                wait_until(lambda: len(watcher.of("d1")) >= seen, 10, "the event")  # noqa: B023
                if "events are still published" in fleet.stderr.text():
                    break
            else:
                raise AssertionError("the journal never filled up")
            lost = len(watcher.of("d1"))
            assert watcher.of("d1")[0].seq > 0  # journaled while there was room
            arms.set_errors("d1", 0x1001, 0x1002)  # more transitions while the disk is full
            wait_until(lambda: len(watcher.of("d1")) >= lost + 2, 10, "events without a journal")
            assert [e.seq for e in watcher.of("d1")][-1] == 0  # not journaled, still published
            body = httpx.get(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).text
            samples = {
                s.name: s.value for f in text_string_to_metric_families(body) for s in f.samples
            }
            assert samples["armada_fleet_journal_up"] == 0
            assert samples["armada_fleet_journal_write_errors_total"] >= 2
        assert fleet.stderr.text().count("events are still published") == 1  # logged once
        assert fleet.stop() == 0
    finally:
        fleet.kill()


# --- forgetting an arm -----------------------------------------------------------------------


def test_forget_from_the_cli_clears_the_arm_and_its_stream_makes_it_a_new_arm(
    stack: Stack,
) -> None:
    """The real gateway still streams g1: forgotten, it is a new arm at its next sample."""
    stack.inject("g1", {"fault": "arm_err", "code": 0x100D})
    raised = stack.watcher.wait_for("g1", "arm_error", "raised")
    done = run_armada(
        "forget", "g1", "--user", "bob", "--reason", "moved to cell 3",
        "--connect", stack.router.endpoint,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "forgot g1 by bob: 1 alarm(s) cleared" in done.stdout
    assert f"cleared {raised.id} arm_error (critical): collision detected" in done.stdout
    cleared = stack.watcher.wait_for("g1", "arm_error", "cleared")
    assert cleared.id == raised.id and cleared.seq > 0
    assert (cleared.detail or {})["cleared_because"] == "arm forgotten by bob: moved to cell 3"
    journaled = [(e.id, e.state) for e in stack.journal("g1")]
    assert journaled[:2] == [(raised.id, "raised"), (raised.id, "cleared")]

    def again() -> list[payloads.AlarmEvent]:
        found = [e for e in stack.events("g1") if e.kind == "arm_error" and e.state == "raised"]
        return [e for e in found if e.id != raised.id]

    wait_until(again, 10, "g1's fault raised again as a new arm's alarm")
    assert "g1" in known_arms(stack.session)
    stack.inject("g1", {"fault": "clear"})
    wait_until(lambda: not active_alarms(stack.session, "arm=g1"), 10, "g1's new alarm cleared")


def test_forget_refuses_unknown_arms_and_bad_parameters_and_changes_nothing(stack: Stack) -> None:
    before = sorted(known_arms(stack.session))
    active = sorted(a.id for a in active_alarms(stack.session))
    (reply,) = forget(stack.session, "arm=nope1;by=alice")
    assert (reply.ok, reply.arm, reply.cleared) == (False, "nope1", [])
    assert reply.error == "no arm 'nope1' is known to the fleet service"
    key = keys.fleet_forget_key()
    for parameters in (
        "by=alice",  # no arm
        "arm=;by=alice",
        "arm=b1.x;by=alice",  # not an arm id
        "arm=" + "a" * 65,
        "arm=b1;by=" + "b" * 65,
        "arm=b1;reason=" + "r" * 257,
    ):
        oks, errors = query_errors(stack.session, key, parameters)
        assert oks == [], parameters
        assert len(errors) == 1 and errors[0].startswith("need arm (an arm id"), (
            parameters,
            errors,
        )
    assert sorted(known_arms(stack.session)) == before
    assert sorted(a.id for a in active_alarms(stack.session)) == active
    unknown = run_armada("forget", "nope1", "--connect", stack.router.endpoint)
    assert unknown.returncode == EXIT_REFUSED
    assert "armada forget: nope1: no arm 'nope1' is known" in unknown.stderr
    too_long = run_armada("forget", "a" * 65, "--connect", stack.router.endpoint)
    assert too_long.returncode == EXIT_REFUSED and "need arm" in too_long.stderr
    usage = run_armada("forget", "b1", "--reason", "a;b", "--connect", stack.router.endpoint)
    assert usage.returncode == EXIT_CONFIG
    assert "b1" in known_arms(stack.session)


def test_a_forgotten_arm_stays_forgotten_after_a_restart_until_its_data_comes_again(
    stack: Stack, tmp_path: Path
) -> None:
    """``armada fleet`` as a process on its own site (key prefix), restarted after a forget."""
    site = "site-f"
    metrics_port = free_tcp_port()
    journal_path = tmp_path / "journal.sqlite3"
    raw = fleet_raw_config(
        journal_path,
        connect=[stack.router.endpoint],
        fleet={"id": "fleet-forget"},
        zenoh={"key_prefix": site},
        metrics={"listen": f"127.0.0.1:{metrics_port}"},
    )
    config = write_toml(tmp_path / "fleet.toml", raw)
    session = stack.session
    # a site's per-arm series carry its key prefix: (key_prefix, arm) is the arm
    watched_f1 = ("armada_fleet_arm_watched", (("arm", "f1"), ("key_prefix", site)))
    watched_f2 = ("armada_fleet_arm_watched", (("arm", "f2"), ("key_prefix", site)))
    online_f1 = ("armada_fleet_arm_online", (("arm", "f1"), ("key_prefix", site)))
    online_f2 = ("armada_fleet_arm_online", (("arm", "f2"), ("key_prefix", site)))

    def metrics() -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        body = httpx.get(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).text
        return {
            (s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(body)
            for s in family.samples
        }

    with (
        alarm_watcher(session, site) as watcher,
        SyntheticArms(session, ["f2"], prefix=site, period_s=0.5),
    ):
        first = ArmadaProcess(["fleet", "--config", str(config)])
        try:
            first.stderr.wait_for("watching")
            with SyntheticArms(session, ["f1"], prefix=site, period_s=0.5) as decommissioned:
                decommissioned.set_errors("f1", 0x100D)
                error = watcher.wait_for("f1", "arm_error", "raised")
                wait_until(lambda: metrics().get(watched_f1) == 1, 10, "f1 watched")
            # f1 leaves its gateway: its token goes, it is offline (its error held)
            offline = watcher.wait_for("f1", "arm_offline", "raised")
            before = metrics()
            assert before[("armada_fleet_arms", ())] == 2
            assert before[watched_f1] == 1  # offline, and still watched: it pages ArmadaArmOffline
            assert before[online_f1] == 0 and before[online_f2] == 1  # seen offline / online

            (reply,) = forget(session, "arm=f1;by=alice;reason=decommissioned", site)
            assert reply.ok and reply.arm == "f1" and reply.warning is None
            assert [e.id for e in reply.cleared] == [error.id, offline.id]  # oldest first
            assert all(e.state == "cleared" and e.seq > 0 for e in reply.cleared)  # journaled
            for kind in ("arm_error", "arm_offline"):
                published = watcher.wait_for("f1", kind, "cleared")
                because = (published.detail or {})["cleared_because"]
                assert because == "arm forgotten by alice: decommissioned"
            assert known_arms(session, site) == ["f2"]
            after = metrics()
            assert watched_f1 not in after and after[watched_f2] == 1
            assert online_f1 not in after and after[online_f2] == 1
            assert after[("armada_fleet_arms", ())] == 1
            assert not [k for k in after if k[0] == "armada_fleet_alarms_active"]
            (again,) = forget(session, "arm=f1;by=alice", site)
            assert not again.ok and again.error == "no arm 'f1' is known to the fleet service"
            assert first.stop() == 0, first.stderr.text()
        finally:
            first.kill()
        events_before_restart = len(watcher.of("f1"))

        second = ArmadaProcess(["fleet", "--config", str(config)])
        try:
            second.stderr.wait_for("watching")
            wait_until(lambda: metrics().get(watched_f2) == 1, 10, "f2 known after the restart")
            time.sleep(raw["rules"]["offline_after"] + 0.5)  # a restored f1 would go offline
            now = metrics()
            assert watched_f1 not in now and now[("armada_fleet_arms", ())] == 1
            assert known_arms(session, site) == ["f2"]
            assert "restored" not in second.stderr.text()
            assert len(watcher.of("f1")) == events_before_restart  # nothing of f1, not even
            # a re-publication of its clears
            with SyntheticArms(session, ["f1"], prefix=site, period_s=0.5) as back:
                back.set_errors("f1", 0x100D)  # f1 streams again: a new arm, watched as usual

                def new_error() -> list[payloads.AlarmEvent]:
                    found = watcher.of("f1", "arm_error")
                    return [e for e in found if e.state == "raised" and e.id != error.id]

                wait_until(new_error, 10, "a new alarm of f1")
                assert metrics().get(watched_f1) == 1
                assert sorted(known_arms(session, site)) == ["f1", "f2"]
                back.set_errors("f1")
                watcher.wait_for("f1", "arm_error", "cleared", code=0x100D)
                wait_until(
                    lambda: (
                        new_error()[0].id
                        in {e.id for e in watcher.of("f1") if e.state == "cleared"}
                    ),
                    10,
                    "the new alarm cleared",
                )
            assert second.stop() == 0, second.stderr.text()
        finally:
            second.kill()
    rows = journal_history(journal_path, "f1")
    forgotten = [(e.id, e.state) for e in rows if e.id in (error.id, offline.id)]
    assert Counter(forgotten) == Counter(
        [
            (error.id, "raised"),
            (offline.id, "raised"),
            (error.id, "cleared"),
            (offline.id, "cleared"),
        ]
    )


def test_a_forget_the_journal_does_not_take_is_published_and_says_it_is_not_durable(
    stack: Stack, tmp_path: Path
) -> None:
    site = "site-w"
    config = fleet_config(
        tmp_path / "journal.sqlite3", connect=[stack.router.endpoint], zenoh={"key_prefix": site}
    )
    with (
        FleetThread(config) as fleet,
        alarm_watcher(stack.session, site) as watcher,
        SyntheticArms(stack.session, ["w1"], prefix=site, period_s=0.5) as arms,
    ):
        arms.set_errors("w1", 0x100D)
        raised = watcher.wait_for("w1", "arm_error", "raised")
        assert fleet._journal is not None
        fleet._journal.close()  # every append fails from now on ("the journal is closed")
        (reply,) = forget(stack.session, "arm=w1;by=alice", site)
        assert reply.ok and [(e.id, e.seq) for e in reply.cleared] == [(raised.id, 0)]
        assert reply.warning is not None and "after a restart" in reply.warning
        assert watcher.wait_for("w1", "arm_error", "cleared").id == raised.id  # published


def test_a_restarted_service_does_not_raise_again_what_the_gateway_cache_remembers(
    stack: Stack, tmp_path: Path
) -> None:
    """The gateways' event caches answer a new subscriber with their recent past, oldest
    first: a code raised and cleared before the restart must not be raised (and cleared)
    again by the next process. It was, after the event keys moved to advanced publishers."""
    fleet_id = "fleet-proc-cache"
    config, journal_path = fleet_process(tmp_path, stack.router, fleet_id)

    def seen(code: int, state: str) -> bool:
        return any(
            e.fleet == fleet_id and e.state == state and e.code == code
            for e in stack.watcher.of("r1")
        )

    first = ArmadaProcess(["fleet", "--config", str(config)])
    try:
        first.stderr.wait_for("watching")
        for code in (0x1002, 0x1003):  # each raised and cleared: in the cache's past
            stack.inject("r1", {"fault": "arm_err", "code": code})
            wait_until(functools.partial(seen, code, "raised"), 15, f"{code:#x} raised")
            stack.inject("r1", {"fault": "clear"})
            wait_until(functools.partial(seen, code, "cleared"), 15, f"{code:#x} cleared")
        assert first.stop() == 0
    finally:
        first.kill()
    second = ArmadaProcess(["fleet", "--config", str(config)])
    try:
        second.stderr.wait_for("watching")
        time.sleep(3.0)  # the caches' answers and the settling window are over by now
        assert second.stop() == 0, second.stderr.text()
    finally:
        second.kill()
    rows = journal_history(journal_path, "r1")
    raised = sorted(r.code for r in rows if r.state == "raised" and r.code is not None)
    assert raised == [0x1002, 0x1003], [(r.id, r.state, r.code) for r in rows]

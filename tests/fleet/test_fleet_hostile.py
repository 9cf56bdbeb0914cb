"""What a hostile peer on the bus can do to the fleet service's inputs (issue 19, part 5).

A real ``armada router`` process on 127.0.0.1, a real fleet service (``FleetThread``, or
``armada fleet`` through the CLI's forget), and a Zenoh client of the router that publishes
what a peer can publish: a gateway's payloads by hand, bounded or not, for made-up arms or
real ones. Each test has arms of its own and a service of its own (its own journal).

The host's wall clock stepping is the one fault a test cannot make for real: it is the
service's ``clock`` parameter (wall-clock seconds, what events are stamped with); every
interval the service measures is on ``time.monotonic``, which the test leaves alone.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from armada.contract import keys, payloads
from fleet.rules import MAX_ARMS
from fleet.service import FleetService, FleetThread
from testbed.fleet import (
    AlarmWatcher,
    SyntheticArms,
    active_alarms,
    alarm_watcher,
    fleet_config,
    known_arms,
    query_errors,
    zenoh_clients,
)
from testbed.gateway import free_tcp_port
from testbed.processes import RouterProcess, router_process, run_armada
from testbed.waiting import wait_until

#: Comfortably above the FAST_RULES offline_after (1.5 s) on a loaded machine.
SETTLE_S = 10.0


@pytest.fixture(scope="module")
def router() -> Iterator[RouterProcess]:
    with router_process(free_tcp_port()) as process:
        yield process


@pytest.fixture(scope="module")
def session(router: RouterProcess) -> Iterator[zenoh.Session]:
    with zenoh_clients(router.endpoint) as (client,):
        yield client


@pytest.fixture
def watcher(session: zenoh.Session) -> Iterator[AlarmWatcher]:
    with alarm_watcher(session) as found:
        yield found


def put(session: zenoh.Session, arm: str, name: keys.EventKey, body: dict[str, Any] | str) -> None:
    """One payload on ``arm/<arm>/<name>``, as any peer may put it (JSON text as given);
    BLOCK, so that a loaded machine drops none of a test's puts (the fleet counts each)."""
    text = body if isinstance(body, str) else json.dumps(body)
    session.put(
        keys.arm_key(arm, name),
        text.encode(),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def bad_payloads(fleet: FleetService, key: str) -> float:
    body = httpx.get(f"http://127.0.0.1:{fleet.metrics_port}/metrics", timeout=5).text
    for family in text_string_to_metric_families(body):
        for sample in family.samples:
            if sample.name == "armada_fleet_bad_payloads_total" and sample.labels["key"] == key:
                return sample.value
    return 0.0


def service(tmp_path: Path, router: RouterProcess, **options: Any) -> FleetThread:
    clock = options.pop("clock", time.time)
    config = fleet_config(tmp_path / "journal.sqlite3", connect=[router.endpoint], **options)
    return FleetThread(config, clock=clock)


# --- 5.1: every list is bounded to what an arm has ------------------------------------------


def test_a_thermal_payload_of_more_joints_than_an_arm_has_is_refused_and_costs_nothing(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session, watcher: AlarmWatcher
) -> None:
    """5,000 joints at 80 °C from an arm that holds a token (a gateway's certificate can):
    refused at decode, counted; no overtemp alarm, and a real arm's error raised at once."""
    with (
        service(tmp_path, router) as fleet,
        SyntheticArms(session, ["wide1", "real1"], period_s=0.5) as arms,
    ):
        wait_until(lambda: {"wide1", "real1"} <= set(known_arms(session)), SETTLE_S, "arms")
        start = time.time()
        for i in range(60):  # a second apart each: every one a new sample of the trend
            body = {
                "arm": "wide1",
                "ts": start + i,
                "seq": 10**6 + i,
                "temperature_c": [80.0] * 5000,
            }
            put(session, "wide1", "thermal", body)
            # 100 a second, still a flood. Back to back, 60 of 30 KB were not all counted
            # once in a CI run (the router waits 0.5 s for room toward a slow session, then
            # closes it: docs/fleet.md "Limits"; likely, not shown)
            time.sleep(0.01)
        arms.set_errors("real1", 0x100D)
        watcher.wait_for("real1", "arm_error", "raised", timeout_s=SETTLE_S)
        key = keys.arm_key("wide1", "thermal")
        wait_until(lambda: bad_payloads(fleet, key) == 60, 3 * SETTLE_S, "60 refused payloads")
        assert watcher.of("wide1") == []
        assert "wide1" in known_arms(session)  # still watched: its good payloads count


def test_error_texts_and_entry_counts_are_bounded(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session, watcher: AlarmWatcher
) -> None:
    """A 16 KB error text (5.9), or more entries than a datagram decodes to (354), is no
    gateway's: the payload is refused, nothing raised."""
    with service(tmp_path, router) as fleet, SyntheticArms(session, ["text1"], period_s=0.5):
        wait_until(lambda: "text1" in known_arms(session), SETTLE_S, "the arm")
        long_text = [{"source": "arm", "code": 0x100D, "hex": "0x100D", "text": "x" * 16_384}]
        many = [{"source": "system", "code": c, "hex": "0x1", "text": "e"} for c in range(400)]
        for seq, entries in enumerate((long_text, many), start=10**6):
            body = {"arm": "text1", "ts": time.time(), "seq": seq, "ok": False, "errors": entries}
            put(session, "text1", "errors", body)
        key = keys.arm_key("text1", "errors")
        wait_until(lambda: bad_payloads(fleet, key) == 2, SETTLE_S, "the refused payloads")
        time.sleep(0.5)
        assert watcher.of("text1") == []


# --- 5.2: made-up arm ids ---------------------------------------------------------------------


def test_made_up_arm_ids_neither_page_nor_lock_a_real_arm_out(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session, watcher: AlarmWatcher
) -> None:
    """One ``status`` each for more made-up ids than the table holds (1,000): none is
    watched (no ``arm_offline``, not in ``fleet/arms``), and a new real arm is watched."""
    with (
        service(tmp_path, router) as fleet,
        SyntheticArms(session, ["early1"], period_s=0.5) as early,
    ):
        wait_until(lambda: "early1" in known_arms(session), SETTLE_S, "the first arm")
        for index in range(MAX_ARMS + 200):
            body = {"arm": f"fake{index}", "ts": time.time(), "seq": 1, "status": "idle"}
            put(session, f"fake{index}", "status", body)
        early.set_errors("early1", 0x100D)  # after the flood: once raised, the flood is in
        watcher.wait_for("early1", "arm_error", "raised", timeout_s=SETTLE_S)
        with SyntheticArms(session, ["late1"], period_s=0.5) as late:
            wait_until(lambda: "late1" in known_arms(session), SETTLE_S, "the new real arm")
            late.set_errors("late1", 0x100D)
            watcher.wait_for("late1", "arm_error", "raised", timeout_s=SETTLE_S)
        time.sleep(2 * 1.5)  # twice offline_after: a watched silent arm would be offline
        assert [e for e in watcher.snapshot() if e.arm.startswith("fake")] == []
        assert not [a for a in known_arms(session) if a.startswith("fake")]
        snapshot = fleet.snapshot()
        assert snapshot is not None and snapshot.refused["arm"] == 0
        assert snapshot.refused["tentative"] >= MAX_ARMS + 200  # counted: a flood shows


def test_forget_all_offline_forgets_every_offline_arm_in_one_call(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session, watcher: AlarmWatcher
) -> None:
    gone = ["gone1", "gone2", "gone3"]
    # offline_after 5 s: stay1 stays online under load; the others go at once (tokens)
    slow = {"offline_after": 5.0}
    with service(tmp_path, router, rules=slow), SyntheticArms(session, ["stay1"], period_s=0.5):
        with SyntheticArms(session, gone, period_s=0.5):
            wait_until(lambda: set(gone) <= set(known_arms(session)), SETTLE_S, "the arms")
        for arm in gone:  # their tokens are withdrawn: offline
            watcher.wait_for(arm, "arm_offline", "raised", timeout_s=SETTLE_S)
        done = run_armada(
            "forget", "--all-offline", "--by", "ops", "--reason", "flood",
            "--connect", router.endpoint, "--timeout", "10",
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert "forgot 3 offline arm(s) by ops: 3 alarm(s) cleared" in done.stdout
        assert known_arms(session) == ["stay1"]
        for arm in gone:
            cleared = watcher.wait_for(arm, "arm_offline", "cleared", timeout_s=SETTLE_S)
            assert (cleared.detail or {})["forgotten_by"] == "ops"
        neither = run_armada("forget", "--connect", router.endpoint)
        assert neither.returncode == 2 and "one ARM or --all-offline" in neither.stderr


# --- 5.3: offline detection on a monotonic clock ------------------------------------------


class SteppedClock:
    """The host's wall clock, stepped by ``offset_s`` (a clock step, injected)."""

    def __init__(self) -> None:
        self.offset_s = 0.0

    def __call__(self) -> float:
        return time.time() + self.offset_s


def test_a_clock_stepping_back_does_not_hide_an_arm_that_fell_silent(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session, watcher: AlarmWatcher
) -> None:
    clock = SteppedClock()
    # one publication, then silence with the token held (the gateway lost the arm's data)
    with service(tmp_path, router, clock=clock), SyntheticArms(session, ["quiet1"], period_s=3600):
        wait_until(lambda: "quiet1" in known_arms(session), SETTLE_S, "the arm")
        clock.offset_s = -3600.0
        offline = watcher.wait_for("quiet1", "arm_offline", "raised", timeout_s=SETTLE_S)
        assert (offline.detail or {})["reason"] == "silent"


def test_a_clock_stepping_forward_takes_no_streaming_arm_offline(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session, watcher: AlarmWatcher
) -> None:
    clock = SteppedClock()
    arms = ["step1", "step2", "step3"]
    slow = {"offline_after": 10.0}  # a margin for a loaded machine; the step is 3600 s
    with (
        service(tmp_path, router, clock=clock, rules=slow),
        SyntheticArms(session, arms, period_s=0.3),
    ):
        wait_until(lambda: set(arms) <= set(known_arms(session)), SETTLE_S, "the arms")
        clock.offset_s = 3600.0
        time.sleep(3.0)  # 30 ticks, the arms streaming throughout
        assert [e for e in watcher.snapshot() if e.arm in arms] == []
        found = {e.arm: e for e in active_alarms(session)}
        assert not set(arms) & set(found)


# --- 5.4: timestamps from the bus and the temperature trend -------------------------------


def ramp(session: zenoh.Session, arm: str, start_ts: float, *, seq: int, rising: bool) -> None:
    """15 thermal samples a second apart (by ``ts``), joint 1 rising 1 °C/s from 40 °C (or
    flat): 70 °C within a minute, well inside the default 300 s horizon."""
    for i in range(15):
        temps = [40.0 + (i if rising else 0.0), 35.0, 35.0]
        body = {"arm": arm, "ts": start_ts + i, "seq": seq + i, "temperature_c": temps}
        put(session, arm, "thermal", body)


@pytest.mark.parametrize(
    "before",
    [
        pytest.param(lambda now: [], id="control-good-times"),
        pytest.param(lambda now: [now + 1e6], id="one-future-dated-sample"),
        pytest.param(lambda now: [now + 3600 + i for i in range(10)], id="clock-stepped-back"),
    ],
)
def test_a_bad_gateway_time_does_not_stop_the_prediction_for_good(
    tmp_path: Path,
    router: RouterProcess,
    session: zenoh.Session,
    watcher: AlarmWatcher,
    before: Any,
) -> None:
    arm = "trend1"
    with service(tmp_path, router):
        token = session.liveliness().declare_token(keys.alive_key(arm))
        try:
            wait_until(lambda: arm in known_arms(session), SETTLE_S, "the arm")
            now = time.time()
            for i, ts in enumerate(before(now)):  # flat: nothing to predict from these
                body = {"arm": arm, "ts": ts, "seq": 100 + i, "temperature_c": [40.0] * 3}
                put(session, arm, "thermal", body)
            ramp(session, arm, now, seq=1000, rising=True)
            predicted = watcher.wait_for(arm, "joint_overtemp_predicted", "raised", SETTLE_S)
            assert predicted.joint == 1
        finally:
            token.undeclare()


@pytest.mark.parametrize("stamp", ["NaN", "Infinity", "-Infinity"])
def test_a_non_finite_ts_is_refused_at_decode_and_raises_nothing(
    tmp_path: Path,
    router: RouterProcess,
    session: zenoh.Session,
    watcher: AlarmWatcher,
    stamp: str,
) -> None:
    arm = f"nan{len(stamp)}"
    with service(tmp_path, router) as fleet:
        token = session.liveliness().declare_token(keys.alive_key(arm))
        try:
            wait_until(lambda: arm in known_arms(session), SETTLE_S, "the arm")
            for i in range(10):  # rising: a fit of NaN times said "in nan min"
                temps = json.dumps([40.0 + i, 35.0])
                put(session, arm, "thermal", f'{{"arm": "{arm}", "ts": {stamp}, '
                    f'"seq": {i}, "temperature_c": {temps}}}')  # fmt: skip
            key = keys.arm_key(arm, "thermal")
            wait_until(
                lambda: (
                    bad_payloads(fleet, key) == 10 or watcher.of(arm, "joint_overtemp_predicted")
                ),
                SETTLE_S,
                "10 refused payloads",
            )
            time.sleep(0.5)
            assert [e.text for e in watcher.of(arm)] == []
            assert bad_payloads(fleet, key) == 10
        finally:
            token.undeclare()


# --- 5.9: the queryables' parameters, and the live alarms' seq ------------------------------


@pytest.fixture
def quiet_fleet(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session
) -> Iterator[FleetService]:
    """A service whose queryables the router already routes to (declarations propagate)."""
    with service(tmp_path, router) as fleet:
        key = keys.fleet_arms_key()
        wait_until(lambda: query_errors(session, key, "x=1")[0], SETTLE_S, "its queryables")
        yield fleet


@pytest.mark.parametrize(
    "parameters",
    [
        "limit=nan",
        "limit=inf",
        "limit=1e400",
        "limit=-inf",
        "limit=0",
        "limit=2.5",
        "all;limit=nan",
        "since=nan",
        "since=inf",
        "all;since=nan",
        "arm=a b",
    ],
)
def test_alarms_parameters_that_are_not_numbers_get_an_error_reply(
    quiet_fleet: FleetService, session: zenoh.Session, parameters: str
) -> None:
    """Each gets one clear error reply (nan/inf/1e400 got none and a traceback in the log,
    ``limit=0`` meant 1,000, ``since=nan`` answered ``[]``)."""
    oks, errors = query_errors(session, keys.fleet_alarms_key(), parameters)
    assert oks == [], parameters
    assert len(errors) == 1, (parameters, errors)
    name = parameters.rsplit(";", maxsplit=1)[-1].split("=", maxsplit=1)[0]
    assert errors[0].startswith(f"{name} must be"), errors


def test_a_name_with_control_characters_is_refused_and_live_alarms_carry_the_journals_seq(
    tmp_path: Path, router: RouterProcess, session: zenoh.Session, watcher: AlarmWatcher
) -> None:
    with service(tmp_path, router), SyntheticArms(session, ["seq1"], period_s=0.5) as arms:
        wait_until(lambda: "seq1" in known_arms(session), SETTLE_S, "the arm")
        arms.set_errors("seq1", 0x100D)
        raised = watcher.wait_for("seq1", "arm_error", "raised", timeout_s=SETTLE_S)
        assert raised.seq > 0
        [live] = active_alarms(session, "arm=seq1")
        assert (live.id, live.seq) == (raised.id, raised.seq)  # it said 0
        for by in ("\x1b[2J\x1b[31mroot", "bell\x07", "new\nline"):
            oks, errors = query_errors(session, keys.fleet_ack_key(), f"id={raised.id};by={by}")
            assert oks == [] and len(errors) == 1, (by, oks)
            assert "by must be printable text" in errors[0]
            oks, errors = query_errors(session, keys.fleet_forget_key(), f"arm=seq1;by={by}")
            assert oks == [] and "by must be printable text" in errors[0], (by, oks)
        [still] = active_alarms(session, "arm=seq1")
        assert (still.state, still.acked_by) == ("raised", None)
        oks, errors = query_errors(session, keys.fleet_ack_key(), f"id={raised.id};by=ops")
        acked = payloads.AckReply.decode(oks[0]).alarm
        assert acked is not None and acked.acked_by == "ops"
        [live] = active_alarms(session, "arm=seq1")
        assert live.state == "acknowledged" and live.seq == acked.seq > raised.seq
        for parameters in ("limit=1", "limit=1000", "limit=5.0", "since=0", "all;limit=3"):
            oks, errors = query_errors(session, keys.fleet_alarms_key(), parameters)
            assert (len(oks), errors) == (1, []), parameters  # in range: answered

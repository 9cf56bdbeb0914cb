"""``armada fleet``, ``armada alarms``, ``armada ack`` as processes, against a running service."""

from __future__ import annotations

import asyncio
import json
import signal
import time
from collections.abc import Awaitable, Iterator
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import TypeVar

import pytest

from armada.contract import keys, payloads
from fleet import cli
from fleet.cli import EXIT_CONFIG, EXIT_REFUSED, EXIT_UNREACHABLE, format_table, parse_since
from fleet.service import FleetService, FleetThread
from testbed.configs import write_toml
from testbed.fleet import (
    SyntheticArms,
    alarm_watcher,
    fleet_config,
    fleet_raw_config,
    query,
    query_errors,
    zenoh_clients,
)
from testbed.gateway import free_tcp_port
from testbed.paths import REPO
from testbed.processes import ArmadaProcess, RouterProcess, router_process, run_armada
from testbed.waiting import wait_until
from tests.support.hostile_bus import answering, hostile_peer

T = TypeVar("T")

# --- armada fleet ----------------------------------------------------------------------------


def test_check_accepts_the_documented_example() -> None:
    done = run_armada("fleet", "--check", "--config", str(REPO / "config/fleet.example.toml"))
    assert done.returncode == 0, done.stderr
    assert "valid" in done.stdout and "fleet1" in done.stdout


@pytest.mark.parametrize(
    ("rules", "key"),
    [
        ({"hysteresis_c": "3"}, "rules.hysteresis_c"),
        ({"arms": {"a1": {"offline_after": 0.1}}}, "rules.arms.a1.offline_after"),
        ({"offline_afterr": 2}, "rules.offline_afterr"),
    ],
    ids=["wrong-type", "per-arm-range", "unknown-key"],
)
@pytest.mark.parametrize("check", [True, False], ids=["check", "run"])
def test_a_bad_config_exits_2_naming_the_key(
    tmp_path: Path, rules: dict[str, object], key: str, check: bool
) -> None:
    raw = fleet_raw_config(tmp_path / "journal.sqlite3", connect=["tcp/127.0.0.1:1"])
    raw["rules"].update(rules)
    config = write_toml(tmp_path / "fleet.toml", raw)
    done = run_armada("fleet", "--config", str(config), *(["--check"] if check else []))
    assert done.returncode == EXIT_CONFIG
    assert key in done.stderr and str(config) in done.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_the_service_stops_on_a_signal_within_2s(tmp_path: Path, sig: signal.Signals) -> None:
    port = free_tcp_port()
    raw = fleet_raw_config(
        tmp_path / "journal.sqlite3", mode="peer", listen=[f"tcp/127.0.0.1:{port}"]
    )
    config = write_toml(tmp_path / "fleet.toml", raw)
    fleet = ArmadaProcess(["fleet", "--config", str(config)])
    try:
        fleet.stderr.wait_for("watching")
        started = time.monotonic()
        assert fleet.stop(sig) == 0, fleet.stderr.text()
        assert time.monotonic() - started < 2.0
        assert "stopped" in fleet.stderr.text()
    finally:
        fleet.kill()


# --- armada alarms / armada ack: arguments ----------------------------------------------------


def test_since_takes_seconds_ago_with_units_or_iso_8601() -> None:
    now = 1_750_000_000.0
    assert parse_since("90", now=lambda: now) == now - 90
    assert parse_since("1.5", now=lambda: now) == now - 1.5
    assert parse_since("15m", now=lambda: now) == now - 900
    assert parse_since("2h", now=lambda: now) == now - 7200
    assert parse_since("1d", now=lambda: now) == now - 86400
    assert (
        parse_since("2025-06-15T15:06:40Z")
        == datetime(2025, 6, 15, 15, 6, 40, tzinfo=UTC).timestamp()
    )
    plus2 = timezone(timedelta(hours=2))
    assert (
        parse_since("2025-06-15T17:06:40+02:00")
        == datetime(2025, 6, 15, 17, 6, 40, tzinfo=plus2).timestamp()
    )
    local = datetime(2025, 6, 15, 8, 0).astimezone().timestamp()
    assert parse_since("2025-06-15T08:00") == local
    with pytest.raises(ValueError, match="neither ISO 8601"):
        parse_since("yesterday")


def test_bad_since_and_separators_in_names_are_usage_errors() -> None:
    done = run_armada("alarms", "--since", "yesterday")
    assert done.returncode == 2 and "neither ISO 8601" in done.stderr
    done = run_armada("ack", "a;b")
    assert done.returncode == 2 and "must not" in done.stderr


def test_table_lists_one_alarm_per_line_with_its_text() -> None:
    alarm = payloads.AlarmEvent(
        id="a1.arm_error.1",
        arm="a1",
        kind="arm_error",
        state="acknowledged",
        severity="critical",
        code=0x100D,
        hex="0x100D",
        text="collision detected",
        raised_at=1_750_000_000.0,
        acked_at=1_750_000_010.0,
        acked_by="alice",
    )
    lines = format_table([alarm]).splitlines()
    assert lines[0].split() == [
        "ID", "ARM", "KIND", "SEVERITY", "STATE", "RAISED", "CLEARED", "CODE", "JOINT", "TEXT",
    ]  # fmt: skip
    assert "acknowledged by alice" in lines[1]
    assert lines[1].startswith("a1.arm_error.1") and lines[1].endswith("collision detected")
    assert format_table([]) == "no alarms"


# --- armada alarms / armada ack: unreachable ---------------------------------------------------


def test_no_router_is_exit_3_within_the_timeout() -> None:
    port = free_tcp_port()  # nothing listens there
    started = time.monotonic()
    done = run_armada("ack", "x", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1")
    assert done.returncode == EXIT_UNREACHABLE
    assert "no Zenoh router reachable" in done.stderr
    assert time.monotonic() - started < 10


def test_a_router_without_a_service_is_exit_3() -> None:
    port = free_tcp_port()
    with router_process(port) as router:
        done = run_armada("alarms", "--connect", router.endpoint, "--timeout", "1")
    assert done.returncode == EXIT_UNREACHABLE
    assert "no fleet service answered on fleet/alarms" in done.stderr


def test_a_zenoh_config_that_cannot_be_read_is_exit_2_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "reader.json5"
    started = time.monotonic()
    done = run_armada("alarms", "--zenoh-config", str(missing), "--timeout", "5")
    assert done.returncode == EXIT_CONFIG, done.stderr
    assert done.stderr.startswith(f"armada alarms: cannot use --zenoh-config {missing}: ")
    assert ".rs:" not in done.stderr  # no Rust source location
    assert time.monotonic() - started < 5  # not retried as an absent router is


def test_forget_without_a_router_or_without_a_service_is_exit_3() -> None:
    port = free_tcp_port()  # nothing listens there
    done = run_armada("forget", "arm1", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1")
    assert done.returncode == EXIT_UNREACHABLE
    assert "armada forget: no Zenoh router reachable" in done.stderr
    with router_process(free_tcp_port()) as router:
        done = run_armada("forget", "arm1", "--connect", router.endpoint, "--timeout", "1")
    assert done.returncode == EXIT_UNREACHABLE
    assert "no fleet service answered on fleet/forget" in done.stderr


def test_forget_arguments_are_checked_before_anything_is_sent() -> None:
    for args in (["a;b"], ["arm1", "--user", "x=y"], ["arm1", "--reason", "why#not"], []):
        done = run_armada("forget", *args, "--connect", "tcp/127.0.0.1:1", "--timeout", "0.1")
        assert done.returncode == EXIT_CONFIG, (args, done.stderr)
    shown = run_armada("forget", "--help")
    assert shown.returncode == 0
    assert "--user U, --by U" in shown.stdout and "--reason TEXT" in shown.stdout
    assert "new arm" in shown.stdout  # says what forgetting does
    listed = run_armada("--help")
    assert "forget" in listed.stdout


# --- against a running service ------------------------------------------------------------------


@pytest.fixture(scope="module")
def router() -> Iterator[RouterProcess]:
    with router_process(free_tcp_port()) as running:
        yield running


@pytest.fixture
def service(tmp_path: Path, router: RouterProcess) -> Iterator[FleetService]:
    config = fleet_config(tmp_path / "journal.sqlite3", connect=[router.endpoint])
    with FleetThread(config) as running:
        yield running


def alarms_cli(router: RouterProcess, *args: str) -> list[dict[str, object]]:
    done = run_armada("alarms", "--json", "--connect", router.endpoint, *args)
    assert done.returncode == 0, done.stderr
    found: list[dict[str, object]] = json.loads(done.stdout)
    return found


def test_alarms_and_ack_against_the_service(router: RouterProcess, service: FleetService) -> None:
    with (
        zenoh_clients(router.endpoint) as (session,),
        alarm_watcher(session) as watcher,
        SyntheticArms(session, ["c1", "c2"], period_s=0.5) as arms,
    ):
        arms.set_errors("c1", 0x100D)
        raised = watcher.wait_for("c1", "arm_error", "raised")
        arms.set_errors("c2", 0x1001)
        watcher.wait_for("c2", "arm_error", "raised")
        arms.set_errors("c2")
        watcher.wait_for("c2", "arm_error", "cleared")

        active = alarms_cli(router, "--active")
        assert [(a["arm"], a["text"]) for a in active] == [("c1", "collision detected")]
        history = alarms_cli(router)
        assert {(a["arm"], a["state"]) for a in history} == {("c1", "raised"), ("c2", "cleared")}
        assert [a["arm"] for a in alarms_cli(router, "--arm", "c2")] == ["c2"]
        assert alarms_cli(router, "--since", "2025-01-01T00:00:00Z", "--arm", "c1")
        assert not alarms_cli(router, "--since", "0", "--active")  # 0 seconds ago: nothing since

        table = run_armada("alarms", "--active", "--connect", router.endpoint)
        assert table.returncode == 0, table.stderr
        assert raised.id in table.stdout and "collision detected" in table.stdout

        done = run_armada("ack", raised.id, "--by", "alice", "--connect", router.endpoint)
        assert done.returncode == 0, done.stderr
        assert f"acknowledged {raised.id} by alice" in done.stdout
        acked = watcher.wait_for("c1", "arm_error", "acknowledged")
        assert acked.id == raised.id and acked.acked_by == "alice"
        assert [a["state"] for a in alarms_cli(router, "--active")] == ["acknowledged"]

        unknown = run_armada("ack", "no-such-alarm", "--connect", router.endpoint)
        assert unknown.returncode == EXIT_REFUSED
        assert "no-such-alarm" in unknown.stderr

        # c2 has no active alarm; c1 has one, acknowledged: forget both, as operators do
        user = run_armada("forget", "c2", "--connect", router.endpoint)
        assert user.returncode == 0, user.stderr
        assert user.stdout.startswith("forgot c2 by ") and "0 alarm(s) cleared" in user.stdout
        done = run_armada(
            "forget", "c1", "--by", "alice", "--reason", "retired",
            "--connect", router.endpoint,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert done.stdout.splitlines() == [
            "forgot c1 by alice: 1 alarm(s) cleared",
            f"  cleared {raised.id} arm_error (critical): collision detected",
        ]
        forgotten = watcher.wait_for("c1", "arm_error", "cleared")
        assert (forgotten.id, forgotten.acked_by) == (raised.id, "alice")
        assert (forgotten.detail or {})["cleared_because"] == "arm forgotten by alice: retired"
        # both still stream here: new arms, c1's fault a new alarm, not acknowledged
        wait_until(lambda: alarms_cli(router, "--active"), what="c1's fault raised again")
        (anew,) = alarms_cli(router, "--active")
        assert (anew["arm"], anew["state"]) == ("c1", "raised") and anew["id"] != raised.id


def test_the_typed_ack_and_forget_check_and_act_as_the_queryables(
    router: RouterProcess, service: FleetService
) -> None:
    """FleetQueries.ack / .forget (the console's way in): the same checks, error texts and
    steps as fleet/ack and fleet/forget, with arguments that are never parsed as text."""
    queries, loop = service._queries, service._loop
    assert queries is not None and loop is not None

    def on_loop(step: Awaitable[T]) -> T:
        async def run() -> T:
            return await step

        return asyncio.run_coroutine_threadsafe(run(), loop).result(10.0)

    with (
        zenoh_clients(router.endpoint) as (session,),
        alarm_watcher(session) as watcher,
        SyntheticArms(session, ["t1"], period_s=0.5) as arms,
    ):
        arms.set_errors("t1", 0x100D)
        raised = watcher.wait_for("t1", "arm_error", "raised")
        ack_key, forget_key = keys.fleet_ack_key(), keys.fleet_forget_key()
        for by in ("\x1b[31malice", "a" * 65):  # refused alike, nothing acknowledged
            with pytest.raises(ValueError, match="need id") as refused:
                on_loop(queries.ack(raised.id, by))
            _, errors = query_errors(session, ack_key, f"id={raised.id};by={by}")
            assert errors == [str(refused.value)]
        unknown = on_loop(queries.ack("no-such-alarm", "alice"))
        assert not unknown.ok and "no-such-alarm" in (unknown.error or "")

        reply = on_loop(queries.ack(raised.id, "alice", "on it; by=mallory"))
        assert reply.ok and reply.alarm is not None and reply.alarm.seq  # once committed
        acked = watcher.wait_for("t1", "arm_error", "acknowledged")
        assert acked.acked_by == "alice"
        assert (acked.detail or {})["ack_note"] == "on it; by=mallory"

        with pytest.raises(ValueError, match="need arm") as refused:
            on_loop(queries.forget("not an arm", "alice"))
        _, errors = query_errors(session, forget_key, "arm=not an arm;by=alice")
        assert errors == [str(refused.value)]
        arms.set_errors("t1")  # (so that the fault is not raised anew after the forget)
        forgot = on_loop(queries.forget("t1", "alice", "retired"))
        assert forgot.ok and forgot.arms == ["t1"] and forgot.cleared_total == 1
        cleared = watcher.wait_for("t1", "arm_error", "cleared")
        assert (cleared.detail or {})["cleared_because"] == "arm forgotten by alice: retired"


def test_a_late_cli_gets_the_state_from_the_queryable(
    router: RouterProcess, service: FleetService
) -> None:
    with zenoh_clients(router.endpoint) as (session,), SyntheticArms(session, ["l1"]) as arms:
        arms.set_errors("l1", 0x5003)
        wait_until(lambda: alarms_cli(router, "--active", "--arm", "l1"), what="the alarm")
    assert alarms_cli(router, "--active", "--arm", "l1")[0]["text"] == "controller over-temperature"


def test_a_prefixed_service_watches_its_site_and_the_cli_finds_it(
    tmp_path: Path, router: RouterProcess
) -> None:
    config = fleet_config(
        tmp_path / "journal.sqlite3", connect=[router.endpoint], zenoh={"key_prefix": "site-a"}
    )
    with (
        FleetThread(config),
        zenoh_clients(router.endpoint) as (session,),
        alarm_watcher(session, "site-a") as watcher,
        SyntheticArms(session, ["p1"], prefix="site-a") as site_a,
        SyntheticArms(session, ["p2"]) as elsewhere,  # no prefix: another site's stream
    ):
        site_a.set_errors("p1", 0x100D)
        elsewhere.set_errors("p2", 0x100D)
        raised = watcher.wait_for("p1", "arm_error", "raised")
        found = alarms_cli(router, "--key-prefix", "site-a", "--active")
        assert [(a["id"], a["arm"]) for a in found] == [(raised.id, "p1")]
        done = run_armada("ack", raised.id, "--prefix", "site-a", "--connect", router.endpoint)
        assert done.returncode == 0, done.stderr
        assert "--prefix is deprecated" in done.stderr  # the old spelling still works
        watcher.wait_for("p1", "arm_error", "acknowledged")
        bodies = query(session, keys.fleet_arms_key("site-a"))
        arms = [row["arm"] for body in bodies for row in body]
        assert arms == ["p1"]  # p2 publishes without the prefix: another site


# --- what a peer on the bus can answer (issue 19, item 5.5) ------------------------------------


def hostile_alarm(**fields: object) -> dict[str, object]:
    alarm: dict[str, object] = {
        "id": "h1-arm_error-1",
        "arm": "h1",
        "kind": "arm_error",
        "state": "raised",
        "severity": "critical",
        "text": "collision detected",
        "raised_at": 1_800_000_000.0,
    }
    return {**alarm, **fields}


def test_alarms_refuses_replies_that_are_not_alarms_and_keeps_the_good_ones() -> None:
    good = [
        hostile_alarm(id="h1-nan", raised_at=float("nan"), text="\x1b]0;pwned\x07\x1b[2J"),
        hostile_alarm(id="h1-far", raised_at=1e300, cleared_at=-1e300),
    ]
    replies = [b"5", b"null", json.dumps(good).encode(), b'[{"id": 1}]']
    with hostile_peer() as (session, endpoint), answering(session, "fleet/alarms", replies):
        done = run_armada("alarms", "--connect", endpoint, "--timeout", "5")
    assert done.returncode == 0, done.stderr
    rows = done.stdout.splitlines()[1:]
    assert [row.split()[0] for row in rows] == ["h1-nan", "h1-far"]
    assert all(row.split()[5] == "?" for row in rows)  # RAISED: no such time, no crash
    assert "\\x1b]0;pwned\\x07\\x1b[2J" in done.stdout and "\x1b" not in done.stdout
    assert "reply 1 of 4 refused: not a list of alarms but a JSON int" in done.stderr
    assert "reply 2 of 4 refused: not a list of alarms but a JSON NoneType" in done.stderr
    assert "reply 4 of 4 refused: 7 error(s), the first at 0.id: " in done.stderr
    as_json = run_json_alarms(replies)
    assert [a["raised_at"] for a in as_json] == [None, 1e300]  # JSON has no NaN


def run_json_alarms(replies: list[bytes]) -> list[dict[str, object]]:
    with hostile_peer() as (session, endpoint), answering(session, "fleet/alarms", replies):
        done = run_armada("alarms", "--json", "--connect", endpoint, "--timeout", "5")
    assert done.returncode == 0, done.stderr
    found: list[dict[str, object]] = json.loads(done.stdout)
    return found


@pytest.mark.parametrize("reply", [b"5", b"null", b"[" * 100_000 + b"]" * 100_000])
def test_alarms_without_a_good_reply_is_refused_with_a_clear_message(reply: bytes) -> None:
    with hostile_peer() as (session, endpoint), answering(session, "fleet/alarms", [reply]):
        done = run_armada("alarms", "--connect", endpoint, "--timeout", "5")
    assert done.returncode == EXIT_REFUSED, done.stderr
    assert done.stderr.startswith("armada alarms: reply 1 of 1 refused: "), done.stderr
    assert "Traceback" not in done.stderr


def test_alarms_does_not_read_a_reply_over_its_bound() -> None:
    alarm = hostile_alarm(text="x" * 400)
    count = cli.MAX_REPLY_BYTES // len(json.dumps(alarm)) + 100
    big = json.dumps([{**alarm, "id": f"h1-{n}"} for n in range(count)]).encode()
    assert len(big) > cli.MAX_REPLY_BYTES
    with hostile_peer() as (session, endpoint), answering(session, "fleet/alarms", [big]):
        done = run_armada("alarms", "--connect", endpoint, "--timeout", "10")
    assert done.returncode == EXIT_REFUSED, done.stdout[-500:]
    assert f"1 reply(ies) over {cli.MAX_REPLY_BYTES} bytes not read" in done.stderr
    assert not done.stdout


def test_ack_is_not_a_success_when_the_reply_is_about_another_alarm() -> None:
    other = payloads.AlarmEvent.model_validate(
        hostile_alarm(id="someone-else", state="acknowledged")
    )
    reply = payloads.AckReply(ok=True, alarm=other).encode()
    with hostile_peer() as (session, endpoint), answering(session, "fleet/ack", [reply]):
        done = run_armada("ack", "h1-arm_error-1", "--connect", endpoint, "--timeout", "5")
    assert done.returncode == EXIT_REFUSED, done.stdout
    assert not done.stdout
    assert "a reply about alarm 'someone-else', not this one: ignored" in done.stderr


def test_forget_is_not_a_success_when_the_reply_is_about_another_arm() -> None:
    reply = payloads.ForgetReply(ok=True, arm="someone-else").encode()
    with hostile_peer() as (session, endpoint), answering(session, "fleet/forget", [reply]):
        done = run_armada("forget", "h1", "--connect", endpoint, "--timeout", "5")
    assert done.returncode == EXIT_REFUSED, done.stdout
    assert "a reply about arm 'someone-else', not this one: ignored" in done.stderr

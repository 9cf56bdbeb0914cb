"""Incidents (issue 22, the fleet side): every critical alarm gets the arm's seconds before it.

The fleet service runs in a thread, a Zenoh client of an ``armada router`` process; the
gateway's low-rate keys come from :class:`fleet_support.SyntheticArms`, and the arm's
history from a history queryable on a real Zenoh session that answers the contract
(``arm/<id>/history``, :class:`armada.contract.payloads.HistoryAnswer`) from datagrams it made at
200 Hz: what the fleet does with answers, gaps, silence and a full directory. The runs
through the real simulator and gateway are at the end of the file.
"""

from __future__ import annotations

import asyncio
import json
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from armada.contract import keys, payloads
from armada.runtime import zclient
from armada.tools.cli import build_parser
from fleet import incidents as incidents_module
from fleet.cli import ask
from fleet.config import parse_fleet_config
from fleet.errors import ConfigError, IncidentsDirError, UnreachableError
from fleet.incidents import (
    MAX_QUEUED_CAPTURES,
    IncidentFiles,
    read_channels,
    read_incident,
)
from fleet.journal import SCHEMA_VERSION, IncidentRow, Journal
from fleet.service import FleetService, FleetThread
from gateway.app import GatewayThread
from gateway.config import parse_config
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.alertmanager import alertmanager_with_webhook
from testbed.fleet import (
    AlarmWatcher,
    SyntheticArms,
    alarm_watcher,
    fleet_config,
    fleet_raw_config,
    secured_site,
    site_router,
    zenoh_clients,
)
from testbed.gateway import free_tcp_port
from testbed.paths import REPO
from testbed.processes import RouterProcess, router_process, run_armada
from testbed.waiting import wait_until

COLLISION = 0x100D
#: A short window, so that a capture is done about 2 s after its raise.
WINDOW: dict[str, Any] = {"before": 1.0, "after": 0.2}
PERIOD_S = 0.005
FAST_PUSH = PushPolicy(check_interval_s=0.5, backoff_initial_s=0.1, backoff_max_s=0.5)
ROUTER = "tcp/127.0.0.1:7447"  # (configs only: nothing connects to it)


# --- a history queryable that answers the contract -------------------------------------------


@dataclass
class History:
    """Answers ``arm/*/history`` for the arms it holds, from datagrams it makes on the fly:
    one per ``PERIOD_S`` from ``started_at``, each a JSON text with its receive time."""

    started_at: float = field(default_factory=lambda: time.time() - 3600.0)
    lost: int | None = 0
    silent: set[str] = field(default_factory=set)
    #: arm -> the bytes it answers instead of its history (a hostile or broken gateway)
    forged: dict[str, bytes] = field(default_factory=dict)
    asked: list[tuple[str, float, float]] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def on_query(self, query: zenoh.Query) -> None:
        parsed = keys.parse_arm_key(str(query.key_expr), "")
        arm = parsed[0] if parsed else "?"
        since = float(query.parameters.get("since") or "nan")
        until = float(query.parameters.get("until") or "nan")
        with self._lock:
            self.asked.append((arm, since, until))
        if arm in self.silent:
            query.drop()
            return
        if arm in self.forged:
            query.reply(str(query.key_expr), self.forged[arm])
            query.drop()
            return
        first = max(since, self.started_at)
        count = max(0, int((until - first) / PERIOD_S))
        datagrams = [
            (first + i * PERIOD_S, json.dumps({"arm": arm, "t": first + i * PERIOD_S}))
            for i in range(count)
        ]
        answer = payloads.HistoryAnswer(
            arm=arm,
            since=since,
            until=until,
            kept_since=datagrams[0][0] if datagrams else None,
            started_at=self.started_at,
            truncated=False,
            lost=self.lost,
            datagrams=datagrams,
            push_period_s=PERIOD_S,
        )
        query.reply(str(query.key_expr), answer.encode())
        query.drop()


@contextmanager
def history_queryable(session: zenoh.Session, history: History) -> Iterator[History]:
    queryable = session.declare_queryable(keys.history_selector(), history.on_query)
    try:
        yield history
    finally:
        queryable.undeclare()


@pytest.fixture(scope="module")
def router() -> Iterator[RouterProcess]:
    with router_process(free_tcp_port()) as process:
        yield process


@dataclass
class Site:
    router: RouterProcess
    session: zenoh.Session
    history: History
    tmp: Path


@pytest.fixture
def site(router: RouterProcess, tmp_path: Path) -> Iterator[Site]:
    with (
        zenoh_clients(router.endpoint) as (session,),
        history_queryable(session, History()) as history,
    ):
        yield Site(router, session, history, tmp_path)


def incident_config(site: Site, **incidents: Any) -> Any:
    return fleet_config(
        site.tmp / "journal.db",
        connect=[site.router.endpoint],
        incidents={**WINDOW, **incidents},
    )


def journal_of(fleet: FleetService) -> Journal:
    assert fleet._journal is not None
    return fleet._journal


@contextmanager
def watched_fleet(
    site: Site, config: Any, arm_ids: list[str]
) -> Iterator[tuple[FleetService, AlarmWatcher, SyntheticArms]]:
    """The fleet service of ``config``, a watcher of its alarms and the synthetic arms
    ``arm_ids`` (at 2 Hz), all on the site's session: how most tests here start."""
    with (
        FleetThread(config) as fleet,
        alarm_watcher(site.session) as watcher,
        SyntheticArms(site.session, arm_ids, period_s=0.5) as arms,
    ):
        yield fleet, watcher, arms


def incident_state(fleet: Any, alarm_id: str, *states: str, timeout_s: float = 20.0) -> Any:
    """The journal's row of the alarm's incident, once it is in one of ``states``."""

    def row() -> IncidentRow | None:
        found = journal_of(fleet).incidents([alarm_id])
        return found[0] if found and found[0].state in states else None

    wait_until(row, timeout_s, f"incident of {alarm_id} {states}")
    return row()


# --- configuration -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("incidents", "message"),
    [
        ({"kinds": ["arm_error", "nope"]}, "incidents.kinds: unknown alarm kind(s) ['nope']"),
        ({"kinds": ["arm_error", "arm_error"]}, "incidents.kinds: a kind is named twice"),
        ({"kinds": "all"}, 'incidents.kinds: expected "critical" or a list of alarm kinds'),
        ({"before": 50, "after": 20}, "before + after = 70 s is over the 60 s"),
        ({"before": 0}, "incidents.before: Input should be greater than 0"),
        ({"after": -1}, "incidents.after: Input should be greater than or equal to 0"),
        ({"dir": "/nonexistent-dir/incidents"}, "directory '/nonexistent-dir' does not exist"),
        ({"max_files": 0}, "incidents.max_files: Input should be greater than or equal to 1"),
        ({"max_bytes": 1000}, "incidents.max_bytes: Input should be greater than or equal to"),
        ({"keep": 3}, "incidents.keep: unknown key"),
    ],
)
def test_incidents_config_refuses_what_cannot_work(
    tmp_path: Path, incidents: dict[str, Any], message: str
) -> None:
    raw = fleet_raw_config(tmp_path / "j.db", connect=[ROUTER], incidents=incidents)
    with pytest.raises(ConfigError) as error:
        parse_fleet_config(raw, "fleet.toml")
    assert message in str(error.value)
    assert str(error.value).count("\n") == 0  # that problem, and only it


def test_incidents_config_defaults_to_critical_alarms_beside_the_journal(tmp_path: Path) -> None:
    config = parse_fleet_config(fleet_raw_config(tmp_path / "j.db", connect=[ROUTER]))
    assert config.incidents_dir == tmp_path / "incidents"
    assert (config.incidents.before_s, config.incidents.after_s) == (10.0, 5.0)
    assert config.incidents.captures("arm_error", "critical")
    assert config.incidents.captures("joint_overtemp", "critical")
    assert not config.incidents.captures("joint_overtemp", "warning")
    named = parse_fleet_config(
        fleet_raw_config(
            tmp_path / "j.db", connect=[ROUTER], incidents={"kinds": ["push_conflict"], "dir": "x"}
        ),
        base_dir=tmp_path,
    )
    assert named.incidents_dir == tmp_path / "x"
    assert named.incidents.captures("push_conflict", "warning")
    assert not named.incidents.captures("arm_error", "critical")


# --- the journal -------------------------------------------------------------------------------

#: The journal's schema 1, as fleet/journal.py made it before incidents (copied, not imported).
SCHEMA_1 = """
CREATE TABLE transitions (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, alarm_id TEXT NOT NULL, arm TEXT NOT NULL,
    kind TEXT NOT NULL, state TEXT NOT NULL, at REAL NOT NULL, event TEXT NOT NULL,
    published INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX transitions_by_arm ON transitions (arm, seq);
CREATE INDEX transitions_by_time ON transitions (at);
CREATE INDEX transitions_unpublished ON transitions (seq) WHERE published = 0;
CREATE TABLE active (alarm_id TEXT PRIMARY KEY, seq INTEGER NOT NULL REFERENCES transitions (seq));
PRAGMA user_version = 1;
"""


def test_a_journal_of_schema_1_is_migrated_and_keeps_its_alarms(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    event = payloads.AlarmEvent(
        id="a1", arm="m1", kind="arm_error", state="raised", severity="critical",
        text="collision detected", raised_at=1000.0, code=COLLISION,
    )  # fmt: skip
    with sqlite3.connect(path) as db:
        db.executescript(SCHEMA_1)
        db.execute(
            "INSERT INTO transitions (alarm_id, arm, kind, state, at, event, published)"
            " VALUES ('a1', 'm1', 'arm_error', 'raised', 1000.0, ?, 1)",
            (event.encode().decode(),),
        )
        db.execute("INSERT INTO active VALUES ('a1', 1)")
    db.close()
    with Journal.open(path) as journal:
        assert [e.id for e in journal.active()] == ["a1"]
        assert journal.last_seq == 1
        assert journal.incidents(["a1"]) == []
        row = IncidentRow("a1", "m1", "written", "/x/a1.mcap", None, 10, 1001.0)
        journal.set_incident(row)
        assert journal.incidents(["a1"]) == [row]
    with Journal.open(path) as journal:  # and again: nothing to migrate, the row is there
        assert journal.incidents() == [row]
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 2
    db.close()


# --- through the fleet service -------------------------------------------------------------------


def test_a_collision_gives_an_incident_file_of_the_window_referenced_by_the_alarm(
    site: Site,
) -> None:
    config = incident_config(site)
    with watched_fleet(site, config, ["c1"]) as (fleet, watcher, arms):
        arms.set_errors("c1", COLLISION)
        raised = watcher.wait_for("c1", "arm_error", "raised")
        # the raised event carries the reference at once (the capture comes later)
        assert raised.detail is not None
        assert raised.detail["incident"]["state"] == "pending"
        assert raised.detail["incident"]["file"] == f"{raised.id}.mcap"
        row = incident_state(fleet, raised.id, "written")
        path = config.incidents_dir / f"{raised.id}.mcap"
        assert row.path == str(path)
        assert row.bytes == path.stat().st_size
        meta, messages = read_incident(path.read_bytes())
        assert meta["alarm_id"] == raised.id
        assert meta["state"] == "written"
        assert json.loads(meta["gaps"]) == []
        since, until = float(meta["since"]), float(meta["until"])
        assert since == pytest.approx(raised.raised_at - 1.0)
        assert until == pytest.approx(raised.raised_at + 0.2)
        # the whole window at the push rate
        assert len(messages) == int((until - since) / PERIOD_S)
        assert messages[0][0] == pytest.approx(since, abs=PERIOD_S)
        # the alarm's current view says written: fleet/alarms (armada alarms --json)
        result = run_armada(
            "alarms", "--json", "--arm", "c1", "--connect", site.router.endpoint, "--timeout", "5"
        )
        assert result.returncode == 0, result.stderr
        (shown,) = json.loads(result.stdout)
        assert shown["detail"]["incident"]["state"] == "written"
        assert shown["detail"]["incident"]["path"] == str(path)
        # armada incident fetches it over Zenoh
        out = site.tmp / "fetched.mcap"
        result = run_armada(
            "incident", raised.id, "--out", str(out), "--connect", site.router.endpoint
        )
        assert result.returncode == 0, result.stderr
        assert out.read_bytes() == path.read_bytes()
        assert "written: arm c1 arm_error" in result.stdout
        assert meta["undecodable"] == str(len(messages))  # made-up datagrams: raw only
        # the metrics
        snapshot = fleet.snapshot()
        assert snapshot is not None and snapshot.incidents is not None
        assert (snapshot.incidents.written, snapshot.incidents.files) == (1, 1)
        assert snapshot.incidents.bytes == path.stat().st_size


def _replayed(path: Path, router: RouterProcess, arm: str) -> dict[str, int]:
    """What ``armada replay FILE --key-prefix replayed`` puts on the bus: samples per key."""
    got: dict[str, int] = {}
    lock = threading.Lock()

    def count(sample: zenoh.Sample) -> None:
        with lock:
            key = str(sample.key_expr)
            got[key] = got.get(key, 0) + 1

    with zenoh_clients(router.endpoint) as (session,):
        subscriber = session.declare_subscriber(keys.arm_selector("**", arm, "replayed"), count)
        time.sleep(0.5)  # the subscription reaches the router
        result = run_armada(
            "replay", str(path), "--key-prefix", "replayed", "--speed", "20",
            "--connect", router.endpoint,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        time.sleep(0.5)
        subscriber.undeclare()
    with lock:
        return dict(got)


def test_an_incident_that_misses_part_of_the_window_is_partial_and_says_so(site: Site) -> None:
    site.history.started_at = time.time() + 0.5  # the gateway "restarts" inside the window
    site.history.lost = 3
    with watched_fleet(site, incident_config(site), ["p1"]) as (fleet, watcher, arms):
        time.sleep(0.5)
        arms.set_errors("p1", COLLISION)
        raised = watcher.wait_for("p1", "arm_error", "raised")
        row = incident_state(fleet, raised.id, "partial")
        assert row.reason is not None and "began holding" in row.reason
        meta, messages = read_incident(Path(row.path).read_bytes())
        gaps = json.loads(meta["gaps"])
        assert any("began holding this arm's history" in gap for gap in gaps)
        assert any("3 datagram(s)" in gap for gap in gaps)
        assert float(meta["started_at"]) == pytest.approx(site.history.started_at)
        assert messages[0][0] >= site.history.started_at


def test_no_answer_from_the_gateway_is_a_failed_incident_with_the_reason(site: Site) -> None:
    site.history.silent.add("n1")
    with watched_fleet(site, incident_config(site), ["n1"]) as (fleet, watcher, arms):
        arms.set_errors("n1", COLLISION)
        raised = watcher.wait_for("n1", "arm_error", "raised")
        row = incident_state(fleet, raised.id, "failed", timeout_s=30)
        assert row.reason is not None and "no answer" in row.reason
        out = site.tmp / "none.mcap"
        result = run_armada(
            "incident", raised.id, "--out", str(out), "--connect", site.router.endpoint
        )
        assert result.returncode == 1
        assert "is failed: no answer" in result.stderr
        assert not out.exists()


def test_a_full_incident_directory_evicts_the_oldest(site: Site) -> None:
    config = incident_config(site, max_files=2)
    arm_ids = ["f1", "f2", "f3"]
    with watched_fleet(site, config, arm_ids) as (fleet, watcher, arms):
        raised = []
        for arm in arm_ids:
            arms.set_errors(arm, COLLISION)
            raised.append(watcher.wait_for(arm, "arm_error", "raised"))
            incident_state(fleet, raised[-1].id, "written")
        files = sorted(p.name for p in config.incidents_dir.iterdir())
        assert files == sorted(f"{e.id}.mcap" for e in raised[1:])
        evicted = incident_state(fleet, raised[0].id, "evicted")
        assert evicted.path is None and "max_files (2)" in (evicted.reason or "")
        snapshot = fleet.snapshot()
        assert snapshot is not None and snapshot.incidents is not None
        assert (snapshot.incidents.written, snapshot.incidents.files) == (3, 2)


def test_a_burst_of_50_alarms_captures_50_incidents(site: Site) -> None:
    arm_ids = [f"b{n}" for n in range(50)]
    assert len(arm_ids) <= MAX_QUEUED_CAPTURES
    with watched_fleet(site, incident_config(site), arm_ids) as (fleet, watcher, arms):
        for arm in arm_ids:
            arms.set_errors(arm, COLLISION)
        raised = [watcher.wait_for(arm, "arm_error", "raised", 20) for arm in arm_ids]

        def captured() -> bool:
            rows = journal_of(fleet).incidents([e.id for e in raised])
            return len(rows) == 50 and all(r.state == "written" for r in rows)

        wait_until(captured, 60, "50 incidents written")
        snapshot = fleet.snapshot()
        assert snapshot is not None and snapshot.incidents is not None
        assert (snapshot.incidents.written, snapshot.incidents.skipped) == (50, 0)


_POOL_PARENT = """
import concurrent.futures, multiprocessing, os, sys, time
from fleet.incidents import watch_parent
pool = concurrent.futures.ProcessPoolExecutor(
    1, mp_context=multiprocessing.get_context("spawn"), initializer=watch_parent,
    initargs=(os.getpid(), 0.1),
)
print(pool.submit(os.getpid).result(timeout=60), flush=True)
time.sleep(60)
"""


def test_a_writer_process_exits_when_the_service_that_started_it_is_killed() -> None:
    """A pool worker holds both ends of its call queue's pipe: a SIGKILLed service's
    writer never saw an end of file and stayed for good (found orphaned after the
    reliability runs). Its watch of the parent ends it."""
    parent = subprocess.Popen(
        [sys.executable, "-c", _POOL_PARENT], stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    try:
        assert parent.stdout is not None
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        parent.kill()
        parent.wait(10)
        wait_until(lambda: not _alive(worker), 10, f"writer process {worker} gone")
    finally:
        parent.kill()
        parent.wait(10)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"  # (a zombie is gone)
    except FileNotFoundError:
        return False


def test_a_warning_alarm_gets_no_incident_by_default(site: Site) -> None:
    with watched_fleet(site, incident_config(site), ["w1"]) as (fleet, watcher, arms):
        arms.temperature_c["w1"] = [65.0] * 6  # over warn (60), under crit (70)
        arms.publish_all()
        raised = watcher.wait_for("w1", "joint_overtemp", "raised")
        assert "incident" not in (raised.detail or {})
        time.sleep(2.0)
        assert journal_of(fleet).incidents([raised.id]) == []
        assert [a for a in site.history.asked if a[0] == "w1"] == []


def test_the_incident_query_refuses_a_bad_id(site: Site) -> None:
    with FleetThread(incident_config(site)):
        for bad in ("../../etc/passwd", "x" * 200):
            out = site.tmp / "bad.mcap"
            result = run_armada(
                "incident", bad, "--out", str(out), "--connect", site.router.endpoint
            )
            assert result.returncode == 1
            assert "need id: an alarm id" in result.stderr
            assert not out.exists()


# --- the access control of a site from `armada certs init` ----------------------------------


def test_on_a_secured_site_operators_and_readers_fetch_incidents_nobody_else(
    tmp_path: Path,
) -> None:
    directory = secured_site(tmp_path / "site")
    key = keys.fleet_incident_key()
    with site_router(directory), ExitStack() as stack:
        role = {name: stack.enter_context(_role_session(directory, name)) for name in ROLES_}
        stack.callback(
            role["fleet"].declare_queryable(key, _answer_with(key, b"MCAP-bytes")).undeclare
        )

        def fetched(name: str) -> bytes | None:
            try:
                answers = ask(role[name], key, {"id": "a1"}, time.monotonic() + 1.5)
            except UnreachableError:
                return None
            return answers[0]

        wait_until(lambda: fetched("reader") == b"MCAP-bytes", 15, "the reader's fetch")
        assert fetched("operator") == b"MCAP-bytes"
        assert fetched("gateway") is None  # its query is refused at the router


ROLES_ = ("fleet", "operator", "reader", "gateway")


@contextmanager
def _role_session(directory: Path, role: str) -> Iterator[zenoh.Session]:
    deadline = time.monotonic() + 10
    while True:
        try:
            session = zenoh.open(zenoh.Config.from_file(str(directory / f"{role}.json5")))
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    try:
        yield session
    finally:
        session.close()


def _answer_with(key: str, data: bytes) -> Any:
    def reply(query: zenoh.Query) -> None:
        query.reply(key, data)
        query.drop()

    return reply


# --- through the real simulator and gateway ----------------------------------------------------

#: The gateway's history and the incident's push rate: every 5 ms (cycle 1).
REAL_PERIOD_S = 0.005


def _real_gateway(router: RouterProcess, sim: SimulatorThread, arm: str) -> GatewayThread:
    config = parse_config(
        {
            "gateway": {"id": f"gw-{arm}", "check_interval": 0.5},
            "zenoh": {"mode": "client", "connect": [router.endpoint]},
            "metrics": {"listen": "127.0.0.1:0"},
            "arms": [
                {
                    "id": arm,
                    "host": "127.0.0.1",
                    "port": sim.arms[0].tcp_port,
                    "udp_port": 0,
                    "cycle": 1,
                }
            ],
        },
        source="<test>",
    )
    return GatewayThread(config, policy=FAST_PUSH)


def _streamed(gateway: Any, arm: str, seconds: float) -> None:
    monitor = gateway.arms[arm].monitor
    start, count = time.monotonic(), monitor.counters.datagrams
    wait_until(
        lambda: (
            time.monotonic() - start >= seconds
            and monitor.counters.datagrams - count >= 0.8 * seconds / REAL_PERIOD_S
        ),
        seconds + 30,
        f"{seconds} s of {arm} streaming",
    )


def _codes(datagram: bytes) -> list[int]:
    codes: list[int] = json.loads(datagram).get("err", [])
    return codes


def test_a_simulated_collision_gives_the_10_s_before_it_at_the_push_rate(
    router: RouterProcess, tmp_path: Path
) -> None:
    config = fleet_config(
        tmp_path / "journal.db", connect=[router.endpoint], incidents={"after": 1.0}
    )
    with (
        SimulatorThread([ArmSpec(firmware="current", motion=True)], base_port=0) as sim,
        _real_gateway(router, sim, "x1") as gateway,
        FleetThread(config) as fleet,
        zenoh_clients(router.endpoint) as (session,),
        alarm_watcher(session) as watcher,
    ):
        _streamed(gateway, "x1", 11.0)  # the history holds the whole window before
        sim.inject(0, "arm_err", code=COLLISION)
        raised = watcher.wait_for("x1", "arm_error", "raised", 15)
        row = incident_state(fleet, raised.id, "written", "partial", timeout_s=40)
    meta, messages = read_incident(Path(row.path).read_bytes())
    gaps = json.loads(meta["gaps"])
    assert not [g for g in gaps if "began holding" in g or "shorter" in g], gaps
    since = float(meta["since"])
    assert since == pytest.approx(raised.raised_at - 10.0)
    before = [(ts, data) for ts, data in messages if ts < raised.raised_at]
    # the 10 s before the raise at 200 Hz (a loaded machine may drop some: lost says so)
    expected = 10.0 / REAL_PERIOD_S
    assert 0.8 * expected <= len(before) <= 1.05 * expected, (len(before), meta["lost"])
    assert before[0][0] - since < 0.05
    # the collision's code appears just before the raise, and not before
    first = next(i for i, (_, data) in enumerate(messages) if COLLISION in _codes(data))
    appeared = messages[first][0]
    assert raised.raised_at - 1.0 < appeared <= raised.raised_at
    assert all(_codes(data) == [0] for _, data in messages[:first])
    assert all(COLLISION in _codes(data) for _, data in messages[first:])
    assert messages[-1][0] >= raised.raised_at + 0.9  # and `after` past it
    # armada record's channels, made of the datagrams: the code appears on errors at the raise
    channels = read_channels(Path(row.path).read_bytes())
    assert meta["undecodable"] == "0"
    assert len(channels["/arm/x1/joints"]) == len(messages)
    errors = [(ts, json.loads(data)) for ts, data in channels["/arm/x1/errors"]]
    coded = [ts for ts, body in errors if any(e["code"] == COLLISION for e in body["errors"])]
    assert coded[0] == appeared and all(body["ok"] for ts, body in errors if ts < appeared)
    # armada replay FILE puts them on the bus again (under another prefix here)
    replayed = _replayed(Path(row.path), router, "x1")
    # joints go out with DROP, as the gateway's do: a loaded machine may drop some of the
    # 20x-speed burst (2000 of 2200 seen beside the parallel suite); errors are BLOCK: all
    assert 0.8 * len(messages) <= replayed["replayed/arm/x1/joints"] <= len(messages)
    assert replayed["replayed/arm/x1/errors"] == len(errors)


def test_a_gateway_restart_inside_the_window_gives_a_partial_incident_that_says_so(
    router: RouterProcess, tmp_path: Path
) -> None:
    config = fleet_config(
        tmp_path / "journal.db",
        connect=[router.endpoint],
        incidents={"after": 0.5, "kinds": ["arm_error"]},
    )
    with (
        SimulatorThread([ArmSpec(firmware="current", motion=True)], base_port=0) as sim,
        FleetThread(config) as fleet,
        zenoh_clients(router.endpoint) as (session,),
        alarm_watcher(session) as watcher,
    ):
        with _real_gateway(router, sim, "x2") as gateway:
            _streamed(gateway, "x2", 2.0)
        with _real_gateway(router, sim, "x2") as gateway:  # a new gateway: a new history
            restarted = time.time()
            _streamed(gateway, "x2", 2.0)
            sim.inject(0, "arm_err", code=COLLISION)
            raised = watcher.wait_for("x2", "arm_error", "raised", 15)
            row = incident_state(fleet, raised.id, "written", "partial", timeout_s=30)
    assert row.state == "partial"
    assert row.reason is not None and "began holding this arm's history" in row.reason
    meta, messages = read_incident(Path(row.path).read_bytes())
    assert meta["state"] == "partial"
    assert float(meta["started_at"]) >= restarted - 1.0
    assert messages and messages[0][0] >= float(meta["started_at"])


def test_alertmanager_annotations_carry_the_incident_and_its_state(
    site: Site, tmp_path: Path
) -> None:
    with alertmanager_with_webhook(tmp_path) as (manager, _webhook):
        config = fleet_config(
            site.tmp / "journal.db",
            connect=[site.router.endpoint],
            incidents=WINDOW,
            alertmanager={"url": manager.url, "resend_interval": 1},
        )
        with watched_fleet(site, config, ["am1"]) as (fleet, watcher, arms):
            arms.set_errors("am1", COLLISION)
            raised = watcher.wait_for("am1", "arm_error", "raised")

            def incident_annotation() -> dict[str, Any] | None:
                alert = manager.alert(raised.id)
                if alert is None or "detail" not in alert["annotations"]:
                    return None
                found: dict[str, Any] = json.loads(alert["annotations"]["detail"])["incident"]
                return found

            wait_until(incident_annotation, 10, "the alert with its incident")
            incident_state(fleet, raised.id, "written")
            wait_until(
                lambda: (incident_annotation() or {}).get("state") == "written",
                15,
                "the alert's incident written",
            )
            annotation = incident_annotation()
            assert annotation is not None
            assert annotation["file"] == f"{raised.id}.mcap"
            assert annotation["fetch"] == f"armada incident {raised.id} --out {raised.id}.mcap"


def test_captures_beyond_the_queue_bound_are_skipped_and_say_why(
    site: Site, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(incidents_module, "MAX_QUEUED_CAPTURES", 2)  # 2 instead of 256
    arm_ids = ["q1", "q2", "q3", "q4"]
    with watched_fleet(site, incident_config(site), arm_ids) as (fleet, watcher, arms):
        for arm in arm_ids:
            arms.set_errors(arm, COLLISION)
        raised = [watcher.wait_for(arm, "arm_error", "raised") for arm in arm_ids]
        rows = [incident_state(fleet, e.id, "written", "failed") for e in raised]
        skipped = [r for r in rows if r.state == "failed"]
        assert len(skipped) == 2 and len(rows) - len(skipped) == 2
        assert all("skipped: 2 captures not finished (2)" in (r.reason or "") for r in skipped)
        snapshot = fleet.snapshot()
        assert snapshot is not None and snapshot.incidents is not None
        assert (snapshot.incidents.written, snapshot.incidents.skipped) == (2, 2)
        assert snapshot.incidents.failed == 0


def test_a_capture_cut_by_a_stop_is_made_at_the_next_start(site: Site) -> None:
    config = incident_config(site, after=4.0)  # the capture waits 5 s: the stop comes first
    with watched_fleet(site, config, ["r1"]) as (fleet, watcher, arms):
        arms.set_errors("r1", COLLISION)
        raised = watcher.wait_for("r1", "arm_error", "raised")
        incident_state(fleet, raised.id, "pending")
    (config.incidents_dir / "left.mcap.part").write_bytes(b"half a file")
    with FleetThread(config) as fleet:  # the alarm is active again (restored): captured
        row = incident_state(fleet, raised.id, "written")
        assert Path(row.path).stat().st_size == row.bytes
        assert not (config.incidents_dir / "left.mcap.part").exists()
        (shown,) = [e for e in _alarms(site, "r1") if e["id"] == raised.id]
        assert shown["detail"]["incident"]["state"] == "written"


def test_a_capture_cut_by_a_stop_of_an_alarm_gone_since_is_failed_and_says_why(
    site: Site,
) -> None:
    config = incident_config(site, after=4.0)
    with watched_fleet(site, config, ["r2"]) as (fleet, watcher, arms):
        arms.set_errors("r2", COLLISION)
        raised = watcher.wait_for("r2", "arm_error", "raised")
        arms.set_errors("r2")
        watcher.wait_for("r2", "arm_error", "cleared")
        incident_state(fleet, raised.id, "pending")
    with FleetThread(config) as fleet:
        row = incident_state(fleet, raised.id, "failed")
        assert row.reason == "the fleet service stopped first"


def _alarms(site: Site, arm: str) -> list[dict[str, Any]]:
    result = run_armada(
        "alarms", "--json", "--arm", arm, "--connect", site.router.endpoint, "--timeout", "5"
    )
    assert result.returncode == 0, result.stderr
    alarms: list[dict[str, Any]] = json.loads(result.stdout)
    return alarms


def test_a_history_answer_that_does_not_decode_or_is_of_another_arm_fails_the_incident(
    site: Site,
) -> None:
    other = payloads.HistoryAnswer(
        arm="someone-else", since=0.0, until=1.0, started_at=0.0, truncated=False, datagrams=[]
    )
    site.history.forged.update({"h1": b'{"arm": "h1", "datagrams": 5}', "h2": other.encode()})
    with watched_fleet(site, incident_config(site), ["h1", "h2", "h3"]) as (fleet, watcher, arms):
        for arm in ("h1", "h2", "h3"):
            arms.set_errors(arm, COLLISION)
        raised = {arm: watcher.wait_for(arm, "arm_error", "raised") for arm in ("h1", "h2", "h3")}
        bad = incident_state(fleet, raised["h1"].id, "failed")
        assert "an answer that does not decode" in (bad.reason or "")
        wrong = incident_state(fleet, raised["h2"].id, "failed")
        assert "an answer about arm 'someone-else'" in (wrong.reason or "")
        incident_state(fleet, raised["h3"].id, "written")  # the other arm's is untouched
        files = sorted(p.name for p in fleet.config.incidents_dir.iterdir())
        assert files == [f"{raised['h3'].id}.mcap"]


def test_an_incident_directory_that_cannot_be_made_stops_the_start_with_a_clear_error(
    site: Site,
) -> None:
    (site.tmp / "taken").write_text("a file, not a directory")
    config = incident_config(site)
    blocked = config.model_copy(
        update={"incidents": config.incidents.model_copy(update={"dir": site.tmp / "taken" / "x"})}
    )
    with pytest.raises(IncidentsDirError, match=r"\[incidents\] dir '.*taken/x': Not a directory"):
        asyncio.run(FleetService(blocked).run())


def test_max_bytes_evicts_the_oldest_files_first_never_the_new_one(tmp_path: Path) -> None:
    files = IncidentFiles(tmp_path / "inc", max_files=100, max_bytes=1024 * 1024)
    files.scan()
    for number in range(3):
        name = f"a{number}.mcap"
        (files.directory / name).write_bytes(b"x" * 400_000)
        evicted = files.added(name, 400_000)
        assert evicted == ([] if number < 2 else ["a0.mcap"])
    assert sorted(p.name for p in files.directory.iterdir()) == ["a1.mcap", "a2.mcap"]
    assert files.counts() == (2, 800_000)
    (files.directory / "big.mcap").write_bytes(b"x" * 2_000_000)  # alone over the bound
    assert files.added("big.mcap", 2_000_000) == ["a1.mcap", "a2.mcap"]
    assert files.counts() == (1, 2_000_000)
    again = IncidentFiles(files.directory, max_files=100, max_bytes=1024 * 1024)
    again.scan()  # a restart counts what is there
    assert again.counts() == (1, 2_000_000)


def test_armada_incident_takes_the_client_options_of_every_tool_on_the_bus() -> None:
    args = build_parser().parse_args(
        [
            "incident", "a1", "--out", "x.mcap", "--connect", "tls/127.0.0.1:7001",
            "--zenoh-config", "reader.json5", "--key-prefix", "site-a",
        ]
    )  # fmt: skip
    assert zclient.ClientOptions.of(args) == zclient.ClientOptions(
        ("tls/127.0.0.1:7001",), Path("reader.json5"), "site-a"
    )
    assert (args.alarm_id, args.out, args.force) == ("a1", Path("x.mcap"), False)


def test_an_incident_no_longer_in_memory_shows_its_state_from_the_journal(
    site: Site, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(incidents_module, "MAX_TRACKED_INCIDENTS", 1)  # 1 instead of 10,000
    with watched_fleet(site, incident_config(site), ["o1", "o2"]) as (fleet, watcher, arms):
        raised = []
        for arm in ("o1", "o2"):
            arms.set_errors(arm, COLLISION)
            raised.append(watcher.wait_for(arm, "arm_error", "raised"))
            incident_state(fleet, raised[-1].id, "written")
        assert raised[0].detail is not None
        assert raised[0].detail["incident"]["state"] == "pending"  # as journaled
        shown = {e["id"]: e for e in _alarms(site, "o1")}  # the journal's rows (--all)
        assert shown[raised[0].id]["detail"]["incident"]["state"] == "written"


def test_armada_incident_does_not_overwrite_a_file_without_force(tmp_path: Path) -> None:
    out = tmp_path / "kept.mcap"
    out.write_bytes(b"an earlier incident")
    result = run_armada("incident", "a1", "--out", str(out), "--timeout", "0.5")
    assert result.returncode == 2
    assert "exists (--force overwrites it)" in result.stderr
    assert out.read_bytes() == b"an earlier incident"

"""Shared pieces of the fleet tests: an ``armada router`` process, Zenoh clients, fleet configs."""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psutil
import zenoh
from zenoh import ext

from armada.contract import keys, payloads
from armada.contract.protocol.codes import system_error
from armada.tools.certs import init_site
from fleet.config import FleetConfig, parse_fleet_config
from testbed.configs import write_toml
from testbed.gateway import free_tcp_port
from testbed.processes import ArmadaProcess, router_process
from testbed.waiting import wait_until


def secured_site(directory: Path, prefix: str = "") -> Path:
    """A site made by ``armada certs init`` in ``directory``: its router listens for TLS on
    a free loopback port; ``prefix`` is the site's key prefix."""
    init_site(directory, listen=f"tls/127.0.0.1:{free_tcp_port()}", prefix=prefix)
    return directory


@contextmanager
def site_router(site: Path) -> Iterator[ArmadaProcess]:
    """``armada router --config <site>/router.json5``, once it listens; killed at the end."""
    process = ArmadaProcess(["router", "--config", str(site / "router.json5")])
    try:
        process.stdout.wait_for("listening on")
        yield process
    finally:
        process.kill()


def client_conf(*endpoints: str, mode: str = "client") -> zenoh.Config:
    """A client (or peer) of explicit endpoints; multicast scouting off, listens nowhere."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    conf.insert_json5("listen/endpoints", "[]")
    return conf


def open_client(*endpoints: str, timeout_s: float = 10.0) -> zenoh.Session:
    """A client session, retried while the router is not up yet."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(client_conf(*endpoints))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@contextmanager
def zenoh_clients(*endpoints: str, count: int = 1) -> Iterator[list[zenoh.Session]]:
    sessions: list[zenoh.Session] = []
    try:
        for _ in range(count):
            sessions.append(open_client(*endpoints))
        yield sessions
    finally:
        for session in sessions:
            session.close()


# --- fleet configuration ---------------------------------------------------------------------

#: Short rules so that alarms raise and clear within a second or two.
FAST_RULES: dict[str, Any] = {"offline_after": 1.5, "clear_after": 0.3}


def fleet_raw_config(
    journal: Path,
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    mode: str = "client",
    rules: dict[str, Any] | None = None,
    **sections: dict[str, Any],
) -> dict[str, Any]:
    """A fleet config as a dict: Zenoh by explicit endpoints, metrics on a free port."""
    raw: dict[str, Any] = {
        "fleet": {"id": "fleet-test"},
        "zenoh": {"mode": mode, "connect": list(connect), "listen": list(listen)},
        "journal": {"path": str(journal)},
        "metrics": {"listen": "127.0.0.1:0"},
        "rules": {**FAST_RULES, **(rules or {})},
    }
    for name, section in sections.items():
        raw[name] = {**raw.get(name, {}), **section}
    return raw


def fleet_config(journal: Path, **options: Any) -> FleetConfig:
    return parse_fleet_config(fleet_raw_config(journal, **options), "<test>")


# --- reading the fleet service over Zenoh ----------------------------------------------------


class AlarmWatcher:
    """Every event on fleet/alarms/*/*, by an advanced subscriber (history, miss detection)."""

    def __init__(self, session: zenoh.Session, prefix: str = "") -> None:
        self._lock = threading.Lock()
        self.events: list[payloads.AlarmEvent] = []
        #: when each of ``events`` arrived (time.monotonic(), this process)
        self.arrived: list[float] = []
        self.misses = 0
        self.raw: list[bytes] = []
        self._subscriber = ext.declare_advanced_subscriber(
            session,
            keys.fleet_alarm_selector(prefix=prefix),
            self._on_sample,
            history=ext.HistoryConfig(detect_late_publishers=True),
            recovery=ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        )
        self._miss_listener = self._subscriber.sample_miss_listener(self._on_miss)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        event = payloads.AlarmEvent.decode(data)
        with self._lock:
            self.raw.append(data)
            self.events.append(event)
            self.arrived.append(time.monotonic())

    def _on_miss(self, miss: ext.Miss) -> None:
        with self._lock:
            self.misses += miss.nb

    def snapshot(self) -> list[payloads.AlarmEvent]:
        with self._lock:
            return list(self.events)

    def timed(self) -> list[tuple[float, payloads.AlarmEvent]]:
        """Every event with when it arrived (time.monotonic())."""
        with self._lock:
            return list(zip(self.arrived, self.events, strict=True))

    def of(self, arm: str, kind: str | None = None) -> list[payloads.AlarmEvent]:
        return [e for e in self.snapshot() if e.arm == arm and (kind is None or e.kind == kind)]

    def wait_for(
        self,
        arm: str,
        kind: str,
        state: str,
        timeout_s: float = 10.0,
        *,
        code: int | None = None,
    ) -> payloads.AlarmEvent:
        """The first event of this arm, kind and state (and code), waiting for it."""
        deadline = time.monotonic() + timeout_s
        while True:
            for event in self.of(arm, kind):
                if event.state == state and (code is None or event.code == code):
                    return event
            if time.monotonic() > deadline:
                seen = [(e.kind, e.state) for e in self.of(arm)]
                raise AssertionError(f"no {kind} {state} for {arm} in {timeout_s}s; saw {seen}")
            time.sleep(0.02)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._miss_listener.undeclare()
            self._subscriber.undeclare()


@contextmanager
def alarm_watcher(session: zenoh.Session, prefix: str = "") -> Iterator[AlarmWatcher]:
    watcher = AlarmWatcher(session, prefix)
    try:
        yield watcher
    finally:
        watcher.close()


def query(
    session: zenoh.Session,
    key: str,
    parameters: str = "",
    timeout_s: float = 5.0,
) -> list[Any]:
    """The JSON bodies of every ok reply to ``key?parameters`` (errors raise)."""
    bodies: list[Any] = []
    selector = f"{key}?{parameters}" if parameters else key
    replies = session.get(
        selector,
        target=zenoh.QueryTarget.ALL,  # every fleet service, as the CLI asks
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for reply in replies:
        if reply.ok is None:
            assert reply.err is not None
            raise AssertionError(f"{selector}: error reply {reply.err.payload.to_string()!r}")
        bodies.append(json.loads(reply.ok.payload.to_bytes()))
    return bodies


def query_errors(
    session: zenoh.Session, key: str, parameters: str, timeout_s: float = 5.0
) -> tuple[list[bytes], list[str]]:
    """``(ok payloads, error texts)`` of every reply to ``key?parameters``."""
    oks: list[bytes] = []
    errors: list[str] = []
    replies = session.get(
        f"{key}?{parameters}",
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for reply in replies:
        if reply.ok is not None:
            oks.append(reply.ok.payload.to_bytes())
        elif reply.err is not None:
            errors.append(reply.err.payload.to_string())
    return oks, errors


def forget(session: zenoh.Session, parameters: str, prefix: str = "") -> list[payloads.ForgetReply]:
    """Every fleet service's ok reply to ``fleet/forget?parameters`` (errors raise)."""
    found = query_errors(session, keys.fleet_forget_key(prefix), parameters)
    assert not found[1], found[1]
    return [payloads.ForgetReply.decode(body) for body in found[0]]


def known_arms(session: zenoh.Session, prefix: str = "") -> list[str]:
    """The arms ``fleet/arms`` lists (every service's answer)."""
    return [row["arm"] for body in query(session, keys.fleet_arms_key(prefix)) for row in body]


def active_alarms(session: zenoh.Session, parameters: str = "") -> list[payloads.AlarmEvent]:
    found = query(session, keys.fleet_alarms_key(), parameters)
    return [payloads.AlarmEvent.model_validate(e) for body in found for e in body]


# --- a synthetic gateway: what the gateway publishes, for many arms, from one session --------


def link_payload(
    arm: str,
    *,
    ts: float = 1.0,
    seq: int = 5,
    push_state: payloads.PushState = "streaming",
    push_target: str = "127.0.0.1:8089",
) -> payloads.Link:
    """A gateway's ``link`` sample of a streaming arm (a healthy link unless told)."""
    return payloads.Link(
        arm=arm,
        ts=ts,
        seq=seq,
        push_state=push_state,
        controller_connected=True,
        push_target=push_target,
        last_datagram_ts=ts,
        rate_hz=200.0,
        datagrams=seq,
        decode_errors=0,
        decode_errors_by_reason={},
        rejected=0,
        reassertions=0,
        reassertions_by_reason={},
        takeovers=0,
    )


class SyntheticArms:
    """Publishes ``errors``, ``status``, ``link`` and ``thermal`` for many arms once a period,
    and holds each arm's liveliness token: the gateway's low-rate output without arms.

    Payloads are built with :mod:`armada.contract.payloads` (what the gateway sends). ``set_errors``
    and ``set_status`` publish at once, as the gateway does on a change.
    """

    def __init__(
        self,
        session: zenoh.Session,
        arms: Sequence[str],
        *,
        prefix: str = "",
        period_s: float = 1.0,
        dof: int = 6,
    ) -> None:
        self.session = session
        self.arms = list(arms)
        self.prefix = prefix
        self.period_s = period_s
        self.dof = dof
        self.errors: dict[str, list[payloads.ErrorEntry]] = {a: [] for a in arms}
        self.status: dict[str, str] = dict.fromkeys(arms, "idle")
        self.temperature_c: dict[str, list[float]] = {a: [35.0] * dof for a in arms}
        self.published = 0
        self._seq = 0
        self._lock = threading.Lock()
        self._publishers: dict[tuple[str, str], zenoh.Publisher] = {}
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> SyntheticArms:
        for arm in self.arms:
            for name in keys.EVENT_KEYS:
                self._publishers[(arm, name)] = self.session.declare_publisher(
                    keys.arm_key(arm, name, self.prefix),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.INTERACTIVE_HIGH,
                    reliability=zenoh.Reliability.RELIABLE,
                )
            self.set_alive(arm, True)
        self._thread = threading.Thread(target=self._run, name="synthetic-arms", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        for token in self._tokens.values():
            token.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()

    def set_alive(self, arm: str, alive: bool) -> None:
        if alive and arm not in self._tokens:
            self._tokens[arm] = self.session.liveliness().declare_token(
                keys.alive_key(arm, self.prefix)
            )
        elif not alive and arm in self._tokens:
            self._tokens.pop(arm).undeclare()

    def set_errors(self, arm: str, *codes: int) -> None:
        """The arm's system codes (``source = "arm"``), published at once."""
        entries = []
        for code in codes:
            found = system_error("arm", code)
            entries.append(
                payloads.ErrorEntry(source="arm", code=code, hex=found.hex, text=found.text)
            )
        with self._lock:
            self.errors[arm] = entries
        self._publish(arm, "errors")

    def _body(self, arm: str, name: str, ts: float, seq: int) -> payloads.Sample:
        if name == "errors":
            found = self.errors[arm]
            return payloads.Errors(arm=arm, ts=ts, seq=seq, ok=not found, errors=found)
        if name == "status":
            return payloads.Status(arm=arm, ts=ts, seq=seq, status=self.status[arm])
        if name == "thermal":
            return payloads.Thermal(arm=arm, ts=ts, seq=seq, temperature_c=self.temperature_c[arm])
        return link_payload(arm, ts=ts, seq=seq)

    def _publish(self, arm: str, name: str) -> None:
        with self._lock:
            self._seq += 1
            body = self._body(arm, name, time.time(), self._seq).encode()
            self.published += 1
        self._publishers[(arm, name)].put(body)

    def publish_all(self) -> None:
        for arm in self.arms:
            for name in keys.EVENT_KEYS:
                self._publish(arm, name)

    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            self.publish_all()
            next_s += self.period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))


# --- the fleet service's CPU at N arms --------------------------------------------------------


@dataclass(frozen=True)
class CpuFigures:
    arms: int
    seconds: float
    #: CPU time over wall time, percent of one core
    fleet_pct: float
    router_pct: float
    publisher_pct: float
    samples_per_s: float
    transitions: int
    fleet_rss_mb: float


def _cpu_s(process: psutil.Process) -> float:
    times = process.cpu_times()
    return float(times.user + times.system)


def measure_fleet_cpu(
    tmp: Path, *, arms: int = 50, seconds: float = 10.0, toggles_per_s: float = 1.0
) -> CpuFigures:
    """The CPU of an ``armada fleet`` process watching ``arms`` synthetic arms.

    This process publishes what a gateway publishes per arm (errors, status, link, thermal,
    once a second each, and a liveliness token) through an ``armada router`` process; the
    service is a client of the router. ``toggles_per_s`` times a second one arm's error code
    is set or cleared in turn (a raise or a clear: journal commit + publish).
    """
    journal = tmp / "cpu-journal.sqlite3"
    with router_process(free_tcp_port()) as router:
        raw = fleet_raw_config(journal, connect=[router.endpoint], rules={"clear_after": 0.0})
        fleet = ArmadaProcess(["fleet", "--config", str(write_toml(tmp / "cpu.toml", raw))])
        try:
            fleet.stderr.wait_for("watching")
            ids = [f"arm{i:03d}" for i in range(arms)]
            with zenoh_clients(router.endpoint) as (session,), SyntheticArms(session, ids) as load:

                def known() -> int:
                    return sum(len(body) for body in query(session, keys.fleet_arms_key()))

                wait_until(lambda: known() >= arms, 30, f"{arms} arms at the service")
                with alarm_watcher(session) as watcher:
                    procs = [psutil.Process(p) for p in (fleet.proc.pid, router.proc.pid)]
                    me = psutil.Process()
                    start_cpu = [_cpu_s(p) for p in (*procs, me)]
                    published = load.published
                    started = time.monotonic()
                    toggles = 0
                    while (elapsed := time.monotonic() - started) < seconds:
                        if toggles_per_s and toggles < elapsed * toggles_per_s:
                            arm = ids[(toggles // 2) % arms]
                            load.set_errors(arm, *([0x1001] if toggles % 2 == 0 else []))
                            toggles += 1
                        time.sleep(0.05)
                    wall = time.monotonic() - started
                    used = [_cpu_s(p) - s for p, s in zip((*procs, me), start_cpu, strict=True)]
                    rss_mb = procs[0].memory_info().rss / 1e6
                    samples = load.published - published
                    transitions = len(watcher.snapshot())
            assert fleet.stop() == 0, fleet.stderr.text()
        finally:
            fleet.kill()
    return CpuFigures(
        arms=arms,
        seconds=wall,
        fleet_pct=100 * used[0] / wall,
        router_pct=100 * used[1] / wall,
        publisher_pct=100 * used[2] / wall,
        samples_per_s=samples / wall,
        transitions=transitions,
        fleet_rss_mb=rss_mb,
    )


if __name__ == "__main__":  # python -m testbed.fleet [ARMS] [SECONDS]
    arm_count = int(sys.argv[1]) if len(sys.argv) > 1 else 50
    duration_s = float(sys.argv[2]) if len(sys.argv) > 2 else 30.0
    with tempfile.TemporaryDirectory() as scratch:
        print(measure_fleet_cpu(Path(scratch), arms=arm_count, seconds=duration_s))

"""The running system for the reliability tests and scripts: processes, faults, figures.

Everything runs on 127.0.0.1, each program as its own process, started by the caller::

    armada sim --control-port P    simulated controllers; faults through the control channel
        |  UDP push  ^ TCP (directly, or through a TcpRelay that can cut the link)
        v            |
    armada gateway --config        Zenoh client of the router; /metrics on a fixed free port
        |  Zenoh
    armada router  <-->  armada fleet --config   (client; journal in the work dir; /metrics)
        |
    this process                   a Zenoh client: StreamWatch (joints, link), AlarmWatcher

A scenario (in testbed/reliability/) builds what it needs with :func:`running_stack`,
injects its faults (testbed.hostile has those the simulator cannot make), and returns a
:class:`testbed.results.Result`: what was done, its figures and its
checks. A test asserts the checks (``result.assert_passed()``); the scripts under
benchmarks/reliability/ run the same scenario at full size and write the Result as JSON,
from which benchmarks/reliability/report.py writes docs/reliability.md.

Every wait here has a deadline and every loop a bound.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import select
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import orjson
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from armada.contract import keys, payloads
from testbed.configs import toml_text, write_toml
from testbed.fleet import AlarmWatcher, fleet_raw_config, open_client, query
from testbed.gateway import free_tcp_port
from testbed.hostile import HostileController, HostileMode, TcpRelay
from testbed.paths import REPO
from testbed.processes import START_TIMEOUT_S, ArmadaProcess, RouterProcess, wait_for_line
from testbed.results import percentile, rounded
from testbed.waiting import wait_until

# --- processes ------------------------------------------------------------------------------


def log_time(line: str) -> float:
    """The Unix time of a log line of ours (``2025-06-01 08:00:00,123 INFO ...``, local)."""
    stamp, millis = line[:19], line[20:23]
    return time.mktime(time.strptime(stamp, "%Y-%m-%d %H:%M:%S")) + int(millis) / 1000


def new_line(process: ArmadaProcess, text: str, after: int, timeout_s: float) -> str:
    """The first stderr line with ``text`` among those after the first ``after`` lines."""
    found: list[str] = []

    def seen() -> bool:
        found[:] = [line for line in process.stderr.lines[after:] if text in line]
        return bool(found)

    wait_until(seen, timeout_s, f"{text!r} in the log", poll_s=0.01)
    return found[0]


# --- the simulator, with its control channel -------------------------------------------------


class SimProcess(ArmadaProcess):
    """``armada sim`` with one ``--arm MODEL`` per arm and its control channel."""

    def __init__(self, models: Sequence[str], *, static: bool = True) -> None:
        self.control_port = free_tcp_port()
        args = ["sim", "--base-port", "0", "--control-port", str(self.control_port)]
        for model in models:
            args += ["--arm", model]
        if static:
            args.append("--static")
        super().__init__(args)
        self._lock = threading.Lock()
        self._conn: socket.socket | None = None
        self._reader: Any = None

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        wait_for_line(self, "control channel on", timeout_s)
        self._conn = socket.create_connection(("127.0.0.1", self.control_port), timeout=5.0)
        self._reader = self._conn.makefile("rb")

    def request(self, body: dict[str, Any]) -> dict[str, Any]:
        """One control-channel request; its reply (``ok`` false raises)."""
        assert self._conn is not None, "wait_ready first"
        with self._lock:
            self._conn.sendall(orjson.dumps(body) + b"\n")
            line = self._reader.readline()
        reply: dict[str, Any] = orjson.loads(line)
        if not reply.get("ok"):
            raise AssertionError(f"control channel refused {body}: {reply}")
        return reply

    def inject(self, arm: int | str, fault: str, **params: Any) -> None:
        self.request({"arm": arm, "fault": fault, **params})

    def arms(self) -> list[dict[str, Any]]:
        found: list[dict[str, Any]] = self.request({"query": "arms"})["arms"]
        return found

    def close_control(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._reader.close()
                self._conn.close()
            self._conn = None


# --- the gateway -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmPlan:
    """One simulated arm of a stack and how the gateway serves it."""

    id: str
    model: str = "RM65-B"
    #: push period in 5 ms steps
    cycle: int = 1
    #: the gateway reaches it through a TcpRelay (``Stack.relays[id]``) that can cut the link
    relayed: bool = False
    custom: dict[str, bool] = field(default_factory=lambda: {"arm_current_status": True})


class GatewayProcess(ArmadaProcess):
    """``armada gateway --config`` (a client of ``router``), /metrics on a free port."""

    def __init__(
        self,
        tmp: Path,
        *,
        router: str,
        arms: Sequence[dict[str, Any]],
        gateway: dict[str, Any] | None = None,
        name: str = "gateway",
    ) -> None:
        self.metrics_port = free_tcp_port()
        raw = {
            "gateway": {"id": f"gw-{name}", **(gateway or {})},
            "zenoh": {"mode": "client", "connect": [router]},
            "metrics": {"listen": f"127.0.0.1:{self.metrics_port}"},
            "arms": [{"host": "127.0.0.1", "udp_port": 0, **arm} for arm in arms],
        }
        self.config = tmp / f"{name}.toml"
        self.config.write_text(toml_text(raw))
        super().__init__(["gateway", "--config", str(self.config)])

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        line = wait_for_line(self, " serving ", timeout_s)
        #: arm id -> the UDP port the gateway receives it on
        self.udp_ports = {
            part.split("<-udp:")[0]: int(part.split("<-udp:")[1])
            for part in line.split(": ", 2)[-1].split(", ")
            if "<-udp:" in part
        }

    def scrape(self, timeout_s: float = 10.0) -> Metrics:
        return scrape(self.metrics_port, timeout_s)


class FleetProcess(ArmadaProcess):
    """``armada fleet --config`` (a client of ``router``); journal and /metrics of its own."""

    def __init__(
        self,
        tmp: Path,
        *,
        router: str,
        fleet_id: str = "fleet-rel",
        journal: Path | None = None,
        sections: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        """``sections``: config tables merged over the test defaults (``rules``, ...)."""
        self.metrics_port = free_tcp_port()
        self.journal = journal or tmp / "journal.sqlite3"
        raw = fleet_raw_config(self.journal, connect=[router])
        tables = {
            "fleet": {"id": fleet_id},
            "metrics": {"listen": f"127.0.0.1:{self.metrics_port}"},
            **(sections or {}),
        }
        for name, section in tables.items():
            raw[name] = {**raw.get(name, {}), **section}
        self.fleet_id = fleet_id
        self.config = write_toml(tmp / f"{fleet_id}.toml", raw)
        super().__init__(["fleet", "--config", str(self.config)])

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        wait_for_line(self, "watching", timeout_s)

    def scrape(self, timeout_s: float = 10.0) -> Metrics:
        return scrape(self.metrics_port, timeout_s)


# --- metrics ---------------------------------------------------------------------------------

Metrics = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def scrape(port: int, timeout_s: float = 10.0) -> Metrics:
    """Every sample of ``http://127.0.0.1:port/metrics``, by (name, sorted labels)."""
    body = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=timeout_s, trust_env=False).text
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(body)
        for s in family.samples
    }


def metric(found: Metrics, name: str, **labels: str) -> float:
    """One sample's value (0 when absent)."""
    return found.get((name, tuple(sorted(labels.items()))), 0.0)


def metric_sum(found: Metrics, name: str, **labels: str) -> float:
    """The sum of every sample of ``name`` whose labels include ``labels``."""
    wanted = set(labels.items())
    return sum(v for (n, ls), v in found.items() if n == name and wanted <= set(ls))


# --- watching the stream ---------------------------------------------------------------------


class StreamWatch:
    """Counts each arm's ``joints`` samples (with their latency) and keeps its ``link`` bodies.

    Latency is this process's receive time minus the payload's ``ts`` (the gateway's
    receive time of the datagram): UDP arrival to subscriber, on one machine's clock.
    """

    def __init__(self, session: zenoh.Session, *, joints: Sequence[str] | None = None) -> None:
        """``joints``: the arms whose joints are counted (None: every arm)."""
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        #: (receive time, latency s) of recent joints samples, per arm
        self.latency: dict[str, deque[tuple[float, float]]] = {}
        #: (receive time, body) of recent link samples, per arm
        self.links: dict[str, deque[tuple[float, dict[str, Any]]]] = {}
        self._subs = [session.declare_subscriber(keys.arm_selector("link"), self._on_link)]
        selectors = (
            [keys.arm_selector("joints")]
            if joints is None
            else [keys.arm_key(arm, "joints") for arm in joints]
        )
        for selector in selectors:
            self._subs.append(session.declare_subscriber(selector, self._on_j))

    def _on_j(self, sample: zenoh.Sample) -> None:
        now = time.time()
        parsed = keys.parse_arm_key(str(sample.key_expr))
        if parsed is None:
            return
        ts = orjson.loads(sample.payload.to_bytes())["ts"]
        arm = parsed[0]
        with self._lock:
            self.counts[arm] = self.counts.get(arm, 0) + 1
            self.latency.setdefault(arm, deque(maxlen=50_000)).append((now, now - ts))

    def _on_link(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_arm_key(str(sample.key_expr))
        if parsed is None:
            return
        body = orjson.loads(sample.payload.to_bytes())
        with self._lock:
            self.links.setdefault(parsed[0], deque(maxlen=5_000)).append((time.time(), body))

    def count(self, arm: str) -> int:
        with self._lock:
            return self.counts.get(arm, 0)

    def link(self, arm: str) -> dict[str, Any] | None:
        with self._lock:
            found = self.links.get(arm)
            return found[-1][1] if found else None

    def links_since(self, arm: str, since: float) -> list[tuple[float, dict[str, Any]]]:
        with self._lock:
            return [(t, b) for t, b in self.links.get(arm, ()) if t >= since]

    def latencies_since(self, arm: str, since: float, until: float = math.inf) -> list[float]:
        with self._lock:
            return [lat for t, lat in self.latency.get(arm, ()) if since <= t < until]

    def max_gap_s(self, arm: str, since: float, until: float) -> float:
        """The longest time without a joints sample of ``arm`` within [since, until]."""
        with self._lock:
            times = [t for t, _ in self.latency.get(arm, ()) if since <= t <= until]
        edges = [since, *times, until]
        return max(b - a for a, b in itertools.pairwise(edges))

    def transition(self, arm: str, state: str, since: float, timeout_s: float) -> float:
        """The gateway's time (link ``ts``) of the arm's first change to ``state`` after ``since``.

        A change: a link sample in ``state`` published after ``since`` whose predecessor (the
        sample before it, whenever it was published) was in another state.
        """
        found: list[float] = []

        def changed() -> bool:
            with self._lock:
                bodies = [b for _, b in self.links.get(arm, ())]
            for previous, body in itertools.pairwise(bodies):
                if (
                    body["ts"] >= since
                    and body["push_state"] == state
                    and previous["push_state"] != state
                ):
                    found.append(float(body["ts"]))
                    return True
            return False

        wait_until(changed, timeout_s, f"{arm} -> {state} on link", poll_s=0.01)
        return found[0]

    def first_link(
        self, arm: str, since: float, timeout_s: float, predicate: Callable[[dict[str, Any]], bool]
    ) -> dict[str, Any]:
        """The first link body of ``arm`` published after ``since`` that satisfies ``predicate``."""
        found: list[dict[str, Any]] = []

        def seen() -> bool:
            found[:] = [
                b for _, b in self.links_since(arm, since) if b["ts"] >= since and predicate(b)
            ]
            return bool(found)

        wait_until(seen, timeout_s, f"a link sample of {arm}", poll_s=0.01)
        return found[0]

    def window(self, arms: Sequence[str], seconds: float) -> dict[str, ArmWindow]:
        """Watch ``seconds``; each arm's sample rate and latency over that window."""
        start, before = time.time(), {a: self.count(a) for a in arms}
        time.sleep(seconds)
        end = time.time()
        return {
            a: ArmWindow.of(
                (self.count(a) - before[a]) / (end - start), self.latencies_since(a, start, end)
            )
            for a in arms
        }

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()


@dataclass(frozen=True)
class ArmWindow:
    """One arm's samples over a window at the subscriber."""

    rate_hz: float
    p50_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, rate_hz: float, latencies_s: Sequence[float]) -> ArmWindow:
        ms = [x * 1000 for x in latencies_s]
        return cls(
            rounded(rate_hz, 1),
            rounded(percentile(ms, 0.5), 2),
            rounded(percentile(ms, 0.99), 2),
            rounded(max(ms) if ms else math.nan, 2),
        )


def alarm_event(
    watcher: AlarmWatcher,
    fleet_id: str,
    arm: str,
    kind: str,
    state: str,
    *,
    since: float,
    timeout_s: float,
    code: int | None = None,
) -> payloads.AlarmEvent:
    """The first event of ``fleet_id`` about ``arm``/``kind`` in ``state`` whose transition
    happened at or after ``since`` (``raised_at``, ``acked_at`` or ``cleared_at``)."""
    field_of = {"raised": "raised_at", "acknowledged": "acked_at", "cleared": "cleared_at"}

    def matching() -> list[payloads.AlarmEvent]:
        return [
            e
            for e in watcher.of(arm, kind)
            if e.fleet == fleet_id
            and e.state == state
            and (getattr(e, field_of[state]) or 0) >= since
            and (code is None or e.code == code)
        ]

    wait_until(matching, timeout_s, f"{fleet_id}: {arm} {kind} {state}")
    return matching()[0]


_WITNESS = """
import json, math, sys, threading, time
import orjson, zenoh
from armada.contract import keys

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("listen/endpoints", "[]")
arms = sys.argv[2].split(",")
lock = threading.Lock()
seen = {arm: [] for arm in arms}

def on_sample(sample):
    now = time.time()
    arm = keys.parse_arm_key(str(sample.key_expr))[0]
    ts = orjson.loads(sample.payload.to_bytes())["ts"]
    with lock:
        seen[arm].append((now, now - ts))

def pick(ordered, q):
    if not ordered:
        return None
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]

def window(start, end):
    report = {}
    with lock:
        for arm, found in seen.items():
            times = [t for t, _ in found if start <= t < end]
            lat = sorted(1000 * l for t, l in found if start <= t < end)
            edges = [start, *times, end]
            report[arm] = {
                "rate_hz": len(times) / (end - start),
                "p50_ms": pick(lat, 0.5), "p99_ms": pick(lat, 0.99),
                "max_ms": lat[-1] if lat else None,
                "max_gap_s": max(b - a for a, b in zip(edges, edges[1:])),
            }
            seen[arm] = [x for x in found if x[0] >= start]
    return report

with zenoh.open(conf) as session:
    subs = [session.declare_subscriber(keys.arm_key(arm, "joints"), on_sample) for arm in arms]
    print("ready", flush=True)
    for line in sys.stdin:
        words = line.split()
        if words[0] == "window":
            print(json.dumps(window(float(words[1]), float(words[2]))), flush=True)
        else:
            break
    for sub in subs:
        sub.undeclare()
"""


class WitnessProcess:
    """A subscriber process counting some arms' joints and their latency, so that what the
    test process itself does (generating datagrams, storms) does not slow the measurement.

    ``window(start, end)``: per arm ``rate_hz``, ``p50_ms``, ``p99_ms``, ``max_ms`` and
    ``max_gap_s`` of the samples received in [start, end) (this machine's clock); samples
    before ``start`` are forgotten.
    """

    def __init__(self, router: str, arms: Sequence[str]) -> None:
        self.arms = list(arms)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _WITNESS, router, ",".join(arms)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self._lock = threading.Lock()

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        assert self.proc.stdout is not None
        readable, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        line = self.proc.stdout.readline() if readable else ""
        if line.strip() != "ready":
            raise AssertionError(f"the witness process did not start ({line!r})")

    def window(self, start: float, end: float) -> dict[str, dict[str, Any]]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        time.sleep(max(0.0, end + 0.05 - time.time()))  # a window ends in the past
        with self._lock:
            self.proc.stdin.write(f"window {start} {end}\n")
            self.proc.stdin.flush()
            found: dict[str, dict[str, Any]] = json.loads(self.proc.stdout.readline())
        return {
            arm: {k: rounded(v, 3) if isinstance(v, float) else v for k, v in w.items()}
            for arm, w in found.items()
        }

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                assert self.proc.stdin is not None
                self.proc.stdin.write("quit\n")
                self.proc.stdin.close()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


# --- the whole stack -------------------------------------------------------------------------


@dataclass
class Stack:
    """A running router, simulator, gateway (and fleet service), and this process's session."""

    tmp: Path
    plans: list[ArmPlan]
    router: RouterProcess
    sim: SimProcess
    gateway: GatewayProcess
    session: zenoh.Session
    watch: StreamWatch
    fleet: FleetProcess | None = None
    alarms: AlarmWatcher | None = None
    relays: dict[str, TcpRelay] = field(default_factory=dict)
    witness: WitnessProcess | None = None

    def index(self, arm: str) -> int:
        return next(i for i, p in enumerate(self.plans) if p.id == arm)

    def inject(self, arm: str, fault: str, **params: Any) -> None:
        self.sim.inject(self.index(arm), fault, **params)

    def plan(self, arm: str) -> ArmPlan:
        return self.plans[self.index(arm)]

    def wait_streaming(self, arms: Sequence[str], timeout_s: float = 20.0) -> None:
        def all_streaming() -> bool:
            links = [self.watch.link(a) for a in arms]
            return all(link is not None and link["push_state"] == "streaming" for link in links)

        wait_until(all_streaming, timeout_s, f"{', '.join(arms)} streaming on link")

    def wait_fleet_settled(self, arms: Sequence[str], timeout_s: float = 30.0) -> None:
        """Until the fleet service sees every arm online and has no active alarm (a start
        passes through arm_offline while the first data is on its way)."""

        def settled() -> bool:
            try:
                rows = [
                    r for b in query(self.session, keys.fleet_arms_key(), timeout_s=2) for r in b
                ]
                active = query(self.session, keys.fleet_alarms_key(), timeout_s=2)
            except AssertionError:
                return False
            online = {r["arm"] for r in rows if r["online"]}
            return set(arms) <= online and not any(active_list for active_list in active)

        wait_until(settled, timeout_s, "the fleet service settled", poll_s=0.2)

    def pids(self) -> dict[str, int]:
        found = {
            "gateway": self.gateway.proc.pid,
            "router": self.router.proc.pid,
            "sim": self.sim.proc.pid,
        }
        if self.fleet is not None:
            found["fleet"] = self.fleet.proc.pid
        return found


@contextlib.contextmanager
def running_stack(
    tmp: Path,
    plans: Sequence[ArmPlan],
    *,
    fleet: dict[str, Any] | None = None,
    extra_arms: Sequence[dict[str, Any]] = (),
    gateway: dict[str, Any] | None = None,
    joints: Sequence[str] | None = None,
    router_port: int | None = None,
    witness: Sequence[str] = (),
) -> Iterator[Stack]:
    """Start router, simulator, gateway (and, with ``fleet`` options, the fleet service).

    ``extra_arms`` are gateway arms without a simulated controller (hostile servers). The
    fleet service gets ``fleet`` as its config sections (``rules``, ``alertmanager``...).
    ``joints``: the arms whose joints this process counts; ``witness``: the arms a
    :class:`WitnessProcess` counts. Stops everything on the way out, also when starting
    failed halfway.
    """
    with contextlib.ExitStack() as stack:
        router = RouterProcess(router_port, wait=False)
        stack.callback(router.kill)
        sim = SimProcess([p.model for p in plans])
        stack.callback(sim.kill)
        stack.callback(sim.close_control)
        router.wait_ready()
        sim.wait_ready()
        ports = {p.id: arm["tcp_port"] for p, arm in zip(plans, sim.arms(), strict=True)}
        relays: dict[str, TcpRelay] = {}
        for plan in plans:
            if plan.relayed:
                relays[plan.id] = stack.enter_context(TcpRelay(ports[plan.id]))
                ports[plan.id] = relays[plan.id].port
        arms = [
            {"id": p.id, "port": ports[p.id], "cycle": p.cycle, "custom": p.custom} for p in plans
        ]
        gw = GatewayProcess(tmp, router=router.endpoint, arms=[*arms, *extra_arms], gateway=gateway)
        stack.callback(gw.kill)
        service: FleetProcess | None = None
        if fleet is not None:
            service = FleetProcess(tmp, router=router.endpoint, sections=fleet)
            stack.callback(service.kill)
        gw.wait_ready()
        if service is not None:
            service.wait_ready()
        session = open_client(router.endpoint, timeout_s=START_TIMEOUT_S)
        stack.callback(session.close)
        watch = StreamWatch(session, joints=joints)
        stack.callback(watch.close)
        alarms: AlarmWatcher | None = None
        if service is not None:
            alarms = AlarmWatcher(session)
            stack.callback(alarms.close)
        witnesses: WitnessProcess | None = None
        if witness:
            witnesses = WitnessProcess(router.endpoint, witness)
            stack.callback(witnesses.close)
            witnesses.wait_ready()
        yield Stack(
            tmp, list(plans), router, sim, gw, session, watch, service, alarms, relays, witnesses
        )


# --- process figures -------------------------------------------------------------------------


@contextlib.contextmanager
def hostile_gateway(
    tmp: Path, router: str, modes: Sequence[HostileMode], *, name: str
) -> Iterator[tuple[GatewayProcess, dict[HostileMode, HostileController], str]]:
    """A gateway of its own serving one good simulated arm and one hostile server per mode.

    Yields the gateway, the servers by mode (arm ``h-<mode>``) and the good arm's id.
    """
    good = f"{name}-ok"
    with contextlib.ExitStack() as stack:
        servers = {mode: stack.enter_context(HostileController(mode)) for mode in modes}
        sim = SimProcess(["RM65-B"])
        stack.callback(sim.kill)
        stack.callback(sim.close_control)
        sim.wait_ready()
        arms = [{"id": good, "port": sim.arms()[0]["tcp_port"], "cycle": 1}]
        arms += [{"id": f"h-{mode}", "port": server.port} for mode, server in servers.items()]
        gateway = GatewayProcess(tmp, router=router, arms=arms, name=name)
        stack.callback(gateway.kill)
        gateway.wait_ready()
        yield gateway, servers, good


# --- the journal -----------------------------------------------------------------------------


def journal_rows(path: Path) -> list[dict[str, Any]]:
    """Every transition row of a journal (read-only; the service may still hold it)."""
    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        rows = db.execute("SELECT seq, event FROM transitions ORDER BY seq").fetchall()
    return [{**json.loads(event), "seq": seq} for seq, event in rows]


def journal_bytes(path: Path) -> int:
    """The journal's size on disk: the file and its WAL."""
    return sum(p.stat().st_size for p in (path, Path(f"{path}-wal")) if p.exists())


def run_quietly(args: Sequence[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        list(args), cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False
    )

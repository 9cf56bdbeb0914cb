"""Alarm latency of the fleet service beside the Prometheus-rule path, and its CPU at N arms.

For each arm count N (``--arms 1,50``) these processes run on 127.0.0.1, started with
``subprocess`` before this script imports Zenoh:

    armada sim --arms N      simulated controllers, 5 ms push, fault injection on its
        |  UDP               control channel (``arm_err`` with a new code)
        v
    armada gateway           Zenoh client of the router; /metrics on a free port
        |  Zenoh                                    |  HTTP scrape every --prom-interval s
        v                                           v
    armada router  <-->  armada fleet          prometheus: rule ``armada_arm_error_code > 0``
        |                (client of the router)     evaluated every --prom-interval s
        v
    this script              Zenoh client: ``arm/*/errors`` and ``fleet/alarms/*/*``

The fleet service also sends its alerts to a local ``prometheus-alertmanager`` (no gossip,
a receiver that notifies no one), so that its CPU is that of a complete service
(``--no-alertmanager`` leaves it out).

Latency of one new error code, from the datagram that carries it:

* **t_send** (the first column): the simulator's send time of that datagram (its send log,
  ``harness.SendTimes``), found by the errors sample's ``seq`` (the gateway's count of the
  arm's datagrams) on the arms whose every datagram the gateway accepted (checked at the
  end of the case against ``armada_udp_datagrams_total``, the push stopped): what an
  operator waits for, from the controller's send to the event, socket queues included.
* **t0**: the gateway's receive stamp (``ts``) of the first ``arm/<id>/errors`` sample that
  carries the code (``errors`` is published at once on a change, so that sample comes from
  the first datagram with the code). Loopback transit and kernel-queue time before the
  gateway reads the datagram are not in it (the gateway benchmark shows both near 0 at 50
  arms).
* **fleet path**: until this script receives the ``raised`` event of that code's
  ``arm_error`` alarm on ``fleet/alarms/<arm>/arm_error`` (gateway -> router -> fleet
  service: decode, rules, journal commit, publish -> router -> here). Same clock.
* **rule path** (the baseline): until the alert of ``armada_arm_error_code > 0`` for the
  arm is active in Prometheus (``activeAt`` in ``/api/v1/alerts``, ``for: 0s``): the wait
  for the next scrape plus the wait for the next rule evaluation, on average about
  (scrape_interval + evaluation_interval) / 2, at worst their sum.

Phases, per N: a quiet window (``--cpu-seconds``) for the fleet service's CPU while N arms
stream and nothing happens; the fleet phase (``--samples`` injections, ``--rate`` per
second over random arms; each a new code, so each is a new alarm and the code it replaces
clears after ``clear_after``); the rule phase (``--rule-rounds`` rounds: every arm gets a
new code at a random moment within one scrape interval, both paths are timed, then every
arm is cleared and both paths are awaited until clear). A code that the next injection
replaced before any datagram carried it (a simulator starved of CPU) is not a sample; it
is counted apart from the events that never came.

    .venv/bin/python benchmarks/fleet_latency.py --arms 1,50

Not a test: it prints one line per measurement and a Markdown table (``--markdown FILE``).

**Bursts** (``--burst 50,200``): N arms report a new error in the same cycle (a site-wide
e-stop). No simulator, gateway or Prometheus: this script is the gateway (a Zenoh client
publishing each arm's ``errors``, ``status``, ``thermal`` and ``link`` once a second and its
liveliness token, payloads from :mod:`armada.contract.payloads`), and at the burst it puts N
``errors`` samples back to back, each with a new code and its own ``ts``. Latency: from
that ``ts`` to this script receiving the ``raised`` event (same clock). Then every arm is
cleared and the clears awaited. A first burst of every arm, not counted, declares the
alarm publishers (each (arm, kind) declares its advanced publisher on its first event,
about 0.5 ms each: a first burst of 200 never-alarmed arms costs some 100 ms more, printed
as ``warm-up``). ``--baseline-src DIR`` (a checkout of the code before a
change) runs a second fleet service from DIR beside this tree's, each with its own router
and journal, all started before Zenoh is imported; the rounds alternate between them
(``--burst-rounds`` each)::

    git archive HEAD~3 | tar -x -C /tmp/base   # plus the compiled modules, as ./dev setup
    .venv/bin/python benchmarks/fleet_latency.py --burst 50,200 --baseline-src /tmp/base

``--fleet-src DIR`` (not burst mode) runs the fleet service of that tree (a baseline: a
checkout before a change, its compiled modules built with this tree's interpreter,
``(cd DIR && $OLDPWD/.venv/bin/python -m armada.runtime.native build)``; it runs with DIR as
its working directory, so DIR's modules come first) and everything else from this one;
alternate runs with and without it, ``--console 0`` and ``--console N``, to put a change
beside its baseline on the same machine. ``--json FILE`` writes every result's
raw figures (each latency sample, ms) for such comparisons.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import random
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from harness import (
    HOST,
    STARTUP_TIMEOUT_S,
    Proc,
    Prometheus,
    SendTimes,
    Sim,
    alertmanager_command,
    arm_id,
    arm_index,
    cpu_seconds,
    free_ports,
    machine_pct,
    machine_ticks,
    percentile,
    prometheus_time,
    rss_mb,
    streaming_link,
)

_ARMADA = Path(sys.executable).with_name("armada")
_HOST = HOST
#: after the last injection of a phase, how long the events may still take
SETTLE_TIMEOUT_S = 10.0
FIRST_CODE = 0x7001
TARGET_P99_MS_AT_50 = 50.0
RULE_NAME = "ArmadaBenchArmErrorCode"


# --- processes ---------------------------------------------------------------------------


def gateway_toml(tcp_ports: list[int], udp_ports: list[int], router: str, metrics: int) -> str:
    lines = [
        "[gateway]",
        'id = "bench"',
        "[zenoh]",
        'mode = "client"',
        f'connect = ["{router}"]',
        "[metrics]",
        f'listen = "{_HOST}:{metrics}"',
    ]
    for index, (tcp_port, udp_port) in enumerate(zip(tcp_ports, udp_ports, strict=True)):
        lines += [
            "[[arms]]",
            f'id = "a{index + 1}"',
            f'host = "{_HOST}"',
            f"port = {tcp_port}",
            f"udp_port = {udp_port}",
        ]
    return "\n".join(lines) + "\n"


def fleet_toml(
    router: str, journal: Path, metrics: int, alertmanager: str | None, console: int | None = None
) -> str:
    lines = [
        "[fleet]",
        'id = "bench"',
        "[zenoh]",
        'mode = "client"',
        f'connect = ["{router}"]',
        "[journal]",
        f'path = "{journal}"',
        "[metrics]",
        f'listen = "{_HOST}:{metrics}"',
    ]
    if alertmanager:
        lines += ["[alertmanager]", f'url = "{alertmanager}"']
    if console is not None:  # --console N: the console on, N clients held open on it
        lines += ["[console]", "enabled = true", f'listen = "{_HOST}:{console}"']
    return "\n".join(lines) + "\n"


RULES_YML = f"""\
groups:
  - name: armada-bench
    rules:
      - alert: {RULE_NAME}
        expr: armada_arm_error_code > 0
"""


def active_since(prometheus: Prometheus) -> dict[str, float]:
    """``activeAt`` (Unix s) of the baseline rule's firing alert, per arm."""
    return {
        a["labels"]["arm"]: prometheus_time(a["activeAt"])
        for a in prometheus.alerts()
        if a["labels"].get("alertname") == RULE_NAME and a["state"] == "firing"
    }


# --- what this script sees on Zenoh ------------------------------------------------------


@dataclass
class Seen:
    """First sightings, keyed by (arm, code); callbacks only queue, one thread files them."""

    first_errors_ts: dict[tuple[str, int], float] = field(default_factory=dict)
    #: that sample's ``seq``: the gateway's count of the arm's datagrams, which pairs with
    #: the simulator's send log where the gateway read every datagram sent
    first_errors_seq: dict[tuple[str, int], int] = field(default_factory=dict)
    #: when this script received that first errors sample
    first_errors_rx: dict[tuple[str, int], float] = field(default_factory=dict)
    raised_at_rx: dict[tuple[str, int], float] = field(default_factory=dict)
    #: the engine's ``raised_at`` (its clock when it saw the code)
    engine_raised_at: dict[tuple[str, int], float] = field(default_factory=dict)
    cleared_at_rx: dict[tuple[str, int], float] = field(default_factory=dict)
    arms_streaming: set[str] = field(default_factory=set)


class Watcher:
    """A Zenoh client of the router: ``arm/*/errors`` and the fleet's alarm events."""

    def __init__(self, router: str) -> None:
        self._router = router
        self._inbox: queue.SimpleQueue[tuple[str, bytes, float] | None] = queue.SimpleQueue()
        self.seen = Seen()
        self.lock = threading.Lock()
        self.bad_payloads = 0
        self._thread = threading.Thread(target=self._file, name="watcher", daemon=True)

    @contextlib.contextmanager
    def running(self) -> Iterator[Watcher]:
        import zenoh

        from armada.contract import keys

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([self._router]))
        self._thread.start()
        session = zenoh.open(conf)
        try:
            subs = [
                session.declare_subscriber(keys.arm_selector("errors"), self._on_errors),
                session.declare_subscriber(keys.fleet_alarm_selector(), self._on_alarm),
            ]
            try:
                yield self
            finally:
                for sub in subs:
                    sub.undeclare()
        finally:
            session.close()
            self._inbox.put(None)
            self._thread.join(5)

    def _on_errors(self, sample: Any) -> None:
        self._inbox.put(("errors", sample.payload.to_bytes(), time.time()))

    def _on_alarm(self, sample: Any) -> None:
        self._inbox.put(("alarm", sample.payload.to_bytes(), time.time()))

    def _file(self) -> None:
        from pydantic import ValidationError

        from armada.contract import payloads

        while (item := self._inbox.get()) is not None:
            kind, body, rx = item
            try:
                if kind == "errors":
                    errors = payloads.Errors.decode(body)
                    with self.lock:
                        self.seen.arms_streaming.add(errors.arm)
                        for entry in errors.errors:
                            key = (errors.arm, entry.code)
                            if key not in self.seen.first_errors_ts:
                                self.seen.first_errors_ts[key] = errors.ts
                                self.seen.first_errors_seq[key] = errors.seq
                                self.seen.first_errors_rx[key] = rx
                    continue
                event = payloads.AlarmEvent.decode(body)
            except ValidationError:
                self.bad_payloads += 1
                continue
            if event.kind != "arm_error" or event.code is None:
                continue
            with self.lock:
                key = (event.arm, event.code)
                if event.state == "raised":
                    self.seen.raised_at_rx.setdefault(key, rx)
                    self.seen.engine_raised_at.setdefault(key, event.raised_at)
                elif event.state == "cleared":
                    self.seen.cleared_at_rx.setdefault(key, rx)

    def fleet_latency_s(self, key: tuple[str, int]) -> float | None:
        with self.lock:
            t0 = self.seen.first_errors_ts.get(key)
            t1 = self.seen.raised_at_rx.get(key)
        return None if t0 is None or t1 is None else t1 - t0

    def split_s(self, key: tuple[str, int]) -> tuple[float, float, float] | None:
        """(t0 -> errors sample here, t0 -> engine's raised_at, raised_at -> event here)."""
        with self.lock:
            t0 = self.seen.first_errors_ts.get(key)
            errors_rx = self.seen.first_errors_rx.get(key)
            raised = self.seen.engine_raised_at.get(key)
            rx = self.seen.raised_at_rx.get(key)
        if t0 is None or errors_rx is None or raised is None or rx is None:
            return None
        return errors_rx - t0, raised - t0, rx - raised

    def raised_rx(self, key: tuple[str, int]) -> float | None:
        with self.lock:
            return self.seen.raised_at_rx.get(key)

    def from_send_s(
        self, key: tuple[str, int], send_times: SendTimes, paired: set[int]
    ) -> float | None:
        """From the controller's send of the first datagram with the code to the raised
        event here (None: the arm is not paired, or the send is not in the log)."""
        with self.lock:
            seq = self.seen.first_errors_seq.get(key)
            rx = self.seen.raised_at_rx.get(key)
        arm = arm_index(key[0])
        if (
            seq is None
            or rx is None
            or arm not in paired
            or not 0 < seq <= len(send_times.arms[arm])
        ):
            return None
        return rx - send_times.arms[arm][seq - 1]

    def t0(self, key: tuple[str, int]) -> float | None:
        with self.lock:
            return self.seen.first_errors_ts.get(key)

    def streaming(self) -> int:
        with self.lock:
            return len(self.seen.arms_streaming)


# --- one arm count -----------------------------------------------------------------------


@dataclass(frozen=True)
class Reading:
    wall: float
    fleet_s: float
    gateway_s: float
    ours_s: float
    machine: tuple[float, float]
    #: benchmarks/console_clients.py (--console N), 0 without
    clients_s: float = 0.0

    def pct(self, before: Reading, name: str) -> float:
        """CPU of one of the fields since ``before``, in % of a core."""
        used_s: float = getattr(self, name) - getattr(before, name)
        return used_s / (self.wall - before.wall) * 100

    def machine_pct(self, before: Reading) -> float:
        return machine_pct(before.machine, self.machine)


@dataclass
class FleetPhase:
    ms: list[float]
    from_inject_ms: list[float]
    errors_ms: list[float]
    in_ms: list[float]
    out_ms: list[float]
    #: codes seen in arm/<id>/errors for which no raised event came
    missing: int
    #: codes replaced by the next one before a datagram carried them (a starved simulator)
    never_on_stream: int
    keys: list[tuple[str, int]] = field(default_factory=list)


@dataclass
class Result:
    arms: int
    fleet_ms: list[float]
    #: the fleet phase from the controller's send (the simulator's log, paired by seq)
    fleet_from_send_ms: list[float]
    #: arms whose every datagram the gateway read (their seq pairs with the send log)
    arms_paired: int
    fleet_from_inject_ms: list[float]
    #: the gateway's errors sample as this script (a peer of the fleet service) gets it
    fleet_errors_ms: list[float]
    #: the fleet path cut at the engine's raised_at: the way in, then journal + publish
    fleet_in_ms: list[float]
    fleet_out_ms: list[float]
    fleet_missing: int
    fleet_never_on_stream: int
    rule_ms: list[float]
    rule_fleet_ms: list[float]
    rule_missing: int
    cpu_quiet_pct: float
    cpu_busy_pct: float
    gateway_cpu_pct: float
    machine_pct: float
    machine_busy_pct: float
    #: CPU of processes this benchmark did not start, while alarming (a shared machine)
    others_busy_pct: float
    fleet_rss_mb: float
    #: benchmarks/console_clients.py's CPU while alarming (--console N; 0 without)
    clients_busy_pct: float = 0.0


def stats(values: Sequence[float]) -> tuple[float, float, float]:
    ordered = sorted(values)
    if not ordered:
        return float("nan"), float("nan"), float("nan")
    return percentile(ordered, 0.5), percentile(ordered, 0.99), ordered[-1]


class Case:
    """sim + router + gateway + fleet + Prometheus for N arms; ``close`` stops them all."""

    def __init__(self, arms: int, args: argparse.Namespace, workdir: Path) -> None:
        self.arms = arms
        self.args = args
        self.workdir = workdir / f"arms-{arms}"
        self.workdir.mkdir()
        self.procs: list[Proc] = []
        self.sim: Sim | None = None
        self.code = FIRST_CODE

    def start(self) -> tuple[str, Prometheus]:
        udp_ports = free_ports(socket.SOCK_DGRAM, self.arms)
        router_port, gateway_metrics, fleet_metrics, am_port = free_ports(socket.SOCK_STREAM, 4)
        self.gateway_metrics = gateway_metrics
        router = f"tcp/{_HOST}:{router_port}"
        alertmanager = None
        if self.args.alertmanager:
            command = alertmanager_command(self.workdir, am_port)
            self.procs.append(Proc("alertmanager", command, self.workdir / "alertmanager.log"))
            alertmanager = f"http://{_HOST}:{am_port}"
        self.sim = Sim(self.arms, self.args.model, self.workdir / "sim.log")
        self._start("router", ["router", "--listen", router], r"listen|Listen")
        gateway_config = self.workdir / "gateway.toml"
        gateway_config.write_text(
            gateway_toml(self.sim.tcp_ports, udp_ports, router, gateway_metrics)
        )
        self._start("gateway", ["gateway", "--config", str(gateway_config)], None)
        fleet_config = self.workdir / "fleet.toml"
        journal = self.workdir / "journal.sqlite3"
        console = free_ports(socket.SOCK_STREAM, 1)[0] if self.args.console else None
        fleet_config.write_text(fleet_toml(router, journal, fleet_metrics, alertmanager, console))
        fleet_command = ["fleet", "--config", str(fleet_config)]
        self._start("fleet", fleet_command, r"watching", src=self.args.fleet_src)
        if console is not None:  # benchmarks/console_clients.py: SSE + page polls, as pages do
            clients = Path(__file__).with_name("console_clients.py")
            url = f"http://{_HOST}:{console}"
            command = [sys.executable, str(clients), url, "--clients", str(self.args.console)]
            log = self.workdir / "console-clients.log"
            self.procs.append(Proc("console-clients", [*command, "--seconds", "86400"], log))
        prometheus = Prometheus(
            self.workdir,
            target=f"{_HOST}:{gateway_metrics}",
            interval_s=self.args.prom_interval,
            rules=RULES_YML,
        )
        self.procs.append(prometheus)
        prometheus.wait_ready()
        return router, prometheus

    def _start(
        self, name: str, command: list[str], ready: str | None, src: Path | None = None
    ) -> Proc:
        program = [str(_ARMADA)]
        if src is not None:  # --fleet-src: that tree's fleet service (its modules first)
            program = [sys.executable, "-m", _cli_module(src)]
        proc = Proc(
            name, [*program, "--log-level", "INFO", *command], self.workdir / f"{name}.log", cwd=src
        )
        self.procs.append(proc)
        if ready is not None:
            proc.wait_for_log(ready)
        return proc

    def proc(self, name: str) -> Proc:
        return next(p for p in self.procs if p.name == name)

    def close(self) -> None:
        for proc in reversed(self.procs):
            proc.stop()
        if self.sim is not None:
            self.sim.stop()

    def next_code(self) -> int:
        self.code += 1
        return self.code

    # -- phases --

    def measure(self, watcher: Watcher, prometheus: Prometheus) -> Result:
        assert self.sim is not None
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while watcher.streaming() < self.arms:
            for proc in self.procs:
                proc.check_alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"only {watcher.streaming()} of {self.arms} arms stream")
            time.sleep(0.2)
        time.sleep(self.args.warmup)  # let the fleet service settle (offline alarms clear)
        fleet_pid, gateway_pid = self.proc("fleet").pid, self.proc("gateway").pid
        ours = [os.getpid(), self.sim.pid, *(p.pid for p in self.procs)]
        clients = [p.pid for p in self.procs if p.name == "console-clients"]

        def reading() -> Reading:
            return Reading(
                wall=time.time(),
                fleet_s=cpu_seconds(fleet_pid),
                gateway_s=cpu_seconds(gateway_pid),
                ours_s=sum(cpu_seconds(pid) for pid in ours),
                machine=machine_ticks(),
                clients_s=sum(cpu_seconds(pid) for pid in clients),
            )

        start = reading()
        time.sleep(self.args.cpu_seconds)
        quiet = reading()
        fleet = self._fleet_phase(watcher)
        alarming = reading()
        rule_ms, rule_fleet_ms, rule_missing = self._rule_phase(watcher, prometheus)
        for proc in self.procs:
            proc.check_alive()
        send_times, paired = self._send_log()
        from_send = [watcher.from_send_s(key, send_times, paired) for key in fleet.keys]
        return Result(
            arms=self.arms,
            fleet_ms=fleet.ms,
            fleet_from_send_ms=[v * 1e3 for v in from_send if v is not None],
            arms_paired=len(paired),
            fleet_from_inject_ms=fleet.from_inject_ms,
            fleet_errors_ms=fleet.errors_ms,
            fleet_in_ms=fleet.in_ms,
            fleet_out_ms=fleet.out_ms,
            fleet_missing=fleet.missing,
            fleet_never_on_stream=fleet.never_on_stream,
            rule_ms=rule_ms,
            rule_fleet_ms=rule_fleet_ms,
            rule_missing=rule_missing,
            cpu_quiet_pct=quiet.pct(start, "fleet_s"),
            cpu_busy_pct=alarming.pct(quiet, "fleet_s"),
            gateway_cpu_pct=quiet.pct(start, "gateway_s"),
            machine_pct=quiet.machine_pct(start),
            machine_busy_pct=alarming.machine_pct(quiet),
            others_busy_pct=alarming.machine_pct(quiet) - alarming.pct(quiet, "ours_s"),
            fleet_rss_mb=rss_mb(fleet_pid),
            clients_busy_pct=alarming.pct(quiet, "clients_s"),
        )

    def _send_log(self) -> tuple[SendTimes, set[int]]:
        """The simulator's send times, and the arms whose every datagram the gateway
        accepted (``armada_udp_datagrams_total`` equal to the sends, once the push is
        stopped): on those, the gateway's ``seq`` n is the n-th datagram sent. Last in a
        case: the arms go silent."""
        assert self.sim is not None
        self.sim.stop_push()
        time.sleep(0.5)  # the last datagrams read
        sent = self.sim.sent()
        url = f"http://{_HOST}:{self.gateway_metrics}/metrics"
        with urllib.request.urlopen(url, timeout=10) as reply:
            text = reply.read().decode()
        accepted = {
            m[1]: float(m[2])
            for m in re.finditer(r'^armada_udp_datagrams_total\{arm="([^"]+)"\} (\S+)$', text, re.M)
        }
        paired = {i for i, n in enumerate(sent) if accepted.get(arm_id(i)) == n}
        return self.sim.send_times(self.workdir / "send-times.bin"), paired

    def _fleet_phase(self, watcher: Watcher) -> FleetPhase:
        """``--samples`` new codes at ``--rate`` per second on random arms."""
        assert self.sim is not None
        injected: list[tuple[tuple[str, int], float]] = []
        period_s = 1.0 / self.args.rate
        next_at = time.monotonic()
        for _ in range(self.args.samples):
            arm = random.randrange(self.arms)
            code = self.next_code()
            sent = time.time()
            self.sim.inject(arm, "arm_err", code=code)
            injected.append(((f"a{arm + 1}", code), sent))
            next_at += period_s * random.uniform(0.5, 1.5)
            time.sleep(max(0.0, next_at - time.monotonic()))
        self._settle(lambda: all(watcher.fleet_latency_s(k) is not None for k, _ in injected))
        self.sim.inject("all", "clear")
        latency = [watcher.fleet_latency_s(k) for k, _ in injected]
        found = [v * 1e3 for v in latency if v is not None]
        splits = [split for key, _ in injected if (split := watcher.split_s(key))]
        return FleetPhase(
            ms=found,
            from_inject_ms=[
                (rx - sent) * 1e3 for (key, sent) in injected if (rx := watcher.raised_rx(key))
            ],
            errors_ms=[errors * 1e3 for errors, _, _ in splits],
            in_ms=[way_in * 1e3 for _, way_in, _ in splits],
            out_ms=[way_out * 1e3 for _, _, way_out in splits],
            missing=sum(
                1 for key, _ in injected if watcher.t0(key) and watcher.raised_rx(key) is None
            ),
            never_on_stream=sum(1 for key, _ in injected if watcher.t0(key) is None),
            keys=[key for key, _ in injected],
        )

    def _rule_phase(
        self, watcher: Watcher, prometheus: Prometheus
    ) -> tuple[list[float], list[float], int]:
        """Rounds: every arm a new code within one scrape interval; both paths timed."""
        assert self.sim is not None
        rule_ms: list[float] = []
        fleet_ms: list[float] = []
        missing = 0
        interval_s = self.args.prom_interval
        for round_ in range(self.args.rule_rounds):
            self._settle(lambda: not active_since(prometheus), timeout_s=3 * interval_s + 10)
            offsets = sorted((random.uniform(0, interval_s), arm) for arm in range(self.arms))
            start = time.monotonic()
            keys: list[tuple[str, int]] = []
            for offset, arm in offsets:
                time.sleep(max(0.0, start + offset - time.monotonic()))
                code = self.next_code()
                self.sim.inject(arm, "arm_err", code=code)
                keys.append((f"a{arm + 1}", code))
            arm_names = {arm for arm, _ in keys}
            self._settle(
                lambda names=arm_names: names <= set(active_since(prometheus)),
                timeout_s=2 * interval_s + 10,
            )
            active = active_since(prometheus)
            for key in keys:
                t0 = watcher.t0(key)
                fleet = watcher.fleet_latency_s(key)
                if t0 is None or key[0] not in active or fleet is None:
                    missing += 1
                    continue
                rule_ms.append((active[key[0]] - t0) * 1e3)
                fleet_ms.append(fleet * 1e3)
            self.sim.inject("all", "clear")
            print(f"  arms {self.arms}: rule round {round_ + 1} done", file=sys.stderr)
        return rule_ms, fleet_ms, missing

    def _settle(self, done: Any, timeout_s: float = SETTLE_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            for proc in self.procs:
                proc.check_alive()
            time.sleep(0.1)


# --- bursts: N arms raise at once ----------------------------------------------------------

#: The burst mode's rules: clears come quickly, so rounds follow each other.
BURST_CLEAR_AFTER_S = 0.2
#: How often the synthetic gateway publishes every arm's keys (as the gateway: once a second).
BURST_HEARTBEAT_S = 1.0
BURST_HEARTBEAT_SLICES = 10
BURST_FIRST_CODE = 0x7101


@dataclass
class BurstVariant:
    """One fleet service (this tree's or the baseline's) with its own router and journal."""

    name: str
    router: str
    procs: list[Proc]
    ms: dict[int, list[float]] = field(default_factory=dict)
    missing: dict[int, int] = field(default_factory=dict)
    #: the fleet process's CPU (user + system) per burst, from its send to its clears
    cpu_ms: dict[int, list[float]] = field(default_factory=dict)
    #: ``ts`` to the engine's raised_at, per size (the rest is journal + publish + here)
    in_ms: dict[int, list[float]] = field(default_factory=dict)
    #: the fleet process's CPU over the counted rounds (heartbeats, captures and all)
    cpu_s: float = 0.0
    wall_s: float = 0.0

    @property
    def fleet_pid(self) -> int:
        return self.procs[1].pid


def _cli_module(src: Path) -> str:
    """The command's module in a source tree: one from before the tools moved (issue 20)
    has it at armada.cli."""
    return "armada.tools.cli" if (src / "armada" / "tools" / "cli.py").exists() else "armada.cli"


def start_burst_variant(name: str, src: Path, workdir: Path) -> BurstVariant:
    router_port, metrics_port = free_ports(socket.SOCK_STREAM, 2)
    router = f"tcp/{_HOST}:{router_port}"
    procs = [
        Proc(
            f"{name}-router",
            [str(_ARMADA), "router", "--listen", router],
            workdir / f"{name}-router.log",
        )
    ]
    procs[0].wait_for_log(r"listen|Listen")
    config = workdir / f"{name}-fleet.toml"
    toml = fleet_toml(router, workdir / f"{name}-journal.sqlite3", metrics_port, None)
    config.write_text(
        toml.replace('id = "bench"', f'id = "bench-{name}"')
        + f"[rules]\nclear_after = {BURST_CLEAR_AFTER_S}\n"
    )
    command = [sys.executable, "-m", _cli_module(src), "--log-level", "INFO"]
    fleet = Proc(
        f"{name}-fleet",
        [*command, "fleet", "--config", str(config)],
        workdir / f"{name}-fleet.log",
        cwd=src,
    )
    procs.append(fleet)
    fleet.wait_for_log("watching")
    return BurstVariant(name, router, procs)


class BurstGateway:
    """The gateway's low-rate output for N arms on one router, and the alarms coming back."""

    def __init__(self, session: Any, arms: list[str]) -> None:
        import zenoh

        from armada.contract import keys

        self.session = session
        self.arms = arms
        self.lock = threading.Lock()
        self.errors: dict[str, list[int]] = {arm: [] for arm in arms}
        self.sent_ts: dict[tuple[str, int], float] = {}
        self.raised_rx: dict[tuple[str, int], float] = {}
        #: the engine's raised_at: when the service's rules saw the sample (the way in ends)
        self.raised_at: dict[tuple[str, int], float] = {}
        self.cleared: set[tuple[str, int]] = set()
        self._seq = 0
        self._stop = threading.Event()
        self._publishers = {
            (arm, name): session.declare_publisher(
                keys.arm_key(arm, name),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for arm in arms
            for name in keys.EVENT_KEYS
        }
        self._tokens = [session.liveliness().declare_token(keys.alive_key(a)) for a in arms]
        self._subscriber = session.declare_subscriber(keys.fleet_alarm_selector(), self._on_alarm)
        self._thread = threading.Thread(target=self._heartbeat, name="burst-gw", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._subscriber.undeclare()
        for token in self._tokens:
            token.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()

    def _on_alarm(self, sample: Any) -> None:
        from armada.contract import payloads

        rx = time.time()
        event = payloads.AlarmEvent.decode(sample.payload.to_bytes())
        if event.kind != "arm_error" or event.code is None:
            return
        with self.lock:
            key = (event.arm, event.code)
            if event.state == "raised":
                self.raised_rx.setdefault(key, rx)
                self.raised_at.setdefault(key, event.raised_at)
            elif event.state == "cleared":
                self.cleared.add(key)

    def put(self, arm: str, name: Any) -> float:
        """Publish one key of one arm now; its ``ts``."""
        from armada.contract import payloads
        from armada.contract.protocol.codes import system_error

        with self.lock:
            self._seq += 1
            seq = self._seq
            codes = list(self.errors[arm])
        ts = time.time()
        body: Any
        if name == "errors":
            entries = [
                payloads.ErrorEntry(
                    source="arm", code=c, hex=system_error("arm", c).hex, text="bench"
                )
                for c in codes
            ]
            body = payloads.Errors(arm=arm, ts=ts, seq=seq, ok=not entries, errors=entries)
        elif name == "status":
            body = payloads.Status(arm=arm, ts=ts, seq=seq, status="idle")
        elif name == "thermal":
            body = payloads.Thermal(arm=arm, ts=ts, seq=seq, temperature_c=[35.0] * 6)
        else:
            body = streaming_link(payloads, arm, ts, seq)
        self._publishers[(arm, name)].put(body.encode())
        return ts

    def _heartbeat(self) -> None:
        from armada.contract import keys

        # as the gateway does (gateway/app.py PERIODIC_SLICES): each arm once a second, a
        # tenth of the arms every 0.1 s. All 200 arms' 800 samples at once (an earlier
        # version) made a wave that a burst met or missed depending on its phase: the two
        # trees of an A/A run differed by 60 ms at the median.
        tick = 0
        while not self._stop.wait(BURST_HEARTBEAT_S / BURST_HEARTBEAT_SLICES):
            for arm in self.arms[tick % BURST_HEARTBEAT_SLICES :: BURST_HEARTBEAT_SLICES]:
                for name in keys.EVENT_KEYS:
                    self.put(arm, name)
            tick += 1

    def burst(self, arms: list[str], code: int) -> list[tuple[str, int]]:
        """These arms report ``code`` now, back to back (one datagram cycle)."""
        with self.lock:
            for arm in arms:
                self.errors[arm] = [code]
        sent = []
        for arm in arms:
            ts = self.put(arm, "errors")
            with self.lock:
                self.sent_ts[(arm, code)] = ts
            sent.append((arm, code))
        return sent

    def clear(self, arms: list[str]) -> None:
        with self.lock:
            for arm in arms:
                self.errors[arm] = []
        for arm in arms:
            self.put(arm, "errors")

    def latency_ms(self, key: tuple[str, int]) -> float | None:
        with self.lock:
            rx = self.raised_rx.get(key)
            return None if rx is None else (rx - self.sent_ts[key]) * 1e3

    def way_in_ms(self, key: tuple[str, int]) -> float | None:
        """``ts`` to the engine's ``raised_at`` (the samples' way in and the rules)."""
        with self.lock:
            at = self.raised_at.get(key)
            return None if at is None else (at - self.sent_ts[key]) * 1e3


def _wait(done: Any, timeout_s: float, procs: list[Proc]) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done():
        for proc in procs:
            proc.check_alive()
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def run_bursts(args: argparse.Namespace) -> int:
    """``--burst``: the variants started first (no fork after Zenoh), rounds alternated."""
    sizes: list[int] = args.burst
    workdir = Path(tempfile.mkdtemp(prefix="armada-fleet-burst-"))
    here = Path(__file__).resolve().parents[1]
    sources = [("after", here)]
    if args.baseline_src:
        sources.insert(0, ("before", args.baseline_src.resolve()))
    variants: list[BurstVariant] = []
    try:
        for name, src in sources:
            variants.append(start_burst_variant(name, src, workdir))
        started, load_before = machine_ticks(), os.getloadavg()[0]
        _burst_rounds(variants, sizes, args)
        print(
            f"machine {machine_pct(started, machine_ticks()):.0f}% of "
            f"{100 * (os.cpu_count() or 1)} busy during the bursts (everything on it); "
            f"load average {load_before:.1f} -> {os.getloadavg()[0]:.1f}",
            flush=True,
        )
    finally:
        for variant in variants:
            for proc in reversed(variant.procs):
                proc.stop()
        if args.keep_logs:
            print(f"logs in {workdir}", file=sys.stderr)
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    table = burst_markdown(variants, sizes, args)
    print()
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    return 0


def _burst_rounds(variants: list[BurstVariant], sizes: list[int], args: argparse.Namespace) -> None:
    import zenoh

    arms = [f"a{n + 1}" for n in range(max(sizes))]
    code = BURST_FIRST_CODE
    with contextlib.ExitStack() as stack:
        gateways = {}
        for variant in variants:
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("connect/endpoints", json.dumps([variant.router]))
            session = stack.enter_context(zenoh.open(conf))
            gateway = BurstGateway(session, arms)
            stack.callback(gateway.close)
            gateways[variant.name] = gateway
        time.sleep(args.warmup)  # every arm known, nothing offline
        for variant in variants:  # each (arm, kind) publisher is declared on its first event
            code += 1
            _one_burst(variant, gateways[variant.name], arms, code)
            print(
                f"warm-up burst {len(arms)} {variant.name}: "
                + _stats_text(variant.ms.pop(len(arms))),
                flush=True,
            )
            variant.missing.clear()
            time.sleep(1.0)
        started = {v.name: (cpu_seconds(v.fleet_pid), time.monotonic()) for v in variants}
        for size in sizes:
            for round_ in range(args.burst_rounds):
                order = variants if round_ % 2 == 0 else variants[::-1]
                for variant in order:
                    code += 1
                    _one_burst(variant, gateways[variant.name], arms[:size], code)
                    print(
                        f"burst {size:3d} round {round_ + 1} {variant.name:6s}: "
                        + _stats_text(variant.ms[size][-size:]),
                        flush=True,
                    )
                    time.sleep(1.0)  # the clears' commits done: the next burst from quiet
        for variant in variants:
            cpu_start, wall_start = started[variant.name]
            variant.cpu_s = cpu_seconds(variant.fleet_pid) - cpu_start
            variant.wall_s = time.monotonic() - wall_start


def _one_burst(variant: BurstVariant, gateway: BurstGateway, arms: list[str], code: int) -> None:
    cpu_before = cpu_seconds(variant.fleet_pid)
    sent = gateway.burst(arms, code)
    _wait(lambda: all(gateway.latency_ms(k) is not None for k in sent), 30, variant.procs)
    found = [ms for k in sent if (ms := gateway.latency_ms(k)) is not None]
    way_in = [ms for k in sent if (ms := gateway.way_in_ms(k)) is not None]
    variant.in_ms.setdefault(len(arms), []).extend(way_in)
    variant.ms.setdefault(len(arms), []).extend(found)
    variant.missing[len(arms)] = variant.missing.get(len(arms), 0) + len(sent) - len(found)
    gateway.clear(arms)
    _wait(lambda: all(k in gateway.cleared for k in sent), 30, variant.procs)
    cpu_ms = (cpu_seconds(variant.fleet_pid) - cpu_before) * 1e3
    variant.cpu_ms.setdefault(len(arms), []).append(cpu_ms)


def _stats_text(values: list[float]) -> str:
    p50, p99, top = stats(values)
    return f"n {len(values)}  p50 {p50:6.1f} ms  p99 {p99:6.1f} ms  max {top:6.1f} ms"


def burst_markdown(variants: list[BurstVariant], sizes: list[int], args: argparse.Namespace) -> str:
    out = [
        "| burst (arms raising at once) | code | alarms | p50 | p99 | max | missing "
        "| way in p50 / p99 | fleet CPU per burst (median) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for size in sizes:
        for variant in variants:
            values = variant.ms.get(size, [])
            p50, p99, top = stats(values)
            cpu = sorted(variant.cpu_ms.get(size, [])) or [math.nan]
            in50, in99, _ = stats(variant.in_ms.get(size, []))
            out.append(
                f"| {size} | {variant.name} | {len(values)} | {p50:.1f} ms | {p99:.1f} ms "
                f"| {top:.1f} ms | {variant.missing.get(size, 0)} | {in50:.1f} / {in99:.1f} ms "
                f"| {cpu[len(cpu) // 2]:.0f} ms |"
            )
    out.append(
        f"\n{args.burst_rounds} bursts per size and code, alternated; errors sample ts to "
        "the raised event (way in: to the engine's raised_at, the samples' way to the rules; "
        f"the rest is the journal's commit and the publication); {os.cpu_count()} CPUs; Python "
        f"{sys.version.split()[0]}. Fleet CPU: "
        "the service's user + system time from a burst's send to its clears (the heartbeats "
        "of every arm in that time included). Over the counted rounds: "
        + "; ".join(
            f"{v.name} {100 * v.cpu_s / v.wall_s:.1f} % of a core" for v in variants if v.wall_s
        )
    )
    return "\n".join(out) + "\n"


# --- the report --------------------------------------------------------------------------


def lines(result: Result) -> list[str]:
    f50, f99, fmax = stats(result.fleet_ms)
    i50, i99, _ = stats(result.fleet_from_inject_ms)
    in50, in99, _ = stats(result.fleet_in_ms)
    out50, out99, _ = stats(result.fleet_out_ms)
    r50, r99, rmax = stats(result.rule_ms)
    s50, s99, smax = stats(result.fleet_from_send_ms)
    return [
        f"arms {result.arms:3d}  from the controller's send: n {len(result.fleet_from_send_ms)}"
        f" ({result.arms_paired} of {result.arms} arms paired)  p50 {s50:6.1f} ms  p99 "
        f"{s99:6.1f} ms  max {smax:6.1f} ms",
        f"arms {result.arms:3d}  fleet path: n {len(result.fleet_ms)} (missing "
        f"{result.fleet_missing}; {result.fleet_never_on_stream} codes never on the stream)  "
        f"p50 {f50:6.1f} ms  "
        f"p99 {f99:6.1f} ms  max {fmax:6.1f} ms"
        f"  (in {in50:.1f}/{in99:.1f}, out {out50:.1f}/{out99:.1f}; from the injection "
        f"request {i50:.1f}/{i99:.1f}; machine {result.machine_busy_pct:.0f}%, of which "
        f"{result.others_busy_pct:.0f}% not ours)",
        f"arms {result.arms:3d}  rule path:  n {len(result.rule_ms)} (missing "
        f"{result.rule_missing})  p50 {r50 / 1e3:6.2f} s  p99 {r99 / 1e3:6.2f} s  max "
        f"{rmax / 1e3:6.2f} s",
        f"arms {result.arms:3d}  fleet CPU {result.cpu_quiet_pct:5.1f}% of a core quiet, "
        f"{result.cpu_busy_pct:5.1f}% while alarming; RSS {result.fleet_rss_mb:.0f} MB; "
        f"gateway {result.gateway_cpu_pct:5.1f}%; machine {result.machine_pct:5.1f}% of "
        f"{100 * (os.cpu_count() or 1)}; console clients {result.clients_busy_pct:.1f}% "
        "while alarming",
    ]


def markdown(results: list[Result], args: argparse.Namespace) -> str:
    out = [
        "| path | arms | samples | p50 | p99 | max |",
        "|---|---:|---:|---:|---:|---:|",
    ]

    def row(name: str, arms: int, values: list[float], unit_ms: float, unit: str) -> str:
        p50, p99, top = (v / unit_ms for v in stats(values))
        digits = 1 if unit == "ms" else 2
        return (
            f"| {name} | {arms} | {len(values)} | {p50:.{digits}f} {unit} "
            f"| {p99:.{digits}f} {unit} | {top:.{digits}f} {unit} |"
        )

    interval = f"{args.prom_interval:g}"
    for r in results:
        out += [
            row(
                f"fleet service: controller's send to alarm event ({r.arms_paired} arms paired)",
                r.arms,
                r.fleet_from_send_ms,
                1,
                "ms",
            ),
            row("fleet service: datagram to alarm event", r.arms, r.fleet_ms, 1, "ms"),
            row("... datagram to the engine's raised_at", r.arms, r.fleet_in_ms, 1, "ms"),
            row(
                "... (datagram to the errors sample at another client)",
                r.arms,
                r.fleet_errors_ms,
                1,
                "ms",
            ),
            row("... raised_at to the event (journal + publish)", r.arms, r.fleet_out_ms, 1, "ms"),
            row(
                f"Prometheus rule ({interval} s scrape, {interval} s eval)",
                r.arms,
                r.rule_ms,
                1e3,
                "s",
            ),
        ]
    out += [
        "",
        "| arms | rule p50 / fleet p50 (same injections) | fleet CPU quiet (% of a core) "
        "| fleet CPU alarming | gateway CPU | machine quiet / alarming (of 200) "
        "| not ours, alarming | events missed / codes never on the stream |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        same_fleet = stats(r.rule_fleet_ms)[0]
        ratio = stats(r.rule_ms)[0] / same_fleet if same_fleet else float("nan")
        out.append(
            f"| {r.arms} | {ratio:.0f}x | {r.cpu_quiet_pct:.1f} | {r.cpu_busy_pct:.1f} "
            f"| {r.gateway_cpu_pct:.0f} | {r.machine_pct:.0f} / {r.machine_busy_pct:.0f} "
            f"| {r.others_busy_pct:.0f} | {r.fleet_missing} / {r.fleet_never_on_stream} |"
        )
    out.append(
        f"\nfleet phase {args.samples} injections at {args.rate:g}/s; rule phase "
        f"{args.rule_rounds} rounds, scrape and evaluation every {interval} s; "
        f"quiet CPU window {args.cpu_seconds:g} s; model {args.model}; "
        f"{os.cpu_count()} CPUs; Python {sys.version.split()[0]}; console clients "
        f"{args.console}; fleet service from "
        f"{args.fleet_src if args.fleet_src else 'this tree'}"
    )
    return "\n".join(out) + "\n"


def parse_arms(text: str) -> list[int]:
    return [int(part) for part in text.split(",") if part.strip()]


def run_case(arms: int, args: argparse.Namespace, workdir: Path) -> Result:
    """One arm count, in this process: every child starts before Zenoh is imported."""
    case = Case(arms, args, workdir)
    try:
        router, prometheus = case.start()
        with Watcher(router).running() as watcher:
            return case.measure(watcher, prometheus)
    finally:
        case.close()


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--arms", type=parse_arms, default=[1, 50], metavar="N,N,...")
    parser.add_argument("--samples", type=int, default=300, help="injections of the fleet phase")
    parser.add_argument("--rate", type=float, default=10.0, help="injections per second")
    parser.add_argument("--rule-rounds", type=int, default=2, help="rounds of the rule phase")
    parser.add_argument(
        "--prom-interval",
        type=float,
        default=15.0,
        help="Prometheus scrape and evaluation interval, s (default: %(default)s, as in "
        "Debian's /etc/prometheus/prometheus.yml)",
    )
    parser.add_argument("--cpu-seconds", type=float, default=10.0, help="quiet CPU window")
    parser.add_argument("--warmup", type=float, default=4.0, help="seconds before measuring")
    parser.add_argument("--model", default="RM75-6F", help="simulated arm model")
    parser.add_argument(
        "--no-alertmanager",
        dest="alertmanager",
        action="store_false",
        help="run the fleet service without [alertmanager] (default: with a local one)",
    )
    parser.add_argument(
        "--burst",
        type=parse_arms,
        metavar="N,N,...",
        help="burst mode: N arms raise at once (no simulator, gateway or Prometheus)",
    )
    parser.add_argument("--burst-rounds", type=int, default=4, help="bursts per size and code")
    parser.add_argument(
        "--baseline-src",
        type=Path,
        metavar="DIR",
        help="burst mode: also run the fleet service of this source tree, alternated",
    )
    parser.add_argument(
        "--console", type=int, default=0, metavar="N", help="the console on, N clients open"
    )
    parser.add_argument(
        "--fleet-src",
        type=Path,
        metavar="DIR",
        help="run the fleet service of this source tree (a baseline), the rest from this one",
    )
    parser.add_argument("--markdown", type=Path, metavar="FILE", help="also write the table")
    parser.add_argument(
        "--json", type=Path, metavar="FILE", help="also write every result's figures (JSON)"
    )
    parser.add_argument("--keep-logs", action="store_true", help="keep the per-process logs")
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--one-case", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.fleet_src is not None:
        args.fleet_src = args.fleet_src.resolve()
        if not (args.fleet_src / "fleet" / "service.py").is_file():
            parser.error(f"--fleet-src {args.fleet_src}: not a source tree (no fleet/service.py)")
    if args.burst:
        return run_bursts(args)
    if args.one_case:  # the child of the loop below: one arm count, its result as JSON
        result = run_case(args.arms[0], args, args.workdir)
        print(json.dumps(asdict(result)), flush=True)
        return 0
    results: list[Result] = []
    workdir = Path(tempfile.mkdtemp(prefix="armada-fleet-bench-"))
    try:
        for arms in args.arms:
            command = [sys.executable, str(Path(__file__).resolve()), *_without_arms(argv)]
            command += ["--arms", str(arms), "--one-case", "--workdir", str(workdir)]
            child = subprocess.run(command, stdout=subprocess.PIPE, text=True, check=True)
            result = Result(**json.loads(child.stdout.strip().splitlines()[-1]))
            results.append(result)
            for line in lines(result):
                print(line, flush=True)
    finally:
        if args.keep_logs:
            print(f"logs in {workdir}", file=sys.stderr)
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    table = markdown(results, args)
    print()
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in results]))
    return 0


def _without_arms(argv: list[str]) -> list[str]:
    """``argv`` without ``--arms X`` / ``--arms=X`` and ``--markdown FILE``."""
    out: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
            continue
        if arg in ("--arms", "--markdown", "--json"):
            skip = True
            continue
        if arg.startswith(("--arms=", "--markdown=", "--json=")):
            continue
        out.append(arg)
    return out


if __name__ == "__main__":
    sys.exit(main())

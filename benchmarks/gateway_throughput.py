"""The sweep: N simulated arms into one gateway, beside the floor, in the same run.

For each arm count (``--arms 1,10,50,100,200``) and each target (``--targets``) three
role processes run on 127.0.0.1 (see harness.py), then stop:

    sender.py            N simulated controllers, 5 ms push; exact send counters
        | UDP
        v
    floor.py             the floor (harness.FLOOR_DEFINITION), or
    gateway_run.py       the gateway: every key (``gateway-all``: a subscriber on every
        | Zenoh tcp      key), or only joints subscribed (``gateway-joints``)
        v
    subscriber.py        latency and seq gaps of ``arm/*/joints`` (+ ``arm/**`` for -all)

Over a steady window of ``--seconds`` after ``--warmup``: CPU of the target per datagram
it processed (its own counters, read over stdin), latency p50/p99/p999/max from the
controller's send to the subscriber's callback (harness.py, "End to end"; the latency from
the target's read to the callback beside it), peak RSS, the kernel receive queue, and
the CPU of the other roles and of the whole machine. Then the push stops, the socket
queues drain, and the loss of the whole run is ``1 - received / sent`` (a late datagram
is not lost). ``--scrape-every S`` scrapes the gateway's ``/metrics`` from this process
meanwhile.

    .venv/bin/python benchmarks/gateway_throughput.py --arms 1,10,50,100,200 \
        --json /tmp/sweep.json --plot docs/benchmarks-sweep.png --doc docs/benchmarks.md

Progress goes to stderr as the sweep runs; the tables to stdout (and into ``--doc``
between its ``<!-- sweep:begin -->`` and ``<!-- sweep:end -->`` markers).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import socket
import statistics
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import get_args

from harness import (
    FLOOR_DEFINITION,
    PYTHON,
    STARTUP_TIMEOUT_S,
    Child,
    Proc,
    Samples,
    Sim,
    UdpQueues,
    cpu_seconds,
    free_ports,
    latency_summary,
    load_average,
    lost,
    machine_pct,
    machine_ticks,
    markdown_table,
    parse_int_list,
    percentile,
    rss_mb,
    share,
    tcp_endpoint,
    udp_queues,
)

from gateway.eventloop import EventLoopChoice

__all__ = ["Sim", "cpu_seconds", "free_ports", "machine_ticks", "percentile", "rss_mb"]

#: ``gateway-joints-nohistory``: as ``gateway-joints`` with ``[history] enabled = false``
#: (the history's cost: alternate the two, e.g. ``--targets gateway-joints,
#: gateway-joints-nohistory,gateway-joints,gateway-joints-nohistory --warmup 32``, so that
#: the history is full, 30 s, before the window).
#: ``gateway-joints-shared`` / ``gateway-all-shared``: as ``gateway-joints`` /
#: ``gateway-all`` with every arm on one ``udp_port`` (one socket, the arms told apart by
#: the port their controller sends from, ``[[arms]] source_port``); alternate them with
#: the socket-per-arm targets (issue 24, "One socket for many arms").
TARGETS = (
    "floor",
    "gateway-all",
    "gateway-joints",
    "gateway-express",
    "gateway-joints-nohistory",
    "gateway-joints-shared",
    "gateway-all-shared",
)
DEFAULT_TARGETS = "floor,gateway-all,gateway-joints"
ARMADA = Path(PYTHON).with_name("armada")
#: ``--doc`` replaces what is between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``,
#: NAME from ``--doc-section`` (``sweep``: the arms in phase; ``sweep-spread``: spread).
DOC_SECTION = "sweep"


@dataclass
class Result:
    target: str
    arms: int
    sent: int
    received: int
    kernel_drops: int
    sub_samples: int
    sub_expected: int
    window_sent: int
    window_datagrams: int
    cpu_us: float
    cpu_target_pct: float
    cpu_sim_pct: float
    cpu_sub_pct: float
    machine_pct: float
    p50_ms: float
    p99_ms: float
    p999_ms: float
    max_ms: float
    rss_mb: float
    rx_queue_peak_kb: float
    load_1m: float
    #: from the controller's send to the subscriber's callback (nan: not paired, loss > 0)
    e2e_p50_ms: float = math.nan
    e2e_p99_ms: float = math.nan
    e2e_p999_ms: float = math.nan
    e2e_max_ms: float = math.nan
    #: arms whose send -> callback latency is in those figures (every datagram read)
    e2e_arms: int = -1
    #: telemetry puts per key in the window (the gateway's ``ArmPublisher.puts``)
    puts: dict[str, int] | None = None
    #: ``peer`` (the subscriber connected to the target) or ``router`` (both clients of
    #: ``armada router``), and the router's CPU then
    zenoh: str = "peer"
    cpu_router_pct: float = math.nan
    #: the round of the sweep (targets alternate within each round; ratios are per round)
    round: int = 1

    @property
    def loss(self) -> float:
        return lost(self.received, self.sent)

    @property
    def sub_loss(self) -> float:
        return lost(self.sub_samples, self.sub_expected)

    @property
    def keep_up(self) -> float:
        """Datagrams processed / sent in the window (under 1: falling behind)."""
        return share(self.window_datagrams, self.window_sent)

    def line(self) -> str:
        return (
            f"{self.target:15s} {self.zenoh:6s} {self.arms:4d} arms: loss {self.loss:7.3%} "
            f"(kernel drops {self.kernel_drops}), subscriber loss {self.sub_loss:7.3%}, "
            f"CPU {self.cpu_us:6.1f} us/datagram ({self.cpu_target_pct:3.0f}% of a core), "
            f"keep-up {self.keep_up:6.1%}, send->callback p50/p99/p999 {self.e2e_p50_ms:.2f}/"
            f"{self.e2e_p99_ms:.2f}/{self.e2e_p999_ms:.2f} ms, read->callback p50/p99 "
            f"{self.p50_ms:.2f}/{self.p99_ms:.2f} ms, RSS {self.rss_mb:.0f} MB, "
            f"machine {self.machine_pct:.0f}%" + (f", puts {self.puts}" if self.puts else "")
        )


@dataclass
class Reading:
    wall: float
    sent: int
    received: int
    puts: dict[str, int]
    cpu_target_s: float
    cpu_sim_s: float
    cpu_sub_s: float
    cpu_router_s: float
    machine: tuple[float, float]


class Case:
    """One target fed by N simulated arms; ``running`` stops every process it started."""

    def __init__(  # noqa: PLR0917
        self,
        target: str,
        arms: int,
        args: argparse.Namespace,
        workdir: Path,
        zenoh: str = "peer",
        round_: int = 1,
    ) -> None:
        self.target = target
        self.round = round_
        self.zenoh_mode = zenoh
        self.arms = arms
        self.args = args
        self.workdir = workdir
        #: every arm on one port for the ``-shared`` targets
        self.shared = target.endswith("-shared")
        self.udp_ports = free_ports(socket.SOCK_DGRAM, 1 if self.shared else arms)
        self.zenoh = tcp_endpoint(free_ports(socket.SOCK_STREAM, 1)[0])
        self.sim: Sim | None = None
        self.children: list[Child] = []
        self.metrics_port: int | None = None
        self.router: Proc | None = None

    def _log(self, role: str) -> Path:
        name = f"{self.target}-{self.arms}-{self.zenoh_mode}-{self.round}-{role}.log"
        return self.workdir / name

    def start(self) -> None:
        self.sim = Sim(self.arms, self.args.model, self._log("sender"), self.args.phases)
        ports = ["--tcp-ports", ",".join(map(str, self.sim.tcp_ports))]
        udp_ports = self.udp_ports * self.arms if self.shared else self.udp_ports
        ports += ["--udp-ports", ",".join(map(str, udp_ports))]
        if self.shared:
            ports += ["--source-ports", ",".join(map(str, self.sim.udp_source_ports))]
        routed = self.zenoh_mode == "router"
        if routed:
            self.router = start_router(self.zenoh, self._log("router"))
        where = ["--router" if routed else "--listen", self.zenoh]
        if self.target == "floor":
            target = Child.role("floor", *where, *ports, log=self._log("target"))
        else:
            express = ["--express"] if self.target == "gateway-express" else []
            if self.target == "gateway-joints-nohistory":
                express.append("--no-history")
            target = Child.role(
                "gateway_run",
                *where,
                *ports,
                *express,
                "--event-loop",
                self.args.event_loop,
                log=self._log("target"),
            )
        self.children.append(target)
        self.metrics_port = target.reply(STARTUP_TIMEOUT_S).get("metrics_port")
        which = "all" if self.target.startswith("gateway-all") else "joints"
        subscriber = Child.role(
            "subscriber",
            "--connect",
            self.zenoh,
            "--keys",
            which,
            *(["--client"] if routed else []),
            log=self._log("subscriber"),
        )
        self.children.append(subscriber)
        subscriber.reply(STARTUP_TIMEOUT_S)
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while subscriber.ask("arms")["arms"] < self.arms:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.target}: not every arm reached the subscriber")
            time.sleep(0.2)

    @property
    def target_child(self) -> Child:
        return self.children[0]

    @property
    def subscriber(self) -> Child:
        return self.children[1]

    def read(self) -> Reading:
        assert self.sim is not None
        counts = self.target_child.ask("counts")
        return Reading(
            wall=time.time(),
            sent=sum(self.sim.sent()),
            received=int(counts["received"]),
            puts=dict(counts.get("puts", {})),
            cpu_target_s=cpu_seconds(self.target_child.pid),
            cpu_sim_s=cpu_seconds(self.sim.pid),
            cpu_sub_s=cpu_seconds(self.subscriber.pid),
            cpu_router_s=cpu_seconds(self.router.pid) if self.router else math.nan,
            machine=machine_ticks(),
        )

    def measure(self) -> Result:
        assert self.sim is not None
        args = self.args
        ports = set(self.udp_ports)
        time.sleep(args.warmup)
        before = self.read()
        self.subscriber.ask("mark")
        rx_peak, rss_peak = 0, 0.0
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            time.sleep(0.25)
            rx_peak = max(rx_peak, udp_queues(ports).rx_queue_bytes)
            rss_peak = max(rss_peak, rss_mb(self.target_child.pid))
        after = self.read()
        window = self.subscriber.ask("report")
        samples_path = self._log("samples").with_suffix(".bin")
        count = int(self.subscriber.ask(f"dump {samples_path}", 60)["samples"])
        self.sim.stop_push()
        self._drain(ports)
        sent_per_arm = self.sim.sent()
        sent = sum(sent_per_arm)
        counts = self.target_child.ask("counts")
        received = int(counts["received"])
        time.sleep(0.5)  # the last samples on their way to the subscriber
        final = self.subscriber.ask("report")
        queues: UdpQueues = udp_queues(ports)
        # an arm whose every datagram was read, in order: its seq pairs with its send
        whole = {
            arm
            for arm, (got, out) in enumerate(zip(counts["per_arm"], sent_per_arm, strict=True))
            if got == out
        }
        end_to_end = {"p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan}
        if whole:
            send_times = self.sim.send_times(self._log("sent").with_suffix(".bin"))
            samples = Samples.read(samples_path, count)
            end_to_end = latency_summary(send_times.end_to_end(samples, whole))
        wall_s = after.wall - before.wall
        processed = after.received - before.received
        cpu_target = after.cpu_target_s - before.cpu_target_s
        latency = window["latency_ms"]
        return Result(
            target=self.target,
            arms=self.arms,
            sent=sent,
            received=received,
            kernel_drops=queues.drops,
            sub_samples=int(final["samples"]),
            sub_expected=int(final["seq_span"]),
            window_sent=after.sent - before.sent,
            window_datagrams=processed,
            cpu_us=cpu_target / max(processed, 1) * 1e6,
            cpu_target_pct=cpu_target / wall_s * 100,
            cpu_sim_pct=(after.cpu_sim_s - before.cpu_sim_s) / wall_s * 100,
            cpu_sub_pct=(after.cpu_sub_s - before.cpu_sub_s) / wall_s * 100,
            machine_pct=machine_pct(before.machine, after.machine),
            p50_ms=latency["p50"],
            p99_ms=latency["p99"],
            p999_ms=latency["p999"],
            max_ms=latency["max"],
            rss_mb=max(rss_peak, rss_mb(self.target_child.pid)),
            rx_queue_peak_kb=rx_peak / 1024,
            load_1m=load_average()[0],
            e2e_p50_ms=end_to_end["p50"],
            e2e_p99_ms=end_to_end["p99"],
            e2e_p999_ms=end_to_end["p999"],
            e2e_max_ms=end_to_end["max"],
            e2e_arms=len(whole),
            puts={k: v - before.puts.get(k, 0) for k, v in after.puts.items()} or None,
            zenoh=self.zenoh_mode,
            round=self.round,
            cpu_router_pct=(after.cpu_router_s - before.cpu_router_s) / wall_s * 100,
        )

    def _drain(self, ports: set[int]) -> None:
        """Until the target's sockets are empty and its counter stops moving."""
        deadline = time.monotonic() + self.args.drain_timeout
        last = -1
        while time.monotonic() < deadline:
            received = int(self.target_child.ask("counts")["received"])
            if received == last and udp_queues(ports).rx_queue_bytes == 0:
                return
            last = received
            time.sleep(0.2)

    def close(self) -> None:
        for child in reversed(self.children):
            child.stop()
        if self.sim is not None:
            self.sim.stop()
        if self.router is not None:
            self.router.stop()


def start_router(endpoint: str, log: Path) -> Proc:
    """``armada router`` listening on ``endpoint``, once it accepts connections."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    router = Proc("armada router", [str(ARMADA), "router", "--listen", endpoint], log)
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        router.check_alive()
        with contextlib.suppress(OSError), socket.create_connection((host, int(port)), 1):
            return router
        if time.monotonic() > deadline:
            router.stop()
            raise TimeoutError(f"armada router on {endpoint} did not listen")
        time.sleep(0.1)


@contextlib.contextmanager
def running(case: Case) -> Iterator[Case]:
    try:
        case.start()
        with scraping(case.metrics_port, case.args.scrape_every):
            yield case
    finally:
        case.close()


@contextlib.contextmanager
def scraping(port: int | None, every_s: float | None) -> Iterator[None]:
    """Scrape ``/metrics`` every ``every_s`` from this process, as Prometheus would."""
    if port is None or not every_s:
        yield
        return
    done = threading.Event()

    def scrape() -> None:
        while not done.wait(every_s):
            url = f"http://127.0.0.1:{port}/metrics"
            with contextlib.suppress(OSError), urllib.request.urlopen(url, timeout=10) as reply:
                reply.read()

    thread = threading.Thread(target=scrape, name="scraper", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(15)


# --- the report --------------------------------------------------------------------------


def _ms(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.2f}"


def results_table(results: Sequence[Result]) -> str:
    floors = {(r.arms, r.zenoh, r.round): r for r in results if r.target == "floor"}
    headers = [
        "target", "zenoh", "arms", "round", "sent", "loss", "kernel drops", "subscriber loss",
        "CPU µs/datagram", "x floor", "target CPU % of a core", "keep-up",
        "send p50 ms", "send p99 ms", "send p999 ms", "send max ms", "arms paired",
        "read p50 ms", "read p99 ms", "RSS MB", "sender CPU %",
        "subscriber CPU %", "router CPU %", "machine CPU % (of 200)", "load 1 min",
    ]  # fmt: skip
    rows = []
    for r in results:
        floor = floors.get((r.arms, r.zenoh, r.round))
        ratio = f"{r.cpu_us / floor.cpu_us:.2f}x" if floor and r is not floor else ""
        rows.append(
            [
                r.target, r.zenoh, r.arms, r.round, r.sent, f"{r.loss:.3%}", r.kernel_drops,
                f"{r.sub_loss:.3%}", f"{r.cpu_us:.1f}", ratio, f"{r.cpu_target_pct:.0f}",
                f"{r.keep_up:.1%}",
                _ms(r.e2e_p50_ms), _ms(r.e2e_p99_ms), _ms(r.e2e_p999_ms), _ms(r.e2e_max_ms),
                "" if r.e2e_arms < 0 else r.e2e_arms,
                _ms(r.p50_ms), _ms(r.p99_ms), f"{r.rss_mb:.0f}",
                f"{r.cpu_sim_pct:.0f}", f"{r.cpu_sub_pct:.0f}",
                "" if math.isnan(r.cpu_router_pct) else f"{r.cpu_router_pct:.0f}",
                f"{r.machine_pct:.0f}",
                f"{r.load_1m:.2f}",
            ]
        )  # fmt: skip
    return markdown_table(headers, rows)


def _round_floor(results: Sequence[Result], r: Result) -> Result | None:
    """The floor of ``r``'s round (same arms, topology and round)."""
    for found in results:
        if found.target == "floor" and (found.arms, found.zenoh, found.round) == (
            r.arms,
            r.zenoh,
            r.round,
        ):
            return found
    return None


def _spread(values: Sequence[float], fmt: str) -> str:
    """``median (min to max)`` of ``values``; the value alone when there is one."""
    ordered = sorted(v for v in values if not math.isnan(v))
    if not ordered:
        return "n/a"
    middle = statistics.median(ordered)
    if len(ordered) == 1:
        return fmt.format(middle)
    return f"{fmt.format(middle)} ({fmt.format(ordered[0])} to {fmt.format(ordered[-1])})"


def ratio_table(results: Sequence[Result]) -> str:
    """Per arm count (and Zenoh topology), over the rounds: CPU per datagram against the
    floor of the same round, and the send -> callback p99 against that floor's (issue
    24's targets: the ratio; the p99 within 5 ms of the floor's with joints only, 10 ms
    with every key). Each ratio is taken within one round, then the median and range
    over the rounds are given: a floor measured once, at another moment than the targets
    it divides, moved a whole sweep's ratios on this shared machine."""
    targets = [t for t in TARGETS[1:] if any(r.target == t for r in results)]
    modes = list(dict.fromkeys(r.zenoh for r in results))
    headers = ["arms", "rounds", "floor µs/datagram", "floor send p99 ms"]
    if len(modes) > 1:
        headers.insert(1, "zenoh")
    for target in targets:
        headers += [f"{target} µs/datagram", "/ floor", "send p99 ms", "- floor's"]
    rows = []
    for arms in sorted({r.arms for r in results}):
        for mode in modes:
            mine = [r for r in results if r.arms == arms and r.zenoh == mode]
            floors = [r for r in mine if r.target == "floor"]
            row: list[object] = [arms]
            if len(modes) > 1:
                row.append(mode)
            row += [
                len({r.round for r in mine}),
                _spread([r.cpu_us for r in floors], "{:.1f}"),
                _spread([r.e2e_p99_ms for r in floors], "{:.2f}"),
            ]
            for target in targets:
                found = [r for r in mine if r.target == target]
                pairs = [(r, _round_floor(results, r)) for r in found]
                row += [
                    _spread([r.cpu_us for r in found], "{:.1f}"),
                    _spread([r.cpu_us / f.cpu_us for r, f in pairs if f], "{:.2f}x"),
                    _spread([r.e2e_p99_ms for r in found], "{:.2f}"),
                    _spread([r.e2e_p99_ms - f.e2e_p99_ms for r, f in pairs if f], "{:+.2f}"),
                ]
            rows.append(row)
    return markdown_table(headers, rows) + f"\nRatios are to the floor: {FLOOR_DEFINITION}.\n"


def context_line(
    args: argparse.Namespace, started: tuple[float, ...], results: Sequence[Result]
) -> str:
    ended = results[-1].load_1m if results else load_average()[0]  # read after the last case
    return (
        f"Window {args.seconds:g} s after {args.warmup:g} s warm-up; model {args.model}; "
        + (
            "every arm pushes at the same instant (a burst of N datagrams every 5 ms); "
            if args.phases == 1
            else f"the arms' pushes spread over {args.phases} slots of the 5 ms cycle; "
        )
        + f"{os.cpu_count()} CPUs, Python {platform.python_version()}; load average (1 min) "
        f"{started[0]:.2f} at the start, {ended:.2f} at the end"
        + (f"; /metrics scraped every {args.scrape_every:g} s" if args.scrape_every else "")
        + ". The machine is shared with other engineers running tests: their load is in "
        "the machine CPU column beside the roles' own."
    )


def render(results: Sequence[Result], args: argparse.Namespace, started: tuple[float, ...]) -> str:
    return (
        ratio_table(results)
        + "\n"
        + results_table(results)
        + "\n"
        + context_line(args, started, results)
        + "\n"
    )


def _medians(results: Sequence[Result], arms: Sequence[int], name: str) -> list[float]:
    """The median of field ``name`` over the rounds, per arm count."""
    return [statistics.median(getattr(r, name) for r in results if r.arms == n) for n in arms]


def plot(results: Sequence[Result], path: Path, before: Sequence[Result] = ()) -> None:
    """CPU per datagram and p99 latency against arms, one line per target and topology,
    the median of the rounds (``before``: an earlier sweep's gateway lines, faint)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (cpu, p99) = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {"floor": "k--", "gateway-all": "C0-o", "gateway-joints": "C1-s"}
    runs = [(results, "", 1.0), ([r for r in before if r.target != "floor"], " (before)", 0.35)]
    for found, suffix, alpha in runs:
        for target, mode in dict.fromkeys((r.target, r.zenoh) for r in found):
            mine = [r for r in found if (r.target, r.zenoh) == (target, mode)]
            arms = sorted({r.arms for r in mine})
            style = styles.get(target, "C2-^")
            label = target + ("" if mode == "peer" else f" ({mode})") + suffix
            cpu.plot(arms, _medians(mine, arms, "cpu_us"), style, label=label, alpha=alpha)
            p99.plot(arms, _medians(mine, arms, "e2e_p99_ms"), style, label=label, alpha=alpha)
    p99_label = "p99 controller's send -> callback, ms"
    for axes, label in ((cpu, "CPU µs per datagram"), (p99, p99_label)):
        axes.set_xscale("log")
        axes.set_xlabel("arms at 5 ms (one gateway process)")
        axes.set_ylabel(label)
        axes.grid(True, which="both", alpha=0.3)
        axes.legend(fontsize="small")
    cpu.set_yscale("log")
    p99.set_yscale("log")
    figure.suptitle("Gateway vs floor (recvfrom + orjson.loads + one batched put), 2 cores, shared")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def write_doc(path: Path, text: str, section: str = DOC_SECTION) -> None:
    opening, closing = f"<!-- {section}:begin -->", f"<!-- {section}:end -->"
    page = path.read_text()
    head, begin, rest = page.partition(opening)
    _, end, tail = rest.partition(closing)
    if not begin or not end:
        raise SystemExit(f"{path}: no {opening} ... {closing} section to replace")
    path.write_text(f"{head}{opening}\n{text}{closing}{tail}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--arms", type=parse_int_list, default=[1, 10, 50, 100, 200])
    parser.add_argument("--targets", default=DEFAULT_TARGETS, help=f"from {', '.join(TARGETS)}")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured window")
    parser.add_argument(
        "--rounds",
        type=int,
        default=2,
        help="every target once per round, alternated; ratios within a round (default 2)",
    )
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before the window")
    parser.add_argument("--model", default="RM75-6F", help="simulated arm model")
    parser.add_argument("--drain-timeout", type=float, default=30.0)
    parser.add_argument("--scrape-every", type=float, metavar="S", help="scrape /metrics")
    parser.add_argument("--json", type=Path, help="write the raw results")
    parser.add_argument("--from-json", type=Path, help="render earlier results, run nothing")
    parser.add_argument("--markdown", type=Path, help="write the tables")
    parser.add_argument("--plot", type=Path, help="write the PNG plot")
    parser.add_argument("--before", type=Path, help="--json of an earlier sweep, to plot beside")
    parser.add_argument("--doc", type=Path, help="replace the sweep section of this page")
    parser.add_argument(
        "--doc-section",
        default=DOC_SECTION,
        metavar="NAME",
        help="the section of --doc: <!-- NAME:begin --> ... <!-- NAME:end --> (default sweep)",
    )
    parser.add_argument("--keep-logs", action="store_true")
    parser.add_argument(
        "--phases",
        type=int,
        default=1,
        metavar="P",
        help="spread the simulated arms over P slots of the 5 ms cycle, as independent "
        "controllers are (default 1: all in phase, one burst of every arm each cycle)",
    )
    parser.add_argument(
        "--zenoh",
        default="peer",
        help="peer: the subscriber connects to the target; router: the target and the "
        "subscriber are clients of an armada router (a site's topology); peer,router "
        "alternates the two per target",
    )
    parser.add_argument(
        "--event-loop",
        choices=get_args(EventLoopChoice),
        default="auto",
        help="[gateway] event_loop of the gateway targets",
    )
    args = parser.parse_args(argv)
    started = load_average()
    if args.from_json:
        saved = json.loads(args.from_json.read_text())
        results = [Result(**row) for row in saved["results"]]
        started = tuple(saved["load_at_start"])
        args.phases = saved.get("phases", 1)
    else:
        results = sweep(args)
    if args.json and not args.from_json:
        body = {
            "load_at_start": started,
            "phases": args.phases,
            "results": [asdict(r) for r in results],
        }
        args.json.write_text(json.dumps(body, indent=1))
    text = render(results, args, started)
    print(text)
    if args.markdown:
        args.markdown.write_text(text)
    if args.plot:
        before = json.loads(args.before.read_text())["results"] if args.before else []
        plot(results, args.plot, [Result(**row) for row in before])
    if args.doc:
        write_doc(args.doc, text, args.doc_section)
    return 0


def sweep(args: argparse.Namespace) -> list[Result]:
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    unknown = set(targets) - set(TARGETS)
    if unknown:
        raise SystemExit(f"unknown targets {sorted(unknown)}; choose from {', '.join(TARGETS)}")
    modes = [m.strip() for m in args.zenoh.split(",") if m.strip()]
    if not modes or set(modes) - {"peer", "router"}:
        raise SystemExit(f"--zenoh: peer, router or both, not {args.zenoh!r}")
    cases = [
        (arms, target, mode, round_)
        for arms in args.arms
        for round_ in range(1, args.rounds + 1)
        for target in targets
        for mode in modes
    ]
    results: list[Result] = []
    workdir = Path(tempfile.mkdtemp(prefix="armada-bench-"))
    try:
        for number, (arms, target, mode, round_) in enumerate(cases, start=1):
            print(
                f"[{number}/{len(cases)}] {target} ({mode}), {arms} arms, round {round_}: "
                "starting "
                f"(load {load_average()[0]:.2f})",
                file=sys.stderr,
                flush=True,
            )
            with running(Case(target, arms, args, workdir, mode, round_)) as case:
                result = case.measure()
            results.append(result)
            print(f"[{number}/{len(cases)}] {result.line()}", file=sys.stderr, flush=True)
    finally:
        if args.keep_logs:
            print(f"logs in {workdir}", file=sys.stderr)
        else:
            for path in workdir.iterdir():
                path.unlink()
            workdir.rmdir()
    return results


if __name__ == "__main__":
    sys.exit(main())

"""The long run (issue 12, "Long runs"): ten arms with faults cycling, figures with slopes.

A router, ten simulated arms at 200/s, a gateway and a fleet service (journal bounded to
its minimum, 1000 rows, so that a long run reaches its bound), all processes. Every
``fault_every_s`` the next arm gets the next fault of ``FAULTS`` (each cleared after its
hold); every ``sample_every_s`` the processes' RSS, open file descriptors and threads, the
journal's size and the datagram loss are sampled. Loss is what the simulator sent that the
gateway neither accepted nor refused (dropped on the way: the faults that drop datagrams
drop them before they are sent, so they do not count).

CI runs 60 s; ``benchmarks/reliability/soak.py --duration 3600`` the documented hour.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.fleet import active_alarms
from testbed.hostile import udp_socket_drops
from testbed.results import Result, Sampler, Timer, rounded, slope_per_hour
from testbed.stack import ArmPlan, Stack, journal_bytes, journal_rows, metric_sum, running_stack
from testbed.waiting import poll_until

SCRIPT = ".venv/bin/python benchmarks/reliability/soak.py"
TESTS = "tests/system/test_reliability_soak.py"
PROCESSES = ("gateway", "fleet", "router", "sim")
#: The fleet service's journal bound in the soak ([journal] max_rows, its minimum).
MAX_ROWS = 1000
#: SQLite checkpoints the WAL at 1000 pages of 4 KiB (and reuses it from the start).
WAL_BOUND_MB = 1000 * (4096 + 24) / 2**20 + 0.1
#: The journal on disk at most: the WAL's bound and max_rows rows of at most 2 KiB.
JOURNAL_BOUND_MB = WAL_BOUND_MB + MAX_ROWS * 2048 / 2**20


class BlackHole:
    """The UDP port a takeover points the push at, counting what it receives (those
    datagrams were sent, and did not go to the gateway: not a loss)."""

    def __init__(self) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.settimeout(0.2)
        self.port: int = self._sock.getsockname()[1]
        self.received = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="black-hole", daemon=True)

    def __enter__(self) -> BlackHole:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(TimeoutError):
                self._sock.recv(65536)
                self.received += 1


@dataclass(frozen=True)
class Fault:
    """One fault of the cycle: injected, held, then undone."""

    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    hold_s: float = 3.0
    undo: tuple[str, dict[str, Any]] = ("clear", {})


def faults(black_hole_port: int) -> list[Fault]:
    return [
        Fault("arm_err", {"code": 0x100D}),
        Fault("joint_err", {"joint": 2, "bits": 0x0008}),
        Fault("temp_ramp", {"joint": 1, "to_c": 75.0, "over_s": 2.0}, hold_s=4.0),
        Fault("estop"),
        Fault("drop", {"percent": 30.0}, undo=("drop", {"percent": 0.0})),
        Fault("corrupt", {"percent": 10.0}, undo=("corrupt", {"percent": 0.0})),
        Fault("stop_push", undo=("resume_push", {})),
        Fault("reboot", {"down_s": 1.0}, hold_s=0.0, undo=("", {})),
        Fault("takeover", {"ip": "127.0.0.1", "port": black_hole_port}, hold_s=0.0, undo=("", {})),
    ]


def soak(
    tmp: Path,
    *,
    duration_s: float = 60.0,
    arms: int = 10,
    fault_every_s: float = 1.0,
    sample_every_s: float = 5.0,
) -> Result:
    result = Result(
        name="soak" if duration_s < 600 else f"soak_{duration_s / 3600:g}h",
        item="Soak: 10 arms with faults cycling; RSS, fds, threads, journal size, loss: all flat",
        what=(
            f"{arms} simulated arms at 200/s, gateway, router and fleet service (journal "
            f"max_rows 1000) for {duration_s:g} s; every {fault_every_s:g} s the next arm gets "
            "the next fault (error codes, joint error, temperature ramp, e-stop, 30% drop, "
            "10% corrupt, push stopped, reboot, takeover), each undone after a few seconds; "
            f"sampled every {sample_every_s:g} s."
        ),
        test=f"{TESTS}::test_soak_ten_arms_with_faults_cycling",
        rerun=f"{SCRIPT} --duration {duration_s:g}",
    )
    plans = [ArmPlan(f"s{n:02d}") for n in range(arms)]
    with (
        Timer(result),
        BlackHole() as black_hole,
        running_stack(tmp, plans, fleet={"journal": {"max_rows": MAX_ROWS}}, joints=()) as stack,
    ):
        ids = [p.id for p in plans]
        stack.wait_streaming(ids, 30)
        stack.wait_fleet_settled(ids)
        assert stack.fleet is not None
        cycle = faults(black_hole.port)
        counters = _Counters(stack, black_hole)
        with Sampler(stack.pids(), every_s=sample_every_s, extra=counters.read) as sampler:
            injected = _cycle_faults(stack, ids, cycle, duration_s, fault_every_s)
        for n in range(arms):  # undo what is still on, then: every arm back, no alarm left
            stack.sim.inject(n, "clear")
        settled = poll_until(lambda: _all_streaming(stack, ids), 30)
        quiet = poll_until(lambda: _no_alarms(stack), 30, poll_s=0.5)
        _figures(result, sampler, injected, duration_s)
        result.check("every arm streams again after the last fault", settled)
        result.check("and the fleet service has no alarm left active", quiet)
        result.check(
            "every process ran to the end",
            all(p.proc.poll() is None for p in (stack.gateway, stack.fleet, stack.router)),
        )
    return result


class _Counters:
    """The run's counters at one moment: datagrams sent and counted, journal, transitions."""

    def __init__(self, stack: Stack, black_hole: BlackHole) -> None:
        self._stack = stack
        self._black_hole = black_hole

    def _sent(self) -> int:
        """What the simulator sent toward the gateway (not to the takeover's black hole)."""
        sent = sum(int(a["datagrams_sent"]) for a in self._stack.sim.arms())
        return sent - self._black_hole.received

    def read(self) -> dict[str, float]:
        stack = self._stack
        assert stack.fleet is not None
        before = self._sent()
        found = stack.gateway.scrape()
        after = self._sent()
        sent = (before + after) / 2  # read around the scrape: the skew is +-(after-before)/2
        counted = metric_sum(found, "armada_udp_datagrams_total") + metric_sum(
            found, "armada_udp_decode_errors_total"
        )
        fleet = stack.fleet.scrape()
        wal = Path(f"{stack.fleet.journal}-wal")
        return {
            "sent": sent,
            "sent_spread": after - before,
            "counted": counted,
            "kernel_drops": sum(udp_socket_drops(p) for p in stack.gateway.udp_ports.values()),
            "journal_bytes": journal_bytes(stack.fleet.journal),
            "journal_wal_bytes": wal.stat().st_size if wal.exists() else 0,
            "journal_rows": len(journal_rows(stack.fleet.journal)),
            "transitions": metric_sum(fleet, "armada_fleet_alarm_transitions_total"),
        }


def _cycle_faults(
    stack: Stack, ids: list[str], cycle: list[Fault], duration_s: float, every_s: float
) -> int:
    """Inject the next fault on the next arm every ``every_s`` until ``duration_s``."""
    started = time.monotonic()
    undo: list[tuple[float, int, str, dict[str, Any]]] = []
    injected = 0
    while (now := time.monotonic()) < started + duration_s:
        for due in [u for u in undo if u[0] <= now]:
            undo.remove(due)
            stack.sim.inject(due[1], due[2], **due[3])
        fault = cycle[injected % len(cycle)]
        # round r puts fault f on arm r + f: every arm meets every fault, and one arm meets
        # a takeover once in len(ids) rounds (three within a minute would be a conflict)
        arm = (injected // len(cycle) + injected % len(cycle)) % len(ids)
        if not any(u[1] == arm for u in undo):
            stack.sim.inject(arm, fault.kind, **fault.params)
            if fault.undo[0]:
                undo.append((now + fault.hold_s, arm, *fault.undo))
        injected += 1
        time.sleep(max(0.0, started + injected * every_s - time.monotonic()))
    for _, arm, kind, params in undo:
        stack.sim.inject(arm, kind, **params)
    return injected


def _all_streaming(stack: Stack, ids: list[str]) -> bool:
    links = [stack.watch.link(a) for a in ids]
    return all(link is not None and link["push_state"] == "streaming" for link in links)


def _no_alarms(stack: Stack) -> bool:
    assert stack.fleet is not None
    return not [
        a
        for a in active_alarms(stack.session)
        if a.fleet == stack.fleet.fleet_id and a.kind != "push_conflict"
    ]


def _figures(result: Result, sampler: Sampler, injected: int, duration_s: float) -> None:
    """Slopes over the run after its first fifth (start-up and warm-up excluded)."""
    samples = [s for s in sampler.samples if "sent" in s]  # a failed read is left out
    figures_missing = len(sampler.samples) - len(samples)
    if not samples:
        raise AssertionError(f"no sample has the run's counters: {sampler.errors[:3]}")
    warm = samples[0]["t"] + duration_s / 5
    late = [s for s in samples if s["t"] >= warm]
    figures: dict[str, Any] = {
        "faults_injected": injected,
        "samples": len(samples),
        "samples_without_counters": figures_missing,
    }
    for name in PROCESSES:
        for figure in ("rss_mb", "fds", "threads"):
            series = [(s["t"], float(s[name][figure])) for s in late if name in s]
            values = [v for _, v in series]
            figures[f"{name}_{figure}"] = {
                "first": values[0] if values else math.nan,
                "last": values[-1] if values else math.nan,
                "min": min(values, default=math.nan),
                "max": max(values, default=math.nan),
                "slope_per_h": rounded(slope_per_hour(series), 2),
            }
    loss = _interval_loss(late)
    total_sent = samples[-1]["sent"] - samples[0]["sent"]
    total_lost = total_sent - (samples[-1]["counted"] - samples[0]["counted"])
    journal = [(s["t"], s["journal_bytes"] / 2**20) for s in late]
    transitions = samples[-1]["transitions"] - samples[0]["transitions"]
    last = samples[-1]
    rows = last["journal_rows"]
    figures.update(
        loss_pct={
            "overall": rounded(100 * total_lost / max(1, total_sent), 4),
            "max_interval": rounded(max((v for _, v in loss), default=0.0), 4),
            "slope_per_h": rounded(slope_per_hour(loss), 4),
        },
        datagrams_sent=total_sent,
        datagrams_lost=total_lost,
        #: a sample's reads of sent and counted are this far apart, at most (datagrams)
        loss_precision_datagrams=max(s["sent_spread"] for s in samples) / 2,
        kernel_drops=last["kernel_drops"] - samples[0]["kernel_drops"],
        journal={
            "rows": rows,
            "max_rows": MAX_ROWS,
            "mb_first": rounded(journal[0][1] if journal else 0.0, 3),
            "mb_last": rounded(journal[-1][1] if journal else 0.0, 3),
            "slope_mb_per_h": rounded(slope_per_hour(journal), 2),
            "wal_mb": rounded(last["journal_wal_bytes"] / 2**20, 3),
            "bytes_per_transition": round(
                (last["journal_bytes"] - samples[0]["journal_bytes"]) / max(1, transitions)
            ),
        },
        transitions=transitions,
        series=samples,
    )
    result.figures.update(figures)
    for name in ("gateway", "fleet", "router"):
        rss = figures[f"{name}_rss_mb"]
        growth = rss["last"] - rss["first"]
        limit = max(5.0, 0.05 * rss["first"])
        result.check(
            f"{name} RSS flat after warm-up ({rss['first']:.1f} -> {rss['last']:.1f} MB, "
            f"{rss['slope_per_h']:+.1f} MB/h; limit {limit:.1f} MB)",
            growth <= limit,
        )
        for figure in ("fds", "threads"):
            found = figures[f"{name}_{figure}"]
            result.check(
                f"{name} {figure} flat ({found['min']:g}..{found['max']:g})",
                found["max"] - found["min"] <= 4,
            )
    result.check(
        f"loss {figures['loss_pct']['overall']:.3f}% of {total_sent:,} datagrams (< 0.1%)",
        figures["loss_pct"]["overall"] < 0.1,
    )
    found = figures["journal"]
    result.check(
        f"journal rows bounded ({found['rows']} of max_rows {MAX_ROWS})", found["rows"] <= MAX_ROWS
    )
    result.check(
        f"its WAL bounded by SQLite's auto-checkpoint ({found['wal_mb']:.2f} MB, 1000 pages)",
        found["wal_mb"] <= WAL_BOUND_MB,
    )
    total_mb = found["mb_last"]
    result.check(
        f"its size bounded ({total_mb:.2f} MB: the WAL's bound plus {MAX_ROWS} rows of 2 KiB "
        f"at most, {JOURNAL_BOUND_MB:.1f} MB)",
        total_mb <= JOURNAL_BOUND_MB,
    )
    result.figure = (
        f"{duration_s / 60:g} min, {injected} faults, {transitions:g} alarm transitions: RSS "
        + ", ".join(
            f"{n} {figures[f'{n}_rss_mb']['slope_per_h']:+.1f} MB/h" for n in ("gateway", "fleet")
        )
        + f"; fds and threads flat; loss {figures['loss_pct']['overall']:.3f}%; journal "
        f"{found['mb_last']:.1f} MB ({found['rows']} rows)"
    )


def _interval_loss(samples: list[dict[str, Any]]) -> list[tuple[float, float]]:
    loss = []
    for a, b in itertools.pairwise(samples):
        sent = b["sent"] - a["sent"]
        if sent > 0:
            loss.append((b["t"], 100 * (sent - (b["counted"] - a["counted"])) / sent))
    return loss

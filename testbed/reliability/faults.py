"""Faults survived, through the running system (issue 12, "Faults survived").

Every scenario drives real processes on 127.0.0.1 (``armada sim`` with its control channel,
``armada gateway``, ``armada router``, ``armada fleet``, Debian's Alertmanager) and returns
a :class:`testbed.results.Result`; each test of tests/system/test_reliability_faults.py runs
its scenario at CI size and asserts its checks. ``benchmarks/reliability/faults.py`` runs the
same scenarios at full size and writes their figures for docs/reliability.md.

Most scenarios share one stack (:func:`fault_stack`, the tests' module fixture), each on
arms of its own, so one fault's effect on the other arms is seen too: the witnesses ``w1``
and ``w2`` must stream on.
The gateway of the shared stack re-reads each push target every second
(``check_interval = 1``; the product default is 5 s, which only delays the noticing of a
cut TCP link); every other timing is the product's.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import random
import resource
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from armada.contract import keys, payloads
from fleet.outbox import MARK_AFTER_S
from testbed.alertmanager import alertmanager_with_webhook
from testbed.fleet import query
from testbed.hostile import HostileMode
from testbed.processes import RouterProcess
from testbed.results import Result, Timer, percentile, process_figures, rounded
from testbed.stack import (
    ArmPlan,
    ArmWindow,
    FleetProcess,
    Stack,
    StreamWatch,
    alarm_event,
    hostile_gateway,
    journal_rows,
    log_time,
    metric,
    new_line,
    running_stack,
)
from testbed.waiting import poll_until, wait_until

SCRIPT = ".venv/bin/python benchmarks/reliability/faults.py"
TESTS = "tests/system/test_reliability_faults.py"
#: Datagrams per second of an arm pushing every 5 ms.
FULL_RATE_HZ = 200.0
WITNESSES = ("w1", "w2")
PLANS = [
    ArmPlan("w1"),  # witnesses: what must not be affected
    ArmPlan("w2"),
    ArmPlan("r1"),  # controller reboots
    ArmPlan("t1", cycle=2),  # takeovers
    ArmPlan("c1", relayed=True),  # TCP cut
    ArmPlan("u1", cycle=2),  # UDP lost
    ArmPlan("l1"),  # 20 % datagram loss
    ArmPlan("b1"),  # a subscriber blocks on its keys
    ArmPlan("k1", cycle=10),  # fleet service SIGKILLed
    ArmPlan("j1", cycle=10),  # journal failures
    *(ArmPlan(f"a{n}", cycle=10) for n in range(1, 5)),  # Alertmanager down
]
GATEWAY = {"check_interval": 1.0}
CHECK_INTERVAL_S = 1.0
#: Rate-sensitive arms whose joints this process counts (the others: link only).
JOINTS = ("w1", "w2", "t1", "c1", "l1", "b1")
#: The gateway's reconnect back-off cap (gateway.push.PushPolicy.backoff_max_s).
BACKOFF_MAX_S = 10.0
STALE_AFTER_S = 0.5


def rate_of(plan: ArmPlan) -> float:
    return FULL_RATE_HZ / plan.cycle


@contextlib.contextmanager
def fault_stack(tmp: Path) -> Iterator[Stack]:
    """The shared stack: every arm of ``PLANS`` streaming, a fleet service watching."""
    with running_stack(tmp, PLANS, fleet={}, gateway=GATEWAY, joints=JOINTS) as stack:
        stack.wait_streaming([p.id for p in PLANS], 30)
        stack.wait_fleet_settled([p.id for p in PLANS])
        yield stack


def witnesses_stream_on(result: Result, stack: Stack, since: float) -> None:
    """Check that the witnesses kept their rate since ``since`` (joints at this process)."""
    now = time.time()
    for arm in WITNESSES:
        times = stack.watch.latencies_since(arm, since, now)
        rate = len(times) / (now - since)
        result.figures[f"{arm}_rate_hz"] = rounded(rate, 1)
        result.check(f"{arm} streamed on at >= 95% of 200/s ({rate:.0f}/s)", rate >= 190)


# --- controller reboot ---------------------------------------------------------------------


def controller_reboot(stack: Stack, *, rounds: int = 10, down_s: float = 1.0) -> Result:
    arm = "r1"
    result = Result(
        name="controller_reboot" if down_s == 1.0 else f"controller_reboot_{down_s:g}s",
        item="Controller reboot, ten times in a row: the push is back each time without help",
        what=(
            f"{rounds} reboots in a row of one simulated controller, each {down_s:g} s down "
            "(connections dropped, connects refused, push configuration forgotten); the next "
            "one as soon as the arm streams again. Time from the simulator's log line "
            "'back after reboot' (listening again) to the gateway's `link` sample `streaming`; "
            "the gateway with its product back-off (0.5 s doubling to 10 s, jitter; a refused "
            "connect retried within 0.5 s)."
        ),
        test=f"{TESTS}::test_controller_reboot_ten_times_in_a_row",
        rerun=f"{SCRIPT} --only controller_reboot --rounds {rounds} --duration {down_s:g}",
    )
    with Timer(result):
        index = stack.index(arm)
        before = stack.gateway.scrape()
        started = time.time()
        recovery: list[float] = []
        for _ in range(rounds):
            mark = len(stack.sim.stderr.lines)
            injected = time.time()
            stack.inject(arm, "reboot", down_s=down_s)
            listening = log_time(
                new_line(stack.sim, f"arm {index}: back after reboot", mark, down_s + 10)
            )
            try:
                streaming = stack.watch.transition(arm, "streaming", injected, BACKOFF_MAX_S + 5)
            except AssertionError:
                result.notes.append(f"round {len(recovery) + 1}: not streaming again in time")
                break
            recovery.append(streaming - listening)
        after = stack.gateway.scrape()
        reconnects = metric(
            after, "armada_push_reassertions_total", arm=arm, reason="reconnect"
        ) - metric(before, "armada_push_reassertions_total", arm=arm, reason="reconnect")
        med, worst = percentile(recovery, 0.5), max(recovery, default=math.nan)
        under = sum(r < 1.0 for r in recovery)
        result.figures.update(
            rounds=rounds,
            down_s=down_s,
            recovery_s=[round(r, 3) for r in recovery],
            median_s=rounded(med),
            p90_s=rounded(percentile(recovery, 0.9)),
            max_s=rounded(worst),
            under_1s=under,
            reconnect_reassertions=int(reconnects),
        )
        result.figure = (
            f"listening -> streaming: median {med:.2f} s, max {worst:.2f} s; "
            f"{under}/{len(recovery)} under 1 s"
        )
        result.check(
            f"streaming again after each of the {rounds} reboots, without help",
            len(recovery) == rounds,
        )
        result.check("each within the back-off cap (10 s) + 1 s", worst < BACKOFF_MAX_S + 1.0)
        result.check(
            f"one 'reconnect' re-assertion per reboot ({reconnects:g})", reconnects == rounds
        )
        witnesses_stream_on(result, stack, started)
        result.targets_check("under 1 s from listening to streaming, every round", under == rounds)
    return result


# --- push taken over -----------------------------------------------------------------------


def takeover(stack: Stack) -> Result:
    arm = "t1"
    result = Result(
        name="push_takeover",
        item="Push taken over by another tool",
        what=(
            "Another tool points the controller's push at its own UDP port (the simulator's "
            "`takeover` fault, as `set_realtime_push` from the vendor's tool does); then it "
            "does so twice more within a minute."
        ),
        test=f"{TESTS}::test_push_taken_over_by_another_tool",
        rerun=f"{SCRIPT} --only push_takeover",
    )
    with Timer(result), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tool:
        tool.bind(("127.0.0.1", 0))
        tool.setblocking(False)
        tool_port = tool.getsockname()[1]
        first = stack.watch.link(arm)
        assert first is not None
        nominal_gap_s = 1 / rate_of(stack.plan(arm))
        injected = time.time()
        stack.inject(arm, "takeover", ip="127.0.0.1", port=tool_port)
        link = _taken_back(stack, arm, first["takeovers"] + 1, injected)
        away_s = stack.watch.max_gap_s(arm, injected, time.time())
        got = _drain(tool)
        takeovers = link["takeovers"] - first["takeovers"]
        reasserted = link["reassertions_by_reason"].get("takeover", 0) - first[
            "reassertions_by_reason"
        ].get("takeover", 0)
        result.figures.update(
            push_away_s=rounded(away_s),
            tool_datagrams=got,
            takeovers_counted=takeovers,
            takeover_reassertions=reasserted,
        )
        # The tool may get nothing at all: when the gateway's periodic check falls just after
        # the takeover, the push is back before the controller's next cycle. The takeover
        # itself is witnessed by the gateway's count and the gap in the data below.
        result.check(
            f"the push moved to the tool ({got} datagrams there, {away_s * 1000:.0f} ms gap "
            "at the gateway)",
            got > 0 or away_s > nominal_gap_s,
        )
        result.check("the takeover is counted once", takeovers == 1)
        result.check("re-asserted for the reason 'takeover'", reasserted == 1)
        result.check(
            f"the push back at the gateway {away_s:.2f} s after the takeover (< 3 s)",
            nominal_gap_s < away_s < 3.0,
        )
        for n in (2, 3):  # the tool keeps taking it: the gateway stops fighting
            since = time.time()
            stack.inject(arm, "takeover", ip="127.0.0.1", port=tool_port)
            if n == 2:
                _taken_back(stack, arm, first["takeovers"] + n, since)
        conflict = stack.watch.first_link(
            arm, injected, 10, lambda b: b["push_state"] == "conflict"
        )
        assert stack.alarms is not None and stack.fleet is not None
        alarm = alarm_event(
            stack.alarms, stack.fleet.fleet_id, arm, "push_conflict", "raised",
            since=injected, timeout_s=10,
        )  # fmt: skip
        result.figures.update(
            conflict_after_s=rounded(conflict["ts"] - injected),
            takeovers_at_conflict=conflict["takeovers"] - first["takeovers"],
            push_conflict_alarm_after_s=rounded(alarm.raised_at - conflict["ts"]),
        )
        result.check(
            "three takeovers within a minute: push state 'conflict'",
            conflict["takeovers"] - first["takeovers"] == 3,
        )
        result.check("the fleet service raised push_conflict", alarm.severity == "warning")
        result.figure = (
            f"the push back {away_s:.2f} s after a takeover (counted, re-asserted); three in a "
            "minute: conflict, push_conflict alarm"
        )
    return result


def _taken_back(stack: Stack, arm: str, takeovers: int, since: float) -> dict[str, Any]:
    """The arm's link once it counts ``takeovers`` and its data reached this process again."""
    link = stack.watch.first_link(arm, since, 10, lambda b: b["takeovers"] >= takeovers)
    counted = stack.watch.count(arm)
    wait_until(lambda: stack.watch.count(arm) > counted + 5, 10, f"{arm}'s data back")
    return link


def _drain(sock: socket.socket) -> int:
    got = 0
    with contextlib.suppress(BlockingIOError):
        for _ in range(100_000):
            sock.recv(65536)
            got += 1
    return got


# --- TCP cut while UDP continues -----------------------------------------------------------


def tcp_cut(stack: Stack, *, cut_s: float = 5.0) -> Result:
    arm = "c1"
    result = Result(
        name="tcp_cut_udp_continues",
        item="TCP link cut while UDP continues",
        what=(
            f"The TCP link to the controller is reset and connects refused for {cut_s:g} s "
            "(a relay between gateway and simulator is cut); the controller keeps pushing UDP."
        ),
        test=f"{TESTS}::test_tcp_cut_while_udp_continues",
        rerun=f"{SCRIPT} --only tcp_cut_udp_continues --duration {cut_s:g}",
    )
    assert stack.alarms is not None and stack.fleet is not None
    fleet_id = stack.fleet.fleet_id
    with Timer(result):
        cut_at = time.time()
        stack.relays[arm].cut()
        down = stack.watch.first_link(arm, cut_at, 10, lambda b: not b["controller_connected"])
        noticed_s = down["ts"] - cut_at
        alarm = alarm_event(
            stack.alarms, fleet_id, arm, "controller_link_down", "raised",
            since=cut_at, timeout_s=cut_s + 10,
        )  # fmt: skip
        time.sleep(max(0.0, cut_at + cut_s - time.time()))  # the cut lasts cut_s
        restored_at = time.time()
        during = stack.watch.links_since(arm, cut_at)
        stack.relays[arm].restore()
        rate = len(stack.watch.latencies_since(arm, cut_at, restored_at)) / (restored_at - cut_at)
        gap = stack.watch.max_gap_s(arm, cut_at, restored_at)
        up = stack.watch.first_link(
            arm, restored_at, BACKOFF_MAX_S + 5, lambda b: b["controller_connected"]
        )
        cleared = alarm_event(
            stack.alarms, fleet_id, arm, "controller_link_down", "cleared",
            since=restored_at, timeout_s=15,
        )  # fmt: skip
        states = sorted({b["push_state"] for t, b in during if t < restored_at})
        reconnects = up["reassertions_by_reason"].get("reconnect", 0) - down[
            "reassertions_by_reason"
        ].get("reconnect", 0)
        result.figures.update(
            cut_s=cut_s,
            noticed_s=rounded(noticed_s),
            rate_during_cut_hz=rounded(rate, 1),
            max_gap_s=rounded(gap),
            push_states_during_cut=states,
            alarm_after_s=rounded(alarm.raised_at - cut_at),
            reconnected_after_restore_s=rounded(up["ts"] - restored_at),
            alarm_cleared_after_restore_s=rounded((cleared.cleared_at or 0) - restored_at),
        )
        nominal = rate_of(stack.plan(arm))
        result.check(f"UDP went on at >= 95% of its rate ({rate:.0f}/s)", rate >= 0.95 * nominal)
        result.check(f"no gap in the data over stale_after ({gap:.3f} s)", gap < STALE_AFTER_S)
        result.check(f"push state stayed 'streaming' ({states})", states == ["streaming"])
        result.check(
            f"the lost link seen within check_interval + 1 s ({noticed_s:.2f} s)",
            noticed_s < CHECK_INTERVAL_S + 1.0,
        )
        result.check("the fleet service raised controller_link_down", alarm.severity == "warning")
        result.check(
            "the link is back within the back-off cap after the relay listens again",
            up["ts"] - restored_at < BACKOFF_MAX_S + 1,
        )
        result.check(f"re-asserted after the reconnect ({reconnects})", reconnects == 1)
        cleared_s = (cleared.cleared_at or math.inf) - up["ts"]
        result.check(
            f"controller_link_down cleared {cleared_s:.2f} s after the link came back (< 5 s)",
            0 <= cleared_s < 5.0,
        )
        result.figure = (
            f"data on at {rate:.0f}/s (max gap {gap * 1000:.0f} ms) through a {cut_s:g} s cut; "
            f"link back {up['ts'] - restored_at:.2f} s after the controller listens again"
        )
    return result


# --- UDP lost while TCP stays --------------------------------------------------------------


def udp_lost(stack: Stack, *, lost_s: float = 4.0) -> Result:
    arm = "u1"
    result = Result(
        name="udp_lost_tcp_stays",
        item="UDP lost while TCP stays",
        what=(
            f"Every datagram of one arm is lost for {lost_s:g} s (the simulator's `drop` "
            "fault at 100%) while its TCP link stays up."
        ),
        test=f"{TESTS}::test_udp_lost_while_tcp_stays",
        rerun=f"{SCRIPT} --only udp_lost_tcp_stays --duration {lost_s:g}",
    )
    assert stack.alarms is not None and stack.fleet is not None
    fleet_id = stack.fleet.fleet_id
    with Timer(result):
        before = stack.watch.link(arm)
        assert before is not None
        lost_at = time.time()
        stack.inject(arm, "drop", percent=100)
        stale_at = stack.watch.transition(arm, "stale", lost_at, 5)
        offline = alarm_event(
            stack.alarms, fleet_id, arm, "arm_offline", "raised", since=lost_at, timeout_s=10
        )
        time.sleep(max(0.0, lost_at + lost_s - time.time()))
        back_from = time.time()
        during = [b for t, b in stack.watch.links_since(arm, lost_at) if t < back_from]
        stack.inject(arm, "drop", percent=0)
        back_at = stack.watch.transition(arm, "streaming", back_from, 5)
        cleared = alarm_event(
            stack.alarms, fleet_id, arm, "arm_offline", "cleared", since=back_from, timeout_s=10
        )
        after = stack.watch.first_link(arm, back_at, 5, lambda b: True)
        stale_reasserts = after["reassertions_by_reason"].get("stale", 0) - before[
            "reassertions_by_reason"
        ].get("stale", 0)
        connected = all(b["controller_connected"] for b in during)
        link_kind = [
            e
            for e in stack.alarms.of(arm, "controller_link_down")
            if e.fleet == fleet_id and e.raised_at >= lost_at
        ]
        result.figures.update(
            lost_s=lost_s,
            stale_after_s=rounded(stale_at - lost_at),
            stale_reassertions=stale_reasserts,
            arm_offline_after_s=rounded(offline.raised_at - lost_at),
            streaming_after_udp_back_s=rounded(back_at - back_from),
            arm_offline_cleared_after_s=rounded((cleared.cleared_at or 0) - back_from),
            # a link sample replaced before it was sent (a put blocked): the first 'stale'
            # link seen is then a later one
            events_coalesced=after["events_coalesced"] - before["events_coalesced"],
        )
        result.check(
            f"'stale' {stale_at - lost_at:.2f} s after the loss (stale_after 0.5 s + 0.3; "
            f"{result.figures['events_coalesced']} reliable payloads coalesced meanwhile)",
            stale_at - lost_at < STALE_AFTER_S + 0.3,
        )
        result.check("the TCP link stayed up throughout", connected)
        result.check(
            f"re-asserted while silent, at most every 2 s ({stale_reasserts})",
            1 <= stale_reasserts <= lost_s / 2 + 1,
        )
        result.check("the fleet service raised arm_offline", offline.severity == "critical")
        result.check(
            "one condition, one alarm: no controller_link_down beside it (TCP is up)",
            not link_kind,
        )
        result.check(
            f"streaming {back_at - back_from:.2f} s after UDP is back (< 1 s)",
            back_at - back_from < 1.0,
        )
        result.check("arm_offline cleared", cleared.id == offline.id)
        result.figure = (
            f"stale after {stale_at - lost_at:.2f} s, re-asserted {stale_reasserts}x, "
            f"streaming {back_at - back_from:.2f} s after UDP returns; arm_offline raised, cleared"
        )
    return result


# --- hostile controllers -------------------------------------------------------------------


def hostile_controllers(stack: Stack, *, observe_s: float = 8.0) -> Result:
    modes: tuple[HostileMode, ...] = ("reset", "silent", "garbage")
    result = Result(
        name="hostile_controllers",
        item="A controller that accepts and resets, never replies, or replies with garbage",
        what=(
            "A gateway of its own serves three TCP servers in place of controllers (one resets "
            "every connection as it accepts it, one never answers, one answers every line "
            "with random bytes and JSON of the wrong types) and one simulated arm; watched "
            f"for {observe_s:g} s."
        ),
        test=f"{TESTS}::test_hostile_controllers_stay_with_their_arm",
        rerun=f"{SCRIPT} --only hostile_controllers --duration {observe_s:g}",
    )
    with (
        Timer(result),
        hostile_gateway(stack.tmp, stack.router.endpoint, modes, name="hostile") as (
            gateway,
            servers,
            good,
        ),
    ):
        watch = StreamWatch(stack.session, joints=[good])
        try:
            wait_until(lambda: watch.count(good) > 0, 20, f"{good} at the subscriber")
            accepted = {m: s.accepted for m, s in servers.items()}
            rss_before = process_figures(gateway.proc.pid).rss_mb
            window = watch.window([good], observe_s)[good]
            attempts = {m: s.accepted - accepted[m] for m, s in servers.items()}
            states = {
                m: sorted({b["push_state"] for _, b in watch.links_since(f"h-{m}", 0)})
                for m in modes
            }
            alive = gateway.proc.poll() is None
            rss_after = process_figures(gateway.proc.pid).rss_mb if alive else math.nan
            stop_started = time.monotonic()
            code = gateway.stop()
            stop_s = time.monotonic() - stop_started
        finally:
            watch.close()
        result.figures.update(
            observe_s=observe_s,
            good_arm=window.__dict__,
            attempts_in_window=attempts,
            push_states=states,
            gateway_rss_mb=[rss_before, rss_after],
            stop_s=rounded(stop_s),
        )
        result.check("the gateway stayed up", alive)
        result.check(
            f"the good arm streamed at >= 95% of 200/s ({window.rate_hz:.0f}/s)",
            window.rate_hz >= 190,
        )
        for mode in modes:
            result.check(
                f"'{mode}' never streaming ({states[mode]})", "streaming" not in states[mode]
            )
            result.check(
                f"'{mode}' tried again, backing off ({attempts[mode]} connects in {observe_s:g} s)",
                1 <= attempts[mode] <= observe_s / 0.25 + 1,
            )
        result.check(f"SIGTERM stops it in {stop_s:.2f} s, exit 0", stop_s < 2.0 and code == 0)
        result.figure = (
            f"good arm at {window.rate_hz:.0f}/s, p99 {window.p99_ms:.1f} ms; connects "
            + ", ".join(f"{m} {n}" for m, n in attempts.items())
            + f" in {observe_s:g} s (backed off); stopped in {stop_s:.2f} s"
        )
    return result


# --- 20 % datagram loss --------------------------------------------------------------------

#: The gateway's receive rate is over the last 10 s, updated once a second.
RATE_WINDOW_S = 11.5


def datagram_loss(stack: Stack, *, percent: float = 20.0, observe_s: float = 0.0) -> Result:
    """``observe_s`` 0: one reading once the window is full (a second one, 10 s later and
    independent, if the first is off); more: one reading a second for that long."""
    arm = "l1"
    result = Result(
        name="datagram_loss_20",
        item="20% datagram loss injected: the loss in metrics and on `link` reads 20% +- 2",
        what=(
            f"The simulator drops {percent:g}% of one arm's datagrams at random (200/s); "
            "the loss as the gateway reports it, on `link` (`loss_ratio`) and in /metrics "
            "(`armada_push_loss_ratio`): 1 - received / expected from the push period, over "
            "the gateway's 10 s window."
        ),
        test=f"{TESTS}::test_twenty_percent_loss_reads_twenty_percent",
        rerun=f"{SCRIPT} --only datagram_loss_20 --duration 60",
    )
    index = stack.index(arm)
    with Timer(result):
        injected = time.time()
        start = _sim_counts(stack, index)
        stack.inject(arm, "drop", percent=percent)
        time.sleep(max(0.0, injected + RATE_WINDOW_S - time.time()))
        readings: list[dict[str, float]] = []
        end = time.time() + observe_s
        for attempt in itertools.count():
            readings.append(_loss_reading(stack, arm))
            if observe_s:
                if time.time() >= end:
                    break
                time.sleep(1.0)
            elif attempt == 1 or _within(readings[-1], percent, 2.0):
                break
            else:  # one window off by chance (sigma 0.9 pt): read the next, independent one
                time.sleep(10.0)
        total = _sim_counts(stack, index)
        stack.inject(arm, "drop", percent=0)
        dropped = total["dropped"] - start["dropped"]
        actual = 100 * dropped / max(1, dropped + total["sent"] - start["sent"])
        link = sorted(r["link"] for r in readings)
        metrics = sorted(r["metrics"] for r in readings)
        inside = sum(_within(r, percent, 2.0) for r in readings)
        result.figures.update(
            percent=percent,
            readings=len(readings),
            link_loss_pct=[rounded(x, 2) for x in link],
            metrics_loss_pct=[rounded(x, 2) for x in metrics],
            within_2_pts=inside,
            simulator_dropped_pct=rounded(actual, 2),
        )
        result.check(
            f"link reads {percent:g}% +- 2 ({percent - 2:g}..{percent + 2:g}; median "
            f"{percentile(link, 0.5):.1f})",
            abs(percentile(link, 0.5) - percent) <= 2.0,
        )
        result.check(
            f"metrics read {percent:g}% +- 2 (median {percentile(metrics, 0.5):.1f})",
            abs(percentile(metrics, 0.5) - percent) <= 2.0,
        )
        result.check(
            f"at least one reading of every 2 within +- 2 ({inside}/{len(readings)})",
            inside >= math.ceil(len(readings) / 2),
        )
        result.figure = (
            f"link {percentile(link, 0.5):.1f}%, metrics {percentile(metrics, 0.5):.1f}% "
            f"(median of {len(readings)}; {inside} within +- 2); "
            f"the simulator dropped {actual:.1f}%"
        )
    return result


def _within(reading: dict[str, Any], percent: float, tolerance: float) -> bool:
    return bool(
        abs(reading["link"] - percent) <= tolerance
        and abs(reading["metrics"] - percent) <= tolerance
    )


def _sim_counts(stack: Stack, index: int) -> dict[str, int]:
    arm = stack.sim.arms()[index]
    return {"sent": arm["datagrams_sent"], "dropped": arm["datagrams_dropped"]}


def _loss_reading(stack: Stack, arm: str) -> dict[str, float]:
    link = stack.watch.link(arm)
    assert link is not None and link.get("loss_ratio") is not None, link
    found = stack.gateway.scrape()
    assert ("armada_push_loss_ratio", (("arm", arm),)) in found, "no loss series"
    return {
        "link": 100 * link["loss_ratio"],
        "metrics": 100 * metric(found, "armada_push_loss_ratio", arm=arm),
    }


# --- a subscriber that blocks in its callback -------------------------------------------------

BLOCKER = """
import json, sys, threading, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("listen/endpoints", "[]")
session = zenoh.open(conf)
def block(sample):
    print("blocked", flush=True)
    threading.Event().wait()  # never returns: Zenoh's thread of this session is stuck
sub = session.declare_subscriber(sys.argv[2], block)
print("ready", flush=True)
threading.Event().wait()
"""


def blocked_subscriber(stack: Stack, *, block_s: float = 8.0) -> Result:
    arm = "b1"
    arms = [arm, *WITNESSES]
    result = Result(
        name="blocked_subscriber",
        item="A subscriber that blocks in its callback does not slow ingestion or other arms",
        what=(
            "A process subscribes to every key of one arm through the router and blocks "
            f"forever in its callback; watched for {block_s:g} s: the gateway's ingestion "
            "(/metrics) of every arm, and the other arms' joints at another subscriber."
        ),
        test=f"{TESTS}::test_a_blocked_subscriber_slows_nothing",
        rerun=f"{SCRIPT} --only blocked_subscriber --duration {block_s:g}",
    )
    with Timer(result):
        baseline = stack.watch.window(arms, 3.0)
        blocker = subprocess.Popen(
            [sys.executable, "-c", BLOCKER, stack.router.endpoint, keys.arm_selector("**", arm)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert blocker.stdout is not None
            assert blocker.stdout.readline().strip() == "ready"
            assert blocker.stdout.readline().strip() == "blocked"
            start, before = time.time(), stack.gateway.scrape()
            during = stack.watch.window(arms, block_s)
            if _witnesses_late(baseline, during):
                # One scheduling stall of ~100 ms on these two shared cores puts a 5 s
                # window's p99 past the limit for every arm alike, the blocked one's own
                # stream included. A slowdown the blocker causes lasts as long as it
                # blocks: it fails a second window too. The first is kept and noted.
                result.figures["during_first_window"] = {a: w.__dict__ for a, w in during.items()}
                result.notes.append("first window late for the witnesses: measured a second")
                during = stack.watch.window(arms, block_s)
            end, after = time.time(), stack.gateway.scrape()
            blocker_alive = blocker.poll() is None
        finally:
            blocker.kill()
            blocker.wait(5)
        ingest = {
            a: (
                metric(after, "armada_udp_datagrams_total", arm=a)
                - metric(before, "armada_udp_datagrams_total", arm=a)
            )
            / (end - start)
            for a in arms
        }
        link_gap = max(
            _gaps([t for t, _ in stack.watch.links_since(w, start) if t <= end], start, end)
            for w in WITNESSES
        )
        result.figures.update(
            block_s=block_s,
            ingestion_hz={a: rounded(v, 1) for a, v in ingest.items()},
            baseline={a: w.__dict__ for a, w in baseline.items()},
            during={a: w.__dict__ for a, w in during.items()},
            witness_link_max_gap_s=rounded(link_gap),
            blocker_still_blocked=blocker_alive,
        )
        for a in arms:
            result.check(f"{a} ingested at >= 95% of 200/s ({ingest[a]:.0f}/s)", ingest[a] >= 190)
        for w in WITNESSES:
            p99_limit = _p99_limit(baseline[w])
            result.check(
                f"{w} reached the other subscriber at >= 95% ({during[w].rate_hz:.0f}/s)",
                during[w].rate_hz >= 0.95 * baseline[w].rate_hz,
            )
            result.check(
                f"{w} p99 latency {during[w].p99_ms:.1f} ms (baseline "
                f"{baseline[w].p99_ms:.1f}; limit {p99_limit:.0f})",
                during[w].p99_ms <= p99_limit,
            )
        result.check(
            f"the witnesses' link came every second (max gap {link_gap:.2f} s)", link_gap < 2.0
        )
        worst = min(ingest.values())
        result.figure = (
            f"ingestion >= {worst:.0f}/s on every arm; witnesses "
            + ", ".join(
                f"{w} {during[w].rate_hz:.0f}/s p99 {during[w].p99_ms:.1f} ms" for w in WITNESSES
            )
            + f"; the blocked arm's own stream at the other subscriber {during[arm].rate_hz:.0f}/s"
        )
    return result


def _p99_limit(baseline: ArmWindow) -> float:
    return max(50.0, 3 * baseline.p99_ms)


def _witnesses_late(baseline: dict[str, ArmWindow], during: dict[str, ArmWindow]) -> bool:
    return any(during[w].p99_ms > _p99_limit(baseline[w]) for w in WITNESSES)


def _gaps(times: list[float], start: float, end: float) -> float:
    edges = [start, *times, end]
    return max(b - a for a, b in itertools.pairwise(edges))


# --- fleet service SIGKILLed mid-alarm -----------------------------------------------------


def fleet_sigkill(stack: Stack, *, rounds: int = 20, seed: int = 12) -> Result:
    arm = "k1"
    fleet_id = "fleet-kill"
    result = Result(
        name="fleet_sigkill",
        item="Fleet service SIGKILLed mid-alarm and restarted: no transition lost or doubled",
        what=(
            f"{rounds} rounds on one arm: a new error code is injected and the fleet service "
            "is SIGKILLed 0-150 ms later (seeded), restarted, the code cleared and the service "
            "SIGKILLed again 0-150 ms later, restarted. Then the journal and every event "
            "received on Zenoh (an advanced subscriber, as docs/fleet.md shows) are compared."
        ),
        test=f"{TESTS}::test_fleet_sigkilled_mid_alarm_loses_and_doubles_nothing",
        rerun=f"{SCRIPT} --only fleet_sigkill --rounds {rounds}",
    )
    assert stack.alarms is not None
    rng = random.Random(seed)
    journal = stack.tmp / f"{fleet_id}.sqlite3"
    codes = [0x7100 + n for n in range(rounds)]
    kills: Counter[str] = Counter()
    killed_at: list[float] = []
    restarts: list[float] = []
    with Timer(result), contextlib.ExitStack() as running:
        service: list[FleetProcess] = []

        def start() -> None:
            began = time.monotonic()
            proc = FleetProcess(
                stack.tmp, router=stack.router.endpoint, fleet_id=fleet_id, journal=journal
            )
            running.callback(proc.kill)
            proc.wait_ready()
            restarts.append(time.monotonic() - began)
            service[:] = [proc]

        def kill_soon(event_seen: Any) -> None:
            time.sleep(rng.uniform(0.0, 0.15))
            kills["after the event" if event_seen() else "before the event"] += 1
            killed_at.append(time.monotonic())
            service[0].proc.send_signal(signal.SIGKILL)
            service[0].proc.wait(5)

        start()
        for code in codes:
            since = time.time()
            stack.inject(arm, "arm_err", code=code)
            kill_soon(
                lambda c=code, s=since: _seen(stack, fleet_id, arm, code=c, state="raised", since=s)
            )
            start()
            alarm_event(
                stack.alarms,
                fleet_id,
                arm,
                "arm_error",
                "raised",
                since=since,
                timeout_s=15,
                code=code,
            )
            since = time.time()
            stack.inject(arm, "clear")
            kill_soon(
                lambda c=code, s=since: _seen(
                    stack, fleet_id, arm, code=c, state="cleared", since=s
                )
            )
            start()
            alarm_event(
                stack.alarms,
                fleet_id,
                arm,
                "arm_error",
                "cleared",
                since=since,
                timeout_s=15,
                code=code,
            )
        time.sleep(1.5)  # late (re)publications would arrive now
        exit_code = service[0].stop()
        rows = journal_rows(journal)
        timed = [(at, e) for at, e in stack.alarms.timed() if e.fleet == fleet_id]
        events = [e for _, e in timed]
        _compare_journal_and_zenoh(result, rows, events, codes)
        unexplained = _repeats_without_a_kill(timed, killed_at)
        result.check(
            f"every repeat follows a kill within {MARK_AFTER_S:g} s of the delivery before "
            f"it ({len(unexplained)} not)",
            not unexplained,
        )
        result.check(f"the last service stopped cleanly (exit {exit_code})", exit_code == 0)
        result.figures.update(
            rounds=rounds,
            kills=dict(kills),
            restart_s_median=rounded(percentile(restarts, 0.5), 2),
            restart_s_max=rounded(max(restarts), 2),
        )
    return result


def _repeats_without_a_kill(
    timed: list[tuple[float, payloads.AlarmEvent]], killed_at: list[float]
) -> list[tuple[str, str, int]]:
    """The repeated deliveries that no kill explains. A transition is marked published
    ``MARK_AFTER_S`` after its publication (fleet/outbox.py): a kill before that republishes
    it at the next start, same id and seq (docs/fleet.md "Delivery"; the consumer drops it).
    So each repeat must have a kill between a moment before the delivery before it (the
    kill may precede the arrival by Zenoh's latency) and ``MARK_AFTER_S`` after it."""
    last: dict[tuple[str, str, int], float] = {}
    unexplained: list[tuple[str, str, int]] = []
    for at, event in sorted(timed, key=lambda pair: pair[0]):
        key: tuple[str, str, int] = (event.id, event.state, event.seq)
        before = last.get(key)
        last[key] = at
        if before is not None and not any(
            before - 1.0 <= k <= before + MARK_AFTER_S + 0.25 for k in killed_at
        ):
            unexplained.append(key)
    return unexplained


def _seen(stack: Stack, fleet_id: str, arm: str, *, code: int, state: str, since: float) -> bool:
    assert stack.alarms is not None
    field = "raised_at" if state == "raised" else "cleared_at"
    return any(
        e.fleet == fleet_id
        and e.code == code
        and e.state == state
        and (getattr(e, field) or 0) >= since
        for e in stack.alarms.of(arm, "arm_error")
    )


def _compare_journal_and_zenoh(
    result: Result,
    rows: list[dict[str, Any]],
    events: list[payloads.AlarmEvent],
    codes: list[int],
) -> None:
    journaled = Counter((r["id"], r["state"]) for r in rows)
    by_code = {code: [r for r in rows if r.get("code") == code] for code in codes}
    seqs: dict[tuple[str, str], set[int]] = {}
    for e in events:
        seqs.setdefault((e.id, e.state), set()).add(e.seq)
    delivered = Counter((e.id, e.state, e.seq) for e in events)
    duplicates = sum(n - 1 for n in delivered.values())
    missing = [k for k in journaled if k not in seqs]
    unknown = [k for k in seqs if k not in journaled]
    doubled = [k for k, found in seqs.items() if len(found) > 1]
    row_seq = {(r["id"], r["state"]): r["seq"] for r in rows}
    wrong_seq = [k for k, found in seqs.items() if k in row_seq and row_seq[k] not in found]
    result.figures.update(
        journal_rows=len(rows),
        events_received=len(events),
        duplicate_deliveries=duplicates,
        missing_on_zenoh=len(missing),
        not_in_journal=len(unknown),
    )
    result.check(
        "the journal has each code raised once and cleared once, one alarm id each",
        all(
            sorted(r["state"] for r in found) == ["cleared", "raised"]
            and len({r["id"] for r in found}) == 1
            for found in by_code.values()
        ),
    )
    result.check("no transition twice in the journal", all(n == 1 for n in journaled.values()))
    result.check(f"every journaled transition reached Zenoh ({len(missing)} missing)", not missing)
    result.check(f"nothing on Zenoh the journal does not have ({len(unknown)})", not unknown)
    result.check(f"no transition on Zenoh under two seqs ({len(doubled)})", not doubled)
    result.check("every event on Zenoh has its journal seq", not wrong_seq)

    result.figure = (
        f"{len(rows)} journal rows, {len(events)} events received: {len(missing)} lost, "
        f"{len(doubled)} doubled, {duplicates} repeated deliveries"
    )


# --- Alertmanager down ---------------------------------------------------------------------


def alertmanager_outage(stack: Stack, *, outage_s: float = 30.0) -> Result:
    fleet_id = "fleet-am"
    result = Result(
        name="alertmanager_outage",
        item="Alertmanager down for 30 s: every alert delivered after it comes back",
        what=(
            f"Alertmanager (Debian's, storage kept) is stopped for {outage_s:g} s while, on "
            "four arms, one alarm that fired before clears, two are raised and one is raised "
            "and cleared; then it is started again on the same port."
        ),
        test=f"{TESTS}::test_alertmanager_down_every_alert_delivered_after",
        rerun=f"{SCRIPT} --only alertmanager_outage --duration {outage_s:g}",
    )
    assert stack.alarms is not None
    watcher = stack.alarms
    (stack.tmp / "am").mkdir(exist_ok=True)
    with (
        Timer(result),
        alertmanager_with_webhook(stack.tmp / "am") as (manager, webhook),
        contextlib.ExitStack() as running,
    ):
        fleet = FleetProcess(
            stack.tmp,
            router=stack.router.endpoint,
            fleet_id=fleet_id,
            journal=stack.tmp / f"{fleet_id}.sqlite3",
            sections={"alertmanager": {"url": manager.url}},
        )
        running.callback(fleet.kill)
        fleet.wait_ready()

        def raise_(arm: str, code: int) -> payloads.AlarmEvent:
            since = time.time()
            stack.inject(arm, "arm_err", code=code)
            return alarm_event(
                watcher, fleet_id, arm, "arm_error", "raised", since=since, timeout_s=10
            )

        def clear(arm: str) -> payloads.AlarmEvent:
            since = time.time()
            stack.inject(arm, "clear")
            return alarm_event(
                watcher, fleet_id, arm, "arm_error", "cleared", since=since, timeout_s=10
            )

        before = raise_("a1", 0x1001)
        wait_until(lambda: manager.alert(before.id) is not None, 15, "the first alert")
        wait_until(lambda: webhook.last_status(before.id) == "firing", 15, "its notification")
        manager.stop()
        down_at = time.time()
        firing = [raise_("a2", 0x1002), raise_("a3", 0x1003)]
        cleared_during = clear("a1")
        flash = raise_("a4", 0x1004)
        clear("a4")
        time.sleep(max(0.0, down_at + outage_s - time.time()))
        during = fleet.scrape()
        manager.start()
        want = {e.id for e in firing}
        delivered_s = wait_until(
            lambda: want <= manager.active_ids() and before.id not in manager.active_ids(),
            30,
            "the firing alerts in Alertmanager again",
        )
        drained_s = wait_until(
            lambda: (
                metric(fleet.scrape(), "armada_fleet_alertmanager_queued") == 0
                and metric(fleet.scrape(), "armada_fleet_alertmanager_up") == 1
            ),
            30,
            "the notifier's queue empty",
        )
        notified = poll_until(
            lambda: (
                all(webhook.last_status(i) == "firing" for i in want)
                and webhook.last_status(before.id) == "resolved"
            ),
            20,
        )
        after = fleet.scrape()
        stored = {i: manager.stored(i)["labels"] for i in want}
        result.figures.update(
            outage_s=outage_s,
            failed_posts_during=metric(during, "armada_fleet_alertmanager_failed_total"),
            up_during=metric(during, "armada_fleet_alertmanager_up"),
            queued_during=metric(during, "armada_fleet_alertmanager_queued"),
            in_alertmanager_after_s=rounded(delivered_s, 2),
            queue_empty_after_s=rounded(drained_s, 2),
            sent_total=metric(after, "armada_fleet_alertmanager_sent_total"),
            dropped_total=metric(after, "armada_fleet_alertmanager_dropped_total"),
            webhook_resolved_for_the_alarm_cleared_during=webhook.last_status(before.id),
            flash_alarm_id=flash.id,
        )
        result.check(
            "the fleet service counted the failed posts", result.figures["failed_posts_during"] > 0
        )
        result.check(
            "it showed Alertmanager down (alertmanager_up 0)", result.figures["up_during"] == 0
        )
        result.check(
            f"the two alarms raised during the outage fire in Alertmanager {delivered_s:.1f} s "
            "after it is back, the one cleared during it does not (< 15 s: the notifier's "
            "status probe every 5 s, its back-off at most 10 s)",
            delivered_s < 15,
        )
        result.check(
            "with their labels (arm, alertname, fleet)",
            all(
                s["fleet"] == fleet_id and s["alertname"] == "ArmadaArmError"
                for s in stored.values()
            ),
        )
        result.check(
            f"the queue drained ({drained_s:.1f} s), nothing dropped",
            metric(after, "armada_fleet_alertmanager_dropped_total") == 0,
        )
        result.check("the receiver was notified: two firing, the cleared one resolved", notified)
        result.check(
            "the alarm cleared during the outage is resolved", cleared_during.id == before.id
        )
        result.figure = (
            f"{outage_s:g} s down: {result.figures['failed_posts_during']:g} failed posts counted; "
            f"every alert in Alertmanager {delivered_s:.1f} s after it is back, queue empty after "
            f"{drained_s:.1f} s, receiver notified"
        )
        assert fleet.stop() == 0
    return result


# --- the journal's disk full or read-only ---------------------------------------------------


def journal_failures(stack: Stack) -> Result:
    arm = "j1"
    fleet_id = "fleet-journal"
    result = Result(
        name="journal_full_or_read_only",
        item="Disk full or a read-only journal directory: the service says so, alarms on, counts",
        what=(
            "While the fleet service runs, its journal refuses writes twice: disk full "
            "(RLIMIT_FSIZE of the running process set to 1 byte with prlimit: the kernel "
            "refuses every write, root too) and read-only (the immutable attribute, chattr +i, "
            "on the journal's directory, file and WAL: root too). In each, an alarm is raised "
            "and cleared; then writes are allowed again and one more alarm is raised and cleared."
        ),
        test=f"{TESTS}::test_journal_full_or_read_only_alarms_go_on_and_are_counted",
        rerun=f"{SCRIPT} --only journal_full_or_read_only",
    )
    assert stack.alarms is not None
    watcher = stack.alarms
    folder = stack.tmp / "journal-dir"
    folder.mkdir(exist_ok=True)
    journal = folder / "journal.sqlite3"
    with Timer(result), contextlib.ExitStack() as running:
        fleet = FleetProcess(
            stack.tmp, router=stack.router.endpoint, fleet_id=fleet_id, journal=journal
        )
        running.callback(fleet.kill)
        fleet.wait_ready()
        code = iter(range(0x7201, 0x7300))

        def cycle() -> list[payloads.AlarmEvent]:
            value = next(code)
            since = time.time()
            stack.inject(arm, "arm_err", code=value)
            raised = alarm_event(
                watcher, fleet_id, arm, "arm_error", "raised", since=since, timeout_s=10, code=value
            )
            since = time.time()
            stack.inject(arm, "clear")
            cleared = alarm_event(
                watcher,
                fleet_id,
                arm,
                "arm_error",
                "cleared",
                since=since,
                timeout_s=10,
                code=value,
            )
            return [raised, cleared]

        figures: dict[str, Any] = {}
        refusals: list[tuple[str, Callable[[], contextlib.AbstractContextManager[None]]]] = [
            ("disk_full", lambda: _fsize_limit(fleet.proc.pid)),
            ("read_only", lambda: _immutable(folder, journal)),
        ]
        for name, refusing in refusals:
            mark = len(fleet.stderr.lines)
            with refusing():
                failing = cycle()
                during = fleet.scrape()
            logged = [line for line in fleet.stderr.lines[mark:] if " ERROR " in line]
            recovered = cycle()
            after = fleet.scrape()
            figures[name] = {
                "published_while_failing": len(failing),
                "seq_while_failing": [e.seq for e in failing],
                "journal_up_while_failing": metric(during, "armada_fleet_journal_up"),
                "write_errors_while_failing": metric(
                    during, "armada_fleet_journal_write_errors_total"
                ),
                "journal_up_after": metric(after, "armada_fleet_journal_up"),
                "error_lines": len(logged),
                "first_error": logged[0].split(": ", 1)[-1] if logged else "",
                "seq_after": [e.seq for e in recovered],
            }
        time.sleep(0.5)  # the last events on their way
        final = fleet.scrape()
        exit_code = fleet.stop()
        rows = journal_rows(journal)
        events = [e for e in watcher.snapshot() if e.fleet == fleet_id]
        unjournaled = [e for e in events if e.seq == 0]
        refused = metric(final, "armada_fleet_journal_write_errors_total")
        result.figures.update(
            figures,
            journal_rows=len(rows),
            events_published=len(events),
            events_not_journaled=len(unjournaled),
            write_errors_total=refused,
            exit_code=exit_code,
        )
        for name, found in figures.items():
            label = name.replace("_", " ")
            result.check(
                f"{label}: the alarm raised and cleared on Zenoh meanwhile, without a seq "
                f"({found['seq_while_failing']})",
                found["published_while_failing"] == 2 and found["seq_while_failing"] == [0, 0],
            )
            result.check(
                f"{label}: journal_up 0 while failing", found["journal_up_while_failing"] == 0
            )
            result.check(
                f"{label}: said so once, clearly: {found['first_error']!r}",
                found["error_lines"] == 1
                and "cannot append" in found["first_error"]
                and "still published" in found["first_error"],
            )
            result.check(
                f"{label}: journaled again afterwards (seq {found['seq_after']}, journal_up 1)",
                all(s > 0 for s in found["seq_after"]) and found["journal_up_after"] == 1,
            )
        # a refused write is a group's commit (one or more transitions) or the commit of
        # earlier groups' marks, made MARK_AFTER_S later when no group carries them
        # (fleet/outbox.py): at most two per transition published without a seq
        result.check(
            f"every write it could not make counted ({refused:g} write errors, "
            f"{len(unjournaled)} events published without a seq)",
            len(figures) <= refused <= 2 * len(unjournaled) and len(unjournaled) >= 4,
        )
        written = {(e.id, e.state, e.seq) for e in events if e.seq > 0}
        result.check(
            f"the journal has exactly what it could write ({len(rows)} rows)",
            {(r["id"], r["state"], r["seq"]) for r in rows} == written,
        )
        result.check("the service stopped cleanly", exit_code == 0)
        result.figure = (
            f"disk full, then read-only: every transition published ({len(unjournaled)} without "
            f"a journal seq), each refused write counted ({refused:g}), one ERROR line per "
            "episode; journaled again once writes are allowed"
        )
    return result


@contextlib.contextmanager
def _fsize_limit(pid: int) -> Iterator[None]:
    """The running process may write no byte beyond offset 1 to any file (root included)."""
    old = resource.prlimit(pid, resource.RLIMIT_FSIZE)
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (1, old[1]))
    try:
        yield
    finally:
        resource.prlimit(pid, resource.RLIMIT_FSIZE, old)


@contextlib.contextmanager
def _immutable(folder: Path, journal: Path) -> Iterator[None]:
    """chattr +i on the journal's directory, file and WAL: writes refused for root too.

    The shared-memory index (-shm) stays writable: SQLite writes it through mmap, where the
    kernel would answer an immutable file with SIGBUS instead of an error.
    """
    paths = [str(p) for p in (folder, journal, Path(f"{journal}-wal")) if p.exists()]
    subprocess.run(["chattr", "+i", *paths], check=True)
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", *paths], check=True)


# --- the Zenoh router SIGKILLed ------------------------------------------------------------


def router_outage(tmp: Path, *, outage_s: float = 10.0) -> Result:
    arms = ["o1", "o2"]
    result = Result(
        name="router_sigkill",
        item="Zenoh router SIGKILLed for 10 s and restarted",
        what=(
            f"The router of a stack (gateway and fleet service its clients, two arms) is "
            f"SIGKILLed, and {outage_s:g} s later started again on the same endpoint; the "
            "fleet service raises arm_offline for both arms during the outage."
        ),
        test=f"{TESTS}::test_router_sigkilled_and_restarted",
        rerun=f"{SCRIPT} --only router_sigkill --duration {outage_s:g}",
    )
    plans = [ArmPlan(a, cycle=2) for a in arms]
    with (
        Timer(result),
        running_stack(tmp, plans, fleet={}) as stack,
        contextlib.ExitStack() as later,
    ):
        assert stack.alarms is not None and stack.fleet is not None
        fleet_id = stack.fleet.fleet_id
        stack.wait_streaming(arms)
        port = stack.router.port
        killed_at = time.time()
        stack.router.proc.send_signal(signal.SIGKILL)
        stack.router.proc.wait(5)
        time.sleep(outage_s)
        counts = {a: stack.watch.count(a) for a in arms}
        restarted_at = time.time()
        router = RouterProcess(port)
        later.callback(router.kill)
        router_up_s = time.time() - restarted_at
        data_s = wait_until(
            lambda: all(stack.watch.count(a) > counts[a] + 10 for a in arms), 30, "data again"
        )
        alive_s = wait_until(lambda: _alive(stack) >= set(arms), 30, "liveliness tokens again")
        fleet_s = wait_until(lambda: _fleet_online(stack) >= set(arms), 30, "the fleet service")
        offline = {
            a: alarm_event(
                stack.alarms, fleet_id, a, "arm_offline", "raised", since=killed_at, timeout_s=30
            )
            for a in arms
        }
        got_s = time.time() - restarted_at
        cleared = {
            a: alarm_event(
                stack.alarms, fleet_id, a, "arm_offline", "cleared", since=killed_at, timeout_s=30
            )
            for a in arms
        }
        raised_during = all(killed_at <= e.raised_at < restarted_at for e in offline.values())
        journal = [
            payloads.AlarmEvent.model_validate(e)
            for body in query(stack.session, keys.fleet_alarms_key(), "all", timeout_s=10)
            for e in body
        ]
        mine = {(e.id, e.state) for e in journal if e.fleet == fleet_id}
        received = {(e.id, e.state) for e in stack.alarms.snapshot() if e.fleet == fleet_id}
        result.figures.update(
            outage_s=outage_s,
            router_started_s=rounded(router_up_s, 2),
            gateway_data_after_s=rounded(data_s + router_up_s, 2),
            liveliness_after_s=rounded(alive_s + data_s + router_up_s, 2),
            fleet_answering_after_s=rounded(fleet_s + alive_s + data_s + router_up_s, 2),
            outage_alarms_received_after_s=rounded(got_s, 2),
            journal_transitions=len(mine),
            missing_at_subscriber=len(mine - received),
            subscriber_misses=stack.alarms.misses,
        )
        figures = result.figures
        result.check(
            f"the gateway's data flows again by itself ({figures['gateway_data_after_s']} s "
            "after the restart; < 15 s)",
            figures["gateway_data_after_s"] < 15,
        )
        result.check(
            f"every arm's liveliness token is back ({figures['liveliness_after_s']} s; < 15 s)",
            figures["liveliness_after_s"] < 15,
        )
        result.check(
            "the fleet service answers again and sees both arms online "
            f"({figures['fleet_answering_after_s']} s; < 15 s)",
            figures["fleet_answering_after_s"] < 15,
        )
        result.check("arm_offline raised during the outage for both arms", raised_during)
        result.check("those alarms reached the subscriber after the outage", len(offline) == 2)
        result.check("and their clears", len(cleared) == 2)
        result.check(
            f"every journaled transition reached the subscriber ({len(mine - received)} missing)",
            mine <= received,
        )
        result.check(
            "the gateway and the fleet service kept running",
            stack.gateway.proc.poll() is None and stack.fleet.proc.poll() is None,
        )
        result.figure = (
            f"after a {outage_s:g} s outage: data {result.figures['gateway_data_after_s']:.1f} s, "
            f"liveliness {result.figures['liveliness_after_s']:.1f} s, fleet "
            f"{result.figures['fleet_answering_after_s']:.1f} s after the restart; outage "
            f"alarms delivered after {got_s:.1f} s"
        )
    return result


def _alive(stack: Stack) -> set[str]:
    found = set()
    for reply in stack.session.liveliness().get(keys.alive_selector(), timeout=2.0):
        if reply.ok is not None:
            parsed = keys.parse_arm_key(str(reply.ok.key_expr))
            if parsed is not None:
                found.add(parsed[0])
    return found


def _fleet_online(stack: Stack) -> set[str]:
    try:
        bodies = query(stack.session, keys.fleet_arms_key(), timeout_s=2.0)
    except AssertionError:
        return set()
    return {row["arm"] for body in bodies for row in body if row["online"]}

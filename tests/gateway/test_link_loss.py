"""Datagram loss as a figure (issue 19, item 3): on ``link``, in /metrics, in ``armada watch``.

The loss is ``1 - received / expected`` with ``expected = window / push period`` (the
configured cycle), over the rate window, known only once the arm has streamed for
``LOSS_MIN_WINDOW_S``. The window arithmetic is checked on an ``ArmMonitor`` with its
injected clock; the figure itself through real processes: ``armada sim`` dropping 20% of
one arm's datagrams at random, ``armada gateway`` and a router, read from ``link`` over
Zenoh, from ``/metrics`` and from ``armada watch --plain``.
"""

from __future__ import annotations

import re
import statistics
import subprocess
import time
from collections.abc import Iterator
from typing import Any

import pytest

from armada.contract import keys
from armada.tools.watch import Board, summary_line
from gateway.monitor import LOSS_MIN_WINDOW_S, RATE_WINDOW_S, ArmMonitor
from testbed.gateway import LINK_WITHOUT_LOSS
from testbed.processes import ARMADA
from testbed.stack import ArmPlan, Stack, metric, running_stack
from testbed.waiting import wait_until

# --- the window, on the monitor's clock -------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def streaming_monitor(clock: Clock, period_s: float = 0.005) -> ArmMonitor:
    monitor = ArmMonitor(
        arm_id="a1", host="127.0.0.1", stale_after_s=0.5, push_period_s=period_s, clock=clock
    )
    monitor.push_state = "streaming"
    return monitor


def stream(monitor: ArmMonitor, clock: Clock, seconds: int, per_second: int) -> None:
    """``seconds`` of ``per_second`` accepted datagrams, the rate sampled once a second."""
    for _ in range(seconds):
        clock.now += 1.0
        monitor.counters.datagrams += per_second
        monitor.sample_rate()


def test_loss_is_unknown_for_five_seconds_of_streaming_then_reads_the_missing_share() -> None:
    clock = Clock()
    monitor = streaming_monitor(clock)  # 200/s expected
    monitor.sample_rate()  # the first mark while streaming: the window starts here
    stream(monitor, clock, int(LOSS_MIN_WINDOW_S) - 1, 160)
    assert monitor.loss_ratio is None and monitor.loss_window_s is None
    stream(monitor, clock, 1, 160)
    assert monitor.loss_window_s == LOSS_MIN_WINDOW_S
    assert monitor.loss_ratio == pytest.approx(0.2)
    stream(monitor, clock, 20, 150)  # the window moves on: only the last 10 s count
    assert monitor.loss_window_s == pytest.approx(RATE_WINDOW_S)
    assert monitor.loss_ratio == pytest.approx(0.25)


def test_expected_comes_from_the_configured_cycle_and_more_is_no_negative_loss() -> None:
    clock = Clock()
    monitor = streaming_monitor(clock, period_s=0.010)  # cycle 2: 100/s expected
    monitor.sample_rate()
    stream(monitor, clock, 6, 90)
    assert monitor.loss_ratio == pytest.approx(0.1)
    stream(monitor, clock, 12, 104)  # a controller a little fast: clamped at 0
    assert monitor.loss_ratio == 0.0


def test_a_push_that_is_not_streaming_has_no_loss_and_the_window_starts_again() -> None:
    clock = Clock()
    monitor = ArmMonitor(
        arm_id="a1", host="127.0.0.1", stale_after_s=0.5, push_period_s=0.005, clock=clock
    )
    stream(monitor, clock, 8, 0)  # configuring: nothing expected yet
    assert monitor.loss_ratio is None
    monitor.push_state = "streaming"  # the first datagram 8 s after the window began
    stream(monitor, clock, 6, 200)
    assert monitor.loss_ratio == pytest.approx(0.0)  # the 8 s before are not loss
    monitor.push_state = "stale"
    stream(monitor, clock, 3, 0)
    assert monitor.loss_ratio is None and monitor.loss_window_s is None
    monitor.push_state = "streaming"
    stream(monitor, clock, 5, 200)  # the window starts at the first reading while streaming
    assert monitor.loss_ratio is None  # it covers 4 s: not known yet
    stream(monitor, clock, 1, 200)
    assert monitor.loss_ratio == pytest.approx(0.0)
    monitor.set_phase("down", "the TCP link is gone")  # the transition's link says no loss
    assert monitor.refresh("again") == "down"
    assert monitor.loss_ratio is None and monitor.loss_window_s is None


# --- through the real processes ---------------------------------------------------------------

DROPPING = "ld"  # 20% dropped by the simulator, cycle 1 (200/s)
CLEAN = "lz"  # nothing dropped, cycle 2 (100/s): a gateway that ignored the cycle reads 50%
PERCENT = 20.0
#: The figure of the dropping arm is 0.20 +- this. A window holds about 2,000 datagrams:
#: the random drop alone has a sigma of 0.9 points, the window's ends +-1 datagram each.
TOLERANCE = 0.04
#: The clean arm reads at most this (a simulator that falls behind on a loaded machine).
CLEAN_AT_MOST = 0.02


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    plans = [ArmPlan(DROPPING, cycle=1), ArmPlan(CLEAN, cycle=2)]
    with running_stack(tmp_path_factory.mktemp("loss"), plans) as running:
        running.sim.inject(running.index(DROPPING), "drop", percent=PERCENT)
        running.wait_streaming([DROPPING, CLEAN])
        yield running


def known_loss(stack: Stack, arm: str, timeout_s: float) -> dict[str, Any]:
    """The arm's latest link body once it says a loss over a full window."""
    found: list[dict[str, Any]] = []

    def full() -> bool:
        link = stack.watch.link(arm)
        if link is None or link.get("loss_window_s") is None:
            return False
        found[:] = [link]
        return bool(link["loss_window_s"] >= RATE_WINDOW_S)

    wait_until(full, timeout_s, f"{arm}: loss over a full window on link", poll_s=0.1)
    return found[0]


def test_twenty_percent_dropped_reads_twenty_percent_on_link_and_in_metrics(stack: Stack) -> None:
    known_loss(stack, DROPPING, timeout_s=30.0)
    known_loss(stack, CLEAN, timeout_s=30.0)
    link_readings: dict[str, list[float]] = {DROPPING: [], CLEAN: []}
    metric_readings: dict[str, list[float]] = {DROPPING: [], CLEAN: []}
    for _ in range(5):  # a reading a second: the median of overlapping windows
        found = stack.gateway.scrape()
        for arm in (DROPPING, CLEAN):
            link = stack.watch.link(arm)
            assert link is not None and link["loss_ratio"] is not None, link
            link_readings[arm].append(link["loss_ratio"])
            assert ("armada_push_loss_ratio", (("arm", arm),)) in found, arm
            metric_readings[arm].append(metric(found, "armada_push_loss_ratio", arm=arm))
        time.sleep(1.0)
    dropped = stack.sim.arms()[stack.index(DROPPING)]
    actual = dropped["datagrams_dropped"] / (
        dropped["datagrams_dropped"] + dropped["datagrams_sent"]
    )
    figures = f"link {link_readings}, metrics {metric_readings}, simulator dropped {actual:.3f}"
    print(figures)
    for readings in (link_readings, metric_readings):
        assert abs(statistics.median(readings[DROPPING]) - PERCENT / 100) <= TOLERANCE, figures
        assert statistics.median(readings[CLEAN]) <= CLEAN_AT_MOST, figures


def test_watch_shows_the_loss(stack: Stack) -> None:
    known_loss(stack, DROPPING, timeout_s=30.0)
    done = subprocess.run(
        [*ARMADA, "watch", "--plain", "--connect", stack.router.endpoint, "--duration", "7"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    shown = re.findall(rf"^{DROPPING}: .*?, loss ([0-9.]+)%, ", done.stdout, re.MULTILINE)
    assert shown, done.stdout
    assert abs(float(shown[-1]) - PERCENT) <= 100 * TOLERANCE, done.stdout
    clean = re.findall(rf"^{CLEAN}: .*?, loss ([0-9.]+)%, ", done.stdout, re.MULTILINE)
    assert clean and float(clean[-1]) <= 100 * CLEAN_AT_MOST, done.stdout


def test_a_stopped_push_is_a_state_not_a_loss_and_a_resumed_one_starts_a_new_window(
    stack: Stack,
) -> None:
    known_loss(stack, CLEAN, timeout_s=30.0)
    stack.sim.inject(stack.index(CLEAN), "stop_push")
    try:
        stopped = time.time()
        stale = stack.watch.first_link(
            CLEAN, stopped, 10.0, lambda body: body["push_state"] != "streaming"
        )
        assert stale["loss_ratio"] is None and stale["loss_window_s"] is None, stale

        def gone_from_metrics() -> bool:
            return ("armada_push_loss_ratio", (("arm", CLEAN),)) not in stack.gateway.scrape()

        wait_until(gone_from_metrics, 10.0, f"{CLEAN}: no loss series while not streaming")
    finally:
        stack.sim.inject(stack.index(CLEAN), "resume_push")
    resumed = time.time()
    again = stack.watch.first_link(
        CLEAN, resumed, 20.0, lambda body: body["push_state"] == "streaming"
    )
    assert again["loss_ratio"] is None, again  # streaming again for under 5 s
    known = stack.watch.first_link(
        CLEAN, resumed, 20.0, lambda body: body["loss_ratio"] is not None
    )
    assert known["loss_window_s"] >= LOSS_MIN_WINDOW_S, known
    assert known["loss_ratio"] <= CLEAN_AT_MOST, known  # the silence before is not loss


def test_the_board_renders_the_loss_column() -> None:
    from rich.console import Console

    board = Board()
    link = (
        b'{"arm":"a1","ts":1.0,"seq":5,"push_state":"streaming","controller_connected":true,'
        b'"push_target":"127.0.0.1:1","last_datagram_ts":1.0,"rate_hz":160.0,'
        b'"loss_ratio":0.2013,"loss_window_s":10.2,"datagrams":5,'
        b'"decode_errors":0,"decode_errors_by_reason":{},"rejected":0,"reassertions":0,'
        b'"reassertions_by_reason":{},"takeovers":0}'
    )
    board.feed_sample(keys.arm_key("a1", "link"), link)
    console = Console(record=True, width=160)
    from armada.tools.watch import render

    console.print(render(board))
    text = console.export_text()
    assert "loss" in text and "20.1%" in text, text
    assert ", loss 20.1%, " in summary_line(board.arms["a1"], [])


def test_a_link_of_an_older_gateway_has_no_loss() -> None:
    board = Board()
    board.feed_sample(keys.arm_key("a1", "link"), LINK_WITHOUT_LOSS)
    assert board.bad_samples == 0
    assert ", loss -, " in summary_line(board.arms["a1"], [])


@pytest.mark.parametrize("bad", [b"-0.1", b"1.5", b"NaN"])
def test_a_loss_beyond_0_to_1_is_refused_by_the_model(bad: bytes) -> None:
    board = Board()
    link = (
        b'{"arm":"a1","ts":1.0,"seq":5,"push_state":"streaming","controller_connected":true,'
        b'"push_target":"127.0.0.1:1","last_datagram_ts":1.0,"rate_hz":200.0,"datagrams":5,'
        b'"loss_ratio":' + bad + b',"loss_window_s":10.0,'
        b'"decode_errors":0,"decode_errors_by_reason":{},"rejected":0,"reassertions":0,'
        b'"reassertions_by_reason":{},"takeovers":0}'
    )
    board.feed_sample(keys.arm_key("a1", "link"), link)
    assert board.bad_samples == 1 and "a1" not in board.arms

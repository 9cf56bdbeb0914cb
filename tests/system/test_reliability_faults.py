"""Faults survived, through the running system (issue 12, "Faults survived").

The scenarios are testbed/reliability/faults.py (``benchmarks/reliability/faults.py`` runs
them at full size); each test runs one at CI size on the shared stack (a module fixture)
and asserts its checks.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from testbed.reliability.faults import (
    alertmanager_outage,
    blocked_subscriber,
    controller_reboot,
    datagram_loss,
    fault_stack,
    fleet_sigkill,
    hostile_controllers,
    journal_failures,
    router_outage,
    takeover,
    tcp_cut,
    udp_lost,
)
from testbed.stack import Stack


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with fault_stack(tmp_path_factory.mktemp("faults")) as running:
        yield running


def test_controller_reboot_ten_times_in_a_row(stack: Stack) -> None:
    controller_reboot(stack, rounds=10, down_s=1.0).assert_passed()


def test_push_taken_over_by_another_tool(stack: Stack) -> None:
    takeover(stack).assert_passed()


def test_tcp_cut_while_udp_continues(stack: Stack) -> None:
    tcp_cut(stack, cut_s=4.0).assert_passed()


def test_udp_lost_while_tcp_stays(stack: Stack) -> None:
    udp_lost(stack, lost_s=4.0).assert_passed()


def test_hostile_controllers_stay_with_their_arm(stack: Stack) -> None:
    hostile_controllers(stack, observe_s=5.0).assert_passed()


def test_twenty_percent_loss_reads_twenty_percent(stack: Stack) -> None:
    datagram_loss(stack, percent=20.0).assert_passed()


def test_a_blocked_subscriber_slows_nothing(stack: Stack) -> None:
    blocked_subscriber(stack, block_s=5.0).assert_passed()


def test_fleet_sigkilled_mid_alarm_loses_and_doubles_nothing(stack: Stack) -> None:
    fleet_sigkill(stack, rounds=3).assert_passed()


def test_alertmanager_down_every_alert_delivered_after(stack: Stack) -> None:
    alertmanager_outage(stack, outage_s=12.0).assert_passed()


def test_journal_full_or_read_only_alarms_go_on_and_are_counted(stack: Stack) -> None:
    journal_failures(stack).assert_passed()


def test_router_sigkilled_and_restarted(tmp_path: Path) -> None:
    router_outage(tmp_path, outage_s=10.0).assert_passed()

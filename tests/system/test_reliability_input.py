"""Bad input, through the running system (issue 12, "Bad input").

The scenarios are testbed/reliability/input.py (``benchmarks/reliability/input.py`` runs
them at full size); each test runs one at CI size on the shared stack (a module fixture)
and asserts its checks.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from testbed.reliability.input import (
    flood,
    input_stack,
    long_tcp_lines,
    malformed_configs,
    mutated_input,
    scrape_storm,
    spoofed_sources,
)
from testbed.stack import Stack


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with input_stack(tmp_path_factory.mktemp("input")) as running:
        yield running


def test_mutated_datagrams_are_counted_published_and_harm_nothing(stack: Stack) -> None:
    mutated_input(stack, count=1000, rate_hz=1000.0).assert_passed()


def test_a_flood_on_one_arm_leaves_the_others_their_rate_and_latency(stack: Stack) -> None:
    flood(stack, count=50_000, seconds=3.0).assert_passed()


def test_spoofed_sources_are_counted_and_never_published(stack: Stack) -> None:
    spoofed_sources(stack, count=2000).assert_passed()


def test_oversized_and_endless_reply_lines_are_reset_and_counted(stack: Stack) -> None:
    long_tcp_lines(stack, observe_s=5.0).assert_passed()


def test_malformed_configs_exit_2_naming_the_key(tmp_path: Path) -> None:
    malformed_configs(tmp_path).assert_passed()


def test_scrape_storms_leave_ingestion_its_rate(stack: Stack) -> None:
    scrape_storm(stack, seconds=2.0).assert_passed()

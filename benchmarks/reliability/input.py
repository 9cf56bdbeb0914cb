"""Bad input (issue 12): the scenarios of testbed/reliability/input.py, full size.

    .venv/bin/python benchmarks/reliability/input.py                        # all, in order
    .venv/bin/python benchmarks/reliability/input.py --only mutated_datagrams --count 100000
    .venv/bin/python benchmarks/reliability/input.py --only metrics_storm --duration 30

Real processes on 127.0.0.1 sharing one stack (started once). Each scenario writes
``results/<name>.json``; ``report.py`` turns them into docs/reliability.md. Exit status 1
when a scenario failed.
"""

from __future__ import annotations

import sys

import reliability_runner as runner
from reliability_runner import Context, Scenario

import testbed.reliability.input as bad_input
from testbed.results import Result


def _mutated(c: Context) -> Result:
    return bad_input.mutated_input(c.stack, count=runner.option(c.args, "count", 100_000))


def _flood(c: Context) -> Result:
    return bad_input.flood(
        c.stack, count=runner.option(c.args, "count", 50_000), seconds=c.duration(3.0)
    )


def _spoofed(c: Context) -> Result:
    return bad_input.spoofed_sources(c.stack, count=runner.option(c.args, "count", 2000))


SCENARIOS = [
    Scenario("mutated_datagrams", _mutated, "--count seeded datagrams (100000)"),
    Scenario("bad_datagram_flood", _flood, "--count bad datagrams (50000) in --duration s (3)"),
    Scenario("spoofed_sources", _spoofed, "--count spoofed datagrams (2000)"),
    Scenario(
        "oversized_tcp_lines",
        lambda c: bad_input.long_tcp_lines(c.stack, observe_s=c.duration(10.0)),
        "oversized and endless reply lines watched --duration s (10)",
    ),
    Scenario(
        "malformed_configs",
        lambda c: bad_input.malformed_configs(c.workdir("configs")),
        "every kind of bad file",
    ),
    Scenario(
        "metrics_storm",
        lambda c: bad_input.scrape_storm(c.stack, seconds=c.duration(10.0)),
        "scrape waves for --duration s (10) on each endpoint",
    ),
]


def main() -> int:
    parser = runner.parser((__doc__ or "").splitlines()[0], SCENARIOS)
    parser.add_argument("--count", type=int, help="datagrams (each scenario has its default)")
    return runner.run(parser.parse_args(), SCENARIOS, bad_input.input_stack)


if __name__ == "__main__":
    sys.exit(main())

"""Faults survived (issue 12): the scenarios of testbed/reliability/faults.py, full size.

    .venv/bin/python benchmarks/reliability/faults.py                       # all, in order
    .venv/bin/python benchmarks/reliability/faults.py --only controller_reboot --duration 10
    .venv/bin/python benchmarks/reliability/faults.py --only fleet_sigkill --rounds 20

Real processes on 127.0.0.1 (armada sim, gateway, router, fleet; Debian's Alertmanager).
Most scenarios share one stack, started once; the router outage has its own. Each writes
``results/<name>.json``; ``report.py`` turns them into docs/reliability.md. Exit status 1
when a scenario failed.
"""

from __future__ import annotations

import sys

import reliability_runner as runner
from reliability_runner import Context, Scenario

from testbed.reliability import faults
from testbed.results import Result


def _reboot(c: Context) -> Result:
    return faults.controller_reboot(
        c.stack, rounds=runner.option(c.args, "rounds", 10), down_s=c.duration(1.0)
    )


def _sigkill(c: Context) -> Result:
    return faults.fleet_sigkill(c.stack, rounds=runner.option(c.args, "rounds", 20))


def _long_reboot(c: Context) -> Result:
    return faults.controller_reboot(
        c.stack, rounds=runner.option(c.args, "rounds", 10), down_s=c.duration(10.0)
    )


SCENARIOS = [
    Scenario("controller_reboot", _reboot, "--rounds reboots (10), each --duration s down (1)"),
    Scenario(
        "controller_reboot_10s",
        _long_reboot,
        "the same with 10 s reboots (the back-off has grown to 8 s by then)",
    ),
    Scenario("push_takeover", lambda c: faults.takeover(c.stack), "one takeover, then three"),
    Scenario(
        "tcp_cut_udp_continues",
        lambda c: faults.tcp_cut(c.stack, cut_s=c.duration(5.0)),
        "the TCP link cut for --duration s (5)",
    ),
    Scenario(
        "udp_lost_tcp_stays",
        lambda c: faults.udp_lost(c.stack, lost_s=c.duration(4.0)),
        "every datagram lost for --duration s (4)",
    ),
    Scenario(
        "hostile_controllers",
        lambda c: faults.hostile_controllers(c.stack, observe_s=c.duration(10.0)),
        "reset, silent and garbage controllers watched --duration s (10)",
    ),
    Scenario(
        "datagram_loss_20",
        lambda c: faults.datagram_loss(c.stack, observe_s=c.duration(60.0)),
        "20% loss read once a second for --duration s (60)",
    ),
    Scenario(
        "blocked_subscriber",
        lambda c: faults.blocked_subscriber(c.stack, block_s=c.duration(60.0)),
        "a subscriber blocked for --duration s (60)",
    ),
    Scenario("fleet_sigkill", _sigkill, "--rounds rounds of two SIGKILLs (20)"),
    Scenario(
        "alertmanager_outage",
        lambda c: faults.alertmanager_outage(c.stack, outage_s=c.duration(30.0)),
        "Alertmanager down --duration s (30)",
    ),
    Scenario(
        "journal_full_or_read_only",
        lambda c: faults.journal_failures(c.stack),
        "disk full, then read-only",
    ),
    Scenario(
        "router_sigkill",
        lambda c: faults.router_outage(c.workdir("router"), outage_s=c.duration(10.0)),
        "the router SIGKILLed for --duration s (10); a stack of its own",
    ),
]


def main() -> int:
    parser = runner.parser((__doc__ or "").splitlines()[0], SCENARIOS)
    parser.add_argument(
        "--rounds", type=int, help="reboots (controller_reboot, 10) or rounds (fleet_sigkill, 20)"
    )
    return runner.run(parser.parse_args(), SCENARIOS, faults.fault_stack)


if __name__ == "__main__":
    sys.exit(main())

"""The soak (issue 12, "Long runs"): testbed/reliability/soak.py for as long as asked.

    .venv/bin/python benchmarks/reliability/soak.py --duration 3600        # the hour
    .venv/bin/python benchmarks/reliability/soak.py --duration 60          # what CI runs

Ten simulated arms with faults cycling through gateway, router and fleet service (all
processes); RSS, file descriptors, threads, journal size and loss sampled, with their
slopes. Writes ``results/soak.json`` (under 10 min) or ``results/soak_<h>h.json``.
"""

from __future__ import annotations

import sys

import reliability_runner as runner
from reliability_runner import Context, Scenario

from testbed.reliability import soak
from testbed.results import Result


def _soak(c: Context) -> Result:
    duration = c.duration(3600.0)
    return soak.soak(
        c.workdir("soak"),
        duration_s=duration,
        arms=runner.option(c.args, "arms", 10),
        sample_every_s=5.0 if duration < 600 else 30.0,
    )


SCENARIOS = [Scenario("soak", _soak, "--arms arms (10) for --duration s (3600)")]


def main() -> int:
    parser = runner.parser((__doc__ or "").splitlines()[0], SCENARIOS)
    parser.add_argument("--arms", type=int, help="simulated arms (10)")
    return runner.run(parser.parse_args(), SCENARIOS)


if __name__ == "__main__":
    sys.exit(main())

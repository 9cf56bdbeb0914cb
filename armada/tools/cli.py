"""The ``armada`` console script: one subcommand per program.

Each program has a light ``cli`` module with ``add_arguments(parser)`` and
``run(args) -> int``; ``run`` imports the program's runtime, so building the parser
never imports Zenoh or opens anything. A target ``"module:name"`` names an object in the
module that has the two functions (one module serving several subcommands).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any

from armada import __version__
from armada.runtime import logs, zclient

#: subcommand -> (module with add_arguments/run, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("simulator.cli", "simulate one or more RealMan arm controllers on 127.0.0.1"),
    "gateway": ("gateway.cli", "own each arm's realtime push and republish it on Zenoh"),
    "demo": (
        "armada.tools.demo",
        "run simulated arms and a gateway on 127.0.0.1 with a live printout",
    ),
    "router": (
        "armada.tools.router",
        "run a Zenoh router for gateways, the fleet service and the CLI",
    ),
    "fleet": ("fleet.cli:fleet", "watch every arm's stream on Zenoh and raise alarms"),
    "alarms": ("fleet.cli:alarms", "list the fleet service's alarms (active or history)"),
    "ack": ("fleet.cli:ack", "acknowledge an alarm of the fleet service"),
    "forget": ("fleet.cli:forget", "make the fleet service forget a decommissioned arm"),
    "incident": ("fleet.cli:incident", "fetch an alarm's incident file from the fleet service"),
    "certs": ("armada.tools.certs", "make a site CA, certificates and mTLS Zenoh configs per role"),
    "watch": ("armada.tools.watch", "a live view of every arm and alarm of a running deployment"),
    "record": ("armada.tools.record", "record every sample of some keys into an MCAP file"),
    "replay": (
        "armada.tools.replay",
        "publish a recording on Zenoh (or its raw datagrams on UDP) again",
    ),
    "foxglove": (
        "armada.tools.foxglove_view",
        "serve every arm's keys live to Foxglove (WebSocket)",
    ),
}

#: The services: their Zenoh session comes from their --config file's [zenoh] table, and
#: the client options every tool takes (--connect, --zenoh-config, --key-prefix) go over it.
SERVICES: frozenset[str] = frozenset({"gateway", "fleet"})


def _program(target: str) -> Any:
    """The module (or ``module:name`` object) with ``add_arguments`` and ``run``."""
    module_name, _, attribute = target.partition(":")
    program = importlib.import_module(module_name)
    return getattr(program, attribute) if attribute else program


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="armada",
        description="Telemetry gateway and fleet monitor for RealMan robot arms.",
    )
    parser.add_argument("--version", action="version", version=f"armada {__version__}")
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging threshold (default: %(default)s)",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, summary) in SUBCOMMANDS.items():
        sub = commands.add_parser(name, help=summary, description=summary)
        sub.set_defaults(_module=module_name)
        _program(module_name).add_arguments(sub)
        if name in SERVICES:
            zclient.add_service_arguments(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logs.start(args.log_level)  # written on a thread of its own (armada.runtime.logs)
    # httpx logs every request at INFO: one line per Alertmanager POST and status probe
    logging.getLogger("httpx").setLevel(max(logging.WARNING, logging.getLogger().level))
    try:
        code: int = _program(args._module).run(args)
    finally:
        logs.stop()
    return code


if __name__ == "__main__":
    sys.exit(main())

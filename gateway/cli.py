"""``armada gateway``: arguments; the runtime is imported by ``run``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

EXIT_CONFIG = 2

_logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="gateway configuration (TOML)"
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="validate the configuration, print a summary and exit (0 valid, 2 invalid)",
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help="log at DEBUG and dump each arm's last refused datagrams once a second",
    )


def run(args: argparse.Namespace) -> int:
    from gateway.config import load_config  # noqa: PLC0415
    from gateway.errors import ConfigError  # noqa: PLC0415

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"armada gateway: invalid configuration\n{exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.check:
        arms = ", ".join(f"{a.id} ({a.host}:{a.port}, udp {a.udp_port})" for a in config.arms)
        print(f"{args.config}: valid; gateway {config.gateway.id}; arms: {arms}")
        return 0
    if args.debug:
        logging.getLogger().setLevel(logging.DEBUG)
    from gateway.runner import run_until_signalled  # noqa: PLC0415

    return run_until_signalled(config, debug=args.debug)

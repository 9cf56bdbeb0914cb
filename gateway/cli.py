"""``armada gateway``: arguments; the runtime is imported by ``run``."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="gateway configuration (TOML)")


def run(args: argparse.Namespace) -> int:
    raise SystemExit("armada gateway: not implemented yet")

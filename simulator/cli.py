"""``armada sim``: arguments; the runtime is imported by ``run``."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arms", type=int, default=1, help="number of controllers")


def run(args: argparse.Namespace) -> int:
    raise SystemExit("armada sim: not implemented yet")

"""Where things are: the checkout, its shipped config and the tests' golden data."""

from __future__ import annotations

from pathlib import Path

#: The checkout's root (the tests run from it; child processes start in it).
REPO = Path(__file__).resolve().parents[1]
#: The shipped config folder (``armada.config`` in the wheel).
CONFIG = REPO / "config"
#: Golden datagrams and documents every test folder shares.
DATA = REPO / "tests" / "data"

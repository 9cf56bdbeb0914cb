"""Fixtures every test module may use; helpers live in the ``*_support`` modules beside it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from simulator_support import Receiver


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    """A UDP socket on 127.0.0.1 that a simulated controller's push can be pointed at."""
    rx = Receiver()
    yield rx
    rx.close()

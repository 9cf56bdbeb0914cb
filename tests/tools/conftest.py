"""The tools' tests (watch, record, replay, foxglove, router, certs, the armada command):
integration tier, each runs against a real router or Zenoh peers."""

from __future__ import annotations

import pytest

from tests.support import tiers

UNIT: dict[str, tiers.Tier] = {
    "test_logs.py": "unit",
    "test_zclient.py": "unit",
}


def pytest_itemcollected(item: pytest.Item) -> None:
    tiers.assign(item, "integration", UNIT)

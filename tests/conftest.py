"""The whole suite's fixtures and hooks: the stale-build check, the tiers, shared fixtures.

Each folder's ``conftest.py`` gives its files their tier (tests/support/tiers.py); the
helpers live in tests/support/ and testbed/ (docs/testing.md).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from armada.runtime import native
from tests.support import tiers
from tests.support.simulator import Receiver

#: pytester runs the checks of the tiers on small made-up suites (tests/test_tiers.py)
pytest_plugins = ["pytester"]


def pytest_sessionstart(session: pytest.Session) -> None:
    """Refuse to test an old build: Python imports a compiled module in place of its source."""
    stale = [m for m in native.status() if m.state == "stale"]
    if stale:
        pytest.exit(f"the compiled hot path is stale: {native.describe(stale)}", returncode=2)


def pytest_configure(config: pytest.Config) -> None:
    for name, help_text in tiers.MARKER_HELP.items():
        config.addinivalue_line("markers", f"{name}: {help_text}")


#: The files whose tests take minutes, longest first: the workers of a parallel run
#: (docs/testing.md) start them first, so that the run does not wait on them at its end.
#: The system scenarios are one xdist group, the fleet's process tests two (their folders'
#: conftest.py): a group starts where its first file stands here.
LONG_FIRST = (
    "tests/system/test_containers.py",
    "tests/system/test_reliability_faults.py",
    "tests/fleet/test_fleet_service.py",
    "tests/fleet/test_fleet_incidents.py",
    "tests/gateway/test_native.py",
    "tests/system/test_reliability_input.py",
    "tests/system/test_reliability_soak.py",
    "tests/system/test_slow_consumer.py",
    "tests/system/test_stack_topology.py",
    "tests/system/test_scale_out.py",
    "tests/system/test_demo.py",
    "tests/fleet/test_fleet_cli.py",
    "tests/fleet/test_fleet_alertmanager.py",
    "tests/fleet/test_fleet_presence.py",
)


def _long_first(item: pytest.Item) -> int:
    path = item.nodeid.split("::", 1)[0]
    return LONG_FIRST.index(path) if path in LONG_FIRST else len(LONG_FIRST)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Every test has exactly one tier (unit, integration, system); the collection fails
    otherwise, naming them. The long files first (a stable sort: the order within a file
    stays)."""
    items.sort(key=_long_first)
    wrong = tiers.untiered(items)
    if wrong:
        listed = "\n  ".join(wrong[:50])
        raise pytest.UsageError(
            f"{len(wrong)} test(s) without exactly one tier marker (unit, integration, system;"
            f" see tests/support/tiers.py):\n  {listed}"
        )


@pytest.fixture(autouse=True)
def _unit_tier_guard(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """In the unit tier a socket, a child process or a Zenoh session raises."""
    if request.node.get_closest_marker("unit") is not None:
        tiers.guard_unit_tier(monkeypatch)


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    """A UDP socket on 127.0.0.1 that a simulated controller's push can be pointed at."""
    rx = Receiver()
    yield rx
    rx.close()

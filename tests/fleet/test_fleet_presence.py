"""One fleet service per fleet id and key prefix, with real ``armada fleet`` processes on
real routers.

A second service of one fleet id that starts while the first runs exits 1 naming the first;
two that meet when a partition heals both keep running, log it and export
``armada_fleet_duplicate_services`` 1 (the shipped rule ``ArmadaFleetDuplicateService``
alerts on it: config/prometheus tests). Another fleet id, or another prefix, is another
fleet: it starts beside.
"""

from __future__ import annotations

import re
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fleet.runner import EXIT_FAILED
from testbed.configs import write_toml
from testbed.fleet import fleet_raw_config, secured_site, site_router
from testbed.gateway import free_tcp_port
from testbed.processes import ArmadaProcess, RouterProcess
from testbed.stack import metric, scrape
from testbed.waiting import wait_until

#: Generous under the shared machine's load: a start is a Python process opening Zenoh.
EXIT_WITHIN_S = 30.0


@contextmanager
def fleet_process(
    tmp_path: Path, name: str, endpoint: str, fleet_id: str = "fleet-a", **zenoh: Any
) -> Iterator[ArmadaProcess]:
    """``armada fleet`` with its own config and journal (``name``), of ``fleet_id``."""
    raw = fleet_raw_config(
        tmp_path / f"{name}.sqlite3",
        connect=[endpoint] if endpoint else [],  # none: the zenoh config file's
        fleet={"id": fleet_id},
        zenoh=zenoh,
    )
    fleet = ArmadaProcess(["fleet", "--config", str(write_toml(tmp_path / f"{name}.toml", raw))])
    try:
        yield fleet
    finally:
        fleet.kill()


def refused_at_start(second: ArmadaProcess) -> str:
    """A second service of fleet id ``fleet-a`` exits 1 within ``EXIT_WITHIN_S``; the
    line of its stderr that names the first."""
    try:
        status = second.proc.wait(EXIT_WITHIN_S)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the second service kept running: {second.stderr.text()}") from None
    assert status == EXIT_FAILED
    return second.stderr.wait_for("another fleet service of fleet id fleet-a")


def metrics_port(fleet: ArmadaProcess) -> int:
    line = fleet.stderr.wait_for("fleet metrics on")
    found = re.search(r":(\d+)/metrics", line)
    assert found is not None, line
    return int(found.group(1))


def test_a_second_service_of_one_fleet_id_exits_1_naming_the_first(tmp_path: Path) -> None:
    port = free_tcp_port()
    router = RouterProcess(port)
    try:
        with fleet_process(tmp_path, "first", router.endpoint) as first:
            first.stderr.wait_for("watching")
            with fleet_process(tmp_path, "second", router.endpoint) as second:
                refused = refused_at_start(second)
                assert "runs on the empty key prefix: fleet id fleet-a (zenoh id " in refused
                assert "watching" not in second.stderr.text()
            # Another fleet id is another fleet, another prefix another site: both start.
            with (
                fleet_process(tmp_path, "other-id", router.endpoint, "fleet-b") as other_id,
                fleet_process(
                    tmp_path, "elsewhere", router.endpoint, key_prefix="site2"
                ) as elsewhere,
            ):
                other_id.stderr.wait_for("watching")
                elsewhere.stderr.wait_for("watching")
                assert other_id.proc.poll() is None and elsewhere.proc.poll() is None
            assert first.proc.poll() is None  # the first one is untouched
            assert metric(scrape(metrics_port(first)), "armada_fleet_duplicate_services") == 0
            assert first.stop() == 0
    finally:
        router.kill()


def test_two_services_that_meet_when_a_partition_heals_both_say_so(tmp_path: Path) -> None:
    """Each starts alone behind its own router; then the routers link: each sees the other."""
    port_a, port_b = free_tcp_port(), free_tcp_port()
    router_a = RouterProcess(port_a)
    router_b = RouterProcess(port_b)
    try:
        with (
            fleet_process(tmp_path, "a", router_a.endpoint) as fleet_a,
            fleet_process(tmp_path, "b", router_b.endpoint) as fleet_b,
        ):
            fleet_a.stderr.wait_for("watching")
            fleet_b.stderr.wait_for("watching")
            ports = {"a": metrics_port(fleet_a), "b": metrics_port(fleet_b)}
            for port in ports.values():
                assert metric(scrape(port), "armada_fleet_duplicate_services") == 0

            router_b.kill()  # the partition heals: b's router comes back linked to a's
            router_b = RouterProcess(port_b, "--connect", router_a.endpoint)

            def both_see_the_other() -> bool:
                return all(
                    metric(scrape(port), "armada_fleet_duplicate_services") == 1
                    for port in ports.values()
                )

            wait_until(both_see_the_other, 30, "each service seeing the other")
            for fleet in (fleet_a, fleet_b):
                seen = fleet.stderr.wait_for("another fleet service of this fleet id appeared")
                assert "fleet id fleet-a (zenoh id " in seen
            assert fleet_a.proc.poll() is None and fleet_b.proc.poll() is None

            assert fleet_b.stop() == 0  # one of them is stopped: the other sees it leave
            wait_until(
                lambda: metric(scrape(ports["a"]), "armada_fleet_duplicate_services") == 0,
                15,
                "a seeing b leave",
            )
            fleet_a.stderr.wait_for("left this key prefix")
    finally:
        router_a.kill()
        router_b.kill()


def test_on_a_secured_site_a_second_service_of_one_fleet_id_is_refused_too(
    tmp_path: Path,
) -> None:
    """The generated access control lets the fleet identity see the other services' tokens
    (``fleet/service/**``); without that rule the check at start saw nothing there."""
    site = secured_site(tmp_path / "site")
    secured = {"config_file": str(site / "fleet.json5")}
    with site_router(site), fleet_process(tmp_path, "first", "", **secured) as first:
        first.stderr.wait_for("watching")
        with fleet_process(tmp_path, "second", "", **secured) as second:
            refused_at_start(second)
        assert first.proc.poll() is None

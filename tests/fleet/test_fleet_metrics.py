"""The fleet service's per-arm metrics, from a snapshot, as Prometheus reads them.

``FleetCollector`` is fed a :class:`FleetSnapshot` directly and its exposition parsed back
(``prometheus_client``), and checked with ``promtool check metrics``: which arms the service
sees online (``armada_fleet_arm_online``, what the ``arms_not_seen`` backstop in
config/prometheus/rules.yml compares per arm) and the ``key_prefix`` label that makes one
site's arm distinct from another site's arm of the same id.
"""

from __future__ import annotations

import dataclasses
import subprocess

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from armada.contract.payloads import AlarmEvent, ArmSummary
from fleet.metrics import FleetCollector, FleetSnapshot
from testbed.gateway import require_tool

PER_ARM = ("armada_fleet_alarms_active", "armada_fleet_arm_watched", "armada_fleet_arm_online")


def snapshot(key_prefix: str = "") -> FleetSnapshot:
    offline = AlarmEvent.model_validate(
        {
            "id": "0123456789abcdef",
            "arm": "arm2",
            "kind": "arm_offline",
            "state": "raised",
            "severity": "critical",
            "text": "no data from the arm for 2 s",
            "raised_at": 1.0,
            "fleet": "f1",
        }
    )
    return FleetSnapshot(
        active=[offline],
        arms=[ArmSummary(arm="arm1", online=True), ArmSummary(arm="arm2", online=False)],
        transitions={},
        bad_payloads={},
        journal_up=True,
        journal_write_errors=0,
        publish_errors=0,
        key_prefix=key_prefix,
    )


def exposition(snap: FleetSnapshot) -> str:
    registry = CollectorRegistry()
    registry.register(FleetCollector(lambda: snap))
    return generate_latest(registry).decode()


def samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def test_arm_online_says_per_arm_whether_the_service_sees_it_online() -> None:
    found = samples(exposition(snapshot()))
    assert found[("armada_fleet_arm_online", (("arm", "arm1"),))] == 1
    assert found[("armada_fleet_arm_online", (("arm", "arm2"),))] == 0  # known, offline
    assert found[("armada_fleet_arm_watched", (("arm", "arm2"),))] == 1  # and still watched
    assert found[("armada_fleet_arms_online", ())] == 1
    assert len([key for key in found if key[0] == "armada_fleet_arm_online"]) == 2


def test_arm_online_has_no_series_for_an_arm_the_service_does_not_know() -> None:
    snap = snapshot()
    forgotten = dataclasses.replace(snap, arms=[snap.arms[0]], active=[])
    found = samples(exposition(forgotten))
    assert [key for key in found if key[0] == "armada_fleet_arm_online"] == [
        ("armada_fleet_arm_online", (("arm", "arm1"),))
    ]


def test_per_arm_series_carry_the_key_prefix_of_the_site() -> None:
    found = samples(exposition(snapshot("hall-a")))
    site = ("key_prefix", "hall-a")
    assert found[("armada_fleet_arm_online", (("arm", "arm1"), site))] == 1
    assert found[("armada_fleet_arm_online", (("arm", "arm2"), site))] == 0
    assert found[("armada_fleet_arm_watched", (("arm", "arm1"), site))] == 1
    active = (("arm", "arm2"), site, ("kind", "arm_offline"), ("severity", "critical"))
    assert found[("armada_fleet_alarms_active", active)] == 1
    per_arm = [labels for name, labels in found if name in PER_ARM]
    assert per_arm and all(site in labels for labels in per_arm)
    # service-wide series have no arm and no prefix
    assert found[("armada_fleet_arms_online", ())] == 1


def test_without_a_key_prefix_the_per_arm_series_have_no_prefix_label() -> None:
    text = exposition(snapshot(""))
    assert "key_prefix" not in text
    assert samples(text)[("armada_fleet_arm_watched", (("arm", "arm1"),))] == 1


def test_console_login_refusals_are_counted_only_with_a_console() -> None:
    assert "console" not in exposition(snapshot())
    with_console = dataclasses.replace(snapshot(), console_logins_refused=3)
    assert samples(exposition(with_console))[("armada_fleet_console_logins_refused_total", ())] == 3


def test_the_exposition_passes_promtool() -> None:
    promtool = require_tool("promtool")
    for prefix in ("", "hall-a"):
        done = subprocess.run(
            [promtool, "check", "metrics"],
            input=exposition(dataclasses.replace(snapshot(prefix), console_logins_refused=1)),
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        assert done.returncode == 0, done.stdout + done.stderr

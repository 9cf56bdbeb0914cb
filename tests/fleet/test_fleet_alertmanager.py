"""The fleet service's Alertmanager side: the notifier against Debian's real Alertmanager.

Every test that talks to Alertmanager runs the real binary on a free loopback port
(testbed/alertmanager.py) and checks the result twice: in Alertmanager's own view
(``GET /api/v2/alerts``) and in the notifications it posts to a webhook receiver.
"""

from __future__ import annotations

import subprocess
import time
import tracemalloc
from datetime import datetime
from pathlib import Path
from typing import Any, get_args

from armada.contract.payloads import AlarmKind
from fleet.alertmanager import (
    ALERT_NAMES,
    ENDS_AT_RESENDS,
    HELD_LABEL,
    AlertmanagerNotifier,
    alert_annotations,
    alert_labels,
)
from fleet.service import FleetThread
from testbed.alertmanager import (
    SHIPPED_CONFIG,
    Alertmanager,
    NotifierThread,
    alarm,
    alertmanager_with_webhook,
)
from testbed.fleet import SyntheticArms, alarm_watcher, fleet_config, forget, zenoh_clients
from testbed.gateway import free_tcp_port, require_tool
from testbed.paths import REPO
from testbed.processes import router_process
from testbed.waiting import wait_until

DOCS = REPO / "docs" / "fleet.md"


def notifier(url: str, **options: Any) -> AlertmanagerNotifier:
    options.setdefault("resend_interval_s", 60.0)
    options.setdefault("probe_interval_s", 0.5)
    return AlertmanagerNotifier(url=url, fleet_id="fleet-test", **options)


def ts(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


# --- the shipped config and the alert's shape ------------------------------------------


def test_shipped_config_passes_amtool_check_config() -> None:
    amtool = require_tool("amtool")
    result = subprocess.run(
        [amtool, "check-config", str(SHIPPED_CONFIG)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 inhibit rules" in result.stdout


BACKSTOP_TEST = """\
rule_files: [rules.yml]
evaluation_interval: 15s
tests:
  - interval: 15s
    input_series:
      - series: 'up{job="armada", instance="gw1:9108"}'
        values: '1x10 0x20'
      - series: 'up{job="armada", instance="gw2:9108"}'
        values: '1x30'
      - series: 'armada_arm_info{job="armada", instance="gw1:9108", arm="a1", dof="7"}'
        values: '1x10'
      - series: 'armada_arm_info{job="armada", instance="gw2:9108", arm="b1", dof="6"}'
        values: '1x30'
    alert_rule_test:
      - eval_time: 2m
        alertname: ArmadaGatewayDown
        exp_alerts: []
      - eval_time: 5m
        alertname: ArmadaGatewayDown
        exp_alerts:
          - exp_labels: {severity: critical, instance: "gw1:9108", arm: a1}
            exp_annotations: {summary: "gateway gw1:9108 of arm a1 is down"}
"""


def documented_backstop_rule() -> str:
    """The Prometheus rule of docs/fleet.md's Alertmanager section (its first yaml block)."""
    section = DOCS.read_text().split("## Alertmanager", 1)[1].split("\n## ", 1)[0]
    return section.split("```yaml\n", 1)[1].split("```", 1)[0]


def test_the_documented_gateway_down_backstop_fires_per_arm_with_its_arm_label(
    tmp_path: Path,
) -> None:
    """The inhibit rule needs ``arm`` on ArmadaGatewayDown: the documented rule gives it."""
    promtool = require_tool("promtool")
    (tmp_path / "rules.yml").write_text(documented_backstop_rule())
    (tmp_path / "test.yml").write_text(BACKSTOP_TEST)
    result = subprocess.run(
        [promtool, "test", "rules", "test.yml"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_every_alarm_kind_has_its_documented_alert_name() -> None:
    assert ALERT_NAMES == {
        "arm_error": "ArmadaArmError",
        "joint_error": "ArmadaJointError",
        "joint_overtemp": "ArmadaJointOvertemp",
        "joint_overtemp_predicted": "ArmadaJointOvertempPredicted",
        "emergency_stop": "ArmadaEmergencyStop",
        "arm_offline": "ArmadaArmOffline",
        "push_conflict": "ArmadaPushConflict",
        "controller_link_down": "ArmadaControllerLinkDown",
    }
    assert set(ALERT_NAMES) == set(get_args(AlarmKind))
    shipped = SHIPPED_CONFIG.read_text()
    assert all(name in shipped for name in ALERT_NAMES.values())  # listed for rule writers


def test_labels_carry_identity_and_annotations_the_text() -> None:
    joint = alarm("j1", kind="joint_error", code=8, hex="0x0008", joint=3, text="Over-temperature")
    assert alert_labels(joint, "f1") == {
        "alertname": "ArmadaJointError",
        "arm": "arm1",
        "kind": "joint_error",
        "severity": "critical",
        "fleet": "f1",
        "alarm_id": "j1",
        "code": "8",
        "joint": "3",
        HELD_LABEL: "true",
    }
    # a site's key prefix names the arm with its id (no label without a prefix)
    assert alert_labels(joint, "f1", "hall-a") == {
        **alert_labels(joint, "f1"),
        "key_prefix": "hall-a",
    }
    offline = alarm("o1", kind="arm_offline", text="no datagram for 2 s")
    assert "code" not in alert_labels(offline, "f1")
    assert HELD_LABEL not in alert_labels(offline, "f1")  # the source of the inhibition
    notes = alert_annotations(
        joint.model_copy(update={"acked_by": "ana", "acked_at": 1.0}), held=True
    )
    assert notes["summary"] == "arm1 joint 3 0x0008: Over-temperature"
    assert notes["hex"] == "0x0008"
    assert notes["acked_by"] == "ana"
    assert notes["held"] == "true"
    long = alarm("x", text="e" * 5000, detail={"eta_s": 120.0})
    assert all(len(v) <= 1000 for v in alert_annotations(long, held=False).values())
    assert alert_annotations(long, held=False)["detail"] == '{"eta_s":120.0}'


# --- delivery --------------------------------------------------------------------------


def test_firing_then_resolved_reach_the_webhook_with_labels_and_annotations(
    tmp_path: Path,
) -> None:
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        sender = notifier(manager.url, resend_interval_s=10.0)
        raised = alarm("a1", raised_at=time.time() - 30)
        with NotifierThread(sender):
            sender.update(raised)
            wait_until(lambda: webhook.last_status("a1") == "firing", what="firing at the webhook")
            got = webhook.alerts("a1")[-1]
            assert got["labels"] == alert_labels(raised, "fleet-test")
            assert got["annotations"]["summary"] == "arm1 0x1001: Joint communication error"
            assert got["annotations"]["hex"] == "0x1001"
            assert abs(ts(got["startsAt"]) - raised.raised_at) < 0.01
            stored = manager.stored("a1")
            assert stored["status"]["state"] == "active"
            # endsAt is 3 resend intervals ahead: Alertmanager resolves it if we die.
            ahead_s = ts(stored["endsAt"]) - time.time()
            assert ENDS_AT_RESENDS * 10.0 - 3 < ahead_s <= ENDS_AT_RESENDS * 10.0

            cleared_at = time.time()
            sender.update(raised.model_copy(update={"state": "cleared", "cleared_at": cleared_at}))
            wait_until(lambda: webhook.last_status("a1") == "resolved", what="resolved at webhook")
            assert abs(ts(webhook.alerts("a1")[-1]["endsAt"]) - cleared_at) < 0.01
            assert manager.active_ids() == set()
            wait_until(lambda: sender.health.tracked == 0, what="resolution acknowledged")
            health = sender.health
            assert health.up and health.sent_total == 2 and health.failed_total == 0
            assert health.queued == 0


def test_firing_alerts_are_resent_every_resend_interval(tmp_path: Path) -> None:
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        sender = notifier(manager.url, resend_interval_s=0.5)
        with NotifierThread(sender):
            sender.update(alarm("a1"))
            wait_until(lambda: manager.alert("a1") is not None, what="alert in alertmanager")
            seen: set[str] = set()

            def ends_at_moved() -> bool:
                found = manager.alert("a1")
                if found is not None:
                    seen.add(found["endsAt"])
                return len(seen) >= 4

            wait_until(ends_at_moved, timeout_s=5, what="endsAt moved by 3 re-sends")
            # Alive well past its first endsAt (1.5 s): only the re-sends keep it.
            assert max(ts(t) for t in seen) - min(ts(t) for t in seen) >= 1.0
            assert manager.active_ids() == {"a1"}
            assert len(webhook.alerts("a1", "firing")) == 1  # re-sends do not re-notify


def test_a_severity_change_resolves_the_old_label_set_and_fires_the_new(
    tmp_path: Path,
) -> None:
    """Labels are the alert's identity: the warning must not linger beside the critical."""
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        sender = notifier(manager.url)
        warm = alarm("t1", kind="joint_overtemp", severity="warning", joint=4, text="61.0 C")
        with NotifierThread(sender):
            sender.update(warm)
            wait_until(lambda: webhook.last_status("t1") == "firing", what="warning firing")
            sender.update(warm.model_copy(update={"severity": "critical", "text": "71.0 C"}))
            wait_until(
                lambda: [a["labels"]["severity"] for a in manager.alerts()] == ["critical"],
                what="only the critical alert active",
            )
            wait_until(
                lambda: webhook.alerts("t1", "resolved") != [], what="warning resolved at webhook"
            )
            assert webhook.alerts("t1", "resolved")[-1]["labels"]["severity"] == "warning"
            assert manager.stored("t1")["annotations"]["text"] == "71.0 C"


def test_a_cleared_alarm_is_delivered_when_the_notifier_stops_right_after(
    tmp_path: Path,
) -> None:
    with alertmanager_with_webhook(tmp_path) as (manager, _webhook):
        sender = notifier(manager.url)
        raised = alarm("a1")
        with NotifierThread(sender) as thread:
            sender.update(raised)
            wait_until(lambda: manager.active_ids() == {"a1"}, what="a1 active")
            sender.update(raised.model_copy(update={"state": "cleared", "cleared_at": time.time()}))
            thread.stop()  # cancels run(): its last bounded delivery sends the resolution
        assert manager.active_ids() == set()


def test_an_idle_notifier_sleeps(tmp_path: Path) -> None:
    """Nothing to send, Alertmanager up and probed: the loops wait, they do not spin."""
    with alertmanager_with_webhook(tmp_path) as (manager, _webhook):
        sender = notifier(manager.url, probe_interval_s=0.1)
        with NotifierThread(sender):
            wait_until(lambda: sender.health.up, what="probe saw alertmanager")
            cpu_s, wall_s = time.process_time(), time.monotonic()
            while time.monotonic() - wall_s < 1.5:  # the window the CPU is measured over
                time.sleep(0.1)
            used_s = time.process_time() - cpu_s
        assert used_s < 0.3, f"{used_s:.2f} s of CPU in 1.5 s idle"
        assert sender.health.sent_total == 0


def test_every_active_alert_is_back_soon_after_alertmanager_restarts(tmp_path: Path) -> None:
    with alertmanager_with_webhook(tmp_path) as (manager, _webhook):
        sender = notifier(manager.url, resend_interval_s=60.0, probe_interval_s=0.5)
        with NotifierThread(sender):
            sender.resync(alarm(f"a{n}", arm=f"arm{n}") for n in range(3))
            wait_until(lambda: manager.active_ids() == {"a0", "a1", "a2"}, what="3 alerts")
            manager.stop()
            manager.start()  # a fresh process: no alerts (they live only in memory)
            started = time.monotonic()
            wait_until(lambda: manager.active_ids() == {"a0", "a1", "a2"}, what="3 alerts again")
            assert time.monotonic() - started < 5  # not at the next resend (60 s)
            wait_until(lambda: sender.health.up, what="health up")


def test_a_30s_outage_in_which_one_alert_clears_and_another_is_raised(tmp_path: Path) -> None:
    """The issue's scenario, with its 30 s. Alertmanager restarts with its storage
    (notification log) as a real one does, so it knows what it notified before."""
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        sender = notifier(manager.url, resend_interval_s=60.0, probe_interval_s=1.0)
        stays = alarm("stays", arm="arm2", code=4098, hex="0x1002")
        clears = alarm("clears", arm="arm1")
        with NotifierThread(sender):
            sender.update(stays)
            sender.update(clears)
            wait_until(lambda: webhook.last_status("clears") == "firing", what="clears firing")
            wait_until(lambda: webhook.last_status("stays") == "firing", what="stays firing")

            manager.stop()
            outage_start = time.monotonic()
            cleared_at = time.time()
            sender.update(clears.model_copy(update={"state": "cleared", "cleared_at": cleared_at}))
            new = alarm("new", arm="arm1", kind="joint_error", code=8, hex="0x0008", joint=2)
            sender.update(new)
            wait_until(lambda: sender.health.failed_total >= 1, what="a failed delivery")
            assert not sender.health.up
            assert sender.health.queued == 2
            # The outage itself is the scenario: hold it for 30 s (back-off grows meanwhile).
            while time.monotonic() - outage_start < 30:
                time.sleep(0.2)
            failed_during_outage = sender.health.failed_total
            assert 3 <= failed_during_outage <= 12  # capped exponential back-off, not a spin
            manager.start()

            wait_until(lambda: manager.active_ids() == {"stays", "new"}, what="stays + new in AM")
            wait_until(lambda: webhook.last_status("new") == "firing", what="new at the webhook")
            wait_until(lambda: webhook.last_status("clears") == "resolved", what="clears resolved")
            resolved = webhook.alerts("clears", "resolved")[-1]
            assert abs(ts(resolved["endsAt"]) - cleared_at) < 0.01
            assert webhook.alerts("new", "firing")[-1]["labels"]["joint"] == "2"
            assert webhook.last_status("stays") == "firing"
            # Alertmanager may notify before the notifier has read the POST's reply.
            wait_until(lambda: sender.health.up and sender.health.queued == 0, what="health up")


# --- bounds --------------------------------------------------------------------------------


def retained_traced_memory(window_s: float = 0.3) -> int:
    """The least traced memory over ``window_s``: what stays, not the notifier thread's
    passing allocations (a retry's request body of up to 1000 alarms is megabytes while it
    lives; against a closed port it lives for well under a millisecond)."""
    least = tracemalloc.get_traced_memory()[0]
    deadline = time.monotonic() + window_s
    while time.monotonic() < deadline:
        time.sleep(0.005)
        least = min(least, tracemalloc.get_traced_memory()[0])
    return least


def test_100k_updates_to_a_closed_port_stay_bounded_resolutions_then_the_newest_dropped() -> None:
    """The 500 resolutions go first; then the first 1000 firing alarms stay tracked, the
    next 1000 wait, and the newest of the flood are dropped: none tracked is ever lost."""
    limit = 1000
    sender = notifier(f"http://127.0.0.1:{free_tcp_port()}", queue_limit=limit)
    with NotifierThread(sender):  # retrying against the closed port all along
        for n in range(limit // 2):
            sender.update(alarm(f"early{n}", state="cleared"))
        tracemalloc.start()
        try:
            for n in range(20_000):  # the table now holds only objects made while tracing
                sender.update(alarm(f"burst{n}"))
            after_20k = retained_traced_memory()
            for n in range(20_000, 100_000):
                sender.update(alarm(f"burst{n}"))
            after_100k = retained_traced_memory()
        finally:
            tracemalloc.stop()
        wait_until(lambda: sender.health.failed_total >= 1, what="a failed delivery")
        health = sender.health
    assert after_100k - after_20k < 256 * 1024, (after_20k, after_100k)
    assert health.tracked == limit and health.queued == limit and health.waiting == limit
    assert health.dropped_total == 100_000 + limit // 2 - 2 * limit
    kept = sender.tracked()
    assert [e.id for e in kept] == [f"burst{n}" for n in range(limit)]
    assert not health.up


def test_updates_coalesce_while_alertmanager_is_down_and_the_latest_state_reaches_it(
    tmp_path: Path,
) -> None:
    """100k updates of 500 alarms against a closed port; then Alertmanager comes up there."""
    port = free_tcp_port()
    sender = notifier(f"http://127.0.0.1:{port}", queue_limit=1000, probe_interval_s=0.3)
    ids = [f"a{n:03d}" for n in range(500)]
    with NotifierThread(sender):
        for round_ in range(200):
            state = "acknowledged" if round_ % 2 else "raised"
            for alarm_id in ids:
                sender.update(alarm(alarm_id, state=state, text=f"round {round_}", raised_at=1e9))
        cleared_at = time.time()
        for alarm_id in ids[:50]:  # cleared, then a late firing state of the same alarm
            sender.update(alarm(alarm_id, state="cleared", cleared_at=cleared_at, raised_at=1e9))
            sender.update(alarm(alarm_id, text="late", raised_at=1e9))
        health = sender.health
        assert health.tracked == 500 and health.dropped_total == 0
        assert health.coalesced_total == 100_000 + 50 - 500
        assert health.ignored_total == 50
        latest = {e.id: e for e in sender.tracked()}
        assert {latest[i].state for i in ids[:50]} == {"cleared"}
        assert {(latest[i].state, latest[i].text) for i in ids[50:]} == {
            ("acknowledged", "round 199")
        }

        with alertmanager_with_webhook(tmp_path, port=port) as (manager, _webhook):
            wait_until(lambda: manager.active_ids() == set(ids[50:]), what="450 alerts in AM")
            texts = {a["annotations"]["text"] for a in manager.alerts()}
            assert texts == {"round 199"}
            wait_until(lambda: sender.health.tracked == 450, what="resolutions delivered")


# --- inhibition ----------------------------------------------------------------------------


def test_a_per_arm_alert_is_inhibited_while_its_arm_is_offline_or_its_gateway_down(
    tmp_path: Path,
) -> None:
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        sender = notifier(manager.url)
        with NotifierThread(sender):
            offline = alarm("off1", kind="arm_offline", text="no datagram for 2 s")
            sender.update(offline)
            sender.set_offline("arm1", True)
            # the source first: in one batch, err1 may be notified before the inhibitor
            # has seen off1
            wait_until(lambda: manager.alert("off1") is not None, what="off1 in AM")
            sender.update(alarm("err1", arm="arm1"))
            sender.update(alarm("err2", arm="arm2"))
            wait_until(lambda: len(manager.alerts()) == 3, what="3 alerts in AM")

            source = manager.stored("off1")
            wait_until(
                lambda: inhibitors(manager, "err1") == [source["fingerprint"]], what="inhibited"
            )
            assert manager.stored("err1")["status"]["state"] == "suppressed"
            assert manager.stored("err1")["annotations"]["held"] == "true"
            assert inhibitors(manager, "err2") == [] and inhibitors(manager, "off1") == []
            wait_until(lambda: webhook.last_status("err2") == "firing", what="err2 notified")
            wait_until(lambda: webhook.last_status("off1") == "firing", what="off1 notified")
            assert webhook.alerts("err1") == []

            # The arm is back: offline clears, the held alert is notified.
            sender.set_offline("arm1", False)
            sender.update(
                offline.model_copy(update={"state": "cleared", "cleared_at": time.time()})
            )
            wait_until(lambda: webhook.last_status("err1") == "firing", what="err1 notified")
            assert "held" not in manager.stored("err1")["annotations"]

            # Prometheus' backstop: the gateway of arm2 is down; arm2's alerts are inhibited.
            manager.post_alerts(
                [{"labels": {"alertname": "ArmadaGatewayDown", "arm": "arm2", "instance": "gw"}}]
            )
            wait_until(
                lambda: inhibitors(manager, "err2") != [], what="err2 inhibited by gateway down"
            )
            assert inhibitors(manager, "err1") == []


def inhibitors(manager: Alertmanager, alarm_id: str) -> list[str]:
    """The fingerprints of the alerts that inhibit ``alarm_id``'s alert in Alertmanager."""
    return list(manager.stored(alarm_id)["status"]["inhibitedBy"])


def test_the_same_arm_id_under_two_key_prefixes_is_two_arms_for_the_inhibitions(
    tmp_path: Path,
) -> None:
    """Two sites, each its fleet service (same `[fleet] id`: the default host name) and
    prefix, both with an ``arm1``: one site's offline arm or gateway down inhibits only that
    site's alerts."""
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        hall_a = notifier(manager.url, key_prefix="hall-a")
        hall_b = notifier(manager.url, key_prefix="hall-b")
        with NotifierThread(hall_a), NotifierThread(hall_b):
            hall_a.update(alarm("a-off", kind="arm_offline", text="no datagram for 2 s"))
            hall_a.set_offline("arm1", True)
            # the source first: an alert that reaches Alertmanager with its inhibitor in
            # one batch may be notified before the inhibitor has seen the source
            wait_until(lambda: manager.alert("a-off") is not None, what="a-off in AM")
            hall_a.update(alarm("a-err"))
            hall_b.update(alarm("b-err"))
            hall_b.update(alarm("b-link", kind="controller_link_down", severity="warning"))
            wait_until(lambda: len(manager.alerts()) == 4, what="4 alerts in AM")
            assert manager.stored("b-err")["labels"]["key_prefix"] == "hall-b"

            offline = manager.stored("a-off")
            wait_until(
                lambda: inhibitors(manager, "a-err") == [offline["fingerprint"]], what="a held"
            )
            wait_until(lambda: webhook.last_status("b-err") == "firing", what="b-err notified")
            wait_until(lambda: webhook.last_status("b-link") == "firing", what="b-link notified")
            assert inhibitors(manager, "b-err") == [] and inhibitors(manager, "b-link") == []
            assert webhook.alerts("a-err") == []

            # hall-b's gateway is down (Prometheus' backstop, with its target's key_prefix):
            # hall-b's arm1 alerts are inhibited, hall-a's offline alert is not
            manager.post_alerts(
                [
                    {
                        "labels": {
                            "alertname": "ArmadaGatewayDown",
                            "arm": "arm1",
                            "key_prefix": "hall-b",
                            "instance": "gw-b:9108",
                            "severity": "critical",
                        }
                    }
                ]
            )
            wait_until(
                lambda: inhibitors(manager, "b-err") != [], what="b-err inhibited by its gateway"
            )
            wait_until(lambda: inhibitors(manager, "b-link") != [], what="b-link inhibited")
            assert inhibitors(manager, "a-off") == []
            assert inhibitors(manager, "a-err") == [offline["fingerprint"]]


def test_an_arm_offline_for_one_fleet_service_does_not_hold_another_s_alerts(
    tmp_path: Path,
) -> None:
    """Two fleet services (ids ``fleet-1``, ``fleet-2``) on one site: an arm is held only
    by the one that sees it offline, so only that one's alerts of the arm are inhibited."""
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        first = AlertmanagerNotifier(url=manager.url, fleet_id="fleet-1", probe_interval_s=0.5)
        second = AlertmanagerNotifier(url=manager.url, fleet_id="fleet-2", probe_interval_s=0.5)
        with NotifierThread(first), NotifierThread(second):
            first.update(alarm("off1", kind="arm_offline", text="no datagram for 2 s"))
            first.set_offline("arm1", True)
            wait_until(lambda: manager.alert("off1") is not None, what="off1 in AM")
            first.update(alarm("err1"))
            second.update(alarm("err2"))
            wait_until(lambda: len(manager.alerts()) == 3, what="3 alerts in AM")
            source = manager.stored("off1")
            wait_until(
                lambda: inhibitors(manager, "err1") == [source["fingerprint"]],
                what="fleet-1's alert held",
            )
            wait_until(lambda: webhook.last_status("err2") == "firing", what="err2 notified")
            assert inhibitors(manager, "err2") == []


# --- the fleet service forgets an arm ------------------------------------------------------


def test_a_forgotten_arm_s_alerts_resolve_in_alertmanager(tmp_path: Path) -> None:
    """A decommissioned arm: offline, its error held; forgotten, both alerts resolve."""
    with (
        alertmanager_with_webhook(tmp_path) as (manager, webhook),
        router_process(free_tcp_port()) as router,
    ):
        config = fleet_config(
            tmp_path / "journal.sqlite3",
            connect=[router.endpoint],
            alertmanager={"url": manager.url, "resend_interval": 1},
        )
        with (
            FleetThread(config),
            zenoh_clients(router.endpoint) as (session,),
            alarm_watcher(session) as watcher,
            SyntheticArms(session, ["keep1"], period_s=0.5) as kept,
        ):
            kept.set_errors("keep1", 0x1001)
            with SyntheticArms(session, ["gone1"], period_s=0.5) as arms:
                arms.set_errors("gone1", 0x100D)
                error = watcher.wait_for("gone1", "arm_error", "raised")
            offline = watcher.wait_for("gone1", "arm_offline", "raised")
            other = watcher.wait_for("keep1", "arm_error", "raised")
            ids = {error.id, offline.id, other.id}
            wait_until(lambda: manager.active_ids() >= ids, what="the three alerts in Alertmanager")
            wait_until(lambda: webhook.last_status(offline.id) == "firing", what="offline paged")
            wait_until(  # the held state reaches Alertmanager with the notifier's next batch
                lambda: manager.stored(error.id)["annotations"].get("held") == "true",
                what="the error held in Alertmanager",
            )

            (reply,) = forget(session, "arm=gone1;by=oncall;reason=scrapped")
            assert reply.ok and {e.id for e in reply.cleared} == {error.id, offline.id}
            wait_until(
                lambda: not manager.active_ids() & {error.id, offline.id},
                timeout_s=15,
                what="the forgotten arm's alerts resolved",
            )
            wait_until(lambda: webhook.last_status(offline.id) == "resolved", what="resolved")
            assert other.id in manager.active_ids()  # the other arm's alert stays
            wait_until(  # paged before the arm went offline, or never (held): not firing now
                lambda: webhook.last_status(error.id) in (None, "resolved"), what="not firing"
            )

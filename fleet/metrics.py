"""The fleet service's Prometheus metrics, read from a snapshot of its state at scrape time.

``FleetCollector.collect`` asks the service for a :class:`FleetSnapshot` (taken on the
service's event loop, so it is consistent) and builds fresh metric families from it;
nothing is updated per sample or per transition for metrics. A scrape while the service is
starting or stopping (no snapshot) exports only ``armada_fleet_up 0``.

Metrics (all documented in docs/fleet.md, section Metrics):

    armada_fleet_up                                  1 while the service runs
    armada_fleet_alarms_active{arm,kind,severity}    active (not cleared) alarms
    armada_fleet_arms                                arms the service knows
    armada_fleet_arms_online                         of them, online
    armada_fleet_arm_watched{arm}                    1 per arm it knows and can alarm on
    armada_fleet_arm_online{arm}                     per arm it knows: 1 online, 0 offline
    armada_fleet_alarm_transitions_total{kind,state} transitions since start
    armada_fleet_bad_payloads_total{key}             payloads that did not decode
    armada_fleet_samples_missed_total{key}           gateway samples lost and not recovered
    armada_fleet_journal_up                          1 while the journal takes writes
    armada_fleet_journal_write_errors_total          failed appends / marks
    armada_fleet_publish_errors_total                failed Zenoh publications
    armada_fleet_refused_total{what}                 what the engine's bounds refused
    armada_fleet_duplicate_services                  others of this fleet id on this key prefix
    armada_fleet_alertmanager_*                      the notifier's health (when configured)
    armada_fleet_incidents_total{outcome}            incident captures: written, partial,
                                                     failed, skipped
    armada_fleet_incident_files                      incident files on disk
    armada_fleet_incident_bytes                      their bytes
    armada_fleet_console_logins_refused_total        console requests refused (429) after
                                                     too many failed logins (console on)

With a ``[zenoh] key_prefix``, every per-arm family also carries ``key_prefix`` (the site
the arm's id is unique in, as on the fleet service's Alertmanager alerts); without one the
label is left out, so a single site's series are as before.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from armada.contract.payloads import AlarmEvent, ArmSummary
from armada.runtime.http import MetricsServer, serve_collector
from fleet.alertmanager import AlertmanagerHealth
from fleet.incidents import IncidentStats

_logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FleetSnapshot:
    """The service's state at one moment, as the metrics read it."""

    active: Sequence[AlarmEvent]
    arms: Sequence[ArmSummary]
    #: (kind, state) -> transitions published since start
    transitions: Mapping[tuple[str, str], int]
    #: key expression -> payloads refused (bounded: see fleet.service.MAX_TRACKED_KEYS)
    bad_payloads: Mapping[str, int]
    journal_up: bool
    journal_write_errors: int
    publish_errors: int
    #: what the engine's bounds refused: "arm" (messages of an untracked arm), "alarm",
    #: "tentative" (arms never seen streaming, dropped once silent or for a new arm)
    refused: Mapping[str, int] = field(default_factory=dict)
    alertmanager: AlertmanagerHealth | None = None
    #: the service's ``[zenoh] key_prefix``: a label of every per-arm family when not empty
    key_prefix: str = ""
    #: other services of this fleet id seen on this key prefix, described (fleet.presence):
    #: should be none
    duplicate_services: Sequence[str] = ()
    #: key name (errors, status, link, thermal) -> gateway samples missed and not recovered
    samples_missed: Mapping[str, int] = field(default_factory=dict)
    #: the incident captures' outcomes and the incident directory (fleet/incidents.py)
    incidents: IncidentStats | None = None
    #: console requests refused (429) after too many failed logins; None: no console
    console_logins_refused: int | None = None


class FleetCollector(Collector):
    """Builds the fleet metrics from ``source()`` each scrape (None: service not running)."""

    def __init__(self, source: Callable[[], FleetSnapshot | None]) -> None:
        self._source = source

    def collect(self) -> Iterator[Metric]:
        try:
            snapshot = self._source()
        except Exception:
            _logger.warning("metrics: cannot take the fleet snapshot", exc_info=True)
            snapshot = None
        up = GaugeMetricFamily("armada_fleet_up", "1 while the fleet service runs")
        up.add_metric([], 0.0 if snapshot is None else 1.0)
        yield up
        if snapshot is not None:
            yield from _families(snapshot)


def _families(s: FleetSnapshot) -> Iterator[Metric]:
    # (key_prefix, arm) is an arm's identity across sites; no label for the empty prefix
    site_labels, site = (["key_prefix"], [s.key_prefix]) if s.key_prefix else ([], [])
    active = GaugeMetricFamily(
        "armada_fleet_alarms_active",
        "Active (raised or acknowledged, not cleared) alarms",
        labels=[*site_labels, "arm", "kind", "severity"],
    )
    for (arm, kind, severity), count in sorted(
        Counter((a.arm, a.kind, a.severity) for a in s.active).items()
    ):
        active.add_metric([*site, arm, kind, severity], count)
    yield active
    arms = GaugeMetricFamily("armada_fleet_arms", "Arms the fleet service knows")
    arms.add_metric([], len(s.arms))
    yield arms
    online = GaugeMetricFamily("armada_fleet_arms_online", "Arms online (streaming, not silent)")
    online.add_metric([], sum(1 for a in s.arms if a.online))
    yield online
    watched = GaugeMetricFamily(
        "armada_fleet_arm_watched",
        "1 for every arm the fleet service knows and alarms on (gone once the arm is forgotten)",
        labels=[*site_labels, "arm"],
    )
    for summary in s.arms:
        watched.add_metric([*site, summary.arm], 1.0)
    yield watched
    arm_online = GaugeMetricFamily(
        "armada_fleet_arm_online",
        "Per arm the fleet service knows: 1 while it sees the arm online, 0 while offline",
        labels=[*site_labels, "arm"],
    )
    for summary in s.arms:
        arm_online.add_metric([*site, summary.arm], 1.0 if summary.online else 0.0)
    yield arm_online
    transitions = CounterMetricFamily(
        "armada_fleet_alarm_transitions",
        "Alarm transitions committed and published since the service started",
        labels=["kind", "state"],
    )
    for (alarm_kind, state), count in sorted(s.transitions.items()):
        transitions.add_metric([alarm_kind, state], count)
    yield transitions
    bad = CounterMetricFamily(
        "armada_fleet_bad_payloads",
        "Payloads on the watched keys that did not decode or did not fit (never alarmed on)",
        labels=["key"],
    )
    for key, count in sorted(s.bad_payloads.items()):
        bad.add_metric([key], count)
    yield bad
    missed = CounterMetricFamily(
        "armada_fleet_samples_missed",
        "Gateway samples on the watched keys lost on the way and not recovered from its cache",
        labels=["key"],
    )
    for key, count in sorted(s.samples_missed.items()):
        missed.add_metric([key], count)
    yield missed
    yield _gauge("armada_fleet_journal_up", "1 while the journal takes writes", s.journal_up)
    yield _counter(
        "armada_fleet_journal_write_errors",
        "Journal appends or publish marks that failed",
        s.journal_write_errors,
    )
    yield _counter(
        "armada_fleet_publish_errors", "Alarm events Zenoh refused to publish", s.publish_errors
    )
    refused = CounterMetricFamily(
        "armada_fleet_refused",
        "Messages of arms not tracked (bad id, over the arm limit) and alarms not raised "
        "(over the per-arm limit)",
        labels=["what"],
    )
    for what, count in sorted(s.refused.items()):
        refused.add_metric([what], count)
    yield refused
    yield _gauge(
        "armada_fleet_duplicate_services",
        "Other fleet services of this fleet id seen on this key prefix (should be 0)",
        len(s.duplicate_services),
    )
    if s.alertmanager is not None:
        yield from _alertmanager_families(s.alertmanager)
    if s.incidents is not None:
        yield from _incident_families(s.incidents)
    if s.console_logins_refused is not None:
        yield _counter(
            "armada_fleet_console_logins_refused",
            "Console requests refused (429) because their client failed to log in too often",
            s.console_logins_refused,
        )


def _incident_families(i: IncidentStats) -> Iterator[Metric]:
    outcomes = CounterMetricFamily(
        "armada_fleet_incidents",
        "Incident captures since start: written (whole window), partial (gaps in the file's "
        "metadata), failed (no file: no answer, refused, disk), skipped (too many waiting)",
        labels=["outcome"],
    )
    for outcome in ("written", "partial", "failed", "skipped"):
        outcomes.add_metric([outcome], float(getattr(i, outcome)))
    yield outcomes
    yield _gauge("armada_fleet_incident_files", "Incident files on disk", i.files)
    yield _gauge("armada_fleet_incident_bytes", "Bytes of the incident files on disk", i.bytes)


def _alertmanager_families(h: AlertmanagerHealth) -> Iterator[Metric]:
    yield _gauge(
        "armada_fleet_alertmanager_up", "1 while Alertmanager answers and takes alerts", h.up
    )
    if h.last_success_ts is not None:
        yield _gauge(
            "armada_fleet_alertmanager_last_success_timestamp_seconds",
            "Time (Unix) of the last successful POST to Alertmanager",
            h.last_success_ts,
        )
    yield _counter("armada_fleet_alertmanager_sent", "Alerts delivered", h.sent_total)
    yield _counter("armada_fleet_alertmanager_failed", "Failed POSTs", h.failed_total)
    yield _counter(
        "armada_fleet_alertmanager_dropped", "Alarms dropped from the full queue", h.dropped_total
    )
    yield _gauge("armada_fleet_alertmanager_queued", "Alarm states waiting for delivery", h.queued)
    yield _gauge(
        "armada_fleet_alertmanager_waiting",
        "New firing alarms waiting for room in the full queue (not sent yet)",
        h.waiting,
    )
    yield _counter(
        "armada_fleet_alertmanager_probe_failed",
        "Status probes that failed (no complete answer in time, not 2xx, too large, not JSON)",
        h.probe_failed_total,
    )


def _gauge(name: str, documentation: str, value: float) -> GaugeMetricFamily:
    family = GaugeMetricFamily(name, documentation)
    family.add_metric([], float(value))
    return family


def _counter(name: str, documentation: str, value: float) -> CounterMetricFamily:
    family = CounterMetricFamily(name, documentation)
    family.add_metric([], float(value))
    return family


def start_metrics_server(
    source: Callable[[], FleetSnapshot | None],
    *,
    host: str,
    port: int,
    web_config: Path | None = None,
) -> MetricsServer:
    """Serve the fleet metrics on host:port (0: a free port) with the gateway's hardened
    HTTP server (timeouts, bounded connections, TLS and basic auth from ``web_config``);
    ``MetricsListenError`` when it cannot bind.
    """
    server = serve_collector(FleetCollector(source), host=host, port=port, web_config=web_config)
    scheme = "https" if server.tls else "http"
    _logger.info("fleet metrics on %s://%s:%d/metrics", scheme, host, server.port)
    return server

"""The Prometheus exporter: every arm's latest state, read at scrape time.

``GatewayCollector.collect`` builds fresh metric families from the monitors each time
``/metrics`` is scraped; nothing is updated per datagram, so the receive path pays nothing
for metrics. The collector runs on the HTTP server's thread while the event loop keeps
writing the monitors: it reads each attribute into a local once, and an arm whose state
cannot be read (half-updated, malformed) is skipped and counted, never failing the scrape.

Value series (temperatures, positions, errors, status, force, lift, expand) exist only
while the arm is fresh; when it goes stale they vanish instead of freezing, and
``armada_arm_up`` drops to 0. Identity, link and counter series stay. Every metric is
documented in docs/metrics.md: they are the product's interface.

The HTTP listener that serves it (bounded, TLS and basic auth from a web config) is the
shared runtime's (:mod:`armada.runtime.http`); the merge of several worker processes'
families is :mod:`gateway.merge`.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from prometheus_client.samples import Sample

from armada.contract.protocol import ArmState
from armada.contract.protocol.codes import ARM_STATUSES
from armada.contract.protocol.errors import DECODE_REASONS
from armada.runtime import exposition
from armada.runtime.http import MetricsServer, serve_collector
from gateway.monitor import PUSH_STATES, REASSERT_REASONS, ArmMonitor
from gateway.receiver import UdpPort

_logger = logging.getLogger(__name__)

AXES: tuple[str, ...] = ("x", "y", "z")
#: A one-axis force sensor's single value is exported on this axis.
ONE_AXIS_AXIS = "z"
MILLIAMPERE_PER_AMPERE = 1000.0
#: At most this many ``armada_arm_error_active`` series per arm in one scrape (the first
#: ones in ``ArmState.errors`` order: arm/system codes, then joints, lift, expand); the
#: rest are counted in ``armada_arm_error_series_dropped``. The decoder's bounds allow
#: about 300 distinct faults per datagram (32 codes, 8 joints x 32 bits, lift, expand).
MAX_ERROR_SERIES_PER_ARM = 64
#: The controller's model string (``get_arm_software_info``) is cut to this many
#: characters in the ``model`` label.
MAX_MODEL_LABEL_LENGTH = 64

#: A staged sample (a ``Sample``, or its line of text) and the list it goes to once its
#: arm was read without error.
Row = tuple[list[Any], Any]


class _Series:
    """One metric family of a scrape; ``row`` stages a sample for it.

    Samples are built directly (``Metric.samples`` is public) with label dicts that may be
    shared between samples: ``add_metric`` would zip and copy labels for each, which is
    most of a 100-arm collect.
    """

    __slots__ = ("metric", "name", "samples")

    def __init__(self, name: str, documentation: str, kind: str) -> None:
        family = CounterMetricFamily if kind == "counter" else GaugeMetricFamily
        self.metric: Metric = family(name, documentation)
        self.name = self.metric.name + ("_total" if kind == "counter" else "")
        self.samples = self.metric.samples

    def row(self, labels: dict[str, str], value: float) -> Row:
        return self.samples, Sample(self.name, labels, value)


class _TextSeries:
    """One family of a text scrape (``GatewayCollector.render_text``): ``row`` stages the
    sample's line, ``name{labels} value``, from the prefix its ``FamilyText`` keeps."""

    __slots__ = ("_kept", "family", "lines", "values")

    def __init__(self, family: exposition.FamilyText, values: dict[float, str]) -> None:
        self.family = family
        self.lines: list[str] = []
        self.values = values  # the scrape's formatted values
        self._kept = family.kept

    def row(self, labels: dict[str, str], value: float) -> Row:
        # the lookups inlined (this is a scrape's cost); a miss goes to the helpers
        entry = self._kept.get(id(labels))
        if entry is None or entry[0] is not labels:
            entry = self.family.entry(labels)
        text = self.values.get(value) or exposition.value_text(value, self.values)
        return self.lines, f"{entry[1]}{text}\n"


#: Makes one family of a scrape: (name, documentation, "gauge" or "counter").
SeriesFactory = Callable[[str, str, str], Any]


class _Scrape:
    """The metric families of one scrape, created empty and filled arm by arm: sample
    families (``_Series``) for ``collect``, text (``_TextSeries``) for ``render_text``."""

    def __init__(self, make: SeriesFactory = _Series) -> None:
        self.series: list[Any] = []
        self._make = make
        g, c = self._gauge, self._counter
        self.up = g("armada_arm_up", "1 while fresh datagrams arrive, 0 when stale or down")
        self.last_ts = g(
            "armada_arm_last_datagram_timestamp_seconds",
            "Gateway receive time (Unix) of the last accepted datagram",
        )
        self.info = g("armada_arm_info", "Identity of the arm; always 1")
        self.connected = g(
            "armada_controller_connected", "1 while the TCP link to the controller is up"
        )
        self.push_state = g("armada_push_state", "1 for the current push state, 0 for the others")
        self.rate = g(
            "armada_arm_receive_rate_hz", "Accepted datagrams per second over the last 10 s"
        )
        self.period = g("armada_arm_push_period_seconds", "Configured push period (cycle x 5 ms)")
        self.loss = g(
            "armada_push_loss_ratio",
            "Share of the datagrams expected from the push period not accepted, over the "
            "last 10 s (or since streaming began, at least 5 s); only while streaming",
        )
        self.datagrams = c("armada_udp_datagrams", "Datagrams decoded and accepted")
        self.decode_errors = c("armada_udp_decode_errors", "Datagrams refused by the decoder")
        self.rejected = c("armada_udp_rejected", "Datagrams dropped before decoding (all arms)")
        self.relay_errors = c(
            "armada_udp_relay_errors", "Failed relays of a datagram to a relay target"
        )
        self.reassertions = c("armada_push_reassertions", "set_realtime_push sent again")
        self.takeovers = c("armada_push_takeovers", "Times another tool redirected the arm's push")
        self.lines_too_long = c(
            "armada_controller_tcp_lines_too_long",
            "Controller TCP connections reset for a line over the framing limit",
        )
        self.publish_errors = c(
            "armada_zenoh_publish_errors",
            "Accepted datagrams whose Zenoh puts or payloads failed",
        )
        self.events_coalesced = c(
            "armada_zenoh_events_coalesced",
            "Reliable payloads replaced by a newer one of the same key before they were sent",
        )
        self.internal_errors = c(
            "armada_arm_internal_errors",
            "Unexpected errors in the arm's link handling, caught so that other arms go on",
        )
        self.skipped = c(
            "armada_metrics_collect_errors",
            "Scrapes that skipped the arm because its state could not be read",
        )
        self.error_code = g(
            "armada_arm_error_code", "First active non-zero arm/system code, 0 when healthy"
        )
        self.active_errors = g(
            "armada_arm_active_errors",
            "Active arm, system, joint, lift and expand faults (one per joint error bit)",
        )
        self.error_active = g(
            "armada_arm_error_active", "1 for each active fault; series exist only while active"
        )
        self.error_dropped = g(
            "armada_arm_error_series_dropped",
            f"Active faults left out of armada_arm_error_active (over {MAX_ERROR_SERIES_PER_ARM})",
        )
        self.status = g("armada_arm_status", "1 for the arm's current status, 0 for the others")
        self.temperature = g("armada_joint_temperature_celsius", "Joint temperature")
        self.current = g("armada_joint_current_amperes", "Joint motor current")
        self.voltage = g("armada_joint_voltage_volts", "Joint supply voltage")
        self.position = g("armada_joint_position_degrees", "Joint angle")
        self.speed = g("armada_joint_speed_rpm", "Joint speed (only when pushed)")
        self.enabled = g("armada_joint_enabled", "1 when the joint is enabled")
        self.joint_error = g("armada_joint_error_code", "Joint error bit flags, raw")
        self.force = g("armada_force_newtons", "Force sensor force (raw or external)")
        self.torque = g("armada_torque_newton_meters", "Force sensor torque (raw or external)")
        self.force_info = g("armada_force_sensor_info", "Force sensor type and frame; always 1")
        self.lift_height = g("armada_lift_height_meters", "Lift height")
        self.lift_position = g("armada_lift_position_degrees", "Lift joint angle")
        self.lift_current = g("armada_lift_current_amperes", "Lift motor current")
        self.lift_enabled = g("armada_lift_enabled", "1 when the lift is enabled")
        self.lift_error = g("armada_lift_error_code", "Lift error bit flags, raw")
        self.expand_position = g("armada_expand_position_degrees", "Expansion joint angle")
        self.expand_current = g("armada_expand_current_amperes", "Expansion joint current")
        self.expand_enabled = g("armada_expand_enabled", "1 when the expansion joint is enabled")
        self.expand_error = g("armada_expand_error_code", "Expansion joint error bit flags, raw")
        self.expand_mode = g("armada_expand_mode", "1 for the expansion joint's current mode")

    def _gauge(self, name: str, doc: str) -> Any:
        series = self._make(name, doc, "gauge")
        self.series.append(series)
        return series

    def _counter(self, name: str, doc: str) -> Any:
        series = self._make(name, doc, "counter")
        self.series.append(series)
        return series


Labels = dict[str, str]
#: Distinct fault label sets an arm keeps between scrapes (beyond, the set starts over).
MAX_CACHED_ERROR_LABELS = 4 * MAX_ERROR_SERIES_PER_ARM


class _ArmLabels:
    """One arm's label dicts, made once and reused by every scrape.

    A 100-arm scrape has about 11,000 samples over about 5,000 label sets, nearly all of
    them the same from one scrape to the next (the arm, a joint, a push state, a reason):
    made once here, they cost no dict per scrape, and the renderer formats each one's
    text once for as long as it is reused (``armada.runtime.exposition.Renderer``). Never
    mutated once made: samples of past scrapes may still hold them.
    """

    __slots__ = (
        "arm",
        "by_arm",
        "decode",
        "errors",
        "expand_mode",
        "force",
        "force_info",
        "info",
        "joints",
        "push_state",
        "reassert",
        "skipped",
        "status",
    )

    def __init__(self, arm: str, key_prefix: str = "") -> None:
        self.arm = arm
        #: the labels every series of the arm has: ``arm``, and ``key_prefix`` when the
        #: gateway has one (an arm id is unique only within its prefix)
        self.by_arm: Labels = {"key_prefix": key_prefix, "arm": arm} if key_prefix else {"arm": arm}
        base = self.by_arm
        self.skipped: Labels = {**base}
        self.push_state = [({**base, "state": p}, p) for p in PUSH_STATES]
        self.decode = [({**base, "reason": r}, r) for r in DECODE_REASONS]
        self.reassert = [({**base, "reason": r}, r) for r in REASSERT_REASONS]
        self.status = [({**base, "status": k}, k) for k in ARM_STATUSES]
        self.joints: list[Labels] = []
        self.force = {
            (axis, kind): {**base, "axis": axis, "kind": kind}
            for kind in ("raw", "external")
            for axis in AXES
        }
        self.info: tuple[tuple[str, ...], Labels] | None = None
        self.force_info: tuple[tuple[str, str], Labels] | None = None
        self.expand_mode: dict[str, Labels] = {}
        self.errors: dict[tuple[str, str, str, str], Labels] = {}

    def joint(self, index: int) -> Labels:
        joints = self.joints
        while len(joints) <= index:
            joints.append({**self.by_arm, "joint": str(len(joints) + 1)})
        return joints[index]

    def identity(self, host: str, model: str, dof: str, firmware: str) -> Labels:
        key = (host, model, dof, firmware)
        if self.info is None or self.info[0] != key:
            labels = {
                **self.by_arm,
                "host": host,
                "model": model,
                "dof": dof,
                "firmware_format": firmware,
            }
            self.info = (key, labels)
        return self.info[1]

    def sensor(self, sensor: str, frame: str) -> Labels:
        key = (sensor, frame)
        if self.force_info is None or self.force_info[0] != key:
            self.force_info = (key, {**self.by_arm, "sensor": sensor, "frame": frame})
        return self.force_info[1]

    def mode(self, mode: str) -> Labels:
        labels = self.expand_mode.get(mode)
        if labels is None:
            labels = self.expand_mode[mode] = {**self.by_arm, "mode": mode}
        return labels

    def error(self, source: str, code: str, text: str, joint: str) -> Labels:
        key = (source, code, text, joint)
        labels = self.errors.get(key)
        if labels is None:
            if len(self.errors) >= MAX_CACHED_ERROR_LABELS:
                self.errors.clear()
            labels = self.errors[key] = {
                **self.by_arm,
                "source": source,
                "code": code,
                "text": text,
                "joint": joint,
            }
        return labels


class GatewayCollector(Collector):
    """Builds every ``armada_*`` metric from the monitors at each scrape.

    With a ``key_prefix`` (the gateway's ``[zenoh] key_prefix``) every per-arm series also
    carries it as the label ``key_prefix``: the rules and Alertmanager's inhibitions name
    an arm by ``(key_prefix, arm)``, as the fleet service's series and alerts do.
    """

    def __init__(
        self,
        monitors: Sequence[ArmMonitor],
        key_prefix: str = "",
        *,
        ports: Sequence[UdpPort] = (),
    ) -> None:
        self._monitors = tuple(monitors)
        #: the shared UDP ports: their datagrams from no arm's source count as rejected
        self._ports = tuple(p for p in ports if p.shared)
        self._skipped = dict.fromkeys((m.arm_id for m in self._monitors), 0)
        self._labels = {m.arm_id: _ArmLabels(m.arm_id, key_prefix) for m in self._monitors}
        self._rejected_labels: Labels = {"reason": "unknown_source"}
        #: render_text's families, kept with their line prefixes from scrape to scrape
        self._texts: dict[str, exposition.FamilyText] = {}
        self._text_lock = threading.Lock()

    def collect(self) -> Iterator[Metric]:
        scrape = _Scrape()
        self._fill(scrape)
        for series in scrape.series:
            yield series.metric

    def render_text(self) -> bytes:
        """What ``/metrics`` serves: the text format 0.0.4 of one collect, byte for byte
        what ``generate_latest`` writes of it, in a fifth of its time (0.6x of ``collect``
        rendered by ``exposition.Renderer``; ``benchmarks/scrape_cost.py``).

        The same rows as ``collect``, each written as its line of text at once: no
        ``Sample`` is made, and each label dict's ``name{labels} `` prefix is kept from one
        scrape to the next (``exposition.FamilyText``). A scrape that finds another one
        writing takes the ``collect`` way instead.
        """
        if not self._text_lock.acquire(blocking=False):
            return exposition.render(self.collect())
        try:
            values: dict[float, str] = {1.0: "1.0"}
            scrape = _Scrape(
                lambda name, doc, kind: _TextSeries(self._text(name, doc, kind), values)
            )
            self._fill(scrape)
            out: list[str] = []
            for series in scrape.series:
                out.append(series.family.header)
                out.extend(series.lines)
                series.family.end_scrape(len(series.lines))
            return "".join(out).encode()
        finally:
            self._text_lock.release()

    def _text(self, name: str, doc: str, kind: str) -> exposition.FamilyText:
        family = self._texts.get(name)
        if family is None:
            family = self._texts[name] = exposition.FamilyText(name, doc, kind)
        return family

    def _fill(self, scrape: _Scrape) -> None:
        rejected = 0
        for monitor in self._monitors:
            arm_id = monitor.arm_id
            labels = self._labels[arm_id]
            try:
                rows = _arm_rows(scrape, monitor, labels)
                rejected += monitor.counters.rejected
            except Exception:
                self._skipped[arm_id] += 1
                first = self._skipped[arm_id] == 1  # the traceback once, then quietly count
                level = logging.WARNING if first else logging.DEBUG
                _logger.log(level, "metrics: arm %s skipped in a scrape", arm_id, exc_info=True)
                rows = []
            rows.append(scrape.skipped.row(labels.skipped, self._skipped[arm_id]))
            for samples, sample in rows:
                samples.append(sample)
        rejected += sum(port.rejected for port in self._ports)
        samples, sample = scrape.rejected.row(self._rejected_labels, rejected)
        samples.append(sample)


def _arm_rows(s: _Scrape, monitor: ArmMonitor, labels: _ArmLabels) -> list[Row]:
    """Every sample of one arm, staged so that a failure leaves none half-written."""
    state = monitor.latest
    fresh = monitor.fresh and state is not None
    rows = _link_rows(s, monitor, labels, state, fresh)
    if fresh and state is not None:
        _error_rows(s, rows, labels, state)
        _status_rows(s, rows, labels, state.status)
        _joint_rows(s, rows, labels, state)
        _force_rows(s, rows, labels, state)
        _lift_expand_rows(s, rows, labels, state)
    return rows


def _link_rows(
    s: _Scrape, monitor: ArmMonitor, labels: _ArmLabels, state: ArmState | None, fresh: bool
) -> list[Row]:
    """The series that stay while the arm is stale: identity, link, rates, counters."""
    counters = monitor.counters
    push_state = monitor.push_state
    last_ts = monitor.last_datagram_ts
    info = labels.identity(
        monitor.host,
        monitor.info.model[:MAX_MODEL_LABEL_LENGTH],
        "" if state is None else str(state.dof),
        "" if state is None else state.firmware_format,
    )
    by_arm = labels.by_arm
    rows: list[Row] = [
        s.up.row(by_arm, 1.0 if fresh else 0.0),
        s.info.row(info, 1.0),
        s.connected.row(by_arm, 1.0 if monitor.controller_connected else 0.0),
        s.rate.row(by_arm, monitor.rate_hz),
        s.period.row(by_arm, monitor.push_period_s),
        s.datagrams.row(by_arm, counters.datagrams),
        s.relay_errors.row(by_arm, counters.relay_errors),
        s.takeovers.row(by_arm, counters.takeovers),
        s.lines_too_long.row(by_arm, counters.tcp_lines_too_long),
        s.publish_errors.row(by_arm, counters.publish_errors),
        s.events_coalesced.row(by_arm, counters.events_coalesced),
        s.internal_errors.row(by_arm, counters.internal_errors),
    ]
    if last_ts > 0:
        rows.append(s.last_ts.row(by_arm, last_ts))
    loss = monitor.loss_ratio
    if loss is not None:
        rows.append(s.loss.row(by_arm, loss))
    rows.extend(
        s.push_state.row(lbl, 1.0 if p == push_state else 0.0) for lbl, p in labels.push_state
    )
    decode_errors = counters.decode_errors
    rows.extend(s.decode_errors.row(lbl, decode_errors.get(r, 0)) for lbl, r in labels.decode)
    reassertions = counters.reassertions
    rows.extend(s.reassertions.row(lbl, reassertions.get(r, 0)) for lbl, r in labels.reassert)
    return rows


def _error_rows(s: _Scrape, rows: list[Row], labels: _ArmLabels, state: ArmState) -> None:
    codes = state.system_codes
    errors = state.errors
    by_arm = labels.by_arm
    rows.append(s.error_code.row(by_arm, codes[0][1] if codes else 0))
    rows.append(s.active_errors.row(by_arm, len(errors)))
    seen: set[tuple[str, str, str]] = set()
    dropped = 0
    for error in errors:
        joint = str(error.joint or "")
        key = (error.source, error.hex, joint)
        if key in seen:  # the err list may repeat a code
            continue
        seen.add(key)
        if len(seen) > MAX_ERROR_SERIES_PER_ARM:
            dropped += 1
            continue
        fault = labels.error(error.source, error.hex, error.text, joint)
        rows.append(s.error_active.row(fault, 1.0))
    rows.append(s.error_dropped.row(by_arm, dropped))


def _status_rows(s: _Scrape, rows: list[Row], labels: _ArmLabels, status: str | None) -> None:
    rows.extend(s.status.row(lbl, 1.0 if k == status else 0.0) for lbl, k in labels.status)
    if status and status not in ARM_STATUSES:  # made per scrape: any text can come here
        rows.append(s.status.row({**labels.by_arm, "status": status}, 1.0))


def _joint_rows(s: _Scrape, rows: list[Row], labels: _ArmLabels, state: ArmState) -> None:
    joints = state.joints
    speed = joints.speed_rpm
    for i in range(state.dof):
        joint = labels.joint(i)  # shared by this joint's samples
        rows.append(s.temperature.row(joint, joints.temperature_c[i]))
        rows.append(s.current.row(joint, joints.current_ma[i] / MILLIAMPERE_PER_AMPERE))
        rows.append(s.voltage.row(joint, joints.voltage_v[i]))
        rows.append(s.position.row(joint, joints.position_deg[i]))
        rows.append(s.enabled.row(joint, 1.0 if joints.enabled[i] else 0.0))
        rows.append(s.joint_error.row(joint, joints.error_code[i]))
        if speed is not None:
            rows.append(s.speed.row(joint, speed[i]))


def _force_rows(s: _Scrape, rows: list[Row], labels: _ArmLabels, state: ArmState) -> None:
    force = state.force
    if force is None:
        return
    rows.append(s.force_info.row(labels.sensor(force.sensor, force.frame_name), 1.0))
    axes = AXES if force.sensor == "six_axis" else (ONE_AXIS_AXIS,)
    for kind, forces, torques in (
        ("raw", force.force_n, force.torque_nm),
        ("external", force.external_force_n, force.external_torque_nm),
    ):
        by_axis = [labels.force[axis, kind] for axis in axes]
        rows.extend(s.force.row(lbl, v) for lbl, v in zip(by_axis, forces, strict=True))
        rows.extend(s.torque.row(lbl, v) for lbl, v in zip(by_axis, torques, strict=False))


def _lift_expand_rows(s: _Scrape, rows: list[Row], labels: _ArmLabels, state: ArmState) -> None:
    by_arm = labels.by_arm
    lift = state.lift
    if lift is not None:
        rows.append(s.lift_height.row(by_arm, lift.height_m))
        rows.append(s.lift_position.row(by_arm, lift.position_deg))
        rows.append(s.lift_current.row(by_arm, lift.current_ma / MILLIAMPERE_PER_AMPERE))
        rows.append(s.lift_enabled.row(by_arm, 1.0 if lift.enabled else 0.0))
        rows.append(s.lift_error.row(by_arm, lift.error_code))
    expand = state.expand
    if expand is not None:
        rows.append(s.expand_position.row(by_arm, expand.position_deg))
        rows.append(s.expand_current.row(by_arm, expand.current_ma / MILLIAMPERE_PER_AMPERE))
        rows.append(s.expand_enabled.row(by_arm, 1.0 if expand.enabled else 0.0))
        rows.append(s.expand_error.row(by_arm, expand.error_code))
        rows.append(s.expand_mode.row(labels.mode(expand.mode_name), 1.0))


def build_registry(monitors: Sequence[ArmMonitor], key_prefix: str = "") -> CollectorRegistry:
    """A private registry holding only the gateway's collector."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(GatewayCollector(monitors, key_prefix))
    return registry


def start_metrics_server(
    monitors: Sequence[ArmMonitor],
    *,
    host: str,
    port: int,
    web_config: Path | None = None,
    key_prefix: str = "",
    ports: Sequence[UdpPort] = (),
) -> MetricsServer:
    """Serve the monitors' metrics on host:port (0 = a free port); ``MetricsListenError``."""
    server = serve_collector(
        GatewayCollector(monitors, key_prefix, ports=ports),
        host=host,
        port=port,
        web_config=web_config,
    )
    scheme = "https" if server.tls else "http"
    _logger.info("metrics on %s://%s:%d/metrics", scheme, host, server.port)
    return server

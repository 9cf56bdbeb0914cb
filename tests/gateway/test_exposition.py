"""``armada.runtime.exposition.render`` writes what ``prometheus_client.generate_latest`` writes.

The fast renderer serves every ``/metrics`` scrape, so it is held to the library byte for
byte: on the gateway's collector fed every fixture (and a stale arm, an arm with a
controller model full of characters to escape) and on generated families (hypothesis:
any label values, any floats, shared and unshared label dicts, every family type the
renderer formats and some it hands back to the library). So is the gateway collector's
own text (``GatewayCollector.render_text``, what a gateway's ``/metrics`` serves), scrape
after scrape as the arms change, against a twin collector over the same monitors.
"""

from __future__ import annotations

import gzip
import math
from collections.abc import Callable, Iterable
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry, generate_latest, make_wsgi_app
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    InfoMetricFamily,
    Metric,
    StateSetMetricFamily,
    SummaryMetricFamily,
)
from prometheus_client.registry import Collector
from prometheus_client.samples import Sample

from armada.contract.protocol import ArmState, decode_datagram
from armada.contract.protocol.codes import ARM_STATUSES
from armada.runtime import exposition
from armada.runtime.exposition import Renderer, go_float, render, render_collector
from armada.runtime.http import metrics_app
from gateway.metrics import GatewayCollector, build_registry
from gateway.monitor import ArmMonitor
from testbed.paths import DATA
from tests.support.datagrams import ManualClock, fed, fixture_bytes, fixture_variant, make_monitor


class Families(Collector):
    def __init__(self, families: list[Metric]) -> None:
        self.families = families

    def collect(self) -> list[Metric]:
        return self.families


def same(collector: Collector) -> bytes:
    expected = generate_latest(collector)
    assert render_collector(collector) == expected
    return expected


def test_the_gateway_collector_on_every_fixture_and_a_stale_arm() -> None:
    clock = ManualClock()
    monitors = [
        fed(path.read_bytes(), arm_id=path.stem.replace(".", "_"))
        for path in sorted(DATA.glob("*.json"))
    ]
    stale = make_monitor("stale", clock)
    stale.accept(decode_datagram(fixture_bytes("legacy-7dof.json")), 1.0)
    clock.now_s += 3600.0
    odd = fed(fixture_bytes("current-7dof-plus.json"), arm_id="odd")
    odd.info.model = 'RM75 "6F"\\ \n\u00e9'
    text = same(build_registry([*monitors, stale, odd]))
    assert b'model="RM75 \\"6F\\"\\\\ \\n\xc3\xa9"' in text
    assert text.count(b"armada_joint_temperature_celsius{") >= 6 * len(monitors)


class Twins:
    """Scrapes of ``render_text``, each checked against ``generate_latest`` of a twin
    collector over the same monitors (each keeps its own count of skipped arms)."""

    def __init__(self, monitors: list[ArmMonitor], key_prefix: str = "") -> None:
        self.fast = GatewayCollector(monitors, key_prefix)
        self.reference = CollectorRegistry(auto_describe=False)
        self.reference.register(GatewayCollector(monitors, key_prefix))

    def __call__(self) -> bytes:
        text = self.fast.render_text()
        assert text == generate_latest(self.reference)
        return text


@pytest.mark.parametrize("key_prefix", ["", "hall-b/line 2"])
def test_render_text_is_generate_latest_scrape_after_scrape(key_prefix: str) -> None:
    clock = ManualClock()
    changing = make_monitor("a1", clock)
    others = [
        fed(path.read_bytes(), arm_id=path.stem.replace(".", "_"))
        for path in sorted(DATA.glob("*.json"))
    ]
    broken = fed(fixture_bytes("legacy-7dof.json"), "broken")
    raw = decode_datagram(fixture_bytes("legacy-7dof.json")).raw
    raw["joint_status"]["joint_temperature"] = [33000]  # reading it fails: skipped, counted
    broken.latest = ArmState(raw)
    never = make_monitor("never", clock)
    scrape = Twins([changing, *others, broken, never], key_prefix)
    for index, path in enumerate([*sorted(DATA.glob("*.json")), DATA / "legacy-7dof.json"]):
        changing.accept(decode_datagram(path.read_bytes()), 1.0 + index)
        changing.info.model = f'model "{index}"\\ \n\u00e9'
        changing.counters.decode_errors["not_json"] += index
        text = scrape()
        assert f'model="model \\"{index}\\"'.encode() in text
        assert b'armada_metrics_collect_errors_total{arm="broken"' in text
        assert b'armada_joint_temperature_celsius{arm="a1"' in text
    clock.now_s += 3600.0  # a1 goes stale: its value series go
    text = scrape()
    assert b'armada_joint_temperature_celsius{arm="a1"' not in text
    assert text.count(b"armada_arm_up{") == len(others) + 2  # not the skipped arm's


def test_render_text_keeps_at_most_its_bound_of_prefixes(monkeypatch: pytest.MonkeyPatch) -> None:
    """An unknown status gets a label dict made anew at every scrape: not kept forever."""
    monkeypatch.setattr(exposition, "KEPT_PREFIXES_SLACK", 3)
    monitor = fed(fixture_variant("current-6dof-faults.json", arm_current_status="warp"))
    scrape = Twins([monitor, fed(fixture_bytes("legacy-7dof.json"), "b")])
    for index in range(60):  # without the bound, the made-anew dicts pass it by the 43rd
        monitor.info.model = f"m{index}"  # a new identity label dict each scrape too
        text = scrape()
        status = scrape.fast._texts["armada_arm_status"]
        lines = text.count(b"\narmada_arm_status{")
        assert len(status.kept) <= 2 * lines + 3
    assert lines == 2 * len(ARM_STATUSES) + 1  # both arms' known statuses and "warp"


def test_render_text_while_another_scrape_writes_takes_the_collect_way() -> None:
    monitors = [
        fed(fixture_bytes("current-7dof-plus.json")),
        fed(fixture_bytes("legacy-6dof.json"), "b"),
    ]
    fast = GatewayCollector(monitors)
    first = fast.render_text()
    with fast._text_lock:  # a scrape writing on another render thread
        assert fast.render_text() == first  # rendered from collect(), the kept texts untouched
    assert fast.render_text() == first


labels = st.dictionaries(
    st.from_regex(r"[a-zA-Z_][a-zA-Z0-9_]{0,8}", fullmatch=True).filter(
        lambda k: not k.startswith("__")
    ),
    st.text(max_size=12),
    max_size=3,
)
values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**53), max_value=2**53),
    st.sampled_from([0.0, -0.0, 1.0, 1e6, 1e7, 123456789.0, 1e-9, 2**53 + 0.0]),
)


@st.composite
def families(draw: st.DrawFn) -> list[Metric]:
    out: list[Metric] = []
    for index in range(draw(st.integers(0, 4))):
        name = f"m{index}_" + draw(st.from_regex(r"[a-z_]{0,6}", fullmatch=True))
        doc = draw(st.text(max_size=20))
        kind = draw(st.sampled_from(["gauge", "counter", "untyped", "info", "stateset"]))
        metric = Metric(name, doc, kind)
        shared = draw(labels)
        sample_name = name + {"counter": "_total", "info": "_info"}.get(kind, "")
        for _ in range(draw(st.integers(0, 5))):
            own = shared if draw(st.booleans()) else draw(labels)
            metric.samples.append(Sample(sample_name, own, draw(values)))
        out.append(metric)
    return out


KEPT = Renderer()  # one renderer across examples: what it keeps must never leak into the next


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(families())
def test_generated_families(generated: list[Metric]) -> None:
    expected = same(Families(generated))
    assert KEPT.render(generated) == expected
    assert KEPT.render(generated) == expected  # every label text from the kept entries


def test_a_kept_renderer_follows_the_arms_from_scrape_to_scrape() -> None:
    """The gateway's label dicts are reused between scrapes and the renderer keeps their
    texts: what changes (values, the controller model, faults, a stale arm) still shows."""
    clock = ManualClock()
    monitor = make_monitor("a1", clock)
    registry = build_registry([monitor, fed(fixture_bytes("legacy-6dof.json"), "b")])
    renderer = Renderer()
    scrapes = [
        fixture_bytes("current-7dof-plus.json"),
        fixture_bytes("current-6dof-faults.json"),
        fixture_bytes("current-7dof-err-int.json"),
        fixture_bytes("legacy-7dof.json"),
    ]
    for index, data in enumerate(scrapes):
        monitor.accept(decode_datagram(data), 1.0 + index)
        monitor.info.model = f"model {index}"
        text = renderer.render(registry.collect())
        assert text == generate_latest(registry)
        assert f'model="model {index}"'.encode() in text
        dof = len(decode_datagram(data).joints.position_deg)
        assert f'joint="{dof}"'.encode() in text
        assert f'joint="{dof + 1}"'.encode() not in text
    clock.now_s += 3600.0  # stale: value series vanish
    assert renderer.render(registry.collect()) == generate_latest(registry)


@given(values)
def test_go_float(value: float) -> None:
    from prometheus_client.utils import floatToGoString

    assert go_float(value) == floatToGoString(value)  # type: ignore[no-untyped-call]


def test_families_it_does_not_format_go_to_the_library() -> None:
    counter = CounterMetricFamily("c", "with created", labels=["a"], created=12.5)
    counter.add_metric(["x"], 3, created=12.5)
    timed = GaugeMetricFamily("t", "with a timestamp", labels=["a"])
    timed.add_metric(["x"], 1.5, timestamp=1700000000.25)
    hist = HistogramMetricFamily("h", "a histogram", buckets=[("1", 2), ("+Inf", 3)], sum_value=4)
    summary = SummaryMetricFamily("s", "a summary", count_value=2, sum_value=3.5)
    info = InfoMetricFamily("i", "an info", value={"version": "1"})
    states = StateSetMetricFamily("ss", "a state set", value={"on": True, "off": False})
    plain = GaugeMetricFamily("g", "plain", value=math.nan)
    same(Families([counter, timed, hist, summary, info, states, plain]))


def test_an_empty_registry() -> None:
    assert render(CollectorRegistry().collect()) == b""


@pytest.mark.parametrize(
    "request_environ",
    [
        {},
        {"HTTP_ACCEPT_ENCODING": "gzip, deflate"},
        {"QUERY_STRING": "name[]=armada_arm_up&name[]=armada_joint_temperature_celsius"},
        {"QUERY_STRING": "name[]=no_such_metric"},
        {"HTTP_ACCEPT": "application/openmetrics-text; version=1.0.0"},  # text all the same
        {"REQUEST_METHOD": "OPTIONS"},
        {"REQUEST_METHOD": "POST"},
        {"PATH_INFO": "/favicon.ico"},
    ],
    ids=["plain", "gzip", "names", "no-names", "openmetrics-asked", "options", "post", "favicon"],
)
def test_the_app_answers_as_prometheus_client_does(request_environ: dict[str, str]) -> None:
    registry = build_registry(
        [fed(fixture_bytes("current-7dof-plus.json")), fed(fixture_bytes("legacy-6dof.json"), "b")]
    )

    def call(app: Callable[..., Iterable[bytes]]) -> tuple[str, dict[str, str], bytes]:
        answer: list[Any] = []
        environ = {"REQUEST_METHOD": "GET", "PATH_INFO": "/metrics", **request_environ}
        body = b"".join(app(environ, lambda status, headers: answer.extend([status, headers])))
        headers = dict(answer[1])
        if headers.get("Content-Encoding") == "gzip":
            body = gzip.decompress(body)
        return answer[0], headers, body

    # The same collector in a registry whose name[] filter sees it (build_registry's does
    # not: prometheus_client's restricted registry skips collectors without names, so the
    # library answered name[] with nothing; metrics_app filters as documented).
    reference = CollectorRegistry(auto_describe=False, support_collectors_without_names=True)
    for collector in registry._collector_to_names:
        reference.register(collector)
    library = make_wsgi_app(reference)
    expected = call(lambda env, start: library({**env, "HTTP_ACCEPT": "text/plain"}, start))
    assert call(metrics_app(registry)) == expected
    # ... and so does a gateway's, which writes its text without samples (render_text)
    (collector,) = reference._collector_to_names
    assert isinstance(collector, GatewayCollector)
    assert call(metrics_app(registry, collector.render_text)) == expected

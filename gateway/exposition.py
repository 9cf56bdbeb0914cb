"""The Prometheus text format 0.0.4, rendered fast: byte for byte what prometheus_client's
``generate_latest`` writes for the same families, in about a fifth of its time.

A 100-arm gateway scrape is about 11,000 samples. ``generate_latest`` formats each
sample's labels afresh (sorting, escaping and joining the label dict), which is most of
its ~47 ms; our collectors share one label dict between the many samples of an arm or a
joint, so here each distinct dict is rendered once per scrape (keyed by identity, while
the families that hold it are alive), metric and label names are escaped once per name,
and the common values (0, 1) are formatted once.

Covers what the Armada collectors produce: gauge, counter, untyped, info and stateset
families without timestamps or exemplars. ``render`` falls back to ``generate_latest``
for anything else (a histogram, a sample with a timestamp), so it is never wrong, only
sometimes not faster. A differential test holds the two together.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from prometheus_client.exposition import generate_latest
from prometheus_client.metrics_core import Metric
from prometheus_client.openmetrics.exposition import escape_label_name, escape_metric_name
from prometheus_client.registry import Collector

#: Family types rendered here (the text format's type word for each).
_TYPES = {
    "gauge": "gauge",
    "counter": "counter",
    "untyped": "untyped",
    "info": "gauge",
    "stateset": "gauge",
    "unknown": "untyped",
}
#: Exposition suffixes of family names, by type (``generate_latest``'s munging).
_NAME_SUFFIX = {"counter": "_total", "info": "_info"}
#: Samples of these suffixes are moved to families of their own by ``generate_latest``.
_OPENMETRICS_SUFFIXES = ("_created", "_gsum", "_gcount")
_INF = math.inf
#: Distinct values formatted once per scrape at most (counters and flags repeat; readings
#: rarely do, so the cache stays small and bounded).
MAX_CACHED_VALUES = 4096


def go_float(value: float) -> str:
    """``prometheus_client.utils.floatToGoString``: Go's formatting of a float."""
    d = float(value)
    if d == _INF:
        return "+Inf"
    if d == -_INF:
        return "-Inf"
    if d != d:  # noqa: PLR0124 - NaN
        return "NaN"
    s = repr(d)
    dot = s.find(".")
    if d > 0 and dot > 6:  # Go switches to exponents sooner than Python
        mantissa = f"{s[0]}.{s[1:dot]}{s[dot + 1 :]}".rstrip("0.")
        return f"{mantissa}e+{dot - 1:02d}"
    return s


def _escape_value(value: str) -> str:
    return value.replace("\\", r"\\").replace("\n", r"\n").replace('"', r"\"")


def _escape_doc(doc: str) -> str:
    return doc.replace("\\", r"\\").replace("\n", r"\n")


class _Renderer:
    """One scrape's caches: label strings by dict identity, names, common values."""

    def __init__(self) -> None:
        #: id(label dict) -> (the dict, kept alive so that its id stays its own; its text)
        self.label_cache: dict[int, tuple[dict[str, str], str]] = {}
        self.names: dict[str, str] = {}
        self._label_names: dict[str, str] = {}
        #: formatted values (zero is not kept: -0.0 == 0.0 but prints differently)
        self.values: dict[float, str] = {1.0: "1.0"}

    def name(self, name: str) -> str:
        escaped = self.names.get(name)
        if escaped is None:
            escaped = self.names[name] = escape_metric_name(name)
        return escaped

    def labels(self, labels: dict[str, str]) -> str:
        label_names = self._label_names
        parts = []
        for key, value in sorted(labels.items()):
            escaped = label_names.get(key)
            if escaped is None:
                escaped = label_names[key] = escape_label_name(key)
            parts.append(f'{escaped}="{_escape_value(value)}"')
        text = "{" + ",".join(parts) + "}"
        self.label_cache[id(labels)] = (labels, text)
        return text

    def value(self, value: float) -> str:
        text = go_float(value)
        if value and len(self.values) < MAX_CACHED_VALUES:
            self.values[value] = text
        return text


def _plain(metric: Metric) -> bool:
    """The family holds only what ``render`` formats itself."""
    if metric.type not in _TYPES:
        return False
    moved = {metric.name + suffix for suffix in _OPENMETRICS_SUFFIXES}
    for sample in metric.samples:
        if sample.timestamp is not None or sample.exemplar is not None or sample.name in moved:
            return False
    return True


class _Families(Collector):
    """A collector yielding given families (to hand one family to ``generate_latest``)."""

    def __init__(self, families: list[Metric]) -> None:
        self._families = families

    def collect(self) -> Iterable[Metric]:
        return self._families


def render(families: Iterable[Metric]) -> bytes:
    """The text format 0.0.4 of ``families``, as ``generate_latest`` writes it."""
    out: list[str] = []
    append = out.append
    r = _Renderer()
    label_cache, names, values = r.label_cache, r.names, r.values
    for metric in families:
        if not _plain(metric):
            append(generate_latest(_Families([metric])).decode())
            continue
        name = r.name(metric.name + _NAME_SUFFIX.get(metric.type, ""))
        append(
            f"# HELP {name} {_escape_doc(metric.documentation)}\n"
            f"# TYPE {name} {_TYPES[metric.type]}\n"
        )
        # The loop below is the whole cost of a scrape's text: lookups inlined.
        for sample_name, labels, value, _, _, _ in metric.samples:
            sample_text = names.get(sample_name) or r.name(sample_name)
            if labels:
                entry = label_cache.get(id(labels))
                label_text = (
                    entry[1] if entry is not None and entry[0] is labels else r.labels(labels)
                )
            else:
                label_text = ""
            value_text = values.get(value) or r.value(value)
            append(f"{sample_text}{label_text} {value_text}\n")
    return "".join(out).encode()


def render_collector(collector: Collector) -> bytes:
    """``render`` of one collect of ``collector`` (a registry or a single collector)."""
    return render(collector.collect())

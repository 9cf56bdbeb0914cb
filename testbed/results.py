"""What a reliability scenario returns and measures: its :class:`Result` (the docs' row and
the test's checks, saved as JSON for docs/reliability.md), a :class:`Timer` that stamps it,
small numbers (percentiles, slopes), and the figures of running processes (:class:`Sampler`:
RSS, file descriptors, threads, CPU).

The benchmarks need no more than this (``benchmarks/reliability/reliability_runner.py``).
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import math
import os
import platform
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import psutil

from testbed.paths import REPO

#: Where the scripts write their JSON results (one file per scenario).
RESULTS_DIR = REPO / "benchmarks" / "reliability" / "results"


# --- results -----------------------------------------------------------------------------


@dataclass
class Check:
    """One condition a scenario verified, in words, and whether it held."""

    text: str
    ok: bool


@dataclass
class Result:
    """A scenario's outcome: the docs' row (item, what, figure) and the test's checks."""

    #: short id, also the JSON file's name (``controller_reboot``)
    name: str
    #: the issue's item, in its words
    item: str
    #: what was done, in one or two sentences
    what: str
    #: the headline figure, in one line
    figure: str = ""
    figures: dict[str, Any] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)
    #: the command that reruns this row at full size
    rerun: str = ""
    #: the test that runs the same code path in CI
    test: str = ""
    duration_s: float = 0.0
    started: str = ""
    machine: dict[str, Any] = field(default_factory=dict)
    #: anything that was seen and should be known (a figure beyond its target, a bug)
    notes: list[str] = field(default_factory=list)
    #: figures the issue sets a target for; reported, not required (``checks`` are)
    targets: list[Check] = field(default_factory=list)

    def check(self, text: str, ok: bool) -> bool:
        self.checks.append(Check(text, bool(ok)))
        return bool(ok)

    def targets_check(self, text: str, met: bool) -> bool:
        self.targets.append(Check(text, bool(met)))
        return bool(met)

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.ok for c in self.checks)

    @property
    def verdict(self) -> str:
        """``pass``, ``fail``, or ``pass; target missed: ...``."""
        if not self.passed:
            return "fail"
        missed = [t.text for t in self.targets if not t.ok]
        return "pass" if not missed else "pass; target missed: " + "; ".join(missed)

    @property
    def failed(self) -> list[str]:
        return [c.text for c in self.checks if not c.ok]

    def assert_passed(self) -> None:
        if not self.passed:
            raise AssertionError(
                f"{self.name}: failed: {self.failed or ['no checks']}\n"
                f"figure: {self.figure}\nfigures: {json.dumps(self.figures, default=str)}\n"
                f"notes: {self.notes}"
            )

    def to_json(self) -> dict[str, Any]:
        body = asdict(self)
        body["verdict"] = self.verdict
        return body


def machine_info() -> dict[str, Any]:
    """The machine a figure was measured on."""
    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "zenoh": importlib.metadata.version("eclipse-zenoh"),
        "sqlite": sqlite3.sqlite_version,
        "load_1m": round(os.getloadavg()[0], 2),
    }


def save_result(result: Result, directory: Path = RESULTS_DIR) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{result.name}.json"
    path.write_text(json.dumps(result.to_json(), indent=2, default=str) + "\n")
    return path


class Timer:
    """``with Timer(result):`` stamps the result's start, duration and machine.

    A wait that timed out (or any other error) inside the block ends the scenario: it is
    recorded as a failed check with its message, so the scenario still returns its Result.
    """

    def __init__(self, result: Result) -> None:
        self._result = result
        self._start = 0.0

    def __enter__(self) -> Result:
        self._start = time.monotonic()
        self._result.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self._result.machine = machine_info()
        return self._result

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object
    ) -> bool:
        self._result.duration_s = round(time.monotonic() - self._start, 1)
        if exc is not None and isinstance(exc, Exception):
            self._result.check(f"stopped: {type(exc).__name__}: {exc}", False)
            return True
        return False


# --- small numbers ---------------------------------------------------------------------------


def percentile(values: Sequence[float], q: float) -> float:
    """The q-quantile (0..1) by nearest rank; NaN for no values."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


def slope_per_hour(points: Sequence[tuple[float, float]]) -> float:
    """Least-squares slope of (seconds, value) points, per hour; 0 for fewer than 2."""
    if len(points) < 2:
        return 0.0
    n = len(points)
    mean_t = sum(t for t, _ in points) / n
    mean_v = sum(v for _, v in points) / n
    var = sum((t - mean_t) ** 2 for t, _ in points)
    if var == 0:
        return 0.0
    cov = sum((t - mean_t) * (v - mean_v) for t, v in points)
    return cov / var * 3600.0


def rounded(value: float, digits: int = 3) -> float:
    return round(value, digits) if math.isfinite(value) else value


@dataclass(frozen=True)
class ProcessFigures:
    rss_mb: float
    fds: int
    threads: int
    cpu_s: float


def process_figures(pid: int) -> ProcessFigures:
    proc = psutil.Process(pid)
    with proc.oneshot():
        times = proc.cpu_times()
        return ProcessFigures(
            rss_mb=round(proc.memory_info().rss / 2**20, 2),
            fds=proc.num_fds(),
            threads=proc.num_threads(),
            cpu_s=round(times.user + times.system, 3),
        )


class Sampler:
    """Samples the figures of some processes every ``every_s`` on a thread of its own."""

    def __init__(
        self,
        pids: dict[str, int],
        *,
        every_s: float = 1.0,
        extra: Callable[[], dict[str, float]] | None = None,
    ) -> None:
        self._pids = pids
        self._every_s = every_s
        self._extra = extra
        self.samples: list[dict[str, Any]] = []
        #: why a sample has no ``extra`` figures
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sampler", daemon=True)
        self._t0 = 0.0

    def __enter__(self) -> Sampler:
        self._t0 = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        while True:
            self.take()
            if self._stop.wait(self._every_s):
                return

    def take(self) -> None:
        row: dict[str, Any] = {"t": round(time.monotonic() - self._t0, 2)}
        for name, pid in self._pids.items():
            with contextlib.suppress(psutil.Error):
                row[name] = asdict(process_figures(pid))
        if self._extra is not None:
            try:
                row.update(self._extra())
            except Exception as exc:  # one failed read is a missing sample, said why
                self.errors.append(f"{type(exc).__name__}: {exc}")
        self.samples.append(row)

    def series(self, name: str, figure: str) -> list[tuple[float, float]]:
        return [(s["t"], float(s[name][figure])) for s in self.samples if name in s]

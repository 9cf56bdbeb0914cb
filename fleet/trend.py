"""The rate of rise of each joint's temperature: a least-squares line over a time window.

Pure arithmetic, no clock of its own: samples carry the gateway's ``ts`` (the times of one
gateway are consistent with each other, whatever its clock says against ours). A ``ts``
older than the last one (the gateway's clock stepped back, or the last one was dated in
the future) means a new time base: the samples start afresh, so one bad ``ts`` costs one
window of prediction, never prediction for good. NaN and Inf are refused at decode
(``armada.contract.payloads.FiniteFloat``), and a line whose arithmetic is not finite is no fit. One
:class:`ThermalTrend` per arm keeps, per joint, the finite samples of the last ``window_s``
seconds, at most :data:`MAX_SAMPLES` of them, and fits ``temperature = a + b * t``.

The work is bounded per sample, and small: a payload has at most ``armada.contract.payloads``
``MAX_JOINTS`` joints (a longer one is refused at decode); each joint keeps the sums of its
line (n, sum t, sum y, sum t*t, sum t*y, with t from an anchor) as samples come and go, so
a fit costs a few operations, not a pass over the window (the newest RECENT_S keep sums of
their own the same way).
The sums are computed again from the samples (anchor: the oldest) once the anchor is
REANCHOR_WINDOWS windows old, which bounds the rounding that adding and removing
accumulates; that is one pass over a joint's samples per REANCHOR_WINDOWS windows.
(Refitting the whole window for every sample cost about 0.2 ms per thermal sample of a
7-joint arm: 200 arms' samples arriving together held the loop for 40 ms, and a burst of
alarms behind them waited; ``docs/benchmarks.md``, "Bursts".)
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

#: Samples kept per joint (600 s at 1 Hz). Samples closer than window / MAX_SAMPLES to the
#: previous one are skipped, so a faster feed never needs more.
MAX_SAMPLES: Final = 600
#: A fit needs at least this many samples ...
MIN_SAMPLES: Final = 5
#: ... spread over at least this fraction of the window, or MIN_SPAN_S, whichever is less
#: (a ramp must be seen within seconds, not only after half a minute).
MIN_SPAN_FRACTION: Final = 0.5
MIN_SPAN_S: Final = 8.0
#: The newest samples over this long must be rising too: a joint that has turned and
#: cools is not predicted to overheat because the older part of the window rose.
RECENT_S: Final = 6.0
#: The sums of a joint are computed afresh once their anchor is this many windows old.
REANCHOR_WINDOWS: Final = 4


@dataclass(frozen=True, slots=True)
class Fit:
    """The line through one joint's recent samples."""

    #: rate of rise, degC per second (negative when cooling)
    rate_c_per_s: float
    #: the line's value at the newest sample
    fitted_c: float
    #: gateway time of the newest sample
    ts: float
    samples: int
    #: the newest measured value
    latest_c: float = math.nan
    #: the rate over the newest RECENT_S alone (None with too few samples there)
    recent_rate_c_per_s: float | None = None

    def seconds_to(self, threshold_c: float) -> float | None:
        """Seconds from the newest sample until ``threshold_c`` at the fitted rate.

        From the newest measured value (the line's, where there is none). ``0.0`` when it
        is already there, ``None`` when it is not rising towards it, now or recently.
        """
        now_c = self.fitted_c if math.isnan(self.latest_c) else self.latest_c
        if now_c >= threshold_c:
            return 0.0
        recent = self.recent_rate_c_per_s
        if self.rate_c_per_s <= 0 or (recent is not None and recent <= 0):
            return None
        return (threshold_c - now_c) / self.rate_c_per_s


class _Series:
    """One joint's kept samples, oldest first, and the sums of their line."""

    __slots__ = ("anchor", "samples", "st", "stt", "sty", "sy")

    def __init__(self) -> None:
        self.samples: deque[tuple[float, float]] = deque()
        self.anchor = 0.0
        self.st = self.sy = self.stt = self.sty = 0.0

    def append(self, t: float, y: float) -> None:
        if not self.samples:
            self.anchor = t
        self.samples.append((t, y))
        dt = t - self.anchor
        self.st += dt
        self.sy += y
        self.stt += dt * dt
        self.sty += dt * y

    def popleft(self) -> None:
        t, y = self.samples.popleft()
        if not self.samples:
            self.st = self.sy = self.stt = self.sty = 0.0
            return
        dt = t - self.anchor
        self.st -= dt
        self.sy -= y
        self.stt -= dt * dt
        self.sty -= dt * y

    def reanchor(self) -> None:
        """The sums again from the samples, with the oldest as anchor."""
        self.anchor = self.samples[0][0] if self.samples else 0.0
        self.st = self.sy = self.stt = self.sty = 0.0
        for t, y in self.samples:
            dt = t - self.anchor
            self.st += dt
            self.sy += y
            self.stt += dt * dt
            self.sty += dt * y

    def line(self) -> tuple[float, float] | None:
        """(rate, value at the anchor) of the line through the samples."""
        n = len(self.samples)
        denominator = n * self.stt - self.st * self.st
        if denominator <= 0:
            return None
        rate = (n * self.sty - self.st * self.sy) / denominator
        return rate, (self.sy - rate * self.st) / n


class ThermalTrend:
    """The last ``window_s`` of one arm's joint temperatures, fitted per joint."""

    def __init__(self, *, window_s: float) -> None:
        self.window_s = window_s
        self._min_step_s = window_s / MAX_SAMPLES
        self._reanchor_after_s = window_s * REANCHOR_WINDOWS
        self._joints: list[_Series] = []
        #: per joint, its samples of the newest RECENT_S (and their sums)
        self._recent: list[_Series] = []
        #: ``ts`` of the last sample added (kept or skipped): None before the first
        self._last_ts: float | None = None
        #: the fit of each joint since its samples last changed (absent: fit again)
        self._fits: dict[int, Fit | None] = {}

    def add(self, ts: float, temperature_c: Sequence[float]) -> None:
        """One sample of every joint; a change of joint count starts afresh.

        Non-finite temperatures are left out (that joint has a gap). A sample not newer than
        the previous one by ``window / MAX_SAMPLES`` is skipped; one older than the last by
        more than that starts afresh (a new time base).
        """
        if self._last_ts is not None and ts < self._last_ts - self._min_step_s:
            self.clear()
        self._last_ts = ts
        if len(temperature_c) != len(self._joints):
            self._joints = [_Series() for _ in temperature_c]
            self._recent = [_Series() for _ in temperature_c]
            self._fits.clear()
        oldest = ts - self.window_s
        for joint, (series, recent, value) in enumerate(
            zip(self._joints, self._recent, temperature_c, strict=True), 1
        ):
            samples = series.samples
            changed = False
            while samples and samples[0][0] < oldest:
                series.popleft()
                changed = True
            if not (samples and ts - samples[-1][0] < self._min_step_s) and math.isfinite(value):
                if len(samples) >= MAX_SAMPLES:
                    series.popleft()
                series.append(ts, value)
                recent.append(ts, value)
                changed = True
            if changed:
                newest = samples[-1][0] if samples else ts
                while recent.samples and (recent.samples[0][0] < newest - RECENT_S or not samples):
                    recent.popleft()
                for kept in (series, recent):
                    if kept.samples and ts - kept.anchor > self._reanchor_after_s:
                        kept.reanchor()
                self._fits.pop(joint, None)

    def fit(self, joint: int) -> Fit | None:
        """The line of a 1-based joint, or ``None`` while there are too few samples."""
        if not 1 <= joint <= len(self._joints):
            return None
        if joint not in self._fits:
            self._fits[joint] = self._fit(self._joints[joint - 1], self._recent[joint - 1])
        return self._fits[joint]

    def _fit(self, series: _Series, recent: _Series) -> Fit | None:
        samples = series.samples
        n = len(samples)
        if n < MIN_SAMPLES:
            return None
        t_last = samples[-1][0]
        if t_last - samples[0][0] < min(self.window_s * MIN_SPAN_FRACTION, MIN_SPAN_S):
            return None
        line = series.line()
        if line is None or not all(math.isfinite(v) for v in line):
            return None  # e.g. times so large that their squares overflow
        rate, at_anchor = line
        recent_line = recent.line() if len(recent.samples) >= 3 else None
        return Fit(
            rate,
            at_anchor + rate * (t_last - series.anchor),
            t_last,
            n,
            latest_c=samples[-1][1],
            recent_rate_c_per_s=None if recent_line is None else recent_line[0],
        )

    def clear(self) -> None:
        self._joints = []
        self._recent = []
        self._fits.clear()
        self._last_ts = None

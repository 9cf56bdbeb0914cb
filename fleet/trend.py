"""The rate of rise of each joint's temperature: a least-squares line over a time window.

Pure arithmetic, no clock of its own: samples carry the gateway's ``ts`` (the times of one
gateway are consistent with each other, whatever its clock says against ours). One
:class:`ThermalTrend` per arm keeps, per joint, the finite samples of the last ``window_s``
seconds, at most :data:`MAX_SAMPLES` of them, and fits ``temperature = a + b * t``.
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
#: ... spread over at least this fraction of the window.
MIN_SPAN_FRACTION: Final = 0.5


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

    def seconds_to(self, threshold_c: float) -> float | None:
        """Seconds from the newest sample until the line reaches ``threshold_c``.

        ``0.0`` when it is already there, ``None`` when it is not rising towards it.
        """
        if self.fitted_c >= threshold_c:
            return 0.0
        if self.rate_c_per_s <= 0:
            return None
        return (threshold_c - self.fitted_c) / self.rate_c_per_s


class ThermalTrend:
    """The last ``window_s`` of one arm's joint temperatures, fitted per joint."""

    def __init__(self, *, window_s: float) -> None:
        self.window_s = window_s
        self._min_step_s = window_s / MAX_SAMPLES
        self._joints: list[deque[tuple[float, float]]] = []

    def add(self, ts: float, temperature_c: Sequence[float]) -> None:
        """One sample of every joint; a change of joint count starts afresh.

        Non-finite temperatures are left out (that joint has a gap). A sample not newer than
        the previous one by ``window / MAX_SAMPLES`` is skipped.
        """
        if len(temperature_c) != len(self._joints):
            self._joints = [deque(maxlen=MAX_SAMPLES) for _ in temperature_c]
        oldest = ts - self.window_s
        for series, value in zip(self._joints, temperature_c, strict=True):
            while series and series[0][0] < oldest:
                series.popleft()
            if series and ts - series[-1][0] < self._min_step_s:
                continue
            if math.isfinite(value):
                series.append((ts, value))

    def fit(self, joint: int) -> Fit | None:
        """The line of a 1-based joint, or ``None`` while there are too few samples."""
        if not 1 <= joint <= len(self._joints):
            return None
        series = self._joints[joint - 1]
        n = len(series)
        if n < MIN_SAMPLES:
            return None
        t0, t_last = series[0][0], series[-1][0]
        if t_last - t0 < self.window_s * MIN_SPAN_FRACTION:
            return None
        sum_t = sum_y = sum_tt = sum_ty = 0.0
        for t, y in series:
            dt = t - t0
            sum_t += dt
            sum_y += y
            sum_tt += dt * dt
            sum_ty += dt * y
        denominator = n * sum_tt - sum_t * sum_t
        if denominator <= 0:
            return None
        rate = (n * sum_ty - sum_t * sum_y) / denominator
        intercept = (sum_y - rate * sum_t) / n
        return Fit(rate, intercept + rate * (t_last - t0), t_last, n)

    def clear(self) -> None:
        self._joints = []

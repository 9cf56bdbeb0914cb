"""One drift-free tick loop that pushes every arm's datagrams.

Tick k is due at ``start + k * 5 ms``; an arm with ``cycle = c`` sends on every c-th
tick. A late loop catches up (runs the missed ticks back to back) so a 5 ms cycle
averages 200 datagrams/s; when it falls more than ``max_behind_s`` behind it skips
ahead and counts the skipped ticks instead of bursting. Sends are nonblocking
``sendto`` calls; a send error is counted on the arm and the loop goes on.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
from collections.abc import Sequence

import orjson

from armada.protocol import units
from simulator.controller import ArmController

_logger = logging.getLogger(__name__)


def corrupt(payload: bytes, mode: str, rng: random.Random) -> bytes:
    """A broken copy of ``payload``: cut short (truncate) or random bytes (garbage)."""
    if mode == "mixed":
        mode = "truncate" if rng.random() < 0.5 else "garbage"
    if mode == "truncate":
        return payload[: rng.randint(1, max(1, len(payload) - 2))]
    return b"\xff" + rng.randbytes(max(0, len(payload) - 1))


class Pusher:
    """Pushes the arms' datagrams on one schedule. ``run`` until cancelled."""

    def __init__(
        self,
        arms: Sequence[ArmController],
        *,
        period_s: float = units.PUSH_CYCLE_S,
        max_behind_s: float = 1.0,
        seed: int | None = None,
    ) -> None:
        self._arms = arms
        self._period_s = period_s
        self._max_behind_ticks = max(1, round(max_behind_s / period_s))
        self._rng = random.Random(seed)
        self.ticks = 0
        self.skipped_ticks = 0
        self.late_ticks = 0

    async def run(self) -> None:
        period = self._period_s
        start_s = time.monotonic()
        tick = 0
        while True:
            now_s = time.monotonic()
            deadline_s = start_s + tick * period
            if now_s < deadline_s:
                await asyncio.sleep(deadline_s - now_s)
                continue
            behind = int((now_s - deadline_s) / period)
            if behind > self._max_behind_ticks:
                self.skipped_ticks += behind
                tick += behind
                _logger.warning("pusher fell %d ticks behind; skipped them", behind)
            elif behind:
                self.late_ticks += 1
            self._tick(tick, now_s)
            tick += 1
            self.ticks = tick
            if behind:
                await asyncio.sleep(0)  # let TCP and control be served while catching up

    def _tick(self, tick: int, now_s: float) -> None:
        rng = self._rng
        dumps = orjson.dumps
        for arm in self._arms:
            target, udp = arm.send_target, arm.udp
            if target is None or udp is None or tick % arm.config.cycle:
                continue
            faults = arm.faults
            payload = dumps(arm.signals.datagram(now_s, arm.layout, faults))
            if faults.drop_percent and rng.random() * 100.0 < faults.drop_percent:
                arm.datagrams_dropped += 1
                continue
            if faults.corrupt_percent and rng.random() * 100.0 < faults.corrupt_percent:
                payload = corrupt(payload, faults.corrupt_mode, rng)
                arm.datagrams_corrupted += 1
            try:
                udp.sendto(payload, target)
            except OSError:  # ECONNREFUSED, EAGAIN, ...: count it, never stop the loop
                arm.send_errors += 1
                continue
            arm.datagrams_sent += 1
            arm.last_datagram = payload

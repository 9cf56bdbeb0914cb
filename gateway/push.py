"""Owning one arm's realtime push: point it at this gateway and keep it there.

    connect --> get_arm_software_info --> set_realtime_push --> get_realtime_push (verify)
       ^                                                              |
       |  link lost / refused / reply over 64 KiB                     v
       +---- back-off <---------------------------------- watch: get_realtime_push every
                                                         check_interval, at once when the
                                                         data goes stale; re-assert when
                                                         the target moved or data stopped

The back-off is capped exponential with jitter, except after a refused connect (the host
answers, nothing listens: a controller rebooting), which is retried within
``refused_retry_max_s`` so that the push is back soon after the controller listens again.

Another tool taking the push back ``takeover_limit`` times within ``takeover_window_s``
puts the arm in ``conflict``: the owner then re-asserts at most once per
``conflict_reassert_interval_s`` instead of fighting in a loop, and leaves conflict when
the push has stayed ours for a whole window.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import random
import time
from dataclasses import dataclass
from typing import Any

from armada.contract.payloads import PushState
from armada.contract.protocol.errors import FrameTooLongError
from armada.contract.protocol.wire import (
    CommandReply,
    PushCustom,
    RealtimePushConfig,
    SetRealtimePush,
    SoftwareInfo,
)
from gateway.controller import ControllerLink
from gateway.errors import ControllerError
from gateway.faults import FaultLatch
from gateway.monitor import ArmMonitor, ReassertReason

_logger = logging.getLogger(__name__)

#: The controller's ``Product_version`` is kept up to this many characters.
MAX_MODEL_CHARS = 64


@dataclass(frozen=True, slots=True)
class PushPolicy:
    """Timing of the push owner. Defaults are the product's; tests shorten them."""

    check_interval_s: float = 5.0
    connect_timeout_s: float = 2.0
    reply_timeout_s: float = 1.0
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 10.0
    #: a connect the controller's host refuses (it answers, nothing listens: a reboot in
    #: progress) is retried within this, not on the doubling back-off, so the push is back
    #: within about this long of the controller listening again; one SYN per attempt
    refused_retry_max_s: float = 0.5
    takeover_limit: int = 3
    takeover_window_s: float = 60.0
    conflict_reassert_interval_s: float = 30.0
    #: re-sending the same config because data stopped: at most this often
    stale_reassert_interval_s: float = 2.0


@dataclass(frozen=True, slots=True)
class PushRequest:
    """What this gateway asks one controller for."""

    host: str
    port: int
    udp_port: int
    cycle: int
    report_ip: str  # "auto": the local address of the TCP link
    force_coordinate: int | None
    custom: dict[str, bool]


class Backoff:
    """Capped exponential back-off with full jitter in [delay/2, delay]."""

    def __init__(self, initial_s: float, max_s: float) -> None:
        self._initial_s = initial_s
        self._max_s = max_s
        self._delay_s = initial_s

    def next_delay(self) -> float:
        delay = self._delay_s
        self._delay_s = min(self._delay_s * 2, self._max_s)
        return random.uniform(delay / 2, delay)

    def reset(self) -> None:
        self._delay_s = self._initial_s


class PushOwner:
    """Runs forever (until cancelled): keeps one controller pushing to ``udp_port``."""

    def __init__(self, *, monitor: ArmMonitor, request: PushRequest, policy: PushPolicy) -> None:
        self._monitor = monitor
        self._request = request
        self._policy = policy
        self._backoff = Backoff(policy.backoff_initial_s, policy.backoff_max_s)
        self._refused_backoff = Backoff(
            min(policy.backoff_initial_s, policy.refused_retry_max_s), policy.refused_retry_max_s
        )
        self._refused = False  # the last connect was refused (see PushPolicy)
        self._takeovers: collections.deque[float] = collections.deque()
        self._last_assert = -1e18
        self._went_stale = asyncio.Event()
        self._target = ""
        self._ours = False  # the last config read from the controller named us
        self._ours_once = False  # a push was asserted in an earlier session
        self._faults = FaultLatch(_logger, f"arm {monitor.arm_id}: push owner")
        monitor.on_transition(self._on_transition)

    def _on_transition(self, monitor: ArmMonitor, old: PushState, reason: str) -> None:
        if monitor.push_state == "stale":
            self._went_stale.set()

    async def run(self) -> None:
        """Until cancelled; nothing that one controller does ends it."""
        while True:
            if self._monitor.phase != "down":  # retries while down stay "down": no flapping
                self._monitor.set_phase("connecting", f"connecting to {self._address}")
            try:
                reason = await self._session(
                    reassert_reason="reconnect" if self._ours_once else None
                )
            except Exception as exc:  # a bug or an unforeseen reply: this arm only
                self._monitor.counters.internal_errors += 1
                self._faults.failed(exc)
                reason = f"internal error: {type(exc).__name__}: {exc}"
            self._monitor.set_phase("down", reason)
            backoff = self._refused_backoff if self._refused else self._backoff
            delay = backoff.next_delay()
            _logger.debug("arm %s: reconnecting in %.2fs", self._monitor.arm_id, delay)
            await asyncio.sleep(delay)

    @property
    def _address(self) -> str:
        return f"{self._request.host}:{self._request.port}"

    async def _session(self, reassert_reason: ReassertReason | None) -> str:
        """One TCP session; returns why it ended."""
        policy = self._policy
        try:
            link = await ControllerLink.open(
                self._monitor.arm_id,
                self._request.host,
                self._request.port,
                connect_timeout_s=policy.connect_timeout_s,
                reply_timeout_s=policy.reply_timeout_s,
            )
        except ControllerError as exc:
            self._refused = exc.refused
            return exc.reason
        self._refused = False
        try:
            await self._own(link, reassert_reason)
        except FrameTooLongError as exc:
            self._monitor.counters.tcp_lines_too_long += 1
            return f"controller sent a line over {exc.limit} bytes; connection reset"
        except ControllerError as exc:
            return exc.reason
        finally:
            await link.close()
        return "session ended"  # pragma: no cover - _own only returns by raising

    async def _own(self, link: ControllerLink, reassert_reason: ReassertReason | None) -> None:
        monitor = self._monitor
        monitor.add_source(link.peer_ip)
        monitor.set_phase("configuring", f"connected to {self._address}")
        await self._read_info(link)
        self._target = self._request.report_ip
        if self._target == "auto":
            self._target = link.local_ip
        await self._assert(link, reassert_reason)
        self._backoff.reset()
        self._refused_backoff.reset()
        self._faults.ok()
        while True:
            await self._wait_for_check()
            await self._check(link)

    async def _read_info(self, link: ControllerLink) -> None:
        try:
            info = await link.request_as({"command": "get_arm_software_info"}, SoftwareInfo)
        except ControllerError as exc:
            _logger.info("arm %s: no software info (%s)", self._monitor.arm_id, exc.reason)
            return
        self._monitor.info.model = info.product_version[:MAX_MODEL_CHARS]

    def _set_command(self) -> dict[str, Any]:
        req = self._request
        return SetRealtimePush(
            cycle=req.cycle,
            enable=True,
            port=req.udp_port,
            ip=self._target,
            force_coordinate=req.force_coordinate,
            custom=PushCustom(**req.custom) if req.custom else None,
        ).to_wire()

    async def _assert(self, link: ControllerLink, reason: ReassertReason | None) -> None:
        """set_realtime_push, then verify with get_realtime_push."""
        arm_id = self._monitor.arm_id
        self._last_assert = time.monotonic()
        if reason is not None:
            self._monitor.counters.reassertions[reason] += 1
        verdict = await link.request_as(self._set_command(), CommandReply)
        if not verdict.state:
            raise ControllerError(arm_id, "controller refused set_realtime_push")
        config = await self._get_config(link)
        problem = self._mismatch(config)
        self._ours_once = True
        if problem and self._foreign(config):
            # Another tool set its target between our set and get: a takeover, which the
            # watch loop answers as the conflict policy allows (not a broken link).
            self._record_takeover(time.monotonic(), problem)
            self._ours = False
            self._monitor.set_phase("asserted", f"push taken over at once ({problem})")
            return
        if problem:
            raise ControllerError(arm_id, f"push not taken: {problem}")
        self._ours = True
        self._monitor.set_phase("asserted", f"push verified at {self._target_text}")

    def _foreign(self, config: RealtimePushConfig) -> bool:
        """The controller pushes somewhere else than this gateway."""
        return (config.ip, config.port) != (self._target, self._request.udp_port)

    @property
    def _target_text(self) -> str:
        return f"{self._target}:{self._request.udp_port}"

    async def _get_config(self, link: ControllerLink) -> RealtimePushConfig:
        config = await link.request_as({"command": "get_realtime_push"}, RealtimePushConfig)
        self._monitor.info.push_target = f"{config.ip}:{config.port}" if config.enable else ""
        return config

    def _mismatch(self, config: RealtimePushConfig) -> str:
        """Why the controller's config is not ours ('' when it is)."""
        req = self._request
        if not config.enable:
            return "push disabled"
        if (config.ip, config.port) != (self._target, req.udp_port):
            return f"pushing to {config.ip}:{config.port}, not {self._target_text}"
        if config.cycle != req.cycle:
            return f"cycle {config.cycle}, not {req.cycle}"
        return ""

    async def _wait_for_check(self) -> None:
        """Until the data goes stale, or check_interval; while stale, re-check less often."""
        timeout = self._policy.check_interval_s
        if self._monitor.push_state == "stale":
            timeout = min(timeout, self._policy.stale_reassert_interval_s)
        self._went_stale.clear()
        # asyncio.timeout, not wait_for: Python 3.11's wait_for can swallow a cancellation
        # that lands as the wait ends, and a lost cancel is a gateway that never stops.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout):
                await self._went_stale.wait()

    async def _check(self, link: ControllerLink) -> None:
        config = await self._get_config(link)
        problem = self._mismatch(config)
        now = time.monotonic()
        self._expire_conflict(now)
        if problem and self._foreign(config):
            if self._ours:  # count each takeover once, not at every check while it lasts
                self._record_takeover(now, problem)
            self._ours = False
            if self._may_reassert(now):
                await self._assert(link, "takeover")
        elif problem:
            await self._assert(link, "wrong_config")
        elif (
            not self._monitor.fresh
            and not self._monitor.in_conflict
            and now - self._last_assert >= self._policy.stale_reassert_interval_s
        ):
            await self._assert(link, "stale")

    def _record_takeover(self, now: float, problem: str) -> None:
        monitor = self._monitor
        monitor.counters.takeovers += 1
        self._takeovers.append(now)
        _logger.warning("arm %s: push taken over (%s)", monitor.arm_id, problem)
        if not monitor.in_conflict and len(self._takeovers) >= self._policy.takeover_limit:
            monitor.set_conflict(
                True,
                f"{len(self._takeovers)} takeovers within {self._policy.takeover_window_s:g}s; "
                f"re-asserting at most every {self._policy.conflict_reassert_interval_s:g}s",
            )

    def _may_reassert(self, now: float) -> bool:
        if not self._monitor.in_conflict:
            return True
        return now - self._last_assert >= self._policy.conflict_reassert_interval_s

    def _expire_conflict(self, now: float) -> None:
        window = self._policy.takeover_window_s
        while self._takeovers and now - self._takeovers[0] > window:
            self._takeovers.popleft()
        if self._monitor.in_conflict and not self._takeovers:
            self._monitor.set_conflict(False, f"no takeover for {window:g}s")

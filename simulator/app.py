"""Composition: N controllers, one pusher, the control channel, the scenario, the printout.

``Simulator`` runs on an asyncio loop (``async with Simulator(specs) as sim``);
``SimulatorThread`` runs one in a background thread for synchronous tests, through
anyio's blocking portal (the one thread bridge).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import logging
import signal
import sys
import time
from collections.abc import Coroutine, Sequence
from pathlib import Path
from typing import Any, TextIO

from anyio.from_thread import BlockingPortal, start_blocking_portal

from simulator.control import ControlServer
from simulator.controller import ArmController
from simulator.errors import FaultError, SimulatorError
from simulator.faults import (
    FaultRequest,
    ScenarioEvent,
    load_scenario,
    parse_arm_selector,
    parse_fault,
)
from simulator.pusher import MAX_PHASES, Pusher
from simulator.spec import ArmSpec

_logger = logging.getLogger(__name__)


class Simulator:
    """Simulated controllers on ``host``; arm i listens on ``base_port + i`` (0: ephemeral).

    The constructor checks the arguments and reads the scenario; ``async with`` binds
    every port and starts the pusher, and undoes exactly that on exit, also when one
    step of the start fails.
    """

    def __init__(
        self,
        specs: Sequence[ArmSpec],
        *,
        host: str = "127.0.0.1",
        base_port: int = 0,
        control_port: int | None = None,
        scenario: str | Path | Sequence[ScenarioEvent] | None = None,
        printout: TextIO | None = None,
        allow_remote: bool = False,
        phases: int = 1,
    ) -> None:
        if not specs:
            raise SimulatorError("at least one arm is needed")
        if not 1 <= phases <= MAX_PHASES:
            raise SimulatorError(f"phases must be 1..{MAX_PHASES}, not {phases}")
        self.phases = phases
        self.specs = list(specs)
        self.host = host
        self.base_port = base_port
        self.control_port = control_port
        self.events = (
            load_scenario(scenario) if isinstance(scenario, str | Path) else list(scenario or [])
        )
        for event in self.events:
            parse_arm_selector(event.arm, len(self.specs))
        self._printout = printout
        self._allow_remote = allow_remote
        self.arms: list[ArmController] = []
        self.pusher: Pusher | None = None
        self.control: ControlServer | None = None
        self.started_s = 0.0
        self._tasks: list[asyncio.Task[None]] = []
        self._running: contextlib.AsyncExitStack | None = None

    async def __aenter__(self) -> Simulator:
        if self._running is not None:
            raise SimulatorError("this simulator is running already")
        async with contextlib.AsyncExitStack() as stack:
            self.started_s = time.monotonic()
            self.arms = []
            for index, spec in enumerate(self.specs):
                port = self.base_port + index if self.base_port else 0
                arm = ArmController(
                    spec,
                    index=index,
                    host=self.host,
                    port=port,
                    start_s=self.started_s,
                    allow_remote=self._allow_remote,
                )
                self.arms.append(await stack.enter_async_context(arm))
            if self.control_port is not None:
                control = ControlServer(self, host="127.0.0.1", port=self.control_port)
                self.control = await stack.enter_async_context(control)
            stack.push_async_callback(self._cancel_tasks)
            self.pusher = Pusher(self.arms, phases=self.phases)
            self._spawn(self.pusher.run(), "pusher")
            if self.events:
                self._spawn(self._play_scenario(), "scenario")
            if self._printout is not None:
                self._spawn(self._print_loop(self._printout), "printout")
            self._running = stack.pop_all()
        _logger.info(
            "simulating %d arms on %s ports %s",
            len(self.arms),
            self.host,
            ",".join(str(a.tcp_port) for a in self.arms[:8])
            + ("..." if len(self.arms) > 8 else ""),
        )
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        running, self._running = self._running, None
        if running is not None:
            await running.aclose()

    async def _cancel_tasks(self) -> None:
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        task = asyncio.get_running_loop().create_task(coro, name=f"simulator.{name}")
        self._tasks.append(task)

    # --- faults ----------------------------------------------------------------------

    def inject(self, arm: int | str, kind: str, **params: Any) -> None:
        """Apply a fault now (on the loop thread). FaultError for a bad request."""
        self.apply(arm, parse_fault(kind, params))

    def apply(self, arm: int | str, request: FaultRequest) -> None:
        now_s = time.monotonic()
        for index in parse_arm_selector(arm, len(self.arms)):
            self.arms[index].apply(request, now_s)

    async def _play_scenario(self) -> None:
        for event in self.events:
            delay_s = self.started_s + event.at_s - time.monotonic()
            if delay_s > 0:
                await asyncio.sleep(delay_s)
            _logger.info("scenario: t=%.1f s arm %s %s", event.at_s, event.arm, event.request)
            try:
                self.apply(event.arm, event.request)
            except FaultError as exc:
                _logger.error("scenario event at %.1f s failed: %s", event.at_s, exc)

    # --- status ----------------------------------------------------------------------

    def snapshot(self) -> list[dict[str, Any]]:
        """Per-arm figures for the control channel and the printout."""
        return [
            {
                "arm": arm.index,
                "model": arm.spec.model,
                "tcp_port": arm.tcp_port,
                "push_target": None if arm.push_target is None else list(arm.push_target),
                "datagrams_sent": arm.datagrams_sent,
                "datagrams_dropped": arm.datagrams_dropped,
                "send_errors": arm.send_errors,
                "status": "rebooting" if arm.rebooting else arm.status,
                "faults": arm.faults.summary(),
            }
            for arm in self.arms
        ]

    async def _print_loop(self, out: TextIO) -> None:
        previous = [0] * len(self.arms)
        while True:
            await asyncio.sleep(1.0)
            for row in self.snapshot():
                index = row["arm"]
                target = row["push_target"]
                rate = row["datagrams_sent"] - previous[index]
                previous[index] = row["datagrams_sent"]
                out.write(
                    f"arm {index:3d} {row['model']:8s} tcp :{row['tcp_port']:<5d} push -> "
                    f"{'-' if target is None else f'{target[0]}:{target[1]}':21s} "
                    f"sent {row['datagrams_sent']:8d} ({rate:4d}/s) {row['status']:9s} "
                    f"faults: {', '.join(row['faults']) or 'none'}\n"
                )
            out.flush()


class SimulatorThread:
    """A ``Simulator`` on its own event loop in a background thread.

    ``with SimulatorThread(specs, base_port=0) as sim: sim.arms[0].tcp_port``;
    ``inject`` is thread-safe and raises FaultError like ``Simulator.inject``. The
    thread and its loop are anyio's blocking portal; the simulator runs in it as an
    async context manager, entered by ``start`` and left by ``stop``.
    """

    def __init__(self, specs: Sequence[ArmSpec], **options: Any) -> None:
        self._simulator = Simulator(specs, **options)
        self._portal: BlockingPortal | None = None
        self._running = contextlib.ExitStack()

    @property
    def arms(self) -> list[ArmController]:
        return self._simulator.arms

    @property
    def simulator(self) -> Simulator:
        return self._simulator

    def __enter__(self) -> SimulatorThread:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start the thread and wait until every port is bound (no-op when running)."""
        if self._portal is not None:
            return
        with contextlib.ExitStack() as stack:
            portal = stack.enter_context(start_blocking_portal(name="simulator"))
            stack.enter_context(portal.wrap_async_context_manager(self._simulator))
            self._portal, self._running = portal, stack.pop_all()

    def stop(self) -> None:
        """Stop the simulator and end its thread (no-op when not running)."""
        self._portal = None
        self._running.close()

    def inject(self, arm: int | str, kind: str, **params: Any) -> None:
        """Apply a fault on the simulator's loop and wait until it is applied."""
        portal = self._portal
        if portal is None:
            raise SimulatorError("simulator not running")
        portal.call(functools.partial(self._simulator.inject, arm, kind, **params))


_EXIT_USAGE = 2


def _usage_error(message: str) -> int:
    print(f"armada sim: error: {message}", file=sys.stderr)
    return _EXIT_USAGE


def run_cli(args: argparse.Namespace) -> int:
    """``armada sim``: build the arms from the options, run until interrupted."""
    try:
        if args.arm_models:
            specs = [
                ArmSpec(
                    model=model, firmware=firmware, motion=not args.static, sections=args.sections
                )
                for model, firmware in args.arm_models
            ]
        else:
            spec = ArmSpec(
                dof=args.dof,
                model=args.model,
                firmware=args.firmware,
                force=args.force,
                motion=not args.static,
                sections=args.sections,
            )
            specs = [spec] * args.arms
        if args.base_port and args.base_port + len(specs) - 1 > 65535:
            return _usage_error(
                f"--base-port {args.base_port} + {len(specs)} arms exceeds port 65535"
            )
        simulator = Simulator(
            specs,
            host=args.host,
            base_port=args.base_port,
            control_port=args.control_port,
            scenario=args.scenario,
            printout=sys.stdout if args.print_status else None,
            allow_remote=args.allow_remote_push,
            phases=args.phases,
        )
    except SimulatorError as exc:
        return _usage_error(str(exc))
    try:
        asyncio.run(_serve(simulator, args.duration))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        print(f"armada sim: cannot listen: {exc}", file=sys.stderr)
        return 1
    return 0


async def _serve(simulator: Simulator, duration_s: float | None) -> None:
    stopping = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stopping.set)
    async with simulator:
        ports = ",".join(str(arm.tcp_port) for arm in simulator.arms)
        print(f"armada sim: {len(simulator.arms)} arms, tcp ports {ports}", file=sys.stderr)
        if simulator.control is not None:
            print(
                f"armada sim: control channel on 127.0.0.1:{simulator.control.port}",
                file=sys.stderr,
            )
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stopping.wait(), duration_s)

"""Benchmark role: the sender, N simulated controllers in this process (5 ms push).

    .venv/bin/python benchmarks/sender.py --arms 50 --model RM75-6F [--phases P]

Each controller answers TCP commands on an ephemeral port of 127.0.0.1 and pushes nothing
until a ``set_realtime_push`` names a target. Prints one JSON line once listening,
``{"tcp_ports": [...], "control_port": P}``, then runs until stdin closes, ``quit`` or
SIGTERM. The control channel (``simulator.control``) gives exact per-arm send counters
and stops the push.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys

from harness import HOST, print_json

from simulator.app import Simulator
from simulator.spec import ArmSpec


async def serve(arms: int, model: str, phases: int) -> None:
    stopping = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stopping.set)
    loop.add_reader(sys.stdin.fileno(), lambda: _on_stdin(stopping))
    specs = [ArmSpec(model=model)] * arms
    async with Simulator(specs, host=HOST, control_port=0, phases=phases) as sim:
        assert sim.control is not None
        print_json(
            {"tcp_ports": [arm.tcp_port for arm in sim.arms], "control_port": sim.control.port}
        )
        await stopping.wait()


def _on_stdin(stopping: asyncio.Event) -> None:
    line = sys.stdin.readline()
    if not line or line.strip() == "quit":
        stopping.set()


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--arms", type=int, required=True)
    parser.add_argument("--model", default="RM75-6F")
    parser.add_argument("--phases", type=int, default=1, help="simulator.Simulator's phases")
    args = parser.parse_args()
    asyncio.run(serve(args.arms, args.model, args.phases))
    return 0


if __name__ == "__main__":
    sys.exit(main())

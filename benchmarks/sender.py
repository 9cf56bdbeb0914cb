"""Benchmark role: the sender, N simulated controllers in this process (5 ms push).

    .venv/bin/python benchmarks/sender.py --arms 50 --model RM75-6F [--phases P]

Each controller answers TCP commands on an ephemeral port of 127.0.0.1 and pushes nothing
until a ``set_realtime_push`` names a target. Prints one JSON line once listening,
``{"tcp_ports": [...], "udp_source_ports": [...], "control_port": P}`` (the UDP port each
arm pushes from: a gateway whose arms share one port tells them apart by it), then runs
until stdin closes, ``quit`` or SIGTERM. The control channel (``simulator.control``)
gives exact per-arm send counters and stops the push.

Every arm records the wall-clock time of each datagram it sends
(``ArmController.send_times``): the send time of the datagram a target numbered ``seq``
(the target counts the arm's datagrams from 1, as the gateway and the floor do) is
``send_times[seq - 1]``. That is the side channel of the end-to-end latency
(``harness.SendTimes``). ``dump PATH`` on stdin writes them (every arm's float64 times,
arm after arm) and answers ``{"counts": [n per arm]}``.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from array import array
from pathlib import Path

from harness import HOST, print_json

from simulator.app import Simulator
from simulator.controller import ArmController
from simulator.spec import ArmSpec


async def serve(arms: int, model: str, phases: int) -> None:
    stopping = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stopping.set)
    specs = [ArmSpec(model=model)] * arms
    async with Simulator(specs, host=HOST, control_port=0, phases=phases) as sim:
        assert sim.control is not None
        for arm in sim.arms:  # before any push target is set: nothing was sent yet
            arm.send_times = array("d")
        loop.add_reader(sys.stdin.fileno(), lambda: _on_stdin(stopping, sim.arms))
        print_json(
            {
                "tcp_ports": [arm.tcp_port for arm in sim.arms],
                "udp_source_ports": [_source_port(arm) for arm in sim.arms],
                "control_port": sim.control.port,
            }
        )
        await stopping.wait()


def _source_port(arm: ArmController) -> int:
    assert arm.udp is not None  # bound while the simulator runs
    port: int = arm.udp.getsockname()[1]
    return port


def _on_stdin(stopping: asyncio.Event, arms: list[ArmController]) -> None:
    line = sys.stdin.readline()
    command, _, argument = line.strip().partition(" ")
    if not line or command == "quit":
        stopping.set()
    elif command == "dump":
        print_json({"counts": dump_send_times(arms, Path(argument))})


def dump_send_times(arms: list[ArmController], path: Path) -> list[int]:
    counts = []
    with path.open("wb") as out:
        for arm in arms:
            times = arm.send_times if arm.send_times is not None else array("d")
            times.tofile(out)
            counts.append(len(times))
    return counts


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

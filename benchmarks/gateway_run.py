"""Benchmark role: the gateway, on a config built from the arguments.

    .venv/bin/python benchmarks/gateway_run.py --listen tcp/127.0.0.1:P \
        --tcp-ports 1,2 --udp-ports 3,4 [--source-ports 5,6] [--express] \
        [--event-loop auto|uvloop|asyncio]

``--udp-ports`` may name one port for every arm (``3,3``): the arms then share one
socket, told apart by ``--source-ports`` (each arm's ``[[arms]] source_port``, the port
its simulated controller pushes from; they are all on 127.0.0.1).

Runs ``gateway.app.Gateway`` on this process's event loop exactly as ``armada gateway``
does (its Zenoh peer listening on ``--listen``, or a client of the router at ``--router``,
as a site runs it; arms ``a1..aN`` on 127.0.0.1, metrics on a
free port). Prints ``{"ready": true, "metrics_port": P}`` once every socket is bound.
Requests on stdin: ``counts`` -> ``{"received": n, "per_arm": [n, ...], "puts": {key:
n}}`` (the arms' ``datagrams`` counters, summed and per arm in config order, and the
telemetry puts per key, ``ArmPublisher.puts``, read in this
process: no scrape, no Zenoh), ``quit``.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any, get_args

from harness import HOST, arm_id, parse_int_list, print_json

from gateway import eventloop
from gateway.app import Gateway
from gateway.config import GatewayConfig, parse_config
from gateway.runner import freeze_heap_when_ready

READY_TIMEOUT_S = 60.0


def build_config(args: argparse.Namespace) -> GatewayConfig:
    arms: list[dict[str, Any]] = [
        {"id": arm_id(index), "host": HOST, "port": tcp_port, "udp_port": udp_port}
        for index, (tcp_port, udp_port) in enumerate(
            zip(args.tcp_ports, args.udp_ports, strict=True)
        )
    ]
    if args.source_ports:
        for arm, source_port in zip(arms, args.source_ports, strict=True):
            arm["source_port"] = source_port
    return parse_config(
        {
            "gateway": {"id": "bench", "event_loop": args.event_loop},
            "zenoh": (
                {"mode": "client", "connect": [args.router]}
                if args.router
                else {"mode": "peer", "listen": [args.listen]}
            )
            | {"express": args.express},
            "metrics": {"listen": f"{HOST}:0"},
            "history": {"enabled": not args.no_history},
            "arms": arms,
        },
        source="<benchmark>",
    )


async def serve(gateway: Gateway) -> None:
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, gateway.stop)
    runner = asyncio.create_task(gateway.run())
    ready = await asyncio.to_thread(gateway.ready.wait, READY_TIMEOUT_S)
    if not ready or runner.done():
        gateway.stop()
        await runner
        raise SystemExit("the gateway did not start")
    await freeze_heap_when_ready(gateway)  # as armada gateway does (gateway.runner)
    loop.add_reader(sys.stdin.fileno(), lambda: _on_stdin(gateway))
    print_json({"ready": True, "metrics_port": gateway.metrics_port})
    await runner


def _on_stdin(gateway: Gateway) -> None:
    line = sys.stdin.readline()
    if not line or line.strip() == "quit":
        gateway.stop()
        return
    received = sum(arm.monitor.counters.datagrams for arm in gateway.arms.values())
    puts: dict[str, int] = {}
    for arm in gateway.arms.values():
        for key, count in arm.publisher.puts.items():
            puts[key] = puts.get(key, 0) + count
    per_arm = [arm.monitor.counters.datagrams for arm in gateway.arms.values()]  # a1..aN
    print_json({"received": received, "per_arm": per_arm, "puts": puts})


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", help="Zenoh endpoint of the gateway's peer")
    where.add_argument("--router", help="the gateway as a Zenoh client of this router")
    parser.add_argument("--tcp-ports", type=parse_int_list, required=True)
    parser.add_argument("--udp-ports", type=parse_int_list, required=True)
    parser.add_argument(
        "--source-ports",
        type=parse_int_list,
        default=[],
        help="each arm's [[arms]] source_port (arms that share a --udp-ports port)",
    )
    parser.add_argument("--express", action="store_true", help="[zenoh] express = true")
    parser.add_argument("--no-history", action="store_true", help="[history] enabled = false")
    parser.add_argument(
        "--event-loop",
        choices=get_args(eventloop.EventLoopChoice),
        default="auto",
        help="[gateway] event_loop",
    )
    args = parser.parse_args()
    config = build_config(args)
    eventloop.run(serve(Gateway(config)), config.gateway.event_loop)  # as armada gateway does
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""What latency do Zenoh and a Python subscriber give on this machine, with nothing of the
gateway: the ceiling under the gateway's p99.

    .venv/bin/python benchmarks/zenoh_latency.py [--burst 50] [--seconds 10] \\
        [--busy 1.2/5,0.25/1] [--rounds 2] [--work-us 20] [--qos batched|express|unbatched]

Two processes on 127.0.0.1 (Zenoh peers, multicast scouting off):

    publisher   ``--burst`` puts every 5 ms of a 300-byte JSON sample stamped with
                ``time.time()``, on one key, congestion control DROP, batched (the
                gateway's telemetry QoS; ``--qos`` for express puts or batching off);
                ``--burst 50`` is 50 arms' datagrams in phase; ``--work-us W`` spins W
                µs before each put, as a receiver works per datagram
    subscriber  a Python callback: ``time.time() - ts`` of each sample (one clock)

and, in the loaded cases, a third that only spins for B ms of every P ms (``--busy
B/P``: 1.2/5 is about the benchmark sender's share of a core at 50 arms). The first
second of samples is left out. Prints p50/p99/p999/max per case, the cases alternated
``--rounds`` times. Not a test; nothing of the gateway runs.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time

from harness import BENCHMARKS, PYTHON, free_ports, percentile, tcp_endpoint, zenoh_peer_config

PERIOD_S = 0.005
WARM_S = 1.0
BODY = "x" * 300


def publish(
    endpoint: str, burst: int, seconds: float, work_us: float = 0.0, qos: str = "batched"
) -> None:
    import orjson
    import zenoh

    conf = zenoh_peer_config(listen=[endpoint])
    if qos == "unbatched":
        conf.insert_json5("transport/link/tx/queue/batching/enabled", "false")
    with zenoh.open(conf) as session:
        publisher = session.declare_publisher(
            "bench/latency",
            congestion_control=zenoh.CongestionControl.DROP,
            express=qos == "express",
        )
        time.sleep(1.0)  # the subscriber connects
        start = time.monotonic()
        tick = 0
        while tick * PERIOD_S < seconds + WARM_S:
            delay = start + tick * PERIOD_S - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for _ in range(burst):
                if work_us:  # what a receiver does per datagram before its put
                    until = time.perf_counter() + work_us / 1e6
                    while time.perf_counter() < until:
                        pass
                publisher.put(orjson.dumps({"ts": time.time(), "body": BODY}))
            tick += 1
        time.sleep(0.3)


def subscribe(endpoint: str, seconds: float) -> None:
    import orjson
    import zenoh

    latencies: list[tuple[float, float]] = []

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time()
        latencies.append((now, now - orjson.loads(sample.payload.to_bytes())["ts"]))

    with zenoh.open(zenoh_peer_config(connect=[endpoint])) as session:
        subscriber = session.declare_subscriber("bench/latency", on_sample)
        time.sleep(1.0 + seconds + WARM_S + 0.8)
        subscriber.undeclare()
    first = latencies[0][0] + WARM_S if latencies else 0.0
    kept = sorted(lat for at, lat in latencies if at >= first)
    print(json.dumps({"n": len(kept), "ms": [v * 1e3 for v in _quantiles(kept)]}))


def _quantiles(values: list[float]) -> list[float]:
    return [percentile(values, q) for q in (0.5, 0.99, 0.999)] + [values[-1] if values else 0]


def spin(busy_ms: float, period_ms: float, seconds: float) -> None:
    end = time.monotonic() + seconds
    due = time.monotonic()
    while due < end:
        began = time.monotonic()
        while time.monotonic() - began < busy_ms / 1e3:
            pass
        due += period_ms / 1e3
        time.sleep(max(0.0, due - time.monotonic()))


def run_case(
    busy: str | None, burst: int, seconds: float, work_us: float, qos: str
) -> tuple[int, list[float]]:
    """(samples kept, [p50, p99, p999, max] in ms) of one case."""
    (port,) = free_ports(socket.SOCK_STREAM, 1)
    endpoint = tcp_endpoint(port)
    me = [PYTHON, str(BENCHMARKS / "zenoh_latency.py")]
    children = []
    if busy is not None:
        children.append(
            subprocess.Popen(
                [*me, "--role", "spin", "--busy", busy, "--seconds", str(seconds + 3.5)]
            )
        )
    children.append(
        subprocess.Popen(
            [
                *me,
                "--role",
                "pub",
                "--endpoint",
                endpoint,
                "--burst",
                str(burst),
                "--seconds",
                str(seconds),
                "--work-us",
                str(work_us),
                "--qos",
                qos,
            ]
        )
    )
    time.sleep(0.5)
    sub = subprocess.run(
        [*me, "--role", "sub", "--endpoint", endpoint, "--seconds", str(seconds)],
        capture_output=True,
        text=True,
        check=True,
    )
    for child in children:
        child.wait(30)
    result = json.loads(sub.stdout)
    return int(result["n"]), [float(v) for v in result["ms"]]


def busy_list(text: str) -> list[str]:
    """``B/P,B/P``: each a busy and a period in ms, 0 < B <= P."""
    found = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        try:
            busy_ms, period_ms = (float(v) for v in item.split("/"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{item!r}: not B/P (ms), e.g. 1.2/5") from None
        if not 0 < busy_ms <= period_ms:
            raise argparse.ArgumentTypeError(f"{item!r}: needs 0 < B <= P")
        found.append(item)
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--role", choices=("pub", "sub", "spin"), help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--burst", type=int, default=50, help="puts every 5 ms (default 50)")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured seconds")
    parser.add_argument(
        "--busy",
        type=busy_list,
        default=["1.2/5", "0.25/1"],
        help="B/P: beside a process spinning B ms of every P ms; comma-separated",
    )
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument(
        "--qos",
        choices=("batched", "express", "unbatched"),
        default="batched",
        help="batched: the gateway's default; express puts; batching off in the config",
    )
    parser.add_argument(
        "--work-us",
        type=float,
        default=0.0,
        help="spin this many µs before each put, as a receiver works per datagram (default 0)",
    )
    args = parser.parse_args(argv)
    if args.role == "pub":
        publish(args.endpoint, args.burst, args.seconds, args.work_us, args.qos)
        return 0
    if args.role == "sub":
        subscribe(args.endpoint, args.seconds)
        return 0
    if args.role == "spin":
        busy_ms, period_ms = (float(v) for v in args.busy[0].split("/"))
        spin(busy_ms, period_ms, args.seconds)
        return 0
    cases: list[str | None] = [None, *args.busy]
    rate = args.burst / PERIOD_S
    print(f"{args.burst} puts every 5 ms ({rate:,.0f}/s), {args.seconds:g} s per case")
    for round_ in range(1, args.rounds + 1):
        for busy in cases:
            count, (p50, p99, p999, top) = run_case(
                busy, args.burst, args.seconds, args.work_us, args.qos
            )
            what = "alone" if busy is None else f"beside a process busy {busy} ms"
            print(
                f"round {round_}: {what:38s} n={count:>7}  p50 {p50:5.2f}  "
                f"p99 {p99:5.2f}  p999 {p999:5.2f}  max {top:6.2f} ms",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

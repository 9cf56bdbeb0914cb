"""How many datagrams one simulator process pushes, and what each costs.

Starts ``armada sim --arms N`` in a subprocess (ephemeral TCP ports, read from its
stderr), opens N UDP sockets on 127.0.0.1 in this process, points each arm's push at
one of them with ``set_realtime_push`` over TCP, counts datagrams for a while, then
prints expected vs received datagrams/s, the simulator's CPU % (from /proc/<pid>/stat)
and CPU microseconds per datagram.

    .venv/bin/python benchmarks/sim_throughput.py --arms 100 --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import re
import selectors
import socket
import subprocess
import sys
import time
from pathlib import Path

_CLK_TCK = os.sysconf("SC_CLK_TCK")
_ARMADA = Path(sys.executable).with_name("armada")


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def start_simulator(arms: int, extra: list[str]) -> tuple[subprocess.Popen[str], list[int]]:
    command = [str(_ARMADA), "--log-level", "WARNING", "sim", "--arms", str(arms)]
    command += ["--base-port", "0", *extra]
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    assert process.stderr is not None
    for line in process.stderr:
        found = re.search(r"tcp ports ([\d,]+)", line)
        if found:
            return process, [int(p) for p in found.group(1).split(",")]
    raise SystemExit(f"simulator exited early with code {process.wait()}")


def set_push(tcp_port: int, udp_port: int, cycle: int) -> None:
    request = {
        "command": "set_realtime_push",
        "cycle": cycle,
        "enable": True,
        "port": udp_port,
        "ip": "127.0.0.1",
        "custom": {"joint_speed": True, "arm_current_status": True},
    }
    with socket.create_connection(("127.0.0.1", tcp_port), timeout=5) as conn:
        conn.sendall(json.dumps(request).encode() + b"\r\n")
        reply = conn.recv(4096)
    if b'"state":true' not in reply:
        raise SystemExit(f"set_realtime_push refused on port {tcp_port}: {reply!r}")


def count(sockets: list[socket.socket], seconds: float) -> tuple[int, int]:
    selector = selectors.DefaultSelector()
    for sock in sockets:
        sock.setblocking(False)
        selector.register(sock, selectors.EVENT_READ)
    received = size = 0
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        for key, _ in selector.select(min(left, 0.1)):
            ready = key.fileobj
            assert isinstance(ready, socket.socket)
            while True:
                try:
                    data = ready.recv(65536)
                except BlockingIOError:
                    break
                received += 1
                size = len(data)
    return received, size


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--cycle", type=int, default=1, help="push cycle, x 5 ms")
    parser.add_argument("--sections", default="none", help="passed to armada sim")
    parser.add_argument("--model", default="RM75-6F")
    args = parser.parse_args()
    process, tcp_ports = start_simulator(
        args.arms, ["--model", args.model, "--sections", args.sections]
    )
    try:
        sockets = []
        for _ in tcp_ports:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind(("127.0.0.1", 0))
            sockets.append(sock)
        for tcp_port, sock in zip(tcp_ports, sockets, strict=True):
            set_push(tcp_port, sock.getsockname()[1], args.cycle)
        count(sockets, 1.0)  # warm-up
        cpu_before, wall_before = cpu_seconds(process.pid), time.monotonic()
        received, size = count(sockets, args.seconds)
        cpu_s = cpu_seconds(process.pid) - cpu_before
        wall_s = time.monotonic() - wall_before
    finally:
        process.terminate()
        process.wait(10)
    expected = args.arms / (args.cycle * 0.005)
    rate = received / wall_s
    print(f"arms {args.arms}, cycle {args.cycle} x 5 ms, {wall_s:.1f} s, datagram {size} bytes")
    print(f"datagrams/s  expected {expected:9.0f}  received {rate:9.0f}  ({rate / expected:.1%})")
    print(f"simulator CPU {cpu_s / wall_s:.1%} of one core")
    print(f"CPU per datagram {cpu_s / max(received, 1) * 1e6:.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())

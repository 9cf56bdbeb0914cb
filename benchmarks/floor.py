"""Benchmark role: the floor, the least a gateway can do per datagram.

    .venv/bin/python benchmarks/floor.py --listen tcp/127.0.0.1:P --tcp-ports 1,2 --udp-ports 3,4
    .venv/bin/python benchmarks/floor.py --router tcp/127.0.0.1:R ...   (a client of a router)

One selector loop over one UDP socket per arm, each with the gateway's receive buffer
(``gateway.receiver.RECEIVE_BUFFER_BYTES``) and read as the gateway's receiver reads
(``UdpPort._on_readable``: as many datagrams per wake-up as were queued last time,
doubled when all of them were there, up to ``MAX_BATCH``; not "until EAGAIN", which costs
a failed ``recvfrom`` and an exception per wake-up, the whole of a wake-up's extra work
when the arms are in phase and each socket holds one datagram): ``recvfrom``, a
receive stamp, ``orjson.loads`` and one Zenoh ``put`` of
``{"arm","ts","seq","joints":<joint_status>}`` on the arm's joints key, from a publisher
with default QoS (batched, not express). No validation, no units, no other key. A Zenoh
peer listening on ``--listen`` (or a client of the router at ``--router``); it points
each simulated controller's push at its socket. Requests on stdin: ``counts`` ->
``{"received": n, "per_arm": [n, ...]}``, ``quit``.
"""

from __future__ import annotations

import argparse
import os
import selectors
import socket
import sys
import time
from typing import Any

import orjson
import zenoh
from harness import (
    HOST,
    arm_id,
    open_session,
    parse_int_list,
    print_json,
    set_push,
    zenoh_client_config,
    zenoh_peer_config,
)

from armada.contract import keys
from gateway.receiver import MAX_BATCH, RECEIVE_BUFFER_BYTES


def serve(conf: zenoh.Config, tcp_ports: list[int], udp_ports: list[int]) -> int:
    with open_session(conf) as session:
        selector = selectors.DefaultSelector()
        sockets: list[socket.socket] = []
        publishers: list[Any] = []
        seqs = [0] * len(udp_ports)
        try:
            for index, port in enumerate(udp_ports):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sockets.append(sock)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
                sock.bind((HOST, port))
                sock.setblocking(False)
                arm = arm_id(index)
                publisher = session.declare_publisher(
                    keys.arm_key(arm, "joints"), encoding=zenoh.Encoding.APPLICATION_JSON
                )
                publishers.append(publisher)
                selector.register(sock, selectors.EVENT_READ, (index, arm, publisher, sock))
            selector.register(sys.stdin, selectors.EVENT_READ, None)
            for tcp_port, udp_port in zip(tcp_ports, udp_ports, strict=True):
                set_push(tcp_port, udp_port)
            print_json({"ready": True})
            return _loop(selector, seqs)
        finally:
            for publisher in publishers:
                publisher.undeclare()
            for sock in sockets:
                sock.close()


def _loop(selector: selectors.BaseSelector, seqs: list[int]) -> int:
    loads, dumps, now = orjson.loads, orjson.dumps, time.time
    batches = [1] * len(seqs)  # datagrams to read at each socket's next wake-up
    pending = ""
    while True:
        for key, _ in selector.select(0.5):
            if key.data is None:
                chunk = os.read(sys.stdin.fileno(), 4096).decode()
                if not chunk:
                    return 0
                pending += chunk
                while "\n" in pending:
                    line, pending = pending.split("\n", 1)
                    if line.strip() == "quit":
                        return 0
                    print_json({"received": sum(seqs), "per_arm": seqs})
                continue
            index, arm, publisher, sock = key.data
            limit = batches[index]
            for count in range(limit):  # as the gateway's receiver reads (UdpPort)
                try:
                    data, _addr = sock.recvfrom(65536)
                except BlockingIOError:
                    batches[index] = max(1, count)
                    break
                ts = now()
                raw = loads(data)
                seqs[index] += 1
                body = {"arm": arm, "ts": ts, "seq": seqs[index], "joints": raw["joint_status"]}
                publisher.put(dumps(body))
            else:
                batches[index] = min(2 * limit, MAX_BATCH)


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", help="Zenoh endpoint of this peer")
    where.add_argument("--router", help="be a Zenoh client of this router")
    parser.add_argument("--tcp-ports", type=parse_int_list, required=True)
    parser.add_argument("--udp-ports", type=parse_int_list, required=True)
    args = parser.parse_args()
    conf = (
        zenoh_client_config(args.router) if args.router else zenoh_peer_config(listen=[args.listen])
    )
    return serve(conf, args.tcp_ports, args.udp_ports)


if __name__ == "__main__":
    sys.exit(main())

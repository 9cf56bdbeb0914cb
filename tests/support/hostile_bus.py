"""A real Zenoh peer on 127.0.0.1 that says what a hostile (or broken) one would: it answers
the fleet service's queryables with the replies a test gives and publishes made-up samples.

The tools connect to it with ``--connect`` as they would to a router. Queries are handed
from Zenoh's thread to one of ours through the queryable's channel and answered there
(never from a Zenoh callback).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import zenoh

from testbed.gateway import free_tcp_port

#: How long the answering thread waits for a query before it looks at its stop flag.
POLL_S = 0.01


def peer_conf(listen: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("connect/endpoints", "[]")
    return conf


@contextmanager
def hostile_peer() -> Iterator[tuple[zenoh.Session, str]]:
    """A peer session listening on a free loopback port, and that endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(peer_conf(endpoint)) as session:
        yield session, endpoint


@contextmanager
def answering(session: zenoh.Session, key: str, replies: Sequence[bytes]) -> Iterator[None]:
    """Every query on ``key`` gets ``replies``, one after the other, then its final."""
    queryable = session.declare_queryable(key)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            query = queryable.try_recv()
            if query is None:
                stop.wait(POLL_S)
                continue
            for body in replies:
                query.reply(query.key_expr, body)
            query.drop()

    thread = threading.Thread(target=serve, name="hostile-answers", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(5)
        queryable.undeclare()

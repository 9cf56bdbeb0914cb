"""``armada router`` as a process: clients meet through it, signals stop it, bad input exits 2."""

from __future__ import annotations

import signal
import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh

from testbed.fleet import zenoh_clients
from testbed.gateway import free_tcp_port
from testbed.processes import ArmadaProcess, router_process, run_armada
from testbed.waiting import wait_until


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_two_clients_meet_through_the_router_until_a_signal_stops_it(sig: signal.Signals) -> None:
    port = free_tcp_port()
    with router_process(port) as router:
        assert f"tcp/127.0.0.1:{port}" in router.banner
        with zenoh_clients(router.endpoint, count=2) as (alice, bob):
            got: list[str] = []
            lock = threading.Lock()

            def on_sample(sample: zenoh.Sample) -> None:
                with lock:
                    got.append(sample.payload.to_string())

            bob.declare_subscriber("test/**", on_sample)
            bob.declare_queryable(
                "test/q", lambda query: query.reply("test/q", f"re:{query.parameters}")
            )

            def delivered() -> bool:
                alice.put("test/x", "hello")
                with lock:
                    return "hello" in got

            wait_until(delivered, 10, "a sample from one client to the other")
            replies = list(alice.get("test/q?n=1", timeout=5))
            assert [r.ok.payload.to_string() for r in replies if r.ok] == ["re:n=1"]
            started = time.monotonic()
            assert router.stop(sig) == 0
            assert time.monotonic() - started < 2.0
        assert "stopped" in router.stdout.text()


def test_default_endpoint_is_local_7447() -> None:
    done = run_armada("router", "--help")
    assert done.returncode == 0
    assert "tcp/127.0.0.1:7447" in done.stdout


def test_config_file_is_read_and_multicast_forced_off(tmp_path: Path) -> None:
    port = free_tcp_port()
    conf = tmp_path / "router.json5"
    conf.write_text(
        "{ // a site router\n"
        f'  listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},\n'
        "  scouting: { multicast: { enabled: true } },\n"
        "}\n"
    )
    router = ArmadaProcess(["router", "--config", str(conf)])
    try:
        banner = router.stdout.wait_for("listening on")
        assert f"tcp/127.0.0.1:{port}" in banner and "7447" not in banner
        router.stderr.wait_for("turns it off")
        with zenoh_clients(f"tcp/127.0.0.1:{port}") as (client,):
            assert client.info.routers_zid()
        assert router.stop() == 0
    finally:
        router.kill()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--listen", "nope"], "listen/endpoints"),
        (["--config", "/nonexistent/router.json5"], "/nonexistent/router.json5"),
    ],
    ids=["bad-endpoint", "missing-config"],
)
def test_bad_arguments_exit_2_with_a_message(args: list[str], message: str) -> None:
    done = run_armada("router", *args)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr
    assert ".rs:" not in done.stderr  # no Rust source locations


def test_a_port_in_use_exits_1() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = run_armada("router", "--listen", f"tcp/127.0.0.1:{port}")
    assert done.returncode == 1, done.stderr
    assert "cannot start" in done.stderr


def test_a_block_message_waits_for_a_slow_consumer_half_a_second_unless_the_file_says(
    tmp_path: Path,
) -> None:
    import json

    from armada.tools.router import build_router_config

    # spelled out, not imported: the test names Zenoh's key, whatever our code calls it
    BLOCK_WAIT_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"  # noqa: N806
    conf, _ = build_router_config(listen=[], connect=[], config_file=None)
    assert json.loads(conf.get_json(BLOCK_WAIT_KEY)) == 500_000  # Zenoh's own: 5 s
    own = tmp_path / "router.json5"
    own.write_text(
        "{ transport: { link: { tx: { queue: { congestion_control: "
        "{ block: { wait_before_close: 2000000 } } } } } } }"
    )
    conf, _ = build_router_config(listen=[], connect=[], config_file=own)
    assert json.loads(conf.get_json(BLOCK_WAIT_KEY)) == 2_000_000

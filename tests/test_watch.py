"""``armada watch``: the live view over Zenoh, from a real gateway and published alarms."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from gateway_support import ARMADA, free_tcp_port, gateway_config, wait_for, zenoh_client

from armada import keys, payloads
from armada.watch import Board, event_line, render, summary_line
from gateway.app import GatewayThread
from simulator import ArmSpec, SimulatorThread


def alarm(state: payloads.AlarmState = "raised", **fields: object) -> payloads.AlarmEvent:
    base: dict[str, object] = {
        "id": "a1-arm_error-1",
        "arm": "a1",
        "kind": "arm_error",
        "state": state,
        "severity": "critical",
        "code": 0x100D,
        "hex": "0x100D",
        "text": "collision detected",
        "raised_at": 1_800_000_000.0,
    }
    base.update(fields)
    return payloads.AlarmEvent.model_validate(base)


def test_the_board_keeps_active_alarms_and_the_feed() -> None:
    board = Board()
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), alarm().encode())
    assert list(board.active) == ["a1-arm_error-1"]
    cleared = alarm("cleared", cleared_at=1_800_000_005.0)
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), cleared.encode())
    assert board.active == {}
    assert [e.state for e in board.feed] == ["raised", "cleared"]
    board.feed_sample(keys.arm_key("a1", "errors"), b"{not json")
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), b'{"id": 1}')
    assert board.bad_samples == 2
    line = event_line(cleared)
    assert "CLEARED" in line and "0x100D" in line and "collision detected" in line


def test_a_prefix_is_honoured() -> None:
    board = Board(prefix="site-a")
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), alarm().encode())  # other site
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error", "site-a"), alarm().encode())
    assert len(board.feed) == 1


def test_watch_shows_a_running_gateway_and_published_alarms(tmp_path: Path) -> None:
    with SimulatorThread([ArmSpec(model="RM75-6F")], host="127.0.0.1", base_port=0) as sim:
        zenoh_port = free_tcp_port()
        config = gateway_config([{"id": "a1", "port": sim.arms[0].tcp_port}], zenoh_port=zenoh_port)
        with GatewayThread(config) as gateway, zenoh_client(zenoh_port) as session:
            wait_for(lambda: gateway.arms["a1"].monitor.push_state == "streaming", what="a1")
            sim.inject(0, "arm_err", code=0x100D)
            proc = subprocess.Popen(
                [*ARMADA, "watch", "--connect", f"tcp/127.0.0.1:{zenoh_port}", "--duration", "4"],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            publisher = session.declare_publisher(keys.fleet_alarm_key("a1", "arm_error"))
            time.sleep(2.0)  # the view is subscribed by now (it starts in well under 2 s)
            publisher.put(alarm().encode())
            out, err = proc.communicate(timeout=20)
            publisher.undeclare()
    assert proc.returncode == 0, err
    assert "a1: status" in out and "push streaming" in out, out
    assert "system 0x100D collision detected" in out or "arm 0x100D" in out, out
    assert "RAISED" in out and "a1 arm_error 0x100D [critical] collision detected" in out, out


def test_the_terminal_view_renders_every_column() -> None:
    from rich.console import Console

    board = Board()
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), alarm().encode())
    link = (
        b'{"arm":"a1","ts":1.0,"seq":5,"push_state":"streaming","controller_connected":true,'
        b'"push_target":"127.0.0.1:1","last_datagram_ts":1.0,"rate_hz":200.0,"datagrams":5,'
        b'"decode_errors":0,"decode_errors_by_reason":{},"rejected":0,"reassertions":0,'
        b'"reassertions_by_reason":{},"takeovers":0}'
    )
    board.feed_sample(keys.arm_key("a1", "link"), link)
    thermal = payloads.Thermal(arm="a1", ts=1.0, seq=5, temperature_c=[30.0, 61.5, 40.0])
    board.feed_sample(keys.arm_key("a1", "thermal"), thermal.encode())
    console = Console(record=True, width=160)
    console.print(render(board))
    text = console.export_text()
    assert "streaming" in text and "J2 61.5°C" in text and "collision detected" in text
    assert "J2 61.5°C" in summary_line(board.arms["a1"], board.alarms_of("a1"))

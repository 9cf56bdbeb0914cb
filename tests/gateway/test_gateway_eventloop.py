"""``[gateway] event_loop``: which loop receives the datagrams, chosen and said at start."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

import pytest
import uvloop

from gateway import eventloop
from gateway.app import GatewayThread
from gateway.config import load_config
from gateway.errors import ConfigError
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import Collector, free_tcp_port, gateway_config, zenoh_client
from testbed.waiting import wait_until

ARM = '[[arms]]\nid = "arm1"\nhost = "127.0.0.1"\nport = 8080\n'


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "gw.toml"
    path.write_text(text, encoding="utf-8")
    return path


def problem_at_event_loop(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    problems = [p.problem for p in info.value.problems if p.key == "gateway.event_loop"]
    assert problems, str(info.value)
    return problems[0]


@pytest.mark.parametrize("choice", ["auto", "uvloop", "asyncio"])
def test_each_choice_loads(tmp_path: Path, choice: str) -> None:
    config = load_config(write(tmp_path, f'[gateway]\nevent_loop = "{choice}"\n{ARM}'))
    assert config.gateway.event_loop == choice


def test_the_default_is_auto_and_auto_is_uvloop_where_it_is_installed(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, ARM))
    assert config.gateway.event_loop == "auto"
    assert eventloop.resolve("auto") == "uvloop"
    assert eventloop.loop_factory("auto") is uvloop.new_event_loop
    assert eventloop.loop_factory("asyncio") is None


def test_an_unknown_loop_is_refused_naming_the_key(tmp_path: Path) -> None:
    problem = problem_at_event_loop(write(tmp_path, f'[gateway]\nevent_loop = "trio"\n{ARM}'))
    assert "'auto', 'uvloop' or 'asyncio'" in problem


def test_uvloop_asked_for_where_it_is_missing_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # uvloop is installed here: its absence (a Windows host) is the fault injected
    monkeypatch.setattr(eventloop, "uvloop_available", lambda: False)
    problem = problem_at_event_loop(write(tmp_path, f'[gateway]\nevent_loop = "uvloop"\n{ARM}'))
    assert "uvloop is not installed" in problem
    config = load_config(write(tmp_path, ARM))  # auto falls back, and says so
    assert eventloop.loop_factory(config.gateway.event_loop) is None
    loop = asyncio.new_event_loop()
    try:
        assert eventloop.describe(loop, "auto") == "asyncio (uvloop is not installed)"
    finally:
        loop.close()


def test_a_loop_the_config_did_not_choose_is_named_as_such() -> None:
    loop = asyncio.new_event_loop()
    try:
        text = eventloop.describe(loop, "uvloop")
    finally:
        loop.close()
    assert text.startswith("asyncio (the loop it was started on")


@pytest.mark.parametrize(
    ("choice", "said"), [("auto", "uvloop 0."), ("uvloop", "uvloop 0."), ("asyncio", "asyncio")]
)
def test_the_gateway_thread_runs_on_the_chosen_loop_and_says_so(
    choice: str, said: str, caplog: pytest.LogCaptureFixture
) -> None:
    """End to end on either loop: datagrams in, joints out on Zenoh."""
    caplog.set_level(logging.INFO, logger="gateway.app")
    zenoh_port = free_tcp_port()
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        config = gateway_config(
            [{"id": "a1", "port": sim.arms[0].tcp_port}],
            zenoh_port=zenoh_port,
            gateway={"event_loop": choice},
        )
        with GatewayThread(config), zenoh_client(zenoh_port) as session:
            got = Collector()
            sub = session.declare_subscriber("arm/a1/joints", got)
            wait_until(lambda: len(got.bodies()) >= 20, timeout_s=20, what="joints")
            sub.undeclare()
    said_lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("event loop")]
    assert len(said_lines) == 1, said_lines
    assert said_lines[0].startswith(f"event loop {said}"), said_lines
    assert "(" not in said_lines[0]  # the loop the config chose, nothing to explain

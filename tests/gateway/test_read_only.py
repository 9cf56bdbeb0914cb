"""The read-only guarantee: a controller is never sent anything but the allowed commands.

``gateway.controller.ALLOWED_COMMANDS`` is the push configuration and read-only queries.
A gateway runs against two recording controllers that answer with everything a hostile
or broken controller can (commands of their own, foreign push targets, refusals, garbage,
lines over the limit, hang-ups, wrong types, poisoned datagrams), while a Zenoh peer
sends garbage on every key and queryable the gateway has and hostile scrapes hit the
metrics endpoint. Every line the controllers received is then checked: a JSON object
whose command is in the allow-list, and a ``set_realtime_push`` carrying exactly what the
configuration says. Two more checks keep it so: the link refuses any other command
before writing a byte, and nothing else in the gateway opens a TCP connection.
"""

from __future__ import annotations

import ast
import asyncio
import contextlib
import ipaddress
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from armada.contract import keys
from armada.contract.protocol.framing import MAX_LINE_BYTES
from armada.contract.protocol.wire import PushCustom
from gateway.app import GatewayThread
from gateway.controller import ALLOWED_COMMANDS, ControllerLink
from gateway.errors import CommandNotAllowedError
from gateway.push import PushPolicy
from testbed.gateway import free_tcp_port, gateway_config, zenoh_client
from testbed.paths import DATA, REPO
from testbed.waiting import wait_until
from tests.support.controller import FakeController

GATEWAY_SOURCES = REPO / "gateway"
DATAGRAM = (DATA / "current-7dof-plus.json").read_bytes()
FAST = PushPolicy(
    check_interval_s=0.1,
    backoff_initial_s=0.02,
    backoff_max_s=0.1,
    stale_reassert_interval_s=0.1,
    conflict_reassert_interval_s=0.2,
)
#: How long the controllers, Zenoh and the scrapes hammer the gateway at least.
HOSTILE_S = 4.0
#: A controller ends each connection after this long, so that every behaviour comes round.
CONNECTION_S = 0.4
FOREIGN_TARGET = {"ip": "127.0.0.1", "port": 9, "cycle": 1, "enable": True, "custom": {}}
NOISE_LINES = [
    b'{"command":"set_arm_power","arm_power":0}',
    b'{"command":"movej","joint":[0,0,0,0,0,0],"v":50,"r":0}',
    b'{"state":"joint_move","command":"set_joint_pos"}',
    b"[1,2,3]",
    b'"a string"',
    b'{"command":null}',
    b"\xff\xfe\x00garbage",
    b"{" * 200,
    b'{"command":"set_realtime_push","state":true,"then":"set_arm_stop"}',
]
POISON_DATAGRAMS = [
    b"",
    b"\xff" * 512,
    b'{"command":"set_joint_pos","joint":[1,2,3]}',
    b"[" * 5000,
    json.dumps({"joint_status": {"joint_position": ["x"] * 7}}).encode(),
]


def _line(body: object) -> bytes:
    return json.dumps(body).encode() + b"\r\n"


class RecordingController(FakeController):
    """Records every line it receives; answers each connection with the next behaviour."""

    BEHAVIOURS = (
        "honest_with_noise",
        "takeover",
        "refuse",
        "wrong_types",
        "garbage",
        "long_line",
        "hang_up",
    )

    def __init__(self, first: int = 0) -> None:
        super().__init__()
        self.lines: list[bytes] = []
        self.datagrams_sent = 0
        self._first = first
        self._lock = threading.Lock()

    def received(self) -> list[bytes]:
        with self._lock:
            return list(self.lines)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        behaviour = self.BEHAVIOURS[(self._first + self.connections) % len(self.BEHAVIOURS)]
        self.connections += 1
        pusher: asyncio.Task[None] | None = None
        try:
            async with asyncio.timeout(CONNECTION_S):  # then the next behaviour
                while line := await reader.readuntil(b"\r\n"):
                    with self._lock:
                        self.lines.append(line)
                    reply = self._reply(behaviour, line)
                    if reply is None:
                        break
                    if behaviour == "honest_with_noise":
                        writer.write(b"".join(n + b"\r\n" for n in NOISE_LINES))
                    writer.write(reply)
                    await writer.drain()
                    target = self._target_of(line)
                    if target is not None and pusher is None:
                        pusher = asyncio.create_task(self._push(*target))
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
            pass
        except TimeoutError:
            pass
        finally:
            if pusher is not None:
                pusher.cancel()
            writer.close()

    def _reply(self, behaviour: str, line: bytes) -> bytes | None:
        try:
            name = str(json.loads(line)["command"])
        except (ValueError, KeyError, TypeError):
            return b"?\r\n"
        if behaviour == "hang_up":
            return None
        if behaviour == "garbage":
            return b"\x00\x01 not json at all\r\n"
        if behaviour == "long_line":
            return b'{"command":"' + name.encode() + b'","x":"' + b"y" * MAX_LINE_BYTES + b'"}\r\n'
        if name == "get_arm_software_info":
            return _line({"state": "arm_software_info", "Product_version": "RM75-6F" * 40})
        if name == "set_realtime_push":
            return _line({"command": name, "state": behaviour != "refuse"})
        if name == "get_realtime_push":
            if behaviour == "takeover":
                return _line({"command": name, **FOREIGN_TARGET})
            if behaviour == "wrong_types":
                return _line({"command": name, "ip": 123, "port": "x", "cycle": -5})
            return _line({"command": name, **self._last_set})
        return _line({"command": name, "state": False})

    @property
    def _last_set(self) -> dict[str, Any]:
        for line in reversed(self.received()):
            body = json.loads(line)
            if body.get("command") == "set_realtime_push":
                return {k: v for k, v in body.items() if k != "command"}
        return FOREIGN_TARGET

    @staticmethod
    def _target_of(line: bytes) -> tuple[str, int] | None:
        body = json.loads(line)
        if body.get("command") != "set_realtime_push":
            return None
        return str(body["ip"]), int(body["port"])

    async def _push(self, ip: str, port: int) -> None:
        """Datagrams to the gateway (only ever to loopback), poisoned ones among them."""
        assert ipaddress.ip_address(ip).is_loopback, ip
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.setblocking(False)
            for n in range(int(HOSTILE_S * 2 / 0.01)):
                data = POISON_DATAGRAMS[n % len(POISON_DATAGRAMS)] if n % 3 == 2 else DATAGRAM
                with contextlib.suppress(OSError):
                    sock.sendto(data, (ip, port))
                self.datagrams_sent += 1
                await asyncio.sleep(0.01)


# --- the hostile world -----------------------------------------------------------------------

GARBAGE_PAYLOADS = [
    b"",
    b"\x00" * 64,
    b'{"command":"set_arm_power","arm_power":0}',
    b'{"command":"set_realtime_push","ip":"10.0.0.1","port":1}',
    b"\xff" * 4096,
    b"x" * 200_000,
]
HOSTILE_REQUESTS = [
    b"GET /metrics?command=set_arm_power HTTP/1.1\r\nHost: x\r\n\r\n",
    b'POST /metrics HTTP/1.1\r\nContent-Length: 36\r\n\r\n{"command":"set_joint_pos","v":1}',
    b"GET /../../etc/passwd HTTP/1.0\r\n\r\n",
    b"\x16\x03\x01\x02\x00garbage\r\n\r\n",
    b"GET / HTTP/1.1\r\nX: " + b"a" * 9000 + b"\r\n\r\n",
    b"SET_REALTIME_PUSH\r\n\r\n",
]


def hammer_zenoh(session: zenoh.Session, arm_ids: list[str], stop: threading.Event) -> int:
    """Garbage on every key and queryable of the gateway's arms; the answers it got."""
    names = [*keys.ARM_KEYS, keys.ALIVE, "command", "set_realtime_push"]
    tokens = [session.liveliness().declare_token(keys.alive_key(arm)) for arm in arm_ids]
    done = answers = 0
    try:
        while not stop.is_set() and done < 20_000:
            for arm in arm_ids:
                for name in names:
                    key = f"{keys.arm_base(arm)}/{name}"
                    session.put(key, GARBAGE_PAYLOADS[done % len(GARBAGE_PAYLOADS)])
                    session.delete(key)
                    done += 2
                selectors = [
                    f"{keys.arm_base(arm)}/**?command=set_arm_power;arm_power=0",
                    f"{keys.arm_base(arm)}/joints?set_realtime_push",
                    "arm/**",
                ]
                for selector in selectors:
                    payload = GARBAGE_PAYLOADS[done % len(GARBAGE_PAYLOADS)]
                    replies = session.get(selector, payload=payload, timeout=0.5)
                    answers += sum(1 for reply in replies if reply.ok is not None)
                    done += 1
    finally:
        for token in tokens:
            token.undeclare()
    return answers


def hammer_metrics(port: int, stop: threading.Event) -> int:
    done = 0
    while not stop.is_set() and done < 2_000:
        request = HOSTILE_REQUESTS[done % len(HOSTILE_REQUESTS)]
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 2) as s:
            s.sendall(request)
            s.settimeout(2)
            while s.recv(65536):
                pass
        done += 1
    return done


@contextlib.contextmanager
def in_threads(*work: Callable[[threading.Event], int]) -> Iterator[list[int]]:
    """Run each ``work(stop)`` on a thread; on exit stop them and collect their counts."""
    stop = threading.Event()
    counts: list[int] = [0] * len(work)

    def run(index: int) -> None:
        counts[index] = work[index](stop)

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(len(work))]
    for thread in threads:
        thread.start()
    try:
        yield counts
    finally:
        stop.set()
        for thread in threads:
            thread.join(10)


def test_nothing_but_allowed_commands_reach_a_controller_whatever_comes_in() -> None:
    custom = dict.fromkeys(PushCustom.model_fields, True)
    custom["expand_state"] = False  # the controller sends lift or expand, not both
    arms_config = [
        {"id": "ro1", "cycle": 2, "report_ip": "127.0.0.1", "custom": custom},
        {"id": "ro2", "force_coordinate": 2, "stale_after": 0.2},
    ]
    zenoh_port = free_tcp_port()
    with RecordingController(0) as first, RecordingController(1) as second:
        controllers = {"ro1": first, "ro2": second}
        arms = [{**a, "port": controllers[str(a["id"])].port} for a in arms_config]
        config = gateway_config(arms, zenoh_port=zenoh_port)
        with GatewayThread(config, policy=FAST) as gateway, zenoh_client(zenoh_port) as peer:
            metrics_port = gateway.metrics_port
            assert metrics_port is not None
            with in_threads(
                lambda stop: hammer_zenoh(peer, list(controllers), stop),
                lambda stop: hammer_metrics(metrics_port, stop),
            ) as counts:
                deadline = time.monotonic() + HOSTILE_S
                wait_until(
                    lambda: (
                        time.monotonic() > deadline
                        and all(
                            c.connections >= 2 * len(c.BEHAVIOURS) for c in controllers.values()
                        )
                    ),
                    HOSTILE_S + 15,
                    "every hostile behaviour twice on both controllers",
                )
            assert all(counts), f"no queryable answers or no scrapes: {counts}"
            assert all(gateway.arms[a].monitor.counters.datagrams > 0 for a in controllers)
    for arm_id, controller in controllers.items():
        lines = controller.received()
        commands = [json.loads(line) for line in lines]
        assert all(isinstance(c, dict) for c in commands)
        names = {c["command"] for c in commands}
        assert names <= ALLOWED_COMMANDS, names - ALLOWED_COMMANDS
        assert names == ALLOWED_COMMANDS  # every path ran, so the check means something
        expected = gateway_config(arms, zenoh_port=zenoh_port).arm(arm_id)
        for command in commands:
            if command["command"] == "set_realtime_push":
                _assert_is_the_configured_push(command, expected.model_dump())


def _assert_is_the_configured_push(command: dict[str, Any], arm: dict[str, Any]) -> None:
    """Only what the config says (and the gateway's own UDP port) goes to the controller."""
    allowed = {"command", "cycle", "enable", "port", "ip", "force_coordinate", "custom"}
    assert set(command) <= allowed, command
    assert command["cycle"] == arm["cycle"] and command["enable"] is True
    assert ipaddress.ip_address(command["ip"]).is_loopback
    assert command.get("force_coordinate") == arm["force_coordinate"]
    assert command.get("custom", {}) == arm["custom"]


# --- the link itself, and who may open one ----------------------------------------------


@settings(max_examples=60, deadline=None)
@given(name=st.text(max_size=40).filter(lambda n: n not in ALLOWED_COMMANDS))
def test_the_link_refuses_any_other_command_before_writing(name: str) -> None:
    with RecordingController() as controller:

        async def attempt() -> None:
            link = await ControllerLink.open(
                "ro", "127.0.0.1", controller.port, connect_timeout_s=2, reply_timeout_s=1
            )
            try:
                with pytest.raises(CommandNotAllowedError):
                    await link.request({"command": name, "arm_power": 0})
                with pytest.raises(CommandNotAllowedError):
                    await link.request({"not_a_command": "get_realtime_push"})
                reply = await link.request({"command": "get_arm_software_info"})
                assert reply["state"] == "arm_software_info"
            finally:
                await link.close()

        asyncio.run(attempt())
        received = [json.loads(line)["command"] for line in controller.received()]
        assert received == ["get_arm_software_info"]


def _calls(tree: ast.AST) -> Iterator[str]:
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            yield ast.unparse(node.func)


def test_only_the_controller_link_opens_connections_in_the_gateway() -> None:
    """No second path to a controller: one module of the gateway connects anywhere."""
    openers = ("open_connection", "create_connection", "sock_connect", ".connect", "connect_ex")
    found: dict[str, set[str]] = {}
    for path in sorted(GATEWAY_SOURCES.glob("*.py")):
        calls = {c for c in _calls(ast.parse(path.read_text())) if c.endswith(openers)}
        if calls:
            found[path.name] = calls
    assert found == {"controller.py": {"asyncio.open_connection"}}, found

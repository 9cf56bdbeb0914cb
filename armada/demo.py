"""``armada demo``: simulated arms -> gateway -> Zenoh, with a live printout.

Runs the same topology as ``docker-compose.yml``, as plain processes on 127.0.0.1:
``armada sim`` (two controllers playing ``config/demo-scenario.toml``) and
``armada gateway --config config/gateway.demo.toml``; this process subscribes over
Zenoh like any user program and prints one line per arm per second.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
PRINT_INTERVAL_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        default=CONFIG_DIR / "gateway.demo.toml",
        help="gateway configuration (default: %(default)s)",
    )
    parser.add_argument(
        "--scenario",
        type=Path,
        default=CONFIG_DIR / "demo-scenario.toml",
        help="faults the simulator plays (default: %(default)s)",
    )
    parser.add_argument(
        "--seconds", type=float, default=0.0, help="stop after this long (default: until Ctrl-C)"
    )


class Board:
    """The latest link / joints / errors sample of each arm (filled from Zenoh's thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.arms: dict[str, dict[str, dict[str, Any]]] = {}

    def __call__(self, sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        body = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.arms.setdefault(parts[-2], {})[parts[-1]] = body

    def lines(self) -> list[str]:
        with self._lock:
            snapshot = {arm: dict(keys) for arm, keys in sorted(self.arms.items())}
        return [_line(arm, keys) for arm, keys in snapshot.items()]


def _line(arm: str, keys: dict[str, dict[str, Any]]) -> str:
    link = keys.get("link", {})
    joints = keys.get("joints", {})
    errors = keys.get("errors", {})
    status = keys.get("status", {}).get("status") or "-"
    positions = " ".join(f"{p:7.2f}" for p in joints.get("position_deg", []))
    temps = joints.get("temperature_c", [])
    hottest = f"{max(temps):5.1f}C" if temps else "  -  "
    faults = ", ".join(
        f"{e['source']}{e.get('joint', '')}:{e['hex']} {e['text']}"
        for e in errors.get("errors", [])
    )
    return (
        f"{arm:6} {link.get('push_state', '?'):11} {link.get('rate_hz', 0.0):6.1f}Hz "
        f"{status:10} joints[deg] {positions}  Tmax {hottest}  errors: {faults or 'none'}"
    )


def _ports(config: Path) -> tuple[int, list[int], str]:
    """(Zenoh port, arm TCP ports, metrics listen) read from the demo's gateway config."""
    document = tomllib.loads(config.read_text())
    endpoint = document["zenoh"]["listen"][0]
    arms = [int(arm["port"]) for arm in document["arms"]]
    return int(endpoint.rsplit(":", 1)[1]), arms, document["metrics"]["listen"]


def run(args: argparse.Namespace) -> int:
    import zenoh  # noqa: PLC0415 - only the demo needs it here

    zenoh_port, arm_ports, metrics = _ports(args.config)
    if arm_ports != list(range(arm_ports[0], arm_ports[0] + len(arm_ports))):
        print("armada demo: the demo config's arm ports must be consecutive", file=sys.stderr)
        return 2
    armada = [sys.executable, "-m", "armada.cli"]
    sim_cmd = [
        *armada, "sim", "--arms", str(len(arm_ports)), "--base-port", str(arm_ports[0]),
        "--model", "RM75-6F", "--sections", "all", "--scenario", str(args.scenario),
    ]  # fmt: skip
    procs = [subprocess.Popen(sim_cmd)]
    procs.append(subprocess.Popen([*armada, "gateway", "--config", str(args.config)]))
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{zenoh_port}"]))
    board = Board()
    print(f"armada demo: metrics at http://{metrics}/metrics; Ctrl-C stops", flush=True)
    try:
        with zenoh.open(conf) as session:
            session.declare_subscriber("arm/*/link", board)
            session.declare_subscriber("arm/*/errors", board)
            session.declare_subscriber("arm/*/status", board)
            session.declare_subscriber("arm/*/joints", board)
            started = time.monotonic()
            while not args.seconds or time.monotonic() - started < args.seconds:
                time.sleep(PRINT_INTERVAL_S)
                if any(p.poll() is not None for p in procs):
                    print("armada demo: a component exited", file=sys.stderr)
                    return 1
                print(f"--- t={time.monotonic() - started:5.1f}s", flush=True)
                for line in board.lines():
                    print(line, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
    return 0

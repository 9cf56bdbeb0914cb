"""``[gateway] workers = 2``: a real ``armada gateway`` supervisor and its worker processes.

    4 simulated arms (this process) --UDP--> worker w0 (a0, a2), worker w1 (a1, a3)
                                                 | Zenoh peers, connecting to
                                                 v
                              a peer in this process on 127.0.0.1: arm/*/joints
    supervisor: /metrics on 127.0.0.1 (every worker's arms, merged), restarts, stop

Everything is a real process, socket and Zenoh session on loopback, multicast scouting
off and explicit endpoints.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import signal
import socket
import subprocess
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import psutil
import pytest
import zenoh
from prometheus_client.core import Metric
from prometheus_client.parser import text_string_to_metric_families

from armada.contract import keys
from gateway.control import Collect, read_frame, write_frame
from gateway.errors import ControlChannelError
from gateway.merge import ExportedFamily, merge_families
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import free_tcp_port, listening_peer_config, require_tool
from testbed.processes import ARMADA
from testbed.waiting import wait_until

ARMS = ("a0", "a1", "a2", "a3")
#: arms i::2
BY_WORKER = {0: ("a0", "a2"), 1: ("a1", "a3")}
#: An arm streams when its last joints sample is younger than this (it pushes every 5 ms).
FRESH_S = 0.3
#: The arms' default ``stale_after``: a longer gap would have made an arm stale.
STALE_AFTER_S = 0.5


class Arrivals:
    """Arrival times of every arm's joints samples (written on Zenoh's thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.times: dict[str, list[float]] = {}

    def __call__(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_arm_key(str(sample.key_expr))
        assert parsed is not None, sample.key_expr
        now = time.monotonic()
        with self._lock:
            self.times.setdefault(parsed[0], []).append(now)

    def fresh(self, arm: str) -> bool:
        with self._lock:
            seen = self.times.get(arm, [])
            return bool(seen) and time.monotonic() - seen[-1] < FRESH_S

    def since(self, arm: str, start: float) -> list[float]:
        with self._lock:
            return [t for t in self.times.get(arm, []) if t >= start]


@dataclass
class Deployment:
    process: subprocess.Popen[bytes]
    arrivals: Arrivals
    metrics_url: str
    log: Path
    recording: Path

    def workers(self) -> dict[int, psutil.Process]:
        """The supervisor's live worker processes by index (from their command lines)."""
        found: dict[int, psutil.Process] = {}
        try:
            children = psutil.Process(self.process.pid).children()
        except psutil.NoSuchProcess:
            return found
        for child in children:
            with contextlib.suppress(psutil.Error):
                command = child.cmdline()
                if "--worker" in command and child.status() != psutil.STATUS_ZOMBIE:
                    found[int(command[command.index("--worker") + 1])] = child
        return found

    def scrape(self) -> str:
        with urllib.request.urlopen(self.metrics_url, timeout=10) as reply:
            body: bytes = reply.read()
        return body.decode()


def write_config(path: Path, tcp_ports: list[int], **gateway: object) -> Path:
    lines = ["[gateway]", 'id = "gw-workers"']
    lines += [f"{key} = {json.dumps(value)}" for key, value in gateway.items()]
    for index, port in enumerate(tcp_ports):
        lines += ["[[arms]]", f'id = "a{index}"', 'host = "127.0.0.1"', f"port = {port}"]
        lines += ["udp_port = 0"]
    path.write_text("\n".join(lines) + "\n")
    return path


def by_worker(families: dict[str, Metric], name: str) -> dict[str, float]:
    return {s.labels["worker"]: s.value for s in families[name].samples}


def _has_recording(folder: Path) -> bool:
    return any(folder.glob("raw-*.mcap"))


def _alive(process: psutil.Process) -> bool:
    try:
        return process.is_running() and process.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[Deployment]:
    zenoh_port, metrics_port = free_tcp_port(), free_tcp_port()
    recording = tmp_path / "raw"
    recording.mkdir()
    arrivals = Arrivals()
    with (
        SimulatorThread([ArmSpec(model="RM65-B")] * 4, host="127.0.0.1", base_port=0) as sim,
        zenoh.open(listening_peer_config(zenoh_port)) as session,
    ):
        subscriber = session.declare_subscriber(keys.arm_selector("joints"), arrivals)
        config = write_config(
            tmp_path / "gateway.toml", [arm.tcp_port for arm in sim.arms], workers=2
        )
        with config.open("a") as file:
            file.write(
                f'[zenoh]\nmode = "peer"\nconnect = ["tcp/127.0.0.1:{zenoh_port}"]\n'
                f'[metrics]\nlisten = "127.0.0.1:{metrics_port}"\n[recording]\ndir = "raw"\n'
            )
        log = tmp_path / "gateway.log"
        with log.open("wb") as out:
            command = [*ARMADA, "--log-level", "INFO", "gateway", "--config", str(config)]
            process = subprocess.Popen([*command, "--debug"], stderr=out)
        found = Deployment(process, arrivals, f"http://127.0.0.1:{metrics_port}/", log, recording)
        started: list[psutil.Process] = []
        try:
            wait_until(lambda: len(found.workers()) == 2, 20, "two worker processes")
            started += found.workers().values()
            yield found
        finally:
            started += found.workers().values()
            if process.poll() is None:
                process.kill()
                process.wait(5)
            for worker in started:
                with contextlib.suppress(psutil.Error):
                    worker.kill()
            subscriber.undeclare()


def test_four_arms_over_two_workers_stream_and_scrape_as_one_gateway(
    deployment: Deployment,
) -> None:
    wait_until(lambda: all(deployment.arrivals.fresh(a) for a in ARMS), 20, "every arm's joints")
    workers = deployment.workers()
    assert sorted(workers) == [0, 1]
    assert all("--debug" in w.cmdline() for w in workers.values()), "options reach the workers"
    assert psutil.Process(deployment.process.pid).num_threads() > 1

    text = deployment.scrape()
    promtool = require_tool("promtool")
    check = subprocess.run(
        [promtool, "check", "metrics"], input=text.encode(), check=False, capture_output=True
    )
    assert check.returncode == 0, check.stdout + check.stderr
    types = [line.split()[2] for line in text.splitlines() if line.startswith("# TYPE ")]
    assert len(types) == len(set(types)), "a metric family twice"
    families = {f.name: f for f in text_string_to_metric_families(text)}
    series = [
        (s.name, tuple(sorted(s.labels.items()))) for f in families.values() for s in f.samples
    ]
    assert len(series) == len(set(series)), "a series twice"
    up = {s.labels["arm"]: s.value for s in families["armada_arm_up"].samples}
    assert up == dict.fromkeys(ARMS, 1.0)
    assert [s.value for s in families["armada_gateway_workers"].samples] == [2.0]
    assert by_worker(families, "armada_gateway_worker_up") == {"0": 1.0, "1": 1.0}
    assert len(families["armada_udp_rejected"].samples) == 1  # one per process, summed

    log = deployment.log.read_text()
    assert "[w0] " in log and "[w1] " in log, "the workers' lines, tagged, in the supervisor's log"
    # the supervisor's heap is frozen once, after the first scrape every worker answered
    deployment.scrape()
    log = deployment.log.read_text()
    assert log.count("objects frozen after the first full scrape") == 1, log[-2000:]
    for index in (0, 1):  # [recording]: a subdirectory per worker
        folder = deployment.recording / f"w{index}"
        wait_until(partial(_has_recording, folder), 5, f"raw files in {folder}")

    stopped = workers[0]  # a worker that does not answer: the scrape still does, without it
    stopped.send_signal(signal.SIGSTOP)
    try:
        began = time.monotonic()
        text = deployment.scrape()
        took_s = time.monotonic() - began
    finally:
        stopped.send_signal(signal.SIGCONT)
    assert took_s < 2.5
    families = {f.name: f for f in text_string_to_metric_families(text)}
    assert {s.labels["arm"] for s in families["armada_arm_up"].samples} == set(BY_WORKER[1])
    assert by_worker(families, "armada_gateway_worker_scrape_misses") == {"0": 1.0, "1": 0.0}


def test_a_killed_worker_is_restarted_while_the_other_streams_on_and_sigterm_stops_all(
    deployment: Deployment,
) -> None:
    arrivals = deployment.arrivals
    wait_until(lambda: all(arrivals.fresh(a) for a in ARMS), 20, "every arm's joints")
    workers = deployment.workers()
    killed_at = time.monotonic()
    workers[1].kill()
    wait_until(lambda: not any(arrivals.fresh(a) for a in BY_WORKER[1]), 5, "w1's arms silent")
    wait_until(
        lambda: deployment.workers().get(1) not in (None, workers[1]), 10, "w1 started again"
    )
    wait_until(
        lambda: all(arrivals.fresh(a) for a in BY_WORKER[1]), 20, "w1's arms streaming again"
    )
    for arm in BY_WORKER[0]:  # the other worker's arms never stopped
        times = [killed_at, *arrivals.since(arm, killed_at), time.monotonic()]  # fresh at kill
        gap_s = max(b - a for a, b in itertools.pairwise(times))
        assert gap_s < STALE_AFTER_S, f"{arm}: a {gap_s:.3f} s gap while w1 restarted"
    assert deployment.workers()[0].pid == workers[0].pid
    families = {f.name: f for f in text_string_to_metric_families(deployment.scrape())}
    assert by_worker(families, "armada_gateway_worker_restarts") == {"0": 0.0, "1": 1.0}
    assert {s.labels["arm"] for s in families["armada_arm_up"].samples} == set(ARMS)

    everyone = [psutil.Process(deployment.process.pid), *deployment.workers().values()]
    began = time.monotonic()
    deployment.process.send_signal(signal.SIGTERM)
    wait_until(lambda: not any(_alive(p) for p in everyone), 2.0, "every process gone")
    assert time.monotonic() - began < 2.0
    assert deployment.process.wait(1) == 0


def test_workers_stop_by_themselves_when_their_supervisor_is_killed(
    deployment: Deployment,
) -> None:
    wait_until(lambda: all(deployment.arrivals.fresh(a) for a in ARMS), 20, "every arm's joints")
    workers = list(deployment.workers().values())
    deployment.process.kill()
    deployment.process.wait(5)
    wait_until(lambda: not any(_alive(w) for w in workers), 5, "the orphaned workers exit")


@pytest.mark.parametrize(
    ("workers", "key"),
    [(0, "gateway.workers"), (3, "gateway.workers"), ("2", "gateway.workers")],
)
def test_a_bad_workers_value_exits_2_naming_the_key(
    tmp_path: Path, workers: object, key: str
) -> None:
    config = write_config(tmp_path / "gateway.toml", [18080, 18081], workers=workers)
    for check in ([], ["--check"]):
        result = subprocess.run(
            [*ARMADA, "gateway", "--config", str(config), *check],
            check=False,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert result.returncode == 2, result.stderr
        assert f"{key}: " in result.stderr


def test_a_listen_endpoint_with_workers_exits_2_saying_what_to_do(tmp_path: Path) -> None:
    config = write_config(tmp_path / "gateway.toml", [18080, 18081], workers=2)
    with config.open("a") as file:
        file.write('[zenoh]\nlisten = ["tcp/127.0.0.1:17447"]\n')
    result = subprocess.run(
        [*ARMADA, "gateway", "--config", str(config)],
        check=False,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 2
    assert "zenoh.listen: " in result.stderr and "armada router" in result.stderr


def test_a_worker_that_cannot_start_stops_the_supervisor_with_exit_1(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        nobody = [free_tcp_port(), free_tcp_port()]  # controllers that are not there
        config = write_config(tmp_path / "gateway.toml", nobody, workers=2)
        text = config.read_text().replace("udp_port = 0", f"udp_port = {port}", 1)
        config.write_text(text + f'[metrics]\nlisten = "127.0.0.1:{free_tcp_port()}"\n')
        result = subprocess.run(
            [*ARMADA, "gateway", "--config", str(config)],
            check=False,
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert result.returncode == 1, result.stderr
    assert "[w0] " in result.stderr and f"UDP port {port}" in result.stderr
    assert "worker w0 exited with code 1 before serving" in result.stderr


def test_a_zenoh_config_file_that_listens_with_workers_exits_2(tmp_path: Path) -> None:
    (tmp_path / "zenoh.json5").write_text('{listen: {endpoints: ["tcp/127.0.0.1:17447"]}}')
    config = write_config(tmp_path / "gateway.toml", [18080, 18081], workers=2)
    with config.open("a") as file:
        file.write('[zenoh]\nconfig_file = "zenoh.json5"\n')
    result = subprocess.run(
        [*ARMADA, "gateway", "--config", str(config), "--check"],
        check=False,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 2, result.stderr
    assert "zenoh.config_file: " in result.stderr and "armada router" in result.stderr


def test_merged_families_keep_each_arm_and_sum_the_series_of_every_process() -> None:
    def exported(arm: str, rejected: float) -> list[ExportedFamily]:
        up = ("armada_arm_up", "up", "gauge", "", [("armada_arm_up", {"arm": arm}, 1.0)])
        sample = ("armada_udp_rejected_total", {"reason": "unknown_source"}, rejected)
        return [up, ("armada_udp_rejected", "dropped", "counter", "", [sample])]

    merged = {m.name: m for m in merge_families([exported("a0", 2), exported("a1", 3)])}
    assert [s.labels["arm"] for s in merged["armada_arm_up"].samples] == ["a0", "a1"]
    assert [s.value for s in merged["armada_udp_rejected"].samples] == [5]


def test_a_control_frame_cut_short_is_an_error_and_eof_between_frames_is_none() -> None:
    ours, theirs = socket.socketpair()
    with ours, theirs:
        write_frame(ours, Collect(7))
        assert read_frame(theirs) == Collect(7)
        ours.sendall(b"\x00\x00\x00\x10abc")
        ours.shutdown(socket.SHUT_WR)
        with pytest.raises(ControlChannelError):
            read_frame(theirs)
    ours, theirs = socket.socketpair()
    with ours, theirs:
        ours.close()
        assert read_frame(theirs) is None

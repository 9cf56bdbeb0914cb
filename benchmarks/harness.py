"""What every benchmark role shares: ports, Zenoh configs, child processes, readings, tables.

The roles are separate scripts in this folder, each started as its own process by the
sweep (``gateway_throughput.py``) and talking JSON lines on stdin/stdout:

    sender.py        the simulated controllers (``simulator.Simulator``), control channel,
                     and the send time of every datagram
    floor.py         the floor loop: recvfrom + orjson.loads + one put of the joints section
    gateway_run.py   the gateway itself (``gateway.app.Gateway``) on a generated config
    subscriber.py    a Zenoh peer in another process: latency and sequence gaps of joints

**End to end** is from the controller's send to the subscriber's callback. The send time
reaches the subscriber by a side channel keyed by ``(arm, seq)``, not in the datagram:
the sender records the wall-clock time of each datagram it sends, per arm, in order; the
target numbers each arm's datagrams from 1 as it reads them (the gateway's and the
floor's ``seq``, published in every payload); the subscriber records ``(arm, seq, time)``
of each sample. Datagram ``seq`` of an arm is the arm's ``seq``-th send as long as the
target read every datagram in order, which loopback UDP from one socket to one socket
keeps unless the kernel drops one: the pairing is exact for every arm whose datagrams
all reached the target (its count equals the sender's), and only those arms are counted
(``SendTimes.end_to_end``; the sweep says how many). A stamp in the datagram would
be tolerated by the gateway (unknown keys are skipped) but not carried to the
subscriber, and carrying it would add a field to every payload and work to the path
being measured.

Programs that are not roles (``armada router``, the fleet service, Prometheus and
Alertmanager, Debian's binaries) run as ``Proc`` with their output in a log file;
``Prometheus`` writes its config and rules and reads ``/api/v1/alerts``
(``fleet_latency.py``).

Readings come from ``psutil`` (CPU time of a process and its threads, RSS, machine CPU)
and, for what psutil does not show, ``/proc/net/udp`` (receive queue and drops of the
measured UDP sockets). Every Zenoh config has multicast scouting off and explicit
endpoints; every socket is on 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import json
import queue
import random
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import psutil

from armada.contract.protocol.units import PUSH_CYCLE_S
from armada.contract.protocol.wire import SetRealtimePush

if TYPE_CHECKING:
    import zenoh

HOST = "127.0.0.1"
BENCHMARKS = Path(__file__).resolve().parent
PYTHON = sys.executable
#: One datagram per arm every push cycle (cycle = 1).
PUSH_PERIOD_S = PUSH_CYCLE_S
STARTUP_TIMEOUT_S = 60.0

#: Said beside every ratio: what the floor loop does (floor.py).
FLOOR_DEFINITION = (
    "floor = one selector loop: recvfrom + orjson.loads + one Zenoh put per datagram of "
    '{"arm","ts","seq","joints":<joint_status>} with default QoS (batched, not express), '
    "the gateway's receive buffer (gateway.receiver.RECEIVE_BUFFER_BYTES) and reads per "
    "wake-up (as many as were queued last time, doubling, up to MAX_BATCH), "
    "a subscriber on arm/*/joints in another process"
)


# --- ports and Zenoh ---------------------------------------------------------------------


def free_ports(kind: int, count: int) -> list[int]:
    """``count`` distinct free ports of 127.0.0.1, below the ephemeral range.

    Below it, ephemeral sockets opened after the choice (the simulator's, Zenoh's) cannot
    take one of them.
    """
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    chosen: list[int] = []
    port = random.randrange(10000, low - 2 * count - 1000)
    while len(chosen) < count:
        port += 1
        with socket.socket(socket.AF_INET, kind) as sock:
            try:
                sock.bind((HOST, port))
            except OSError:
                continue
        chosen.append(port)
    return chosen


def tcp_endpoint(port: int) -> str:
    return f"tcp/{HOST}:{port}"


def zenoh_peer_config(*, listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Config:
    """A peer that listens and connects exactly where told; multicast scouting off."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def arm_id(index: int) -> str:
    """The id of the target's arm ``index`` (0-based: the sender's arm of that index)."""
    return f"a{index + 1}"


def arm_index(arm: str) -> int:
    """``arm_id``'s inverse."""
    return int(arm[1:]) - 1


def zenoh_client_config(router: str) -> zenoh.Config:
    """A client of the router at ``router``; multicast scouting off."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    return conf


def streaming_link(payloads: Any, arm: str, ts: float, seq: int) -> Any:
    """The ``link`` payload of an arm streaming at 200 Hz with nothing wrong, built with
    ``payloads`` (``armada.contract.payloads`` of the tree under test)."""
    return payloads.Link(
        arm=arm,
        ts=ts,
        seq=seq,
        push_state="streaming",
        controller_connected=True,
        push_target=f"{HOST}:8089",
        last_datagram_ts=ts,
        rate_hz=200.0,
        datagrams=seq,
        decode_errors=0,
        decode_errors_by_reason={},
        rejected=0,
        reassertions=0,
        reassertions_by_reason={},
        takeovers=0,
    )


def open_session(conf: zenoh.Config, timeout_s: float = STARTUP_TIMEOUT_S) -> zenoh.Session:
    """``zenoh.open``, retried until a router being started answers."""
    import zenoh

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def set_push(tcp_port: int, udp_port: int) -> None:
    """Point one simulated controller's push at ``127.0.0.1:udp_port`` (cycle 1)."""
    request = SetRealtimePush(cycle=1, port=udp_port, ip=HOST).to_wire()
    with socket.create_connection((HOST, tcp_port), timeout=5) as conn:
        conn.sendall(json.dumps(request).encode() + b"\r\n")
        reply = conn.recv(4096)
    if b'"state":true' not in reply:
        raise RuntimeError(f"set_realtime_push refused on port {tcp_port}: {reply!r}")


# --- readings ----------------------------------------------------------------------------


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (all its threads), in seconds."""
    times = psutil.Process(pid).cpu_times()
    return float(times.user + times.system)


def rss_mb(pid: int) -> float:
    return float(psutil.Process(pid).memory_info().rss) / 2**20


def machine_ticks() -> tuple[float, float]:
    """(busy, total) CPU seconds of all CPUs since boot."""
    times = psutil.cpu_times()
    idle = times.idle + getattr(times, "iowait", 0.0)
    total = float(sum(times)) - getattr(times, "guest", 0.0) - getattr(times, "guest_nice", 0.0)
    return total - idle, total


def machine_pct(before: tuple[float, float], after: tuple[float, float]) -> float:
    """Busy CPU between two readings, in % of one core (200 = both cores of two)."""
    busy, total = after[0] - before[0], after[1] - before[1]
    return busy / max(total, 1e-9) * 100 * (psutil.cpu_count() or 1)


@dataclass
class UdpQueues:
    rx_queue_bytes: int
    drops: int


def udp_queues(ports: set[int]) -> UdpQueues:
    """Summed receive queue and drop counter of the IPv4 UDP sockets bound to ``ports``."""
    rx = drops = 0
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if int(fields[1].rsplit(":", 1)[1], 16) in ports:
            rx += int(fields[4].split(":")[1], 16)
            drops += int(fields[12])
    return UdpQueues(rx, drops)


def share(part: float, whole: float) -> float:
    """``part / whole``; nan when there is no whole (nothing sent, nothing expected)."""
    return part / whole if whole else float("nan")


def lost(got: float, expected: float) -> float:
    """The share of ``expected`` that did not arrive (loss); nan when nothing was expected."""
    return 1 - share(got, expected)


def percentile(sorted_values: Sequence[float], fraction: float) -> float:
    """Nearest-rank percentile of already sorted values (nan when there are none)."""
    if not sorted_values:
        return float("nan")
    index = min(len(sorted_values) - 1, max(0, round(fraction * (len(sorted_values) - 1))))
    return sorted_values[index]


def load_average() -> tuple[float, float, float]:
    one, five, fifteen = psutil.getloadavg()
    return one, five, fifteen


# --- child processes ---------------------------------------------------------------------


class Lines:
    """Reads a child's text stream on a thread, so that the pipe never fills up."""

    def __init__(self, stream: IO[str]) -> None:
        self.queue: queue.Queue[str] = queue.Queue()
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._thread.start()

    def _run(self, stream: IO[str]) -> None:
        for line in stream:
            self.queue.put(line)

    def next(self, timeout_s: float) -> str:
        try:
            return self.queue.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(f"no line within {timeout_s} s") from None


def terminate(process: subprocess.Popen[Any], timeout_s: float = 10.0) -> None:
    """SIGTERM a child still running, wait up to ``timeout_s``, then SIGKILL it."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5.0)


class Child:
    """One role script in a process: requests on stdin, one JSON line back per request."""

    def __init__(self, name: str, command: Sequence[str], *, log: Path) -> None:
        self.name = name
        self.log_path = log
        self._log = log.open("w")
        self.process = subprocess.Popen(
            list(command),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            bufsize=1,
        )
        assert self.process.stdout is not None
        self._out = Lines(self.process.stdout)

    @classmethod
    def role(cls, script: str, *args: str, log: Path) -> Child:
        """Start ``benchmarks/<script>.py`` with this interpreter."""
        return cls(script, [PYTHON, str(BENCHMARKS / f"{script}.py"), *args], log=log)

    @property
    def pid(self) -> int:
        return self.process.pid

    def reply(self, timeout_s: float = 20.0) -> dict[str, Any]:
        """The next JSON line the child prints (other lines are skipped)."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            self.check_alive()
            try:
                line = self._out.next(min(left, 1.0))
            except TimeoutError:
                continue
            if line.startswith("{"):
                found: dict[str, Any] = json.loads(line)
                return found
        raise TimeoutError(f"{self.name}: no reply within {timeout_s} s")

    def ask(self, request: str, timeout_s: float = 20.0) -> dict[str, Any]:
        stdin = self.process.stdin
        assert stdin is not None
        stdin.write(request + "\n")
        stdin.flush()
        return self.reply(timeout_s)

    def check_alive(self) -> None:
        code = self.process.poll()
        if code is not None:
            self._log.flush()
            tail = self.log_path.read_text()[-3000:]
            raise RuntimeError(f"{self.name} exited with code {code}; stderr tail:\n{tail}")

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask nicely (``quit``, then SIGTERM), then kill."""
        process = self.process
        if process.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                assert process.stdin is not None
                process.stdin.write("quit\n")
                process.stdin.flush()
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(3.0)
        terminate(process, timeout_s)
        with contextlib.suppress(OSError, ValueError):
            if process.stdin is not None:
                process.stdin.close()
        self._log.close()


@dataclass
class SendTimes:
    """The wall-clock send time of each datagram, per arm (the sender's ``dump``)."""

    arms: list[array[float]]

    @classmethod
    def read(cls, path: Path, counts: Sequence[int]) -> SendTimes:
        arms = []
        with path.open("rb") as source:
            for count in counts:
                times = array("d")
                times.fromfile(source, count)
                arms.append(times)
        return cls(arms)

    def end_to_end(self, samples: Samples, arms_paired: set[int]) -> list[float]:
        """Sorted seconds from each sample's send to its callback, for the arms of
        ``arms_paired`` (those whose target read every datagram sent; samples whose send
        is not recorded are left out)."""
        latencies = []
        arms = self.arms
        for arm, seq, received in zip(samples.arm, samples.seq, samples.received, strict=True):
            times = arms[arm] if arm in arms_paired and 0 <= arm < len(arms) else None
            if times is not None and 0 < seq <= len(times):
                latencies.append(received - times[seq - 1])
        latencies.sort()
        return latencies


@dataclass
class Samples:
    """``(arm index, seq, callback time)`` of each joints sample (the subscriber's ``dump``)."""

    arm: array[int]
    seq: array[int]
    received: array[float]

    @classmethod
    def empty(cls) -> Samples:
        return cls(array("q"), array("q"), array("d"))

    def write(self, path: Path) -> int:
        with path.open("wb") as out:
            for column in (self.arm, self.seq, self.received):
                column.tofile(out)
        return len(self.arm)

    @classmethod
    def read(cls, path: Path, count: int) -> Samples:
        found = cls.empty()
        with path.open("rb") as source:
            for column in (found.arm, found.seq, found.received):
                column.fromfile(source, count)
        return found


def latency_summary(sorted_s: Sequence[float]) -> dict[str, float]:
    """n, p50, p99, p999 and max in ms of sorted latencies in seconds."""
    return {
        "n": len(sorted_s),
        "p50": percentile(sorted_s, 0.5) * 1e3,
        "p99": percentile(sorted_s, 0.99) * 1e3,
        "p999": percentile(sorted_s, 0.999) * 1e3,
        "max": (sorted_s[-1] if sorted_s else float("nan")) * 1e3,
    }


class Proc:
    """A child process whose stdout and stderr go to a log file (a program that is not a
    role: a router, Prometheus, the fleet service)."""

    def __init__(self, name: str, command: list[str], log: Path, cwd: Path | None = None) -> None:
        self.name = name
        self.log = log
        with log.open("wb") as out:
            self.process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=cwd)

    @property
    def pid(self) -> int:
        return self.process.pid

    def check_alive(self) -> None:
        code = self.process.poll()
        if code is not None:
            raise RuntimeError(f"{self.name} exited ({code}): {self.log.read_text()[-3000:]}")

    def wait_for_log(self, pattern: str, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not re.search(pattern, self.log.read_text(errors="replace")):
            self.check_alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name}: no {pattern!r} in its log in {timeout_s} s")
            time.sleep(0.1)

    def stop(self) -> None:
        terminate(self.process)


# --- Prometheus and Alertmanager (Debian's binaries) -------------------------------------

#: An Alertmanager that takes alerts and notifies no one.
ALERTMANAGER_YML = """\
route:
  receiver: nobody
  group_by: [arm, alertname]
receivers:
  - name: nobody
"""


def alertmanager_command(workdir: Path, port: int) -> list[str]:
    """``prometheus-alertmanager`` on ``127.0.0.1:port``, no cluster gossip."""
    config = workdir / "alertmanager.yml"
    config.write_text(ALERTMANAGER_YML)
    return [
        shutil.which("prometheus-alertmanager") or "/usr/bin/prometheus-alertmanager",
        f"--config.file={config}",
        f"--web.listen-address={HOST}:{port}",
        "--cluster.listen-address=",  # no gossip (it would listen on 0.0.0.0:9094)
        f"--storage.path={workdir / 'alertmanager-data'}",
    ]


PROMETHEUS_YML = """\
global:
  scrape_interval: {interval}s
  scrape_timeout: {timeout}s
  evaluation_interval: {interval}s
rule_files: [rules.yml]
scrape_configs:
  - job_name: armada
    static_configs:
      - targets: ["{target}"]
"""


class Prometheus(Proc):
    """A Prometheus on a free port of 127.0.0.1 scraping ``target`` (``host:port``) every
    ``interval_s``, with ``rules`` (a rules file's YAML); read through its HTTP API."""

    def __init__(self, workdir: Path, *, target: str, interval_s: float, rules: str) -> None:
        self.port = free_ports(socket.SOCK_STREAM, 1)[0]
        config = workdir / "prometheus.yml"
        config.write_text(
            PROMETHEUS_YML.format(
                interval=f"{interval_s:g}", timeout=f"{min(interval_s, 10.0):g}", target=target
            )
        )
        (workdir / "rules.yml").write_text(rules)
        command = [
            shutil.which("prometheus") or "/usr/bin/prometheus",
            f"--config.file={config}",
            f"--storage.tsdb.path={workdir / 'tsdb'}",
            f"--web.listen-address={HOST}:{self.port}",
            "--log.level=warn",
        ]
        super().__init__("prometheus", command, workdir / "prometheus.log")

    def get(self, path: str) -> Any:
        with urllib.request.urlopen(f"http://{HOST}:{self.port}{path}", timeout=5) as reply:
            return json.loads(reply.read())

    def wait_ready(self) -> None:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            self.check_alive()
            try:
                with urllib.request.urlopen(f"http://{HOST}:{self.port}/-/ready", timeout=2):
                    return
            except OSError:
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.2)

    def alerts(self) -> list[dict[str, Any]]:
        """``/api/v1/alerts``: every alert of the rules, pending or firing."""
        found: list[dict[str, Any]] = self.get("/api/v1/alerts")["data"]["alerts"]
        return found


def prometheus_time(rfc3339: str) -> float:
    """Prometheus' RFC 3339 with nanoseconds -> Unix seconds (to the microsecond)."""
    text = rfc3339.replace("Z", "+00:00")
    head, dot, rest = text.partition(".")
    if dot:
        digits = re.match(r"\d+", rest)
        assert digits is not None
        text = f"{head}.{digits.group()[:6]}{rest[digits.end() :]}"
    return datetime.fromisoformat(text).timestamp()


class Sim:
    """The sender role (``sender.py``: N simulated controllers), driven by its control channel."""

    def __init__(self, arms: int, model: str, log: Path, phases: int = 1) -> None:
        self._child = Child.role(
            "sender", "--arms", str(arms), "--model", model, "--phases", str(phases), log=log
        )
        ready = self._child.reply(STARTUP_TIMEOUT_S)
        self.tcp_ports: list[int] = list(ready["tcp_ports"])
        #: the UDP port each arm pushes from (all on ``HOST``)
        self.udp_source_ports: list[int] = list(ready["udp_source_ports"])
        self._control = socket.create_connection((HOST, int(ready["control_port"])), timeout=10)
        self._reader = self._control.makefile("rb")

    @property
    def pid(self) -> int:
        return self._child.pid

    def _request(self, request: dict[str, Any]) -> dict[str, Any]:
        self._control.sendall(json.dumps(request).encode() + b"\n")
        reply: dict[str, Any] = json.loads(self._reader.readline())
        if not reply.get("ok"):
            raise RuntimeError(f"simulator refused {request}: {reply}")
        return reply

    def sent(self) -> list[int]:
        """Datagrams sent so far, per arm (exact)."""
        return [row["datagrams_sent"] for row in self._request({"query": "arms"})["arms"]]

    def stop_push(self) -> None:
        self._request({"arm": "all", "fault": "stop_push"})

    def inject(self, arm: int | str, fault: str, **params: Any) -> None:
        """A fault through the control channel (``simulator.control``)."""
        self._request({"arm": arm, "fault": fault, **params})

    def send_times(self, path: Path) -> SendTimes:
        """Every datagram's send time so far (written to ``path`` by the sender)."""
        counts = self._child.ask(f"dump {path}", timeout_s=60)["counts"]
        return SendTimes.read(path, counts)

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            self._reader.close()
            self._control.close()
        self._child.stop()


# --- tables ------------------------------------------------------------------------------


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table; the first column left-aligned, the others right-aligned."""
    align = ["---", *["---:"] * (len(headers) - 1)]
    lines = [headers, align, *[[str(cell) for cell in row] for row in rows]]
    return "\n".join("| " + " | ".join(line) + " |" for line in lines) + "\n"


def parse_int_list(text: str) -> list[int]:
    return [int(part) for part in re.split(r"[,\s]+", text) if part]


def print_json(body: dict[str, Any]) -> None:
    """A role's reply: one JSON line on stdout."""
    print(json.dumps(body), flush=True)

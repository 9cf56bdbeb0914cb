"""N simulated arms into one gateway process: loss, CPU per datagram, latency, RSS.

For each arm count N (``--arms 1,10,50,100``) and each target (``--targets gateway,baseline``)
four processes run on 127.0.0.1, started with ``subprocess`` (no fork after a Zenoh import):

    armada sim --arms N          one process for every arm, 5 ms push; control channel on
        |  UDP                   127.0.0.1 (exact per-arm ``datagrams_sent``, ``stop_push``)
        v
    target                       ``armada gateway --config <tmp toml>`` (a Zenoh peer listening
        |  Zenoh tcp             on tcp/127.0.0.1:<free>), or the baseline loop of this file:
        v                        ``recvfrom`` + ``orjson.loads`` + one Zenoh ``put`` per datagram
    subscriber (this file)       a Zenoh peer connected to the target, subscribed to
                                 ``arm/*/joints`` (and ``arm/*/link`` for the gateway's counters)

After a warm-up the script samples, over a steady window of ``--seconds``:

* CPU of the target (and of the simulator, the subscriber and the whole machine) from
  ``/proc/<pid>/stat`` utime+stime and ``/proc/stat``; CPU microseconds per datagram =
  target CPU time in the window / datagrams the target received in the window (the
  gateway's per-arm ``datagrams`` counters from ``arm/<id>/link``, interpolated to the
  window's edges; the baseline counts its own);
* latency: the subscriber computes ``time.time() - ts`` at delivery, ``ts`` being the
  target's receive stamp in the payload (same clock). The gateway stamps ``ts`` after
  decoding, the baseline right after ``recvfrom``; time a datagram waits in the kernel
  socket buffer is not in either stamp, so the peak receive queue is reported beside it;
* RSS (``VmRSS``) of the target, kernel receive queue and drops of the target's UDP
  sockets (``/proc/net/udp``).

Then every arm's push is stopped (simulator ``stop_push``) and, once the target's counters
settle, the exact loss of the whole run is ``1 - received / sent``; subscriber-side loss
(Zenoh congestion control DROP) is counted from gaps in each arm's ``seq``.

    .venv/bin/python benchmarks/gateway_throughput.py --arms 1,10,50,100 --seconds 10

Not a test: it prints one line per case and a Markdown table (``--markdown FILE`` writes it).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import queue
import random
import re
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

_CLK_TCK = os.sysconf("SC_CLK_TCK")
_ARMADA = Path(sys.executable).with_name("armada")
_SCRIPT = Path(__file__).resolve()
_HOST = "127.0.0.1"
PUSH_PERIOD_S = 0.005
#: what the gateway asks of its UDP sockets; the baseline asks the same
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
STARTUP_TIMEOUT_S = 60.0
#: after stop_push: the gateway publishes ``link`` once a second
SETTLE_S = 2.2
TARGETS = {"zero_loss_max_arms": 50, "cpu_ratio": 3.0, "p99_ms_at_50": 2.0}


# --- /proc readings ----------------------------------------------------------------------


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads), in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def machine_ticks() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs, from /proc/stat."""
    values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = values[3] + values[4]  # idle + iowait
    total = sum(values[:8])  # guest time is already in user
    return total - idle, total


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


# --- small helpers -----------------------------------------------------------------------


def free_ports(kind: int, count: int) -> list[int]:
    """``count`` distinct free ports of 127.0.0.1, below the ephemeral range.

    Below it, the simulator's own ephemeral sockets (opened after the choice) cannot take
    one of them.
    """
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    chosen: list[int] = []
    port = random.randrange(10000, low - 2 * count - 1000)
    while len(chosen) < count:
        port += 1
        with socket.socket(socket.AF_INET, kind) as sock:
            try:
                sock.bind((_HOST, port))
            except OSError:
                continue
        chosen.append(port)
    return chosen


def percentile(sorted_values: Sequence[float], fraction: float) -> float:
    if not sorted_values:
        return float("nan")
    index = min(len(sorted_values) - 1, max(0, round(fraction * (len(sorted_values) - 1))))
    return sorted_values[index]


class Lines:
    """Reads a child's text stream on a thread, so the pipe never fills up."""

    def __init__(self, stream: IO[str], *, keep: int = 200) -> None:
        self.queue: queue.Queue[str] = queue.Queue()
        self.tail: list[str] = []
        self._keep = keep
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._thread.start()

    def _run(self, stream: IO[str]) -> None:
        for line in stream:
            self.queue.put(line)
            self.tail = [*self.tail[-self._keep :], line]

    def next(self, timeout_s: float) -> str:
        try:
            return self.queue.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(f"no line within {timeout_s} s") from None

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            found = re.search(pattern, self.next(left))
            if found:
                return found
        raise TimeoutError(f"no line matching {pattern!r} within {timeout_s} s")


class Child:
    """One started process: JSON requests on stdin, one JSON line back on stdout."""

    def __init__(self, name: str, command: list[str], *, log: Path) -> None:
        self.name = name
        self.log_path = log
        self._log = log.open("w")
        self.process = subprocess.Popen(
            command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            bufsize=1,
        )
        assert self.process.stdout is not None
        self.out = Lines(self.process.stdout)

    @property
    def pid(self) -> int:
        return self.process.pid

    def ask(self, request: str, timeout_s: float = 20.0) -> dict[str, Any]:
        stdin = self.process.stdin
        assert stdin is not None
        stdin.write(request + "\n")
        stdin.flush()
        while True:
            line = self.out.next(timeout_s)
            if line.startswith("{"):
                reply: dict[str, Any] = json.loads(line)
                return reply

    def check_alive(self) -> None:
        code = self.process.poll()
        if code is not None:
            tail = self.log_path.read_text()[-3000:]
            raise RuntimeError(f"{self.name} exited with code {code}; stderr tail:\n{tail}")

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask nicely (``quit`` / SIGTERM), then kill."""
        process = self.process
        if process.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                assert process.stdin is not None
                process.stdin.write("quit\n")
                process.stdin.flush()
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(2.0)
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(5.0)
        with contextlib.suppress(OSError, ValueError):
            if process.stdin is not None:
                process.stdin.close()
        self._log.close()


# --- the simulator -----------------------------------------------------------------------


class Sim:
    """``armada sim`` in a subprocess, driven through its control channel."""

    def __init__(self, arms: int, model: str, log: Path) -> None:
        command = [str(_ARMADA), "--log-level", "WARNING", "sim", "--arms", str(arms)]
        command += ["--host", _HOST, "--base-port", "0", "--control-port", "0", "--model", model]
        self._log = log.open("w")
        self.process = subprocess.Popen(
            command, stdout=self._log, stderr=subprocess.PIPE, text=True, bufsize=1
        )
        assert self.process.stderr is not None
        self.err = Lines(self.process.stderr)
        ports = self.err.wait_for(r"tcp ports ([\d,]+)", STARTUP_TIMEOUT_S)
        self.tcp_ports = [int(p) for p in ports.group(1).split(",")]
        control = self.err.wait_for(r"control channel on 127\.0\.0\.1:(\d+)", 10.0)
        self._control = socket.create_connection((_HOST, int(control.group(1))), timeout=10)
        self._reader = self._control.makefile("rb")

    @property
    def pid(self) -> int:
        return self.process.pid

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

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            self._reader.close()
            self._control.close()
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)
        self._log.close()


# --- role: subscriber --------------------------------------------------------------------


def zenoh_config(*, listen: str | None = None, connect: str | None = None) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return conf


@dataclass
class ArmSeen:
    count: int = 0
    window_count: int = 0
    first_seq: int = 0
    last_seq: int = 0
    link: list[tuple[float, int]] = field(default_factory=list)


def interpolate(samples: Sequence[tuple[float, int]], at: float) -> float:
    """The counter value at time ``at``, linear between (or beyond) the nearest samples."""
    if not samples:
        return 0.0
    if len(samples) == 1:
        return float(samples[0][1])
    pairs = list(itertools.pairwise(samples))
    (t0, v0), (t1, v1) = next(
        (pair for pair in pairs if pair[1][0] >= at), pairs[-1]
    )  # the first pair ending after ``at``, else the last pair
    if t1 == t0:
        return float(v1)
    return v0 + (v1 - v0) * (at - t0) / (t1 - t0)


class Subscription:
    """State of the subscriber role; callbacks run on Zenoh's threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.arms: dict[str, ArmSeen] = {}
        self.latency_s: list[float] = []

    def on_joints(self, sample: Any) -> None:
        now = time.time()
        import orjson

        body = orjson.loads(sample.payload.to_bytes())
        seq = body["seq"]
        with self.lock:
            self.latency_s.append(now - body["ts"])
            seen = self.arms.get(body["arm"])
            if seen is None:
                seen = self.arms[body["arm"]] = ArmSeen(first_seq=seq)
            seen.count += 1
            seen.window_count += 1
            seen.first_seq = min(seen.first_seq, seq)
            seen.last_seq = max(seen.last_seq, seq)

    def on_link(self, sample: Any) -> None:
        import orjson

        body = orjson.loads(sample.payload.to_bytes())
        with self.lock:
            seen = self.arms.setdefault(body["arm"], ArmSeen())
            seen.link.append((body["ts"], body["datagrams"]))

    def handle(self, words: list[str]) -> dict[str, Any]:
        with self.lock:
            if words[0] == "counts":
                return {"arms": sum(1 for a in self.arms.values() if a.count)}
            if words[0] == "mark":
                self.latency_s = []
                for seen in self.arms.values():
                    seen.window_count = 0
                return {"ok": True}
            if words[0] == "report":
                return self._report(float(words[1]), float(words[2]))
        return {"error": f"unknown command {words}"}

    def _report(self, t0: float, t1: float) -> dict[str, Any]:
        latency = sorted(self.latency_s)
        arms = self.arms.values()
        return {
            "window_samples": sum(a.window_count for a in arms),
            "latency_ms": {
                "n": len(latency),
                "p50": percentile(latency, 0.5) * 1e3,
                "p99": percentile(latency, 0.99) * 1e3,
                "p999": percentile(latency, 0.999) * 1e3,
                "max": (latency[-1] if latency else float("nan")) * 1e3,
            },
            "samples": sum(a.count for a in arms),
            "seq_span": sum(a.last_seq - a.first_seq + 1 for a in arms if a.count),
            "link_window": sum(
                interpolate(a.link, t1) - interpolate(a.link, t0) for a in arms if a.link
            ),
            "link_at_t1": sum(interpolate(a.link, t1) for a in arms if a.link),
            "link_total": sum(a.link[-1][1] for a in arms if a.link),
        }


def subscriber_main(connect: str) -> int:
    import zenoh

    state = Subscription()
    session = zenoh.open(zenoh_config(connect=connect))
    try:
        joints = session.declare_subscriber("arm/*/joints", state.on_joints)
        link = session.declare_subscriber("arm/*/link", state.on_link)
        print(json.dumps({"ready": True}), flush=True)
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "quit":
                break
            print(json.dumps(state.handle(words)), flush=True)
        joints.undeclare()
        link.undeclare()
    finally:
        session.close()
    return 0


# --- role: baseline ----------------------------------------------------------------------


def set_push(tcp_port: int, udp_port: int) -> None:
    """Point one simulated controller's push at ``127.0.0.1:udp_port`` (5 ms)."""
    request = {
        "command": "set_realtime_push",
        "cycle": 1,
        "enable": True,
        "port": udp_port,
        "ip": _HOST,
    }
    with socket.create_connection((_HOST, tcp_port), timeout=5) as conn:
        conn.sendall(json.dumps(request).encode() + b"\r\n")
        reply = conn.recv(4096)
    if b'"state":true' not in reply:
        raise RuntimeError(f"set_realtime_push refused on port {tcp_port}: {reply!r}")


def baseline_main(listen: str, tcp_ports: list[int], udp_ports: list[int]) -> int:
    """The least a gateway must do: recvfrom, orjson.loads, one put with a receive stamp."""
    import orjson
    import zenoh

    session = zenoh.open(zenoh_config(listen=listen))
    selector = selectors.DefaultSelector()
    sockets: list[socket.socket] = []
    publishers: list[Any] = []
    seqs = [0] * len(udp_ports)
    try:
        for index, port in enumerate(udp_ports):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sockets.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.bind((_HOST, port))
            sock.setblocking(False)
            publisher = session.declare_publisher(
                f"arm/a{index + 1}/joints",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
                express=True,
            )
            publishers.append(publisher)
            selector.register(sock, selectors.EVENT_READ, (index, f"a{index + 1}", publisher, sock))
        selector.register(sys.stdin, selectors.EVENT_READ, None)
        for tcp_port, udp_port in zip(tcp_ports, udp_ports, strict=True):
            set_push(tcp_port, udp_port)
        print(json.dumps({"ready": True}), flush=True)
        loads, dumps, now = orjson.loads, orjson.dumps, time.time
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
                        print(json.dumps({"received": sum(seqs)}), flush=True)
                    continue
                index, arm, publisher, sock = key.data
                while True:
                    try:
                        data, _addr = sock.recvfrom(65536)
                    except BlockingIOError:
                        break
                    ts = now()
                    raw = loads(data)
                    seqs[index] += 1
                    body = {"arm": arm, "ts": ts, "seq": seqs[index], "joints": raw["joint_status"]}
                    publisher.put(dumps(body))
    finally:
        for publisher in publishers:
            publisher.undeclare()
        for sock in sockets:
            sock.close()
        session.close()


# --- one case ----------------------------------------------------------------------------


def gateway_toml(
    tcp_ports: list[int], udp_ports: list[int], zenoh_port: int, *, express: bool
) -> str:
    lines = [
        "[gateway]",
        'id = "bench"',
        "[zenoh]",
        'mode = "peer"',
        f'listen = ["tcp/{_HOST}:{zenoh_port}"]',
        f"express = {'true' if express else 'false'}",
        "[metrics]",
        f'listen = "{_HOST}:0"',
    ]
    for index, (tcp_port, udp_port) in enumerate(zip(tcp_ports, udp_ports, strict=True)):
        lines += [
            "[[arms]]",
            f'id = "a{index + 1}"',
            f'host = "{_HOST}"',
            f"port = {tcp_port}",
            f"udp_port = {udp_port}",
        ]
    return "\n".join(lines) + "\n"


@dataclass
class Snapshot:
    wall: float
    sent: int
    cpu_target_s: float
    cpu_sim_s: float
    cpu_sub_s: float
    machine: tuple[int, int]
    udp: UdpQueues
    received: int | None  # baseline only: its own counter


@dataclass
class Result:
    target: str
    arms: int
    window_s: float
    sent: int
    received: int
    kernel_drops: int
    sub_samples: int
    sub_expected: int
    window_datagrams: float
    cpu_us: float
    cpu_target_pct: float
    cpu_sim_pct: float
    cpu_sub_pct: float
    machine_pct: float
    window_sub_samples: int
    window_sent: int
    backlog_end: float
    drain_s: float
    p50_ms: float
    p99_ms: float
    max_ms: float
    rss_mb: float
    rx_queue_peak_kb: float

    @property
    def loss(self) -> float:
        return 1 - self.received / self.sent if self.sent else float("nan")

    @property
    def sub_loss(self) -> float:
        return 1 - self.sub_samples / self.sub_expected if self.sub_expected else float("nan")

    @property
    def other_pct(self) -> float:
        """CPU used by processes outside this benchmark (a shared machine), % of a core."""
        return self.machine_pct - self.cpu_target_pct - self.cpu_sim_pct - self.cpu_sub_pct

    @property
    def window_sub_loss(self) -> float:
        if not self.window_datagrams:
            return float("nan")
        return 1 - self.window_sub_samples / self.window_datagrams

    @property
    def keep_up(self) -> float:
        """Datagrams processed / datagrams sent in the window (< 1: falling behind)."""
        return self.window_datagrams / self.window_sent if self.window_sent else float("nan")

    @property
    def queue_wait_ms(self) -> float:
        """Wait in the kernel queue at the window's end: backlog / arrival rate."""
        return self.backlog_end / (self.arms / PUSH_PERIOD_S) * 1e3

    def line(self) -> str:
        return (
            f"{self.target:8s} arms {self.arms:3d}  sent {self.sent:7d} recv {self.received:7d} "
            f"loss {self.loss:7.3%} (kernel drops {self.kernel_drops})  "
            f"sub loss {self.sub_loss:7.3%} (window {self.window_sub_loss:7.3%})  "
            f"CPU {self.cpu_us:6.1f} us/dgram "
            f"({self.cpu_target_pct:5.1f}% core)  p50 {self.p50_ms:6.2f} ms p99 "
            f"{self.p99_ms:7.2f} ms max {self.max_ms:7.1f} ms  RSS {self.rss_mb:5.1f} MB  "
            f"rxq peak {self.rx_queue_peak_kb:7.0f} KB  keep-up {self.keep_up:6.1%} "
            f"backlog {self.backlog_end:7.0f} (~{self.queue_wait_ms:6.0f} ms, drained in "
            f"{self.drain_s:4.1f} s)  sim {self.cpu_sim_pct:5.1f}%  "
            f"sub {self.cpu_sub_pct:5.1f}%  machine {self.machine_pct:5.1f}% "
            f"(other {self.other_pct:5.1f}%)"
        )


class Case:
    """One target fed by N simulated arms; every process it starts is stopped by ``close``."""

    def __init__(self, target: str, arms: int, args: argparse.Namespace, workdir: Path) -> None:
        self.target = target
        self.arms = arms
        self.args = args
        self.workdir = workdir
        self.sim: Sim | None = None
        self.children: list[Child] = []
        self.udp_ports = free_ports(socket.SOCK_DGRAM, arms)
        self.zenoh_port = free_ports(socket.SOCK_STREAM, 1)[0]

    def _log(self, name: str) -> Path:
        return self.workdir / f"{self.target}-{self.arms}-{name}.log"

    def start(self) -> None:
        self.sim = Sim(self.arms, self.args.model, self._log("sim"))
        if self.target.startswith("gateway"):
            config = self.workdir / f"{self.target}-{self.arms}.toml"
            express = self.target == "gateway-express"
            config.write_text(
                gateway_toml(self.sim.tcp_ports, self.udp_ports, self.zenoh_port, express=express)
            )
            command = [str(_ARMADA), "--log-level", "INFO", "gateway", "--config", str(config)]
        else:
            command = [sys.executable, str(_SCRIPT), "_baseline", f"tcp/{_HOST}:{self.zenoh_port}"]
            command += [",".join(map(str, self.sim.tcp_ports)), ",".join(map(str, self.udp_ports))]
        self.children.append(Child(self.target, command, log=self._log("target")))
        if self.target == "baseline":
            self.target_child.out.wait_for(r'"ready"', STARTUP_TIMEOUT_S)
        subscriber = [sys.executable, str(_SCRIPT), "_subscriber", f"tcp/{_HOST}:{self.zenoh_port}"]
        self.children.append(Child("subscriber", subscriber, log=self._log("subscriber")))
        self.subscriber.out.wait_for(r'"ready"', STARTUP_TIMEOUT_S)
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while self.subscriber.ask("counts")["arms"] < self.arms:
            for child in self.children:
                child.check_alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.target}: not every arm reached the subscriber")
            time.sleep(0.2)

    @property
    def target_child(self) -> Child:
        return self.children[0]

    @property
    def subscriber(self) -> Child:
        return self.children[1]

    def snapshot(self) -> Snapshot:
        assert self.sim is not None
        sent = sum(self.sim.sent())
        wall = time.time()
        received = None
        if self.target == "baseline":
            received = int(self.target_child.ask("counts")["received"])
        return Snapshot(
            wall=wall,
            sent=sent,
            cpu_target_s=cpu_seconds(self.target_child.pid),
            cpu_sim_s=cpu_seconds(self.sim.pid),
            cpu_sub_s=cpu_seconds(self.subscriber.pid),
            machine=machine_ticks(),
            udp=udp_queues(set(self.udp_ports)),
            received=received,
        )

    def measure(self) -> Result:
        assert self.sim is not None
        time.sleep(self.args.warmup)
        ports = set(self.udp_ports)
        before = self.snapshot()
        self.subscriber.ask("mark")
        rx_peak = 0
        rss_peak = 0.0
        end = time.monotonic() + self.args.seconds
        while time.monotonic() < end:
            time.sleep(0.25)
            rx_peak = max(rx_peak, udp_queues(ports).rx_queue_bytes)
            rss_peak = max(rss_peak, rss_mb(self.target_child.pid))
        after = self.snapshot()
        window = self.subscriber.ask(f"report {before.wall} {after.wall}")
        self.sim.stop_push()
        stopped = time.monotonic()
        drain_deadline = stopped + self.args.drain_timeout
        while udp_queues(ports).rx_queue_bytes and time.monotonic() < drain_deadline:
            time.sleep(0.05)
        drain_s = time.monotonic() - stopped
        time.sleep(SETTLE_S)
        sent_total = sum(self.sim.sent())
        final = self.subscriber.ask(f"report {before.wall} {after.wall}")
        if self.target == "baseline":
            assert before.received is not None and after.received is not None
            received_total = int(self.target_child.ask("counts")["received"])
            window_datagrams = float(after.received - before.received)
            processed_at_t1 = float(after.received)
        else:
            received_total = int(final["link_total"])
            window_datagrams = float(window["link_window"])
            processed_at_t1 = float(window["link_at_t1"])
        for child in self.children:
            child.check_alive()
        wall_s = after.wall - before.wall
        busy = after.machine[0] - before.machine[0]
        total = after.machine[1] - before.machine[1]
        cpu_target = after.cpu_target_s - before.cpu_target_s
        latency = window["latency_ms"]
        return Result(
            target=self.target,
            arms=self.arms,
            window_s=wall_s,
            sent=sent_total,
            received=received_total,
            kernel_drops=udp_queues(ports).drops,
            sub_samples=int(final["samples"]),
            sub_expected=int(final["seq_span"]),
            window_datagrams=window_datagrams,
            cpu_us=cpu_target / max(window_datagrams, 1.0) * 1e6,
            cpu_target_pct=cpu_target / wall_s * 100,
            cpu_sim_pct=(after.cpu_sim_s - before.cpu_sim_s) / wall_s * 100,
            cpu_sub_pct=(after.cpu_sub_s - before.cpu_sub_s) / wall_s * 100,
            machine_pct=busy / max(total, 1) * 100 * (os.cpu_count() or 1),
            window_sub_samples=int(window["window_samples"]),
            window_sent=after.sent - before.sent,
            backlog_end=max(0.0, after.sent - processed_at_t1),
            drain_s=drain_s,
            p50_ms=latency["p50"],
            p99_ms=latency["p99"],
            max_ms=latency["max"],
            rss_mb=max(rss_peak, rss_mb(self.target_child.pid)),
            rx_queue_peak_kb=rx_peak / 1024,
        )

    def close(self) -> None:
        for child in reversed(self.children):
            child.stop()
        if self.sim is not None:
            self.sim.stop()


@contextlib.contextmanager
def running(case: Case) -> Iterator[Case]:
    try:
        case.start()
        yield case
    finally:
        case.close()


# --- the report --------------------------------------------------------------------------


def markdown(results: list[Result], args: argparse.Namespace) -> str:
    head = (
        "| target | arms | sent | loss | kernel drops | subscriber loss | CPU µs/datagram "
        "| target CPU (% of a core) | keep-up | queue wait at end ms | p50 ms | p99 ms "
        "| max ms | RSS MB | peak rx queue KB | sim CPU % | subscriber CPU % "
        "| machine CPU % (of 200) |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    rows = [
        f"| {r.target} | {r.arms} | {r.sent} | {r.loss:.3%} | {r.kernel_drops} "
        f"| {r.sub_loss:.3%} | {r.cpu_us:.1f} | {r.cpu_target_pct:.0f} | {r.keep_up:.1%} "
        f"| {r.queue_wait_ms:.0f} | {r.p50_ms:.2f} "
        f"| {r.p99_ms:.2f} | {r.max_ms:.1f} | {r.rss_mb:.0f} | {r.rx_queue_peak_kb:.0f} "
        f"| {r.cpu_sim_pct:.0f} | {r.cpu_sub_pct:.0f} | {r.machine_pct:.0f} |"
        for r in results
    ]
    ratios = []
    by_key = {(r.target, r.arms): r for r in results}
    for arms in sorted({r.arms for r in results}):
        gateway, baseline = by_key.get(("gateway", arms)), by_key.get(("baseline", arms))
        if gateway and baseline:
            ratios.append(
                f"| {arms} | {gateway.cpu_us:.1f} | {baseline.cpu_us:.1f} "
                f"| {gateway.cpu_us / baseline.cpu_us:.2f}x |"
            )
    text = head + "\n".join(rows) + "\n"
    if ratios:
        text += (
            "\n| arms | gateway µs/datagram | baseline µs/datagram | ratio |\n"
            "|---:|---:|---:|---:|\n" + "\n".join(ratios) + "\n"
        )
    text += (
        f"\nwindow {args.seconds:g} s after {args.warmup:g} s warm-up; model {args.model}; "
        f"{os.cpu_count()} CPUs; Python {sys.version.split()[0]}\n"
    )
    return text


def parse_arms(text: str) -> list[int]:
    return [int(part) for part in text.split(",") if part.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["_subscriber"]:
        return subscriber_main(argv[1])
    if argv[:1] == ["_baseline"]:
        return baseline_main(argv[1], parse_arms(argv[2]), parse_arms(argv[3]))
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--arms", type=parse_arms, default=[1, 10, 50, 100], metavar="N,N,...")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured window")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before the window")
    parser.add_argument(
        "--targets",
        default="gateway,baseline",
        help="comma-separated: gateway (default config: Zenoh batches telemetry), "
        "gateway-express ([zenoh] express = true), baseline",
    )
    parser.add_argument("--model", default="RM75-6F", help="simulated arm model")
    parser.add_argument(
        "--drain-timeout",
        type=float,
        default=30.0,
        help="after the push stops, wait at most this long for the socket queues to empty",
    )
    parser.add_argument("--markdown", type=Path, metavar="FILE", help="also write the table")
    parser.add_argument("--keep-logs", action="store_true", help="keep the per-process logs")
    args = parser.parse_args(argv)
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    results: list[Result] = []
    workdir = Path(tempfile.mkdtemp(prefix="armada-bench-"))
    try:
        for arms in args.arms:
            for target in targets:
                with running(Case(target, arms, args, workdir)) as case:
                    result = case.measure()
                results.append(result)
                print(result.line(), flush=True)
    finally:
        if args.keep_logs:
            print(f"logs in {workdir}", file=sys.stderr)
        else:
            for path in workdir.iterdir():
                path.unlink()
            workdir.rmdir()
    table = markdown(results, args)
    print()
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())

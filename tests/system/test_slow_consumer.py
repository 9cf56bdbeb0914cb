"""Issue 19 item 1: a consumer that reads one arm's events slowly delays no other arm's.

Everything is a real process on 127.0.0.1: ``armada router --config config/zenoh/router.json5``
(the router as shipped) or the gateway listening as a Zenoh peer; ``armada gateway`` fed by a
UDP sender in this process (arm ``bad``'s errors change with every datagram, about 2,000 a
second; arm ``good`` streams at 200 Hz with no error); a slow consumer, a Zenoh session in a
child process that subscribes to ``arm/bad/errors`` and sleeps 0.2 s in its callback; a
healthy subscriber in this process that times arm ``good``'s ``link`` (published once a
second, its ``ts`` the gateway's wall clock when it put it); and ``armada fleet``, which must
still see every errors transition of every arm.
"""

from __future__ import annotations

import itertools
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
import pytest
import zenoh

from armada.contract import keys
from testbed.configs import toml_text
from testbed.fleet import FAST_RULES, AlarmWatcher, alarm_watcher, client_conf, open_client
from testbed.gateway import free_tcp_port
from testbed.paths import DATA, REPO
from testbed.processes import START_TIMEOUT_S, ArmadaProcess, wait_for_line
from testbed.stack import FleetProcess, GatewayProcess, metric, metric_sum

pytestmark = pytest.mark.slow

#: The slow consumer's pause per sample (the issue's figure).
SLOW_CALLBACK_S = 0.2
#: The bound the issue sets: no other arm's events delayed by more than this.
MAX_DELAY_S = 1.0
#: How long the slow consumer is watched while arm bad's errors churn (the stall it
#: caused came within about 2 s and lasted 5 s).
WATCH_S = 12.0
#: Datagrams of arm bad per 5 ms tick (about 2,000 a second, each with a new error code).
BAD_PER_TICK = 10
TICK_S = 0.005
#: The rest of arm bad's error list: makes each errors sample a few kB, so that what the
#: slow consumer does not read fills the buffers between it and the gateway within seconds.
BAD_STEADY_CODES = list(range(0x5001, 0x5001 + 31))  # the protocol allows 32

SLOW_CONSUMER = """
import json, sys, threading, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", json.dumps(sys.argv[2]))
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("listen/endpoints", "[]")
for _ in range(100):
    try:
        session = zenoh.open(conf)
        break
    except zenoh.ZError:
        time.sleep(0.1)
first = threading.Event()
def slow(sample):
    if not first.is_set():
        first.set()
        print("receiving", flush=True)
    time.sleep(float(sys.argv[4]))
sub = session.declare_subscriber(sys.argv[3], slow)
print("ready", flush=True)
threading.Event().wait()
"""


def _datagram(codes: list[int]) -> bytes:
    doc: dict[str, Any] = json.loads((DATA / "current-6dof-faults.json").read_text())
    doc["err"] = codes
    doc["arm_current_status"] = "idle"
    doc["joint_status"]["joint_err_code"] = [0] * 6
    doc["lift_state"]["err_flag"] = 0
    doc.pop("hand", None)
    return orjson.dumps(doc)


class UdpArms:
    """Sends arm bad's churning datagrams and arm good's steady ones, on a thread.

    ``good_codes`` may be changed while it runs (arm good's error list, e.g. to raise and
    clear an alarm); ``bad_churn`` False makes arm bad steady at ``bad_final``. ``cycle``:
    arm bad's changing code goes round that many values instead of being new every time
    (its list still changes with every datagram, but the fleet gets a bounded set of alarms).
    """

    def __init__(self, ports: dict[str, int], *, cycle: int | None = None) -> None:
        self._ports = ports
        self._cycle = cycle
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self.good_codes: list[int] = []
        self.bad_churn = True
        self.bad_final: list[int] = []
        self.bad_sent = 0
        self._thread = threading.Thread(target=self._run, name="udp-arms", daemon=True)

    def __enter__(self) -> UdpArms:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close()

    def _run(self) -> None:
        bad = ("127.0.0.1", self._ports["bad"])
        good = ("127.0.0.1", self._ports["good"])
        codes = (
            itertools.count(0x1001)
            if self._cycle is None
            else itertools.cycle(range(0x1001, 0x1001 + self._cycle))
        )
        next_tick = time.monotonic()
        while not self._stop.is_set():
            if self.bad_churn:
                for _ in range(BAD_PER_TICK):
                    code = next(codes)
                    self._sock.sendto(_datagram([code, *BAD_STEADY_CODES]), bad)
                    self.bad_sent += 1
            else:
                self._sock.sendto(_datagram(self.bad_final), bad)
            self._sock.sendto(_datagram(self.good_codes), good)
            next_tick += TICK_S
            time.sleep(max(0.0, next_tick - time.monotonic()))


class LinkTimes:
    """Arrival time and publish time (``ts``) of arm good's ``link`` samples."""

    def __init__(self, session: zenoh.Session, arm: str = "good") -> None:
        self._lock = threading.Lock()
        self.samples: list[tuple[float, float]] = []
        self._sub = session.declare_subscriber(keys.arm_key(arm, "link"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.time()
        ts = float(orjson.loads(sample.payload.to_bytes())["ts"])
        with self._lock:
            self.samples.append((now, ts))

    def between(self, start: float, end: float) -> list[tuple[float, float]]:
        with self._lock:
            return [(t, ts) for t, ts in self.samples if start <= t <= end]

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class Figures:
    max_gap_s: float
    max_delay_s: float
    samples: int


def _figures(links: LinkTimes, start: float, end: float) -> Figures:
    seen = links.between(start, end)
    edges = [start, *(t for t, _ in seen), end]
    gap = max(b - a for a, b in itertools.pairwise(edges))
    delay = max((t - ts for t, ts in seen), default=float("inf"))
    return Figures(max_gap_s=gap, max_delay_s=delay, samples=len(seen))


class SlowConsumer:
    """The child process that reads ``selector`` slowly."""

    def __init__(self, endpoint: str, selector: str, *, mode: str = "client") -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SLOW_CONSUMER, endpoint, mode, selector, str(SLOW_CALLBACK_S)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "ready"

    def wait_receiving(self) -> None:
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "receiving"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(5)


@contextmanager
def slow_consumer(endpoint: str, selector: str, *, mode: str = "client") -> Iterator[SlowConsumer]:
    consumer = SlowConsumer(endpoint, selector, mode=mode)
    try:
        yield consumer
    finally:
        consumer.kill()


def _arms() -> list[dict[str, Any]]:
    """Two arms whose controllers are down: the gateway takes their datagrams all the same."""
    return [{"id": arm, "port": free_tcp_port()} for arm in ("bad", "good")]


class ShippedRouter(ArmadaProcess):
    """``armada router`` with the shipped config, narrowed to loopback by ``--listen``."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        config = REPO / "config" / "zenoh" / "router.json5"
        super().__init__(["router", "--config", str(config), "--listen", self.endpoint])
        wait_for_line(self, "listening on", START_TIMEOUT_S, stdout=True)


@contextmanager
def shipped_router() -> Iterator[ShippedRouter]:
    router = ShippedRouter()
    try:
        yield router
    finally:
        router.kill()


class PeerGateway(GatewayProcess):
    """``armada gateway`` listening as a Zenoh peer on ``tcp/127.0.0.1:<port>``."""

    def __init__(self, tmp: Path, *, arms: list[dict[str, Any]]) -> None:
        self.metrics_port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        raw = {
            "gateway": {"id": "gw-peer"},
            "zenoh": {"mode": "peer", "listen": [self.endpoint]},
            "metrics": {"listen": f"127.0.0.1:{self.metrics_port}"},
            "arms": [{"host": "127.0.0.1", "udp_port": 0, **arm} for arm in arms],
        }
        self.config = tmp / "peer.toml"
        self.config.write_text(toml_text(raw))
        ArmadaProcess.__init__(self, ["gateway", "--config", str(self.config)])


def _measure(endpoint: str, ports: dict[str, int], *, mode: str, selector: str) -> Figures:
    with consumer_session(endpoint, mode) as session:
        links = LinkTimes(session)
        with UdpArms(ports), slow_consumer(endpoint, selector, mode=mode) as c:
            c.wait_receiving()
            start = time.time()
            time.sleep(WATCH_S)
            end = time.time()
            assert c.alive(), "the slow consumer died"
        links.close()
    return _figures(links, start, end)


@contextmanager
def consumer_session(endpoint: str, mode: str) -> Iterator[zenoh.Session]:
    """A healthy subscriber's session: a client of the router, or a peer of the gateway."""
    if mode == "client":
        session = open_client(endpoint)
    else:
        session = zenoh.open(client_conf(endpoint, mode=mode))
    try:
        yield session
    finally:
        session.close()


def _assert_no_stall(figures: Figures) -> None:
    # The stall shows as delay (publish to arrival) or a gap; the count only says the key
    # streamed (the gateway's once-a-second loop itself slips on a loaded machine).
    assert figures.samples >= WATCH_S / 2, figures
    assert figures.max_delay_s <= MAX_DELAY_S, f"good's link delayed: {figures}"
    assert figures.max_gap_s <= 1.0 + MAX_DELAY_S, f"good's link stalled: {figures}"


def test_a_slow_consumer_through_the_shipped_router_delays_no_other_arm(tmp_path: Path) -> None:
    with shipped_router() as router:
        gateway = GatewayProcess(tmp_path, router=router.endpoint, arms=_arms())
        try:
            gateway.wait_ready()
            figures = _measure(
                router.endpoint,
                gateway.udp_ports,
                mode="client",
                selector=keys.arm_key("bad", "errors"),
            )
        finally:
            gateway.kill()
    print(f"router: {figures}")
    _assert_no_stall(figures)


def test_a_slow_consumer_of_every_arm_s_errors_at_a_peer_gateway_delays_no_other_key(
    tmp_path: Path,
) -> None:
    """The gateway a Zenoh peer, the consumers connected to it: the slow one reads every
    arm's errors, so arm good's errors puts meet its full queue too, and (on the arm's one
    sender thread) would hold up good's link, which the slow consumer does not read."""
    gateway = PeerGateway(tmp_path, arms=_arms())
    try:
        gateway.wait_ready()
        figures = _measure(
            gateway.endpoint, gateway.udp_ports, mode="peer", selector=keys.arm_selector("errors")
        )
    finally:
        gateway.kill()
    print(f"peer: {figures}")
    _assert_no_stall(figures)


def test_every_shipped_zenoh_config_bounds_a_block_wait_to_half_a_second() -> None:
    # spelled out, not imported: the test names Zenoh's key, whatever our code calls it
    BLOCK_WAIT_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"  # noqa: N806
    shipped = sorted((REPO / "config" / "zenoh").glob("*.json5"))
    assert shipped
    for path in shipped:
        wait = json.loads(zenoh.Config.from_file(str(path)).get_json(BLOCK_WAIT_KEY))
        assert wait == 500_000, f"{path.name}: wait_before_close {wait} us"


#: Payload of the BLOCK publisher below: a few kB, as an alarm event with a long text.
BLOCK_PAYLOAD = b"x" * 2500


def _block_puts(session: zenoh.Session, key: str, stop: threading.Event) -> None:
    publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    while not stop.is_set():
        publisher.put(BLOCK_PAYLOAD)
        time.sleep(0.0005)
    publisher.undeclare()


def test_a_block_publisher_behind_a_slow_consumer_stalls_the_shipped_router_half_a_second() -> None:
    """What still blocks (the fleet's alarm events, queries and replies, declarations):
    one session puts BLOCK samples that the slow consumer reads, and once a second
    a sample on another key that a healthy subscriber reads. The router holds up the
    second key only until it closes the slow session (0.5 s, then it reconnects), not for
    Zenoh's 5 s."""
    with (
        shipped_router() as router,
        consumer_session(router.endpoint, "client") as publishing,
        consumer_session(router.endpoint, "client") as watching,
    ):
        times: list[float] = []
        watching.declare_subscriber("armada-test/good", lambda _s: times.append(time.time()))
        stop = threading.Event()
        blocking = threading.Thread(
            target=_block_puts, args=(publishing, "armada-test/bad", stop), daemon=True
        )
        with slow_consumer(router.endpoint, "armada-test/bad") as consumer:
            blocking.start()
            consumer.wait_receiving()
            start = time.time()
            while time.time() < start + WATCH_S:
                publishing.put("armada-test/good", b"tick")
                time.sleep(0.1)
            end = time.time()
            stop.set()
        blocking.join(10)
    edges = [start, *(t for t in times if start <= t <= end), end]
    gap = max(b - a for a, b in itertools.pairwise(edges))
    print(f"block: longest gap of the other key {gap:.2f} s")
    assert gap <= MAX_DELAY_S, f"the other key stalled {gap:.2f} s"


#: Arm good's first code; each round raises and clears the next one, with a pause between.
GOOD_FIRST_CODE = 0x3001
ROUND_PAUSE_S = 0.5
#: From arm good's datagram to the fleet's alarm event: the gateway's 1 s bound plus the
#: fleet's own work (a journal commit, on a loaded machine).
MAX_ALARM_LATENCY_S = MAX_DELAY_S + 0.5


def _raise_and_clear(udp: UdpArms, watcher: AlarmWatcher, code: int) -> tuple[float, float]:
    """Arm good reports ``code`` until the fleet raises it, then nothing until it clears.

    The seconds from the first datagram with the code to the raised event here, and from
    the first without it to the cleared event, less the rule's ``clear_after``.
    """
    start = time.monotonic()
    udp.good_codes = [code]
    watcher.wait_for("good", "arm_error", "raised", timeout_s=15, code=code)
    raised = time.monotonic()
    udp.good_codes = []
    watcher.wait_for("good", "arm_error", "cleared", timeout_s=15, code=code)
    cleared = time.monotonic()
    return raised - start, cleared - raised - FAST_RULES["clear_after"]


def test_with_a_slow_consumer_the_fleet_sees_every_errors_transition_of_every_arm(
    tmp_path: Path,
) -> None:
    """Through the shipped router: arm good's errors raise and clear alarms within the
    bound while arm bad's errors churn under a slow consumer; the fleet gets arm bad's
    changes too (its codes raised, its last list applied). Arm bad's errors change some
    400 times a second: a sample of it dropped on the way to the fleet may be gone from
    the gateway's 16-sample cache before the fleet asks, and is then counted (reported,
    not asserted: it depends on the machine's load); arm good's, changing rarely, come
    back from the cache.

    "Every transition" is every payload the gateway puts: its sender coalesces changes
    that a newer one replaced before the put (counted in ``events_coalesced``).
    """
    with shipped_router() as router:
        gateway = GatewayProcess(tmp_path, router=router.endpoint, arms=_arms())
        fleet = FleetProcess(tmp_path, router=router.endpoint, sections={"rules": FAST_RULES})
        try:
            gateway.wait_ready()
            fleet.wait_ready()
            with (
                consumer_session(router.endpoint, "client") as session,
                alarm_watcher(session) as watcher,
                UdpArms(gateway.udp_ports, cycle=4) as udp,
                slow_consumer(router.endpoint, keys.arm_key("bad", "errors")) as consumer,
            ):
                consumer.wait_receiving()
                watcher.wait_for("bad", "arm_error", "raised", timeout_s=15, code=0x1004)
                latencies: list[tuple[float, float]] = []
                codes = itertools.count(GOOD_FIRST_CODE)
                end = time.monotonic() + WATCH_S  # the slow consumer's queue fills meanwhile
                while time.monotonic() < end:
                    latencies.append(_raise_and_clear(udp, watcher, next(codes)))
                    time.sleep(ROUND_PAUSE_S)
                assert consumer.alive(), "the slow consumer died"
                udp.bad_final = [0x2001]
                udp.bad_churn = False
                watcher.wait_for("bad", "arm_error", "raised", timeout_s=15, code=0x2001)
                for code in range(0x1001, 0x1005):
                    watcher.wait_for("bad", "arm_error", "cleared", timeout_s=15, code=code)
            missed = metric_sum(fleet.scrape(), "armada_fleet_samples_missed_total")
        finally:
            fleet.kill()
            gateway.kill()
    print(f"alarm latency of arm good (raise, clear): {latencies}")
    assert max(max(pair) for pair in latencies) <= MAX_ALARM_LATENCY_S, latencies
    print(f"samples the fleet missed and could not recover (arm bad's): {missed:g}")


def test_the_fleet_counts_a_gateway_sample_it_missed_and_could_not_recover(
    tmp_path: Path,
) -> None:
    """A gateway-like publisher skips four sequence numbers and has no cache to recover
    them from: the fleet's advanced subscriber reports the miss, the service counts it in
    its metrics and logs it once."""
    with shipped_router() as router:
        fleet = FleetProcess(tmp_path, router=router.endpoint, sections={"rules": FAST_RULES})
        try:
            fleet.wait_ready()
            with consumer_session(router.endpoint, "client") as session:
                key = keys.arm_key("x1", "errors")
                source = session.declare_publisher(key).id

                def put(sn: int) -> None:
                    body = {"arm": "x1", "ts": time.time(), "seq": sn, "ok": True, "errors": []}
                    info = zenoh.SourceInfo(source, sn)
                    session.put(key, orjson.dumps(body), source_info=info)

                put(0)
                time.sleep(0.5)
                put(5)
                wait_for_line(fleet, "missed and not recovered", 20)
                missed = metric(fleet.scrape(), "armada_fleet_samples_missed_total", key="errors")
        finally:
            fleet.kill()
    assert missed == 4

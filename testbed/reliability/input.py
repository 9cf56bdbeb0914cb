"""Bad input, through the running system (issue 12, "Bad input").

Each scenario drives real processes on 127.0.0.1 and returns a Result; the tests run them
at CI size (fewer mutated datagrams, one short storm), ``benchmarks/reliability/input.py``
at full size (100,000 mutated datagrams, 50,000 in the flood) for docs/reliability.md.

The shared stack: a router, simulated arms ``w1`` ``w2`` (the witnesses, 200/s each) and
``s1`` (whose datagrams are spoofed), a gateway that also serves ``fz`` and ``fl`` (arms
with no controller: their UDP ports get the mutated datagrams and the flood), and a fleet
service (for its metrics endpoint).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import math
import random
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hypothesis
import orjson
import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from armada.contract import keys
from armada.contract.protocol import DecodeError, decode_datagram
from armada.contract.protocol.errors import DECODE_REASONS
from testbed.gateway import free_tcp_port
from testbed.hostile import HostileMode, udp_sender, udp_socket_drops
from testbed.paths import DATA
from testbed.results import Result, Sampler, Timer, percentile, process_figures, rounded
from testbed.stack import (
    ArmPlan,
    Stack,
    StreamWatch,
    alarm_event,
    hostile_gateway,
    metric,
    run_quietly,
    running_stack,
)
from testbed.strategies import (
    any_datagram,
    dropped,
    encode,
    hostile_values,
    json_values,
    paths,
    replaced,
)
from testbed.waiting import poll_until, wait_until

SCRIPT = ".venv/bin/python benchmarks/reliability/input.py"
TESTS = "tests/system/test_reliability_input.py"
ARMADA = ["python", "-m", "armada.tools.cli"]
WITNESSES = ("w1", "w2")
PLANS = [ArmPlan("w1"), ArmPlan("w2"), ArmPlan("s1", cycle=2)]
#: Arms with no controller (nothing listens on their TCP port): UDP targets only.
TARGETS = ("fz", "fl")
#: hypothesis' seed for the mutated datagrams (the same datagrams in every run).
SEED = 20260612


@contextlib.contextmanager
def input_stack(tmp: Path) -> Iterator[Stack]:
    extra = [{"id": arm, "port": free_tcp_port()} for arm in TARGETS]
    with running_stack(
        tmp, PLANS, fleet={}, extra_arms=extra, joints=(), witness=WITNESSES
    ) as stack:
        stack.wait_streaming([p.id for p in PLANS], 30)
        yield stack


class KeyCounter:
    """Counts the samples of one key (and keeps a predicate's hits), from Zenoh's thread."""

    def __init__(self, session: zenoh.Session, key: str, marked: Any = None) -> None:
        self._lock = threading.Lock()
        self.count = 0
        self.marked = 0
        self._marked = marked
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        hit = self._marked is not None and self._marked(sample.payload.to_bytes())
        with self._lock:
            self.count += 1
            self.marked += bool(hit)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


def witness_windows(stack: Stack, start: float, end: float) -> dict[str, dict[str, Any]]:
    """The witnesses' rate and latency over [start, end), from their own subscriber process."""
    assert stack.witness is not None
    return stack.witness.window(start, end)


def check_witnesses(
    result: Result,
    during: dict[str, dict[str, Any]],
    baseline: dict[str, dict[str, Any]] | None = None,
    *,
    latency: bool = True,
) -> None:
    """Each witness at >= 95% of 200/s and, with ``latency``, its p99 at most 50 ms or three
    times its baseline."""
    for arm, found in during.items():
        result.check(
            f"{arm} kept its rate ({found['rate_hz']:.0f}/s, >= 95% of 200)",
            found["rate_hz"] >= 190,
        )
        if not latency:
            continue
        limit = max(50.0, 3 * baseline[arm]["p99_ms"]) if baseline else 50.0
        p99 = found["p99_ms"] if found["p99_ms"] is not None else float("inf")
        result.check(f"{arm} kept its latency (p99 {p99:.1f} ms, limit {limit:.0f})", p99 <= limit)


def decode_counts(found: Any, arm: str) -> dict[str, int]:
    counts: dict[str, int] = {
        reason: int(metric(found, "armada_udp_decode_errors_total", arm=arm, reason=reason))
        for reason in DECODE_REASONS
    }
    counts["accepted"] = int(metric(found, "armada_udp_datagrams_total", arm=arm))
    return counts


def delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: after[k] - before.get(k, 0) for k in after}


# --- property-based mutated datagrams --------------------------------------------------------

MUTATIONS = (
    "none", "replace", "drop", "truncate", "insert", "overwrite", "splice", "bytes", "json"
)  # fmt: skip


@st.composite
def mutated_datagrams(draw: st.DrawFn) -> bytes:
    """A datagram of either firmware, as it is or mutated one way (as test_decode_properties)."""
    doc = draw(any_datagram)
    raw = encode(doc)
    how = draw(st.sampled_from(MUTATIONS))
    if how == "replace":
        return encode(replaced(doc, draw(st.sampled_from(paths(doc))), draw(hostile_values)))
    if how == "drop":
        return encode(dropped(doc, draw(st.sampled_from(paths(doc)))))
    if how == "truncate":
        return raw[: draw(st.integers(0, len(raw) - 1))]
    if how == "insert":
        at = draw(st.integers(0, len(raw)))
        return raw[:at] + draw(st.binary(min_size=1, max_size=8)) + raw[at:]
    if how == "overwrite":
        at = draw(st.integers(0, len(raw) - 1))
        return raw[:at] + bytes([draw(st.integers(0, 255))]) + raw[at + 1 :]
    if how == "splice":
        other = encode(draw(any_datagram))
        return raw[: draw(st.integers(0, len(raw)))] + other[draw(st.integers(0, len(other))) :]
    if how == "bytes":
        return draw(st.binary(max_size=512))
    if how == "json":
        return encode(draw(json_values))
    return raw


def generate_mutated(count: int) -> list[tuple[bytes, str]]:
    """``count`` seeded mutated datagrams, each with its outcome by the decoder itself
    (``accepted`` or the DecodeError reason): what the gateway must count."""
    made: list[tuple[bytes, str]] = []

    @settings(
        max_examples=count,
        database=None,
        deadline=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @hypothesis.seed(SEED)
    @given(data=mutated_datagrams())
    def collect(data: bytes) -> None:
        try:
            decode_datagram(data)
        except DecodeError as exc:
            made.append((data, exc.reason))
        else:
            made.append((data, "accepted"))

    collect()
    return made


def send_paced(
    sock: socket.socket, target: tuple[str, int], datagrams: Sequence[bytes], rate_hz: float
) -> float:
    """Send at ``rate_hz`` (in bursts of 100); the seconds it took."""
    start = time.monotonic()
    for n, data in enumerate(datagrams):
        sock.sendto(data, target)
        if n % 100 == 99:
            time.sleep(max(0.0, start + (n + 1) / rate_hz - time.monotonic()))
    return time.monotonic() - start


#: Runs at least this long also hold RSS flat (+10 MB) after their first tenth.
WARM_SLOPE_MIN_COUNT = 10_000


#: Of the telemetry samples the gateway put, the share the transport may drop (DROP) here.
MAX_DROPPED_SHARE = 0.05


def next_link(stack: Stack, arm: str, timeout_s: float = 5.0) -> dict[str, Any]:
    """The arm's first ``link`` sample published from now on: its counters as of now."""
    since = time.time()
    found: list[dict[str, Any]] = []

    def published() -> bool:
        found[:] = [body for _, body in stack.watch.links_since(arm, since)]
        return bool(found)

    poll_until(published, timeout_s)
    assert found, f"no link sample of {arm} within {timeout_s} s"
    return found[0]


def mutated_input(stack: Stack, *, count: int = 100_000, rate_hz: float = 2000.0) -> Result:
    arm = "fz"
    result = Result(
        name="mutated_datagrams",
        item="100,000 property-based mutated datagrams into a running gateway",
        what=(
            f"{count:,} datagrams from hypothesis (seed {SEED}, the strategies of "
            "tests/protocol/test_decode_properties.py: a valid datagram of either firmware, "
            "as it is or with a value replaced by anything, a key dropped, truncated, bytes "
            "inserted or overwritten, two spliced; or random bytes, or random JSON), generated "
            f"first, then sent at {rate_hz:,.0f}/s to one arm's UDP port of a running gateway "
            "while two other arms stream at 200/s. Each datagram's outcome is known beforehand "
            "from the decoder itself."
        ),
        test=f"{TESTS}::test_mutated_datagrams_are_counted_published_and_harm_nothing",
        rerun=f"{SCRIPT} --only mutated_datagrams --count {count}",
    )
    port = stack.gateway.udp_ports[arm]
    states = KeyCounter(stack.session, keys.arm_key(arm, "state"))
    with Timer(result), contextlib.closing(udp_sender()) as sock:
        try:
            began = time.monotonic()
            made = generate_mutated(count)
            generated_s = time.monotonic() - began
            tally = Counter(outcome for _, outcome in made)
            before = decode_counts(stack.gateway.scrape(), arm)
            link_before = next_link(stack, arm)
            drops = udp_socket_drops(port)
            start = time.time()
            datagrams = [d for d, _ in made]
            warm = max(1, len(made) // 10)
            with Sampler({"gateway": stack.gateway.proc.pid}, every_s=0.5) as sampler:
                rss_before = process_figures(stack.gateway.proc.pid).rss_mb
                sent_s = send_paced(sock, ("127.0.0.1", port), datagrams[:warm], rate_hz)
                time.sleep(0.5)
                rss_warm = process_figures(stack.gateway.proc.pid).rss_mb
                sent_s += send_paced(sock, ("127.0.0.1", port), datagrams[warm:], rate_hz)
                end = time.time()
                counted: dict[str, int] = {}

                def all_counted() -> bool:
                    counted.update(delta(decode_counts(stack.gateway.scrape(), arm), before))
                    return sum(counted.values()) >= len(made)

                poll_until(all_counted, 30, poll_s=0.2)
                link_after = next_link(stack, arm)
                put = link_after["published"]["state"] - link_before["published"]["state"]
                poll_until(lambda: states.count >= put, 10)
            kernel_drops = udp_socket_drops(port) - drops
            during = witness_windows(stack, start, max(end, start + 1.0))
            rss = [v for _, v in sampler.series("gateway", "rss_mb")]
        finally:
            states.close()
        sent = len(made)
        result.figures.update(
            sent=sent,
            generated_s=rounded(generated_s, 1),
            sent_s=rounded(sent_s, 1),
            largest_bytes=max(len(d) for d, _ in made),
            expected=dict(sorted(tally.items())),
            counted={k: v for k, v in sorted(counted.items()) if v},
            state_puts=put,
            publish_errors=link_after["publish_errors"] - link_before["publish_errors"],
            delivered_state_samples=states.count,
            kernel_drops=kernel_drops,
            gateway_rss_mb={
                "before": rss_before,
                "after_first_tenth": rss_warm,
                "peak": max(rss),
                "end": rss[-1],
            },
            witnesses=during,
        )
        result.check("the gateway kept running", stack.gateway.proc.poll() is None)
        result.check(f"the kernel dropped none ({kernel_drops})", kernel_drops == 0)
        mismatch = {k: (counted.get(k, 0), tally.get(k, 0)) for k in set(tally) | set(counted)}
        mismatch = {k: v for k, v in mismatch.items() if v[0] != v[1]}
        result.check(
            "every datagram counted as accepted or as a decode error with its reason, exactly "
            f"as the decoder says (mismatches {mismatch})",
            not mismatch,
        )
        publish_errors = result.figures["publish_errors"]
        result.check(
            f"every accepted one published: the gateway put {put} state samples for "
            f"{tally['accepted']} accepted, with {publish_errors} publish errors",
            put == tally["accepted"] and publish_errors == 0,
        )
        # Telemetry is put with congestion control DROP (a late sample is worthless), so a
        # loaded machine may drop a few between the gateway, the router and this process;
        # what this checks is that what was put arrives, not Zenoh's queues.
        result.check(
            f"what was put arrived: {states.count} of {put} state samples "
            f"(at least {1 - MAX_DROPPED_SHARE:.0%}: the key is DROP)",
            put * (1 - MAX_DROPPED_SHARE) <= states.count <= put,
        )
        peak = max([*rss, rss_warm])
        result.check(
            f"RSS bounded: {rss_before:.0f} MB before, {rss_warm:.0f} after the first tenth, "
            f"{peak:.0f} at the peak (limits: +50 MB, +10 MB after the first tenth)",
            # the slope after the first tenth says "no leak" only over a long run: in a short
            # one (CI's 1,000) the first tenth is 100 datagrams and the one-time growth of the
            # first long error lists (see the note below) comes after it
            peak - rss_before < 50 and (count < WARM_SLOPE_MIN_COUNT or peak - rss_warm < 10),
        )
        if rss_warm - rss_before > 10:
            result.notes.append(
                f"The gateway's RSS grew {rss_warm - rss_before:.0f} MB within the first tenth "
                "and little after: the jump comes with the first `errors` payloads of the arm "
                "that carry long error lists (many joint error bits) and have a subscriber "
                "(+16 MB and +10 MB on two datagrams in a separate run, none without an "
                "`errors` subscriber or with only a `joints` one); bounded, not a leak."
            )
        check_witnesses(result, during)
        result.figure = (
            f"{sent:,} sent: {tally['accepted']:,} accepted and published, "
            f"{sent - tally['accepted']:,} decode errors in "
            f"{len([k for k in tally if k != 'accepted'])} reasons, each counted exactly; "
            f"RSS {rss_before:.0f} MB, {rss_warm:.0f} after the first tenth, {peak:.0f} peak; "
            "witnesses "
            + ", ".join(f"{a} {w['rate_hz']:.0f}/s p99 {w['p99_ms']} ms" for a, w in during.items())
        )
    return result


# --- a flood of bad datagrams --------------------------------------------------------------


def bad_datagrams(count: int, seed: int = 7) -> list[bytes]:
    """Undecodable datagrams of several kinds: random bytes, cut and broken JSON."""
    rng = random.Random(seed)
    valid = (DATA / "current-6dof-faults.json").read_bytes().strip()
    made = []
    for n in range(count):
        kind = n % 4
        if kind == 0:
            made.append(rng.randbytes(rng.randint(1, 1400)))
        elif kind == 1:
            made.append(valid[: rng.randint(1, len(valid) - 1)])
        elif kind == 2:
            made.append(b'{"state":"realtime_arm_joint_state","joint_status":' + b"[" * 40)
        else:
            made.append(b"[" + b"1," * rng.randint(1, 300) + b"1]")
    return made


def flood(stack: Stack, *, count: int = 50_000, seconds: float = 3.0) -> Result:
    arm = "fl"
    result = Result(
        name="bad_datagram_flood",
        item="A flood of 50,000 bad datagrams in a few seconds on one arm",
        what=(
            f"{count:,} undecodable datagrams (random bytes, cut JSON, deep nesting, arrays) "
            f"sent to one arm's UDP port in {seconds:g} s, while two other arms stream at 200/s."
        ),
        test=f"{TESTS}::test_a_flood_on_one_arm_leaves_the_others_their_rate_and_latency",
        rerun=f"{SCRIPT} --only bad_datagram_flood --count {count} --duration {seconds:g}",
    )
    port = stack.gateway.udp_ports[arm]
    datagrams = bad_datagrams(count)
    with Timer(result), contextlib.closing(udp_sender()) as sock:
        baseline_end = time.time()
        time.sleep(3.0)  # a baseline window before the flood
        baseline = witness_windows(stack, baseline_end, time.time())
        before = decode_counts(stack.gateway.scrape(), arm)
        drops = udp_socket_drops(port)
        start = time.time()
        cpu_before = process_figures(stack.gateway.proc.pid).cpu_s
        for n, data in enumerate(datagrams):
            sock.sendto(data, ("127.0.0.1", port))
            if n % 500 == 499:  # paced: count datagrams over `seconds`
                time.sleep(max(0.0, start + seconds * (n + 1) / count - time.time()))
        sent_s = time.time() - start
        time.sleep(1.0)  # what the flood left in the socket is read now
        end = time.time()
        cpu = process_figures(stack.gateway.proc.pid).cpu_s - cpu_before
        counted = delta(decode_counts(stack.gateway.scrape(), arm), before)
        kernel_drops = udp_socket_drops(port) - drops
        during = witness_windows(stack, start, end)
        errors = sum(v for k, v in counted.items() if k != "accepted")
        result.figures.update(
            sent=count,
            sent_in_s=rounded(sent_s, 2),
            decode_errors=errors,
            accepted=counted["accepted"],
            kernel_drops=kernel_drops,
            gateway_cpu_pct=rounded(100 * cpu / (end - start), 1),
            baseline=baseline,
            witnesses=during,
        )
        result.check("the gateway kept running", stack.gateway.proc.poll() is None)
        result.check(f"none accepted ({counted['accepted']})", counted["accepted"] == 0)
        result.check(
            f"every datagram counted as a decode error or dropped by the kernel "
            f"({errors} + {kernel_drops} of {count})",
            errors + kernel_drops == count,
        )
        check_witnesses(result, during, baseline)
        result.figure = (
            f"{count:,} in {sent_s:.1f} s: {errors:,} decode errors counted, {kernel_drops:,} "
            "dropped by the kernel; witnesses "
            + ", ".join(
                f"{a} {w['rate_hz']:.0f}/s p99 {w['p99_ms']:.1f} ms" for a, w in during.items()
            )
        )
    return result


# --- spoofed sources -----------------------------------------------------------------------

#: A joint temperature no simulated arm has: a published sample with it came from us.
MARK_C = 99.999


def spoofed_datagram() -> bytes:
    doc = json.loads((DATA / "legacy-6dof.json").read_bytes())
    doc["joint_status"]["joint_temperature"] = [int(MARK_C * 1000)] * 6
    return orjson.dumps(doc)


def spoofed_sources(stack: Stack, *, count: int = 2000) -> Result:
    arm = "s1"
    sources = ("127.0.0.2", "127.0.0.3")
    result = Result(
        name="spoofed_sources",
        item="Spoofed sources (another loopback address): never published, counted",
        what=(
            f"{count:,} valid datagrams (marked: every joint at {MARK_C} C) sent to one arm's "
            f"UDP port from {' and '.join(sources)} (the arm's controller is 127.0.0.1), "
            "while the arm streams; then 20 from 127.0.0.1 (the control: those are published)."
        ),
        test=f"{TESTS}::test_spoofed_sources_are_counted_and_never_published",
        rerun=f"{SCRIPT} --only spoofed_sources --count {count}",
    )
    port = stack.gateway.udp_ports[arm]
    data = spoofed_datagram()
    marker = b'"temperature_c":[' + ",".join([str(MARK_C)] * 6).encode()
    joints = KeyCounter(stack.session, keys.arm_key(arm, "joints"), lambda body: marker in body)
    with Timer(result), contextlib.ExitStack() as closing:
        closing.callback(joints.close)
        senders = [closing.enter_context(contextlib.closing(udp_sender(ip))) for ip in sources]
        before = stack.gateway.scrape()
        link_before = stack.watch.link(arm)
        assert link_before is not None
        for n in range(count):
            senders[n % len(senders)].sendto(data, ("127.0.0.1", port))
            if n % 200 == 199:
                time.sleep(0.01)
        wait_until(
            lambda: (
                metric(stack.gateway.scrape(), "armada_udp_rejected_total", reason="unknown_source")
                - metric(before, "armada_udp_rejected_total", reason="unknown_source")
                >= count
            ),
            10,
            "every spoofed datagram counted",
        )
        after = stack.gateway.scrape()
        since = time.time()
        link = stack.watch.first_link(arm, since, 5, lambda b: True)
        spoofed_published = joints.marked
        streamed = joints.count
        with contextlib.closing(udp_sender("127.0.0.1")) as genuine:
            for _ in range(20):
                genuine.sendto(data, ("127.0.0.1", port))
                time.sleep(0.005)
        control = poll_until(lambda: joints.marked > spoofed_published, 5)
        rejected = metric(after, "armada_udp_rejected_total", reason="unknown_source") - metric(
            before, "armada_udp_rejected_total", reason="unknown_source"
        )
        result.figures.update(
            sent=count,
            rejected_metric=rejected,
            rejected_link=link["rejected"] - link_before["rejected"],
            spoofed_samples_published=spoofed_published,
            arm_samples_meanwhile=streamed,
            control_published=joints.marked - spoofed_published,
        )
        result.check(f"all counted as rejected in /metrics ({rejected:g})", rejected == count)
        result.check(
            f"and on link ({link['rejected'] - link_before['rejected']})",
            link["rejected"] - link_before["rejected"] == count,
        )
        result.check(f"none published ({spoofed_published})", spoofed_published == 0)
        result.check("the arm's own datagrams were published meanwhile", streamed > 0)
        result.check("the same datagram from 127.0.0.1 is published (the control)", control)
        result.figure = (
            f"{count:,} spoofed: {rejected:g} rejected (metrics and link), 0 published; "
            "the same bytes from the controller's address are"
        )
    return result


# --- oversized and endless TCP reply lines ---------------------------------------------------


def long_tcp_lines(stack: Stack, *, observe_s: float = 8.0) -> Result:
    result = Result(
        name="oversized_tcp_lines",
        item="Oversized or endless TCP reply lines: reset, counted, memory bounded",
        what=(
            "A gateway of its own serves two TCP servers in place of controllers: one answers "
            "every command with a 200 KiB line, one sends bytes without a line end for as long "
            f"as the connection lasts; and one simulated arm. Watched for {observe_s:g} s."
        ),
        test=f"{TESTS}::test_oversized_and_endless_reply_lines_are_reset_and_counted",
        rerun=f"{SCRIPT} --only oversized_tcp_lines --duration {observe_s:g}",
    )
    modes: tuple[HostileMode, ...] = ("oversized", "endless")
    with (
        Timer(result),
        hostile_gateway(stack.tmp, stack.router.endpoint, modes, name="lines") as (
            gateway,
            servers,
            good,
        ),
    ):
        watch = StreamWatch(stack.session, joints=[good])
        try:
            wait_until(lambda: watch.count(good) > 0, 20, f"{good} at the subscriber")
            with Sampler({"gateway": gateway.proc.pid}, every_s=0.25) as sampler:
                window = watch.window([good], observe_s)[good]
            found = gateway.scrape()
            accepted = {m: s.accepted for m, s in servers.items()}
            sent_mb = {m: rounded(s.bytes_sent / 2**20, 1) for m, s in servers.items()}
            alive = gateway.proc.poll() is None
        finally:
            watch.close()
        counted = {
            m: metric(found, "armada_controller_tcp_lines_too_long_total", arm=f"h-{m}")
            for m in modes
        }
        rss = [v for _, v in sampler.series("gateway", "rss_mb")]
        result.figures.update(
            observe_s=observe_s,
            connections=accepted,
            lines_too_long_counted=counted,
            bytes_sent_mb=sent_mb,
            gateway_rss_mb={"start": rss[0], "peak": max(rss), "end": rss[-1]},
            good_arm=window.__dict__,
        )
        result.check("the gateway kept running", alive)
        for mode in modes:
            result.check(
                f"'{mode}': every connection reset and counted ({counted[mode]:g} of "
                f"{accepted[mode]} connections)",
                accepted[mode] >= 2 and counted[mode] >= accepted[mode] - 1,
            )
        growth = max(rss) - rss[0]
        result.check(f"memory bounded (RSS grew {growth:.1f} MB, limit 20)", growth < 20)
        result.check(f"the good arm streamed on ({window.rate_hz:.0f}/s)", window.rate_hz >= 190)
        result.figure = (
            "reset and counted: "
            + ", ".join(f"{m} {counted[m]:g}/{accepted[m]} connections" for m in modes)
            + f"; RSS {rss[0]:.0f} -> {max(rss):.0f} MB peak; good arm {window.rate_hz:.0f}/s"
        )
    return result


# --- malformed configurations ----------------------------------------------------------------


@dataclass(frozen=True)
class BadConfig:
    """A file one program refuses: exit 2 and a message that names ``key``."""

    program: str  # gateway, fleet, router, sim
    kind: str  # wrong type, unknown key, duplicate, impossible value, not parseable
    key: str
    body: str


GATEWAY_ARM = '[[arms]]\nid = "a1"\nhost = "127.0.0.1"\nport = 8080\nudp_port = 8089\n'
GATEWAY_ARM2 = '[[arms]]\nid = "a2"\nhost = "127.0.0.2"\nport = 8080\nudp_port = 8090\n'
FLEET_BASE = '[journal]\npath = "journal.sqlite3"\n'


def _gateway(body: str, key: str, kind: str) -> BadConfig:
    return BadConfig("gateway", kind, key, body)


def _fleet(body: str, key: str, kind: str) -> BadConfig:
    return BadConfig("fleet", kind, key, body)


A1, A2 = GATEWAY_ARM, GATEWAY_ARM2
WRONG, UNKNOWN, DUPLICATE, IMPOSSIBLE = "wrong type", "unknown key", "duplicate", "impossible"
MISSING, UNPARSEABLE = "missing key", "not parseable"
BAD_CONFIGS = [
    _gateway(A1.replace("udp_port = 8089", 'udp_port = "8089"'), "arms[0].udp_port", WRONG),
    _gateway('[gateway]\ncheck_interval = "5"\n' + A1, "gateway.check_interval", WRONG),
    _gateway(A1.replace('id = "a1"', "id = 1"), "arms[0].id", WRONG),
    _gateway('[zenoh]\nlisten = "tcp/127.0.0.1:7447"\n' + A1, "zenoh.listen", WRONG),
    _gateway(A1 + 'colour = "red"\n', "arms[0].colour", UNKNOWN),
    _gateway('[zenohh]\nmode = "peer"\n' + A1, "zenohh", UNKNOWN),
    _gateway(A1 + "custom = { wings = true }\n", "arms[0].custom.wings", UNKNOWN),
    _gateway(A1 + A2.replace('"a2"', '"a1"'), "arms[1].id", DUPLICATE),
    _gateway(  # one UDP port and one address: the arms need distinct source ports
        A1
        + "source_port = 5001\n"
        + A2.replace("8090", "8089")
        .replace("127.0.0.2", "127.0.0.1")
        .replace("port = 8080", "port = 8081")
        + "source_port = 5001\n",
        "arms[1].source_port",
        DUPLICATE,
    ),
    _gateway(A1 + A2.replace("127.0.0.2", "127.0.0.1"), "arms[1].host", DUPLICATE),
    _gateway(A1 + 'relay = ["127.0.0.1:9000", "127.0.0.1:9000"]\n', "arms[0].relay[1]", DUPLICATE),
    _gateway(A1 + "cycle = 0\n", "arms[0].cycle", IMPOSSIBLE),
    _gateway(A1.replace("port = 8080", "port = 70000"), "arms[0].port", IMPOSSIBLE),
    _gateway(A1 + "stale_after = 0.004\n", "arms[0].stale_after", IMPOSSIBLE),
    _gateway("[gateway]\ncheck_interval = 0\n" + A1, "gateway.check_interval", IMPOSSIBLE),
    _gateway("[gateway]\nreply_timeout = 1e300\n" + A1, "gateway.reply_timeout", IMPOSSIBLE),
    _gateway('[metrics]\nlisten = "127.0.0.1:99999"\n' + A1, "metrics.listen", IMPOSSIBLE),
    _gateway(A1.replace("127.0.0.1", "999.1.1.1"), "arms[0].host", IMPOSSIBLE),
    _gateway('[zenoh]\nlisten = ["tcp/127.0.0.1:9108"]\n' + A1, "zenoh.listen[0]", IMPOSSIBLE),
    _gateway('[zenoh]\nmode = "client"\n' + A1, "zenoh.connect", IMPOSSIBLE),
    _gateway('[gateway]\nid = "gw"\n', "arms", MISSING),
    _gateway(A1 + "[[arms]\n", "invalid TOML", UNPARSEABLE),
    _fleet(FLEET_BASE + 'max_rows = "many"\n', "journal.max_rows", WRONG),
    _fleet(FLEET_BASE + "[rules]\nclear_after = true\n", "rules.clear_after", WRONG),
    _fleet(FLEET_BASE + "[rules]\ncolour = 1\n", "rules.colour", UNKNOWN),
    _fleet(FLEET_BASE + '[fleet]\nid = "f1"\nname = "x"\n', "fleet.name", UNKNOWN),
    _fleet(FLEET_BASE + "[rules]\noffline_after = 0.1\n", "rules.offline_after", IMPOSSIBLE),
    _fleet(FLEET_BASE + "[rules]\novertemp_warn_c = 80\n", "rules.overtemp_", IMPOSSIBLE),
    _fleet(
        FLEET_BASE + "[rules.arms.a1]\nhysteresis_c = 20\n",
        "rules.arms.a1.hysteresis_c",
        IMPOSSIBLE,
    ),
    _fleet(
        FLEET_BASE + '[alertmanager]\nurl = "http://127.0.0.1:9093/?x=1"\n',
        "alertmanager.url",
        IMPOSSIBLE,
    ),
    _fleet(FLEET_BASE.replace("journal.sqlite3", "no/journal.sqlite3"), "journal.path", IMPOSSIBLE),
    _fleet('[fleet]\nid = "f1"\n', "journal", MISSING),
    _fleet(FLEET_BASE + '[fleet]\nid = "a"\nid = "b"\n', "invalid TOML", DUPLICATE),
    BadConfig("router", UNPARSEABLE, "config.json5", "{ mode: 'router', listen: "),
    BadConfig(
        "sim",
        IMPOSSIBLE,
        "event[0].code",
        '[[event]]\nat = 1.0\narm = 0\nfault = "arm_err"\ncode = -5\n',
    ),
    BadConfig("sim", UNKNOWN, "event[0].fault", '[[event]]\nat = 1.0\narm = 0\nfault = "boom"\n'),
]


def _command(case: BadConfig, path: Path) -> list[str]:
    if case.program == "router":
        return ["router", "--config", str(path), "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"]
    if case.program == "sim":
        return ["sim", "--base-port", "0", "--scenario", str(path), "--duration", "1"]
    return [case.program, "--config", str(path)]


def run_bad_config(case: BadConfig, folder: Path, number: int) -> dict[str, Any]:
    suffix = {"router": "config.json5"}.get(case.program, "toml")
    path = folder / f"bad{number}.{suffix}"
    path.write_text(case.body)
    done = run_quietly(
        [sys.executable, "-m", "armada.tools.cli", *_command(case, path)], timeout_s=30
    )
    said = done.stderr.strip().splitlines()
    return {
        "program": case.program,
        "kind": case.kind,
        "key": case.key,
        "exit": done.returncode,
        "named": case.key in done.stderr,
        "message": next((line for line in said if case.key in line), said[-1] if said else ""),
    }


def malformed_configs(tmp: Path, cases: Sequence[BadConfig] = BAD_CONFIGS) -> Result:
    result = Result(
        name="malformed_configs",
        item="Malformed configs of every kind: exit 2 naming the key",
        what=(
            f"{len(cases)} files, each with one problem (wrong types, unknown keys and "
            "sections, duplicate ids, ports, controllers and relays, impossible values, "
            "missing keys, files that do not parse), given to `armada gateway --config`, "
            "`armada fleet --config`, `armada router --config` and `armada sim --scenario` "
            "(a real start, not --check)."
        ),
        test=f"{TESTS}::test_malformed_configs_exit_2_naming_the_key",
        rerun=f"{SCRIPT} --only malformed_configs",
    )
    folder = tmp / "configs"
    folder.mkdir(exist_ok=True)
    with Timer(result), concurrent.futures.ThreadPoolExecutor(4) as pool:
        outcomes = list(pool.map(lambda n: run_bad_config(cases[n], folder, n), range(len(cases))))
        kinds = Counter(o["kind"] for o in outcomes)
        for outcome in outcomes:
            result.check(
                f"{outcome['program']} ({outcome['kind']}): exit {outcome['exit']}, names "
                f"{outcome['key']!r}: {outcome['message'][:120]!r}",
                outcome["exit"] == 2 and outcome["named"],
            )
        good = sum(o["exit"] == 2 and o["named"] for o in outcomes)
        result.figures.update(
            cases=len(cases), exit_2_and_named=good, kinds=dict(kinds), outcomes=outcomes
        )
        result.figure = (
            f"{good}/{len(cases)} files refused with exit 2 and the key named ("
            + ", ".join(f"{n} {k}" for k, n in kinds.items())
            + ")"
        )
    return result


# --- scrapes and half-open connections on each metrics endpoint ------------------------------


async def _scrape_once(port: int, timeout_s: float) -> tuple[int, float]:
    """(HTTP status, seconds) of one scrape on a connection of its own (0: failed)."""
    started = time.monotonic()
    try:
        async with asyncio.timeout(timeout_s):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            await writer.drain()
            body = await reader.read()
            writer.close()
    except (OSError, TimeoutError):
        return 0, time.monotonic() - started
    status = int(body.split(b" ", 2)[1]) if body.startswith(b"HTTP/1.1 ") else 0
    return status, time.monotonic() - started


async def _storm(port: int, *, scrapes: int, half_open: int, seconds: float) -> dict[str, Any]:
    """``half_open`` connections that never finish their request, then waves of ``scrapes``
    concurrent scrapes for ``seconds``; then: when did the server close the half-open ones
    (seconds after each was opened), does it serve at once."""
    closers = []
    for _ in range(half_open):
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(b"GET /metrics HTTP/1.1\r\nHost: x\r\n")  # the head never ends
        closers.append((asyncio.create_task(_closed(reader, time.monotonic())), writer))
    await asyncio.sleep(0.2)
    statuses: Counter[int] = Counter()
    times: list[float] = []
    waves = 0
    end = time.monotonic() + seconds
    while waves == 0 or time.monotonic() < end:
        done = await asyncio.gather(*(_scrape_once(port, 30) for _ in range(scrapes)))
        statuses.update(s for s, _ in done)
        times.extend(t for _, t in done)
        waves += 1
    closed_after = await _all_closed(closers, timeout_s=10.0)
    after = await _scrape_once(port, 5)
    return {
        "waves": waves,
        "statuses": dict(statuses),
        "p50_s": rounded(percentile(times, 0.5), 3),
        "p99_s": rounded(percentile(times, 0.99), 3),
        "half_open_closed": sum(math.isfinite(t) for t in closed_after),
        "half_open_closed_after_s": {
            "p50": rounded(percentile(closed_after, 0.5), 2),
            "max": rounded(max(closed_after, default=math.nan), 2),
        },
        "scrape_after": {"status": after[0], "seconds": rounded(after[1], 3)},
    }


async def _closed(reader: asyncio.StreamReader, opened: float) -> float:
    """Seconds from ``opened`` until the server closed the connection."""
    with contextlib.suppress(OSError):
        while await reader.read(65536):
            pass
    return time.monotonic() - opened


async def _all_closed(
    closers: list[tuple[asyncio.Task[float], asyncio.StreamWriter]], *, timeout_s: float
) -> list[float]:
    """Each connection's time to be closed by the server (inf: still open after the wait)."""
    await asyncio.wait([task for task, _ in closers], timeout=timeout_s)
    found = []
    for task, writer in closers:
        found.append(task.result() if task.done() else math.inf)
        task.cancel()
        writer.transport.abort()
    return found


def scrape_storm(
    stack: Stack, *, scrapes: int = 200, half_open: int = 200, seconds: float = 10.0
) -> Result:
    result = Result(
        name="metrics_storm",
        item="200 concurrent scrapes and 200 half-open connections on each metrics endpoint",
        what=(
            f"On the gateway's and then the fleet service's /metrics: {half_open} connections "
            f"that send half a request and stop, then waves of {scrapes} concurrent scrapes "
            f"for {seconds:g} s; meanwhile two arms stream at 200/s and, for the fleet "
            "service, an alarm is raised and timed."
        ),
        test=f"{TESTS}::test_scrape_storms_leave_ingestion_its_rate",
        rerun=f"{SCRIPT} --only metrics_storm --duration {seconds:g}",
    )
    assert stack.fleet is not None and stack.alarms is not None
    with Timer(result):
        for name, port in (
            ("gateway", stack.gateway.metrics_port),
            ("fleet", stack.fleet.metrics_port),
        ):
            raise_s: list[float] = []
            stop = threading.Event()
            raiser = threading.Thread(
                target=_raise_alarms, args=(stack, stop, raise_s), daemon=True
            )
            start = time.time()
            cpu_before = process_figures(stack.pids()[name]).cpu_s
            if name == "fleet":
                raiser.start()
            storm = asyncio.run(_storm(port, scrapes=scrapes, half_open=half_open, seconds=seconds))
            stop.set()
            if name == "fleet":
                raiser.join(15)
            end = time.time()
            storm["cpu_pct"] = rounded(
                100 * (process_figures(stack.pids()[name]).cpu_s - cpu_before) / (end - start), 1
            )
            witnesses = witness_windows(stack, start, start + seconds)
            result.figures[name] = {**storm, "witnesses": witnesses}
            ok = storm["statuses"].get(200, 0)
            total = sum(storm["statuses"].values())
            result.check(f"{name}: every scrape answered 200 ({ok}/{total})", ok == total)
            result.check(
                f"{name}: the server closed every half-open connection "
                f"({storm['half_open_closed']}/{half_open}, after "
                f"{storm['half_open_closed_after_s']} s: the 5 s request timeout, or evicted "
                "at 256 connections)",
                storm["half_open_closed"] == half_open,
            )
            result.check(
                f"{name}: serves again at once after ({storm['scrape_after']})",
                storm["scrape_after"]["status"] == 200 and storm["scrape_after"]["seconds"] < 1.0,
            )
            check_witnesses(result, witnesses, latency=False)
            if name == "fleet":
                worst = max(raise_s, default=float("inf"))
                result.figures["fleet"]["alarm_raise_s"] = [rounded(x, 3) for x in raise_s]
                result.check(
                    f"fleet: alarms raised meanwhile within 1 s ({len(raise_s)}, "
                    f"worst {worst:.3f} s)",
                    bool(raise_s) and worst < 1.0,
                )
        gw, fl = result.figures["gateway"], result.figures["fleet"]
        result.figure = (
            f"gateway: {sum(gw['statuses'].values())} scrapes, p99 {gw['p99_s']:.2f} s; fleet: "
            f"{sum(fl['statuses'].values())} scrapes, p99 {fl['p99_s']:.2f} s; all 200, "
            "half-open ones closed, witnesses at rate, alarms on time"
        )
    return result


def _raise_alarms(stack: Stack, stop: threading.Event, took: list[float]) -> None:
    """Raise and clear an alarm on w2 over and over; how long each raise took to arrive."""
    assert stack.alarms is not None and stack.fleet is not None
    code = 0x7301
    while not stop.is_set() and code < 0x7400:
        since = time.time()
        stack.inject("w2", "arm_err", code=code)
        event = alarm_event(
            stack.alarms, stack.fleet.fleet_id, "w2", "arm_error", "raised",
            since=since, timeout_s=10, code=code,
        )  # fmt: skip
        took.append(time.time() - since)
        del event
        stack.inject("w2", "clear")
        with contextlib.suppress(AssertionError):
            alarm_event(
                stack.alarms, stack.fleet.fleet_id, "w2", "arm_error", "cleared",
                since=since, timeout_s=10, code=code,
            )  # fmt: skip
        code += 1

"""``[history]``: the gateway keeps each arm's recent raw datagrams and answers
``arm/<id>/history?since=..;until=..`` (issue 22).

A real gateway (in this process, on its own event loop) fed by the simulator over UDP,
asked by a Zenoh peer over TCP on 127.0.0.1 (multicast scouting off); ``armada record
--since`` and the workers run as real processes.
"""

from __future__ import annotations

import json
import math
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any

import pytest
import zenoh
from mcap.reader import make_reader

from armada.contract import keys, payloads
from armada.contract.payloads import MAX_HISTORY_WINDOW_S, HistoryAnswer
from gateway.app import GatewayThread
from gateway.config import parse_config
from gateway.errors import ConfigError
from gateway.history import CHUNK_S, ArmHistory, Compressor
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import (
    FAST,
    free_tcp_port,
    gateway_config,
    listening_peer_config,
    zenoh_client,
)
from testbed.processes import ARMADA
from testbed.threads import thread_stack
from testbed.waiting import wait_until

PUSH_PERIOD_S = 0.005
QUERY_TIMEOUT_S = 10.0


def ask(session: zenoh.Session, arm: str, parameters: str) -> list[zenoh.Reply]:
    key = keys.arm_history_key(arm)
    return list(session.get(f"{key}?{parameters}" if parameters else key, timeout=QUERY_TIMEOUT_S))


def answer(session: zenoh.Session, arm: str, since: float, until: float) -> HistoryAnswer:
    replies = ask(session, arm, keys.history_parameters(since, until))
    assert len(replies) == 1, replies
    reply = replies[0]
    assert reply.ok is not None, reply.err.payload.to_string() if reply.err else reply
    return HistoryAnswer.decode(reply.ok.payload.to_bytes())


def refusal(session: zenoh.Session, arm: str, parameters: str) -> str:
    replies = ask(session, arm, parameters)
    assert len(replies) == 1, replies
    assert replies[0].err is not None, f"{parameters!r} was answered"
    return replies[0].err.payload.to_string()


@contextmanager
def gateway_with_arm(
    zenoh_port: int, *, history: dict[str, Any] | None = None, streamed_s: float = 1.0
) -> Iterator[tuple[Any, Any]]:
    """A simulated moving arm ``a1`` and a gateway over it, streamed for ``streamed_s``."""
    with thread_stack(
        [ArmSpec(model="RM65-B", motion=True)],
        zenoh_port=zenoh_port,
        sections={"history": history} if history is not None else {},
        policy=FAST,
        gateway={"check_interval": PushPolicy().check_interval_s},  # the product's, as before
    ) as running:
        count = int(streamed_s / PUSH_PERIOD_S)
        monitor = running.gateway.arms["a1"].monitor
        wait_until(lambda: monitor.counters.datagrams > count, 30.0, "the arm streaming")
        yield running.sim, running.gateway


def test_a_window_is_answered_with_the_accepted_raw_datagrams_at_the_push_rate() -> None:
    port = free_tcp_port()
    with gateway_with_arm(port, streamed_s=3.0) as (sim, gateway), zenoh_client(port) as session:
        sent = sim.arms[0].last_datagram
        now = time.time()
        got = answer(session, "a1", now - 2.0, now)
        monitor = gateway.arms["a1"].monitor
    assert got.arm == "a1" and (got.since, got.until) == (now - 2.0, now)
    assert not got.truncated
    assert got.started_at <= got.kept_since <= now - 2.0  # type: ignore[operator]
    assert got.push_period_s == PUSH_PERIOD_S
    # 2 s at 200 Hz, under a loaded machine's jitter; what did not come is counted
    assert 300 <= len(got.datagrams) <= 420, len(got.datagrams)
    assert got.lost is not None and got.lost <= 100
    times = [ts for ts, _ in got.datagrams]
    assert times == sorted(times) and now - 2.0 <= times[0] and times[-1] <= now
    texts = [text.encode() for _, text in got.datagrams]
    assert all(json.loads(text)["state"] == "realtime_arm_joint_state" for text in texts)
    # the raw bytes as received, and numbered as the gateway numbered them
    assert got.first_seq is not None
    assert got.first_seq + len(got.datagrams) - 1 <= monitor.seq
    assert sent is not None and (sent in texts or times[-1] < now - 0.1)


def test_the_history_holds_30_s_at_200_hz_within_its_default_bound() -> None:
    """35 s of the simulator's datagrams at 200 Hz (their receive times made up: 35 real
    seconds of streaming would prove nothing more) through the real compressor."""
    config = parse_config({"arms": [{"id": "a1", "host": "127.0.0.1"}]}, source="<test>")
    limits = config.history
    assert limits.enabled and limits.seconds == 30.0
    with SimulatorThread([ArmSpec(model="RM65-B", motion=True)], host="127.0.0.1") as sim:
        from tests.support.simulator import Client, Receiver, push_request

        receiver = Receiver()
        Client(sim.arms[0].tcp_port).send(push_request(receiver.port))
        sample = receiver.collect(1.0)
        receiver.close()
    assert len(sample) > 100
    compressor = Compressor()
    compressor.start()
    history = ArmHistory(
        arm_id="a1",
        push_period_s=PUSH_PERIOD_S,
        seconds=limits.seconds,
        max_bytes=limits.max_bytes_per_arm,
        compressor=compressor,
        wall_clock=lambda: 1000.0,
    )
    count = int(35.0 / PUSH_PERIOD_S)
    for i in range(count):
        history.append(1000.0 + i * PUSH_PERIOD_S, sample[i % len(sample)], i + 1)
    wait_until(lambda: history.held_bytes < 1_000_000, 30.0, "the chunks compressed")
    compressor.stop()
    newest = 1000.0 + (count - 1) * PUSH_PERIOD_S
    assert history.kept_since is not None
    assert newest - history.kept_since >= limits.seconds
    assert newest - history.kept_since <= limits.seconds + 2 * CHUNK_S
    assert history.stats.evicted_for_bytes == 0
    # compressed: well under a megabyte for 30 s (docs/incidents.md has the figures)
    assert history.held_bytes < 1_000_000, history.held_bytes


@pytest.mark.parametrize(
    ("parameters", "reason"),
    [
        (f"since={{now}};until={{now_plus_{int(MAX_HISTORY_WINDOW_S) + 1}}}", "at most 60 s"),
        ("since=0;until={now}", "at most 60 s"),
        ("since=nan;until={now}", "finite"),
        ("since=-inf;until={now}", "finite"),
        ("since={now};until=inf", "finite"),
        ("since={now};until={now}", "must be after"),
        ("since=yesterday", "Unix time"),
        ("until={now}", "since=<unix s> is required"),
        ("", "since=<unix s> is required"),
        ("since={now};limit=5", "unknown parameter 'limit'"),
        ("since={now};since={now}", "given twice"),
        ("since=" + "1" * 100, "over 64 characters"),
    ],
)
def test_a_hostile_query_is_refused_with_its_reason_and_changes_nothing(
    parameters: str, reason: str
) -> None:
    port = free_tcp_port()
    with gateway_with_arm(port) as (_, gateway), zenoh_client(port) as session:
        history = gateway.history.arms["a1"]
        now = time.time()
        shown = parameters.replace(f"{{now_plus_{int(MAX_HISTORY_WINDOW_S) + 1}}}", repr(now + 61))
        message = refusal(session, "a1", shown.replace("{now}", repr(now)))
        assert reason in message, message
        assert message.startswith("arm a1 history: ") or "busy" in message
        assert history.stats.refused == 1
        before = history.stats.datagrams
        wait_until(lambda: history.stats.datagrams > before + 50, 10.0, "datagrams kept after")
        end = time.time()
        got = answer(session, "a1", end - 0.5, end)
    assert len(got.datagrams) > 50


def test_an_unknown_arm_and_a_wildcard_get_have_no_history_reply() -> None:
    port = free_tcp_port()
    with gateway_with_arm(port) as _, zenoh_client(port) as session:
        now = time.time()
        assert ask(session, "nope", keys.history_parameters(now - 1, now)) == []
        everything = list(session.get(keys.all_arms_selector(), timeout=QUERY_TIMEOUT_S))
        answered = [str(reply.ok.key_expr) for reply in everything if reply.ok is not None]
        assert everything and all(reply.ok is not None for reply in everything)
        assert keys.arm_history_key("a1") not in answered
        # the arm's own answer is still there
        assert len(answer(session, "a1", now - 0.5, now).datagrams) > 50


def test_a_window_before_the_history_began_says_so_and_a_restart_begins_it_later() -> None:
    port = free_tcp_port()
    with SimulatorThread([ArmSpec(model="RM65-B", motion=True)], host="127.0.0.1") as sim:
        config = gateway_config([{"id": "a1", "port": sim.arms[0].tcp_port}], zenoh_port=port)
        starts: list[float] = []
        answers: list[HistoryAnswer] = []
        first_stop = 0.0
        for _ in range(2):
            with GatewayThread(config, policy=FAST) as gateway, zenoh_client(port) as session:
                counters = gateway.arms["a1"].monitor.counters
                wait_until(partial(_streamed, counters, 200), 30.0, "the arm streaming")
                now = time.time()
                got = answer(session, "a1", now - 20.0, now)
                starts.append(got.started_at)
                answers.append(got)
            first_stop = first_stop or time.time()
    first, second = answers
    assert first.started_at > first.since  # a window older than the gateway: not covered
    assert second.started_at > first_stop > first.started_at  # the restart: a gap
    assert all(ts >= second.started_at for ts, _ in second.datagrams)
    assert first.kept_since is not None and first.kept_since >= first.started_at


def _streamed(counters: Any, count: int) -> bool:
    return bool(counters.datagrams > count)


def test_history_off_declares_no_queryable() -> None:
    port = free_tcp_port()
    with (
        gateway_with_arm(port, history={"enabled": False}) as (_, gateway),
        zenoh_client(port) as session,
    ):
        now = time.time()
        assert gateway.history is None
        assert ask(session, "a1", keys.history_parameters(now - 1, now)) == []


def test_the_answer_is_capped_and_says_truncated() -> None:
    from gateway import history as history_module

    port = free_tcp_port()
    with gateway_with_arm(port, streamed_s=1.5) as (_, gateway):
        history = gateway.history.arms["a1"]
        now = time.time()
        window = history_module.Window(now - 1.0, now)
        snapshot = history.snapshot(window)  # from this thread: it only reads lists
        body = history_module.build_answer(snapshot, max_bytes=50_000)
    got = HistoryAnswer.decode(body)
    assert got.truncated and len(body) <= 50_000
    assert 10 < len(got.datagrams) < 150
    assert got.lost is not None and got.lost <= 20  # counted up to the cut, not the window


@pytest.mark.parametrize(
    ("section", "key", "problem"),
    [
        ({"seconds": 0.5}, "history.seconds", "greater than or equal to 1"),
        ({"seconds": math.inf}, "history.seconds", "finite"),
        ({"max_bytes_per_arm": 10}, "history.max_bytes_per_arm", "greater than or equal"),
        ({"keep": 3}, "history.keep", "unknown"),
        ({"enabled": "yes"}, "history.enabled", "boolean"),
    ],
)
def test_a_bad_history_section_is_named(section: dict[str, Any], key: str, problem: str) -> None:
    raw = {"history": section, "arms": [{"id": "a", "host": "h"}]}
    with pytest.raises(ConfigError) as caught:
        parse_config(raw, source="<test>")
    assert caught.value.key == key
    assert problem in caught.value.problem.lower() or problem in caught.value.problem


def _mcap(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as stream:
        return [
            (channel.topic, message.log_time, message.data)
            for _, channel, message in make_reader(stream).iter_messages(log_time_order=False)
        ]


def test_record_since_starts_the_file_with_the_recent_past(tmp_path: Path) -> None:
    port = free_tcp_port()
    out = tmp_path / "since.mcap"
    with gateway_with_arm(port, streamed_s=4.0):
        subprocess.run(
            [
                *ARMADA,
                "record",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--keys",
                keys.arm_selector("joints"),
                "--keys",
                keys.arm_selector("errors"),
                "--since",
                "3s",
                "--duration",
                "1.5",
                "--out",
                str(out),
            ],
            check=True,
            timeout=60,
        )
    messages = _mcap(out)
    joints = [
        (log, payloads.Joints.decode(data))
        for topic, log, data in messages
        if topic == "/arm/a1/joints"
    ]
    # the history's samples carry the gateway's receive time as their log time; the live
    # ones, the recorder's (later)
    past = [sample for log, sample in joints if log == int(sample.ts * 1e9)]
    assert len(past) > 480, len(past)  # about 3 s at 200 Hz
    assert past[-1].ts - past[0].ts > 2.5
    assert joints[: len(past)] == [(int(s.ts * 1e9), s) for s in past], "the past comes first"
    assert len(joints) > len(past) + 100, "and the live stream after it"
    seqs = [sample.seq for _, sample in joints]
    assert seqs == sorted(set(seqs)), "a sample written twice"
    # from the past into the live stream without a hole (a loaded machine may drop a few
    # live samples: Zenoh's congestion control drops telemetry rather than block)
    assert seqs[len(past)] - seqs[len(past) - 1] <= 5
    assert len(seqs) >= 0.95 * (seqs[-1] - seqs[0] + 1)
    errors = [
        payloads.Errors.decode(data) for topic, _, data in messages if topic == "/arm/a1/errors"
    ]
    assert errors and errors[0].ts <= past[0].ts + 0.01  # errors: at the first datagram


def test_a_history_rebuilds_the_payloads_the_gateway_published_byte_for_byte() -> None:
    from armada.runtime.history_payloads import HistoryPayloads

    port = free_tcp_port()
    live: dict[tuple[str, int], bytes] = {}

    def kept(sample: zenoh.Sample) -> None:
        body = sample.payload.to_bytes()
        name = str(sample.key_expr).rsplit("/", 1)[1]
        live[(name, json.loads(body)["seq"])] = body

    with gateway_with_arm(port) as _, zenoh_client(port) as session:
        subscribers = [
            session.declare_subscriber(keys.arm_key("a1", name), kept)
            for name in ("state", "joints", "pose")
        ]
        wait_until(lambda: len(live) > 300, 10.0, "live samples")
        now = time.time()
        got = answer(session, "a1", now - 1.0, now)
        for subscriber in subscribers:
            subscriber.undeclare()
    assert got.first_seq is not None
    builder = HistoryPayloads("a1", ("state", "joints", "pose"))
    rebuilt = {
        (name, got.first_seq + index): payload
        for index, (ts, text) in enumerate(got.datagrams)
        for name, payload in builder.datagram(ts, got.first_seq + index, text.encode())
    }
    both = rebuilt.keys() & live.keys()
    assert len(both) > 300
    assert all(rebuilt[key] == live[key] for key in both)


def _answered(session: zenoh.Session, arm: str, seconds: float) -> HistoryAnswer | None:
    now = time.time()
    replies = ask(session, arm, keys.history_parameters(now - seconds, now))
    oks = [reply.ok for reply in replies if reply.ok is not None]
    return HistoryAnswer.decode(oks[0].payload.to_bytes()) if len(oks) == 1 else None


def _worker(supervisor: int, index: int) -> Any:
    import psutil

    for child in psutil.Process(supervisor).children():
        command = child.cmdline()
        if "--worker" in command and command[command.index("--worker") + 1] == str(index):
            return child
    return None


@pytest.mark.slow
def test_each_worker_answers_for_its_own_arms_and_a_worker_restart_begins_its_history_later(
    tmp_path: Path,
) -> None:
    zenoh_port = free_tcp_port()
    with (
        SimulatorThread([ArmSpec(model="RM65-B")] * 2, host="127.0.0.1") as sim,
        zenoh.open(listening_peer_config(zenoh_port)) as session,
    ):
        lines = ["[gateway]", 'id = "gw-history"', "workers = 2"]
        lines += ["[zenoh]", 'mode = "peer"', f'connect = ["tcp/127.0.0.1:{zenoh_port}"]']
        lines += ["[metrics]", f'listen = "127.0.0.1:{free_tcp_port()}"']
        for index, arm in enumerate(sim.arms):
            lines += ["[[arms]]", f'id = "a{index}"', 'host = "127.0.0.1"']
            lines += [f"port = {arm.tcp_port}", "udp_port = 0"]
        config = tmp_path / "gateway.toml"
        config.write_text("\n".join(lines) + "\n")
        log = (tmp_path / "gateway.log").open("wb")
        process = subprocess.Popen([*ARMADA, "gateway", "--config", str(config)], stderr=log)
        try:
            first: dict[str, HistoryAnswer] = {}

            def both_answer() -> bool:
                for arm in ("a0", "a1"):
                    got = _answered(session, arm, 1.0)
                    if got is None or len(got.datagrams) < 100:
                        return False
                    first[arm] = got
                return True

            wait_until(both_answer, 60.0, "both workers answering for their arms")
            # arms i::2: a0 is worker 0's, a1 worker 1's; kill worker 0, the supervisor
            # restarts it: a0's history begins again, a1's goes on
            killed_at = time.time()
            _worker(process.pid, 0).kill()

            def restarted() -> bool:
                got = _answered(session, "a0", 1.0)
                return got is not None and got.started_at > killed_at and len(got.datagrams) > 50

            wait_until(restarted, 60.0, "worker 0 back, answering for a0")
            a0 = _answered(session, "a0", 5.0)
            a1 = _answered(session, "a1", 5.0)
        finally:
            process.terminate()
            process.wait(20)
            log.close()
    assert a0 is not None and a1 is not None
    assert a0.started_at > killed_at > first["a0"].started_at
    assert a0.started_at > a0.since and all(ts >= a0.started_at for ts, _ in a0.datagrams)
    assert a1.started_at == first["a1"].started_at  # worker 1 kept its history
    assert a1.kept_since == first["a1"].kept_since  # ... and its oldest datagram


def test_datagrams_the_push_cycle_expected_and_that_did_not_come_are_counted_as_lost() -> None:
    port = free_tcp_port()
    with gateway_with_arm(port) as (sim, _), zenoh_client(port) as session:
        start = time.time()
        sim.inject(0, "drop", percent=50)
        time.sleep(1.0)
        sim.inject(0, "clear")
        time.sleep(0.5)
        got = answer(session, "a1", start, start + 1.0)
        calm_end = time.time()
        calm = answer(session, "a1", calm_end - 0.4, calm_end)
    # half of 1 s at 200 Hz dropped at the source: about 100 (the +-1 of the edges, and a
    # simulator slowed down by a loaded machine, come on top)
    assert got.lost is not None and 60 <= got.lost <= 200, got.lost
    assert 40 <= len(got.datagrams) <= 140
    assert calm.lost is not None and calm.lost < 40


def test_a_history_answer_bounds_what_a_consumer_parses() -> None:
    base = {"arm": "a1", "since": 1.0, "until": 2.0, "started_at": 0.0, "truncated": False}
    base["datagrams"] = []
    assert HistoryAnswer.decode(json.dumps(base)).lost is None  # unknown, never 0
    with pytest.raises(ValueError, match="is over"):
        HistoryAnswer.decode(b" " * (payloads.MAX_HISTORY_ANSWER_BYTES + 1))
    for bad in ({"since": math.nan}, {"lost": -1}, {"datagrams": [[math.inf, "{}"]]}):
        with pytest.raises(ValueError):
            HistoryAnswer.decode(json.dumps({**base, **bad}))
    too_many = [[1.5, "{}"]] * (payloads.MAX_HISTORY_DATAGRAMS + 1)
    with pytest.raises(ValueError):
        HistoryAnswer.decode(json.dumps({**base, "datagrams": too_many}))

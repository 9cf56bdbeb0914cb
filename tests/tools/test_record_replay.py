"""``armada record`` and ``armada replay``: MCAP files of a real Zenoh stream, and back.

The recorder runs as a process (a Zenoh client of a peer this test opens on 127.0.0.1);
files are read back with the ``mcap`` library's own readers. A file cut by SIGKILL or by
a full disk (``prlimit --fsize``) must read up to its last complete chunk.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import orjson
import pytest
import zenoh
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from armada.contract import keys, payloads
from armada.runtime import mcapfile, rawlog
from armada.tools import record
from armada.tools.replay import FileInfo, iter_messages
from testbed.gateway import free_tcp_port, listening_peer_config
from testbed.paths import REPO
from testbed.processes import ARMADA, LineReader
from testbed.waiting import wait_until

STOP_TIMEOUT_S = 10.0


# --- helpers -------------------------------------------------------------------------------


class Child:
    """A child process with its stderr lines collected."""

    def __init__(self, args: list[str]) -> None:
        self.args = args
        self.proc = subprocess.Popen(
            args,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        assert self.proc.stderr is not None
        self.stderr = LineReader(self.proc.stderr)

    def samples(self) -> int:
        """The latest progress line's sample count."""
        for line in reversed(self.stderr.lines):
            if line.startswith("recording: "):
                return int(line.split()[1])
        return 0

    def stop(self, sig: signal.Signals = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(STOP_TIMEOUT_S)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()


@contextmanager
def recorder(port: int, out: Path, *extra: str, prefix: list[str] | None = None) -> Iterator[Child]:
    args = [*(prefix or []), *ARMADA, "record", "--connect", f"tcp/127.0.0.1:{port}"]
    child = Child([*args, "--out", str(out), "--progress", "0.1", *extra])
    try:
        child.stderr.wait_for("recording ")
        yield child
    finally:
        child.stop(signal.SIGKILL)


@contextmanager
def peer(port: int) -> Iterator[zenoh.Session]:
    session = zenoh.open(listening_peer_config(port))
    try:
        yield session
    finally:
        session.close()


def matched(publisher: zenoh.Publisher) -> None:
    def matching() -> bool:
        status: Any = publisher.matching_status  # the stubs say bool; it is a MatchingStatus
        return bool(status.matching)

    wait_until(matching, 10, "the recorder's subscription")


def joints(arm: str, seq: int, ts: float) -> payloads.Joints:
    return payloads.Joints(
        arm=arm,
        ts=ts,
        seq=seq,
        position_deg=[0.0, 20.0, 0.0, 70.0, 0.0, 90.0, float(seq)],
        current_ma=[137.4, 1801.2, 847.1, 240.1, 270.3, -52.3, 20.7],
        voltage_v=[24.0] * 7,
        temperature_c=[32.3, 32.6, 33.9, 33.8, 34.7, 35.9, 37.8],
        enabled=[True] * 7,
        error_code=[0] * 7,
    )


def alarm_event(state: payloads.AlarmState = "raised") -> payloads.AlarmEvent:
    return payloads.AlarmEvent(
        id="0123456789abcdef",
        arm="a1",
        kind="arm_error",
        state=state,
        severity="critical",
        code=0x100D,
        hex="0x100D",
        text="collision detected",
        raised_at=1_800_000_000.0,
    )


def stream_messages(path: Path) -> tuple[list[Any], BaseException | None]:
    """Every message the ``mcap`` StreamReader gets out of the file, and what stopped it."""
    found: list[Any] = []
    with path.open("rb") as f:
        try:
            for item in StreamReader(f, validate_crcs=True).records:
                if type(item).__name__ == "Message":
                    found.append(item)
        except Exception as exc:  # the cut
            return found, exc
    return found, None


# --- schemas and times ---------------------------------------------------------------------

FOXGLOVE_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def assert_foxglove_readable(schema: dict[str, Any], path: str = "") -> None:
    """What Foxglove's JSON Schema reader (parseJsonSchema) accepts: one type per field."""
    assert schema.get("type") == "object", path
    for name, field in schema["properties"].items():
        where = f"{path}.{name}"
        assert field.get("type") in FOXGLOVE_TYPES, where
        if field["type"] == "object":
            assert_foxglove_readable(field, where)
        if field["type"] == "array":
            item = field["items"]
            assert item.get("type") in FOXGLOVE_TYPES - {"array"}, where
            if item["type"] == "object":
                assert_foxglove_readable(item, where)


def assert_fields_in_schema(body: Any, schema: dict[str, Any], path: str = "") -> None:
    if schema.get("type") == "object" and schema["properties"] and isinstance(body, dict):
        for name, value in body.items():
            assert name in schema["properties"], f"{path}.{name} not in the schema"
            assert_fields_in_schema(value, schema["properties"][name], f"{path}.{name}")
    if schema.get("type") == "array" and isinstance(body, list) and body:
        assert_fields_in_schema(body[0], schema["items"], path + "[0]")


MODELS: list[type[payloads.Payload]] = [*payloads.ARM_PAYLOADS.values(), payloads.AlarmEvent]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.__name__)
def test_every_payload_schema_is_one_foxglove_reads(model: type[payloads.Payload]) -> None:
    schema = mcapfile.json_schema(model)
    assert schema["title"] == f"armada.contract.payloads.{model.__name__}"
    assert "$defs" not in json.dumps(schema) and "anyOf" not in json.dumps(schema)
    assert_foxglove_readable(schema)
    assert set(model.model_fields) == set(schema["properties"])


def test_a_full_state_payload_has_every_field_in_its_schema() -> None:
    sample = Path(REPO, "tests/data/current-7dof-plus.json").read_bytes()
    from armada.contract.protocol.decode import decode_datagram
    from armada.runtime import payloads as gw

    state = decode_datagram(sample)
    body = {"arm": "a1", "ts": 1.0, "seq": 1, "joints": gw.joints_body(state.joints)}
    body["pose"] = gw.pose_body(state.pose)
    assert_fields_in_schema(body, mcapfile.json_schema(payloads.State))
    assert_fields_in_schema(alarm_event().model_dump(), mcapfile.json_schema(payloads.AlarmEvent))


def test_keys_get_their_payload_models() -> None:
    assert mcapfile.model_for_key(keys.arm_key("a1", "joints")) is payloads.Joints
    assert mcapfile.model_for_key(keys.arm_key("a1", "link", "site"), "site") is payloads.Link
    assert mcapfile.model_for_key(keys.fleet_alarm_key("a1", "arm_error")) is payloads.AlarmEvent
    assert mcapfile.model_for_key("arm/a1/custom") is None
    assert mcapfile.schema_for_key("somewhere/else") is mcapfile.ANY_JSON


def test_the_publish_time_is_the_payloads_ts() -> None:
    gateway_body = b'{"arm":"a1","ts":1797190101.1358,"seq":500,"position_deg":[0.0]}'
    assert mcapfile.payload_ts_ns(gateway_body) == int(1797190101.1358 * 1e9)
    model_body = joints("a1", 3, 1797190102.5).encode()
    assert mcapfile.payload_ts_ns(model_body) == int(1797190102.5 * 1e9)
    assert mcapfile.payload_ts_ns(b'{"ts": 1797190103}') == 1797190103 * 10**9
    assert mcapfile.payload_ts_ns(alarm_event().encode()) is None
    assert mcapfile.payload_ts_ns(b"not json") is None
    assert mcapfile.payload_ts_ns(b'{"ts":"soon"}') is None


# --- recording a live stream ---------------------------------------------------------------


def test_record_writes_every_sample_on_its_own_channel(tmp_path: Path) -> None:
    port, out = free_tcp_port(), tmp_path / "rec.mcap"
    sent: dict[str, list[bytes]] = {}
    with peer(port) as session, recorder(port, out) as child:
        jkey, akey = keys.arm_key("a1", "joints"), keys.fleet_alarm_key("a1", "arm_error")
        # BLOCK: a loaded machine drops none of the 50 back-to-back puts
        pub = session.declare_publisher(jkey, congestion_control=zenoh.CongestionControl.BLOCK)
        matched(pub)
        token = session.liveliness().declare_token(keys.alive_key("a1"))
        for seq in range(50):
            body = joints("a1", seq, time.time()).encode()
            pub.put(body)
            sent.setdefault(jkey, []).append(body)
        for key, body in [
            (akey, alarm_event().encode()),
            (akey, alarm_event("cleared").encode()),
            ("arm/a1/custom", b'{"anything": [1, 2]}'),
            ("fleet/other", b'{"x": 1}'),
        ]:
            session.put(key, body)
            sent.setdefault(key, []).append(body)
        token.undeclare()
        wait_until(lambda: child.samples() >= 56, 30, "56 samples recorded")
        assert child.stop() == 0
        assert "recorded 56 samples on 5 channels" in child.stderr.text()
        assert "dropped 0 (writer behind)" in child.stderr.text()

    with out.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 56 + 2  # + the active alarms, twice
        got: dict[str, list[Any]] = {}
        for schema, channel, message in reader.iter_messages():
            assert channel.topic.startswith("/")
            got.setdefault(channel.topic[1:], []).append((schema, channel, message))
    assert set(got) == {*sent, keys.alive_key("a1"), record.ACTIVE_ALARMS_TOPIC[1:]}
    for key, bodies in sent.items():
        assert [m.data for _, _, m in got[key]] == bodies, key
    schema, channel, _ = got[jkey][0]
    assert channel.message_encoding == "json" and schema is not None
    assert schema.name == "armada.contract.payloads.Joints" and schema.encoding == "jsonschema"
    assert json.loads(schema.data) == mcapfile.json_schema(payloads.Joints)
    assert got[akey][0][0].name == "armada.contract.payloads.AlarmEvent"
    assert got["arm/a1/custom"][0][0].name == "armada.Json"
    for _, _, message in got[jkey]:
        ts_ns = int(orjson.loads(message.data)["ts"] * 1e9)
        assert message.publish_time == ts_ns
        assert 0 <= message.log_time - ts_ns < 5 * 10**9  # received after it was sent
    for _, _, message in got[akey]:
        assert message.publish_time == message.log_time  # no ts: the receive time
    alive = got[keys.alive_key("a1")]
    assert [json.loads(m.data) for _, _, m in alive] == [{"alive": True}, {"alive": False}]
    assert alive[0][1].metadata == {"armada.kind": "liveliness"}
    derived = got[record.ACTIVE_ALARMS_TOPIC[1:]]
    assert derived[0][1].metadata == {"armada.kind": "derived"}
    first, second = (json.loads(m.data) for _, _, m in derived)
    assert first["count"] == 1 and first["alarms"][0]["text"] == "collision detected"
    assert second == {"alarms": [], "count": 0}


def test_record_refuses_to_overwrite_and_says_when_nothing_answers(tmp_path: Path) -> None:
    out = tmp_path / "exists.mcap"
    out.write_bytes(b"keep me")
    done = subprocess.run(
        [*ARMADA, "record", "--out", str(out), "--connect", "tcp/127.0.0.1:1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 2 and "exists" in done.stderr
    assert out.read_bytes() == b"keep me"


def _flood(session: zenoh.Session, child: Child, until_bytes: int, timeout_s: float = 15) -> int:
    """State-sized samples as fast as the recorder takes them, until the file has this much."""
    block = zenoh.CongestionControl.BLOCK  # paced by the recorder: nothing lost on the way
    pub = session.declare_publisher(keys.arm_key("a1", "state"), congestion_control=block)
    matched(pub)
    seq = 0
    deadline = time.monotonic() + timeout_s
    while child.proc.poll() is None and time.monotonic() < deadline:
        for _ in range(200):
            filler = os.urandom(300).hex().encode()  # 600 bytes that zstd cannot squeeze away
            body = b'{"arm":"a1","ts":%r,"seq":%d,"x":"%s"}' % (time.time(), seq, filler)
            pub.put(body)
            seq += 1
        if _written_bytes(child) >= until_bytes:
            break
        time.sleep(0.01)
    return seq


def _written_bytes(child: Child) -> float:
    for line in reversed(child.stderr.lines):
        if line.startswith("recording: "):
            return float(line.split(", ")[2].split()[0]) * 1e6
    return 0.0


def _assert_contiguous(messages: list[Any]) -> None:
    seqs = [orjson.loads(m.data)["seq"] for m in messages]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_a_file_cut_by_sigkill_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    port, out = free_tcp_port(), tmp_path / "killed.mcap"
    with peer(port) as session, recorder(port, out) as child:
        _flood(session, child, until_bytes=3_000_000)
        assert child.stop(signal.SIGKILL) == -signal.SIGKILL
    with out.open("rb") as f, pytest.raises(McapError):
        make_reader(f).get_summary()  # no summary: the file really is cut
    messages, cut = stream_messages(out)
    assert cut is not None
    assert len(messages) > 1000
    _assert_contiguous(messages)
    info = FileInfo()
    with out.open("rb") as f:
        replayed = sum(1 for _ in iter_messages(f, info))
    assert info.cut and replayed == len(messages)


@pytest.mark.skipif(shutil.which("prlimit") is None and not os.environ.get("CI"), reason="prlimit")
def test_a_full_disk_stops_the_recording_and_leaves_a_readable_file(tmp_path: Path) -> None:
    port, out, limit = free_tcp_port(), tmp_path / "full.mcap", 2_500_000
    with (
        peer(port) as session,
        recorder(port, out, prefix=["prlimit", f"--fsize={limit}"]) as child,
    ):
        _flood(session, child, until_bytes=limit * 10)  # until the recorder gives up
        assert child.proc.wait(STOP_TIMEOUT_S) == 1
        text = child.stderr.text()
        assert "readable up to its last complete chunk" in text, text
    assert 1_000_000 < out.stat().st_size <= limit
    messages, cut = stream_messages(out)
    assert isinstance(cut, EndOfFile)  # cut back to a record boundary: nothing half-written
    assert len(messages) > 500
    assert f"last complete chunk ({len(messages)} samples)" in text
    _assert_contiguous(messages)


def test_a_cut_anywhere_loses_only_the_chunk_it_falls_in(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mcapfile, "CHUNK_BYTES", 20_000)
    path = tmp_path / "whole.mcap"
    sink = mcapfile.McapSink(path=path)
    sink.open()
    channel = sink.channel_for(keys.arm_key("a1", "joints"), mcapfile.KIND_SAMPLE)
    for seq in range(2000):
        sink.write(channel, joints("a1", seq, 1_800_000_000.0 + seq).encode(), seq + 1, seq + 1)
    sink.close()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) > 20
    data = path.read_bytes()
    for index in range(1, len(chunks), 3):
        chunk = chunks[index]
        cut_at = chunk.chunk_start_offset + chunk.chunk_length // 2
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:cut_at])
        messages, error = stream_messages(cut)
        assert error is not None
        assert len(messages) == chunks[index - 1].message_end_time  # log times are 1..n
        info = FileInfo()
        with cut.open("rb") as f:
            assert sum(1 for _ in iter_messages(f, info)) == len(messages)
        assert info.cut


# --- replay into a fresh fleet service -----------------------------------------------------

#: (arm, fault to inject, what clears it, the alarm kinds it raises), played one after another
SCENARIO: list[tuple[str, dict[str, Any], dict[str, Any], tuple[str, ...]]] = [
    ("e1", {"fault": "arm_err", "code": 0x100D}, {"fault": "clear"}, ("arm_error",)),
    ("j1", {"fault": "joint_err", "joint": 3, "bits": 8}, {"fault": "clear"}, ("joint_error",)),
    ("x1", {"fault": "estop"}, {"fault": "clear"}, ("emergency_stop",)),
    # the gateway withdraws the arm's liveliness token: replayed from the recording
    ("q1", {"fault": "stop_push"}, {"fault": "resume_push"}, ("arm_offline",)),
]
SCENARIO_ARMS = [arm for arm, *_ in SCENARIO]


def _transitions(events: list[payloads.AlarmEvent]) -> list[tuple[Any, ...]]:
    return [(e.arm, e.kind, e.state, e.severity, e.code, e.joint, e.text) for e in events]


def test_a_replayed_incident_raises_and_clears_the_same_alarms(tmp_path: Path) -> None:
    from fleet.service import FleetThread
    from gateway.app import GatewayThread
    from gateway.config import parse_config
    from gateway.push import PushPolicy
    from simulator import ArmSpec, SimulatorThread
    from testbed.fleet import alarm_watcher, fleet_config, zenoh_clients
    from testbed.processes import router_process

    out = tmp_path / "incident.mcap"
    specs = [ArmSpec(motion=False), ArmSpec(dof=7, motion=False), ArmSpec(), ArmSpec(motion=False)]
    policy = PushPolicy(check_interval_s=0.5, backoff_initial_s=0.1, backoff_max_s=0.5)
    with router_process(free_tcp_port()) as live, SimulatorThread(specs, base_port=0) as sim:
        arms = [
            {"id": arm, "host": "127.0.0.1", "port": sim.arms[i].tcp_port, "udp_port": 0}
            | {"cycle": 10, "custom": {"arm_current_status": True}}
            for i, arm in enumerate(SCENARIO_ARMS)
        ]
        gateway = parse_config(
            {
                "gateway": {"id": "gw-replay-test", "check_interval": 0.5},
                "zenoh": {"mode": "client", "connect": [live.endpoint]},
                "metrics": {"listen": "127.0.0.1:0"},
                "arms": arms,
            },
            source="<test>",
        )
        recorded_at = fleet_config(tmp_path / "a.sqlite3", connect=[live.endpoint])
        with (
            GatewayThread(gateway, policy=policy),
            FleetThread(recorded_at),
            zenoh_clients(live.endpoint) as (session,),
            alarm_watcher(session) as watcher,
        ):
            wait_until(lambda: all(a.datagrams_sent > 40 for a in sim.arms), 20, "every arm")
            port = int(live.endpoint.rsplit(":", 1)[1])
            with recorder(port, out) as child:
                wait_until(lambda: child.samples() > 100, 10, "the stream in the recording")
                for index, (arm, fault, clear, kinds) in enumerate(SCENARIO):
                    params = dict(fault)
                    sim.inject(index, params.pop("fault"), **params)
                    for kind in kinds:
                        watcher.wait_for(arm, kind, "raised")
                    sim.inject(index, clear["fault"])
                    for kind in kinds:
                        watcher.wait_for(arm, kind, "cleared")
                time.sleep(0.3)  # the last events reach the recorder
                assert child.stop() == 0
    with out.open("rb") as f:
        recorded = [
            payloads.AlarmEvent.decode(m.data)
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
            if c.topic.startswith("/fleet/alarms/")
        ]
    expected = _transitions(recorded)
    assert len(expected) >= 8  # each alarm raised and cleared (and others the faults bring)
    assert {k for *_, kinds in SCENARIO for k in kinds} <= {e[1] for e in expected}

    with router_process(free_tcp_port()) as fresh:
        replayed_at = fleet_config(tmp_path / "b.sqlite3", connect=[fresh.endpoint])
        with (
            FleetThread(replayed_at),
            zenoh_clients(fresh.endpoint) as (session,),
            alarm_watcher(session) as watcher,
        ):
            done = subprocess.run(
                [*ARMADA, "replay", str(out), "--connect", fresh.endpoint],
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=60,
                check=False,
            )
            assert done.returncode == 0, done.stderr
            assert "replaying" in done.stderr and "arm/**" in done.stderr
            wait_until(lambda: len(watcher.snapshot()) >= len(expected), 10, "the alarms")
            got = _transitions(watcher.snapshot())
    # the replay's end withdraws the recorded tokens: arm_offline follows, after the incident
    assert got[: len(expected)] == expected
    assert all(t[1] == "arm_offline" and t[2] == "raised" for t in got[len(expected) :])


# --- the raw datagram recording ------------------------------------------------------------


def _raw_files(directory: Path) -> list[Path]:
    return sorted(directory.glob(rawlog.FILE_GLOB))


def _raw_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == rawlog.PROFILE
        return [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]


def test_raw_datagrams_are_recorded_per_arm_byte_for_byte(tmp_path: Path) -> None:
    recorder = rawlog.RawRecorder.open(tmp_path / "raw", 2_000_000, 3600.0)
    sent = []
    for i in range(300):
        arm, data = f"arm{i % 3}", b'{"state":"joint_state","n":%d}' % i
        recorder.write(arm, 1_800_000_000.0 + i / 100, data)
        sent.append((arm, int((1_800_000_000.0 + i / 100) * 1e9), data))
    recorder.write("arm0", 1.0, b"x" * (rawlog.MAX_DATAGRAM_BYTES + 1))  # over the bound
    recorder.close()
    assert (recorder.stats.written, recorder.stats.dropped, recorder.error) == (300, 1, None)
    (path,) = _raw_files(tmp_path / "raw")
    assert _raw_messages(path) == sent
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert sorted(c.topic for c in summary.channels.values()) == ["arm0", "arm1", "arm2"]
    assert {c.message_encoding for c in summary.channels.values()} == {rawlog.MESSAGE_ENCODING}


def test_raw_files_rotate_by_size_and_age_and_the_oldest_go(tmp_path: Path) -> None:
    directory = tmp_path / "raw"
    recorder = rawlog.RawRecorder.open(directory, rawlog.MIN_FILE_BYTES, 3600.0, max_files=3)
    for i in range(6000):  # about 7 MB that does not compress: six or more files
        recorder.write("arm1", 1_800_000_000.0 + i / 200, os.urandom(1200))
    recorder.close()
    files = _raw_files(directory)
    assert recorder.stats.files >= 6 and len(files) == 3  # the newest three kept
    assert all(len(_raw_messages(f)) > 0 for f in files)
    # A file ends with the chunk that took it to max_bytes: at most max_bytes (what came
    # before, in chunks flushed by age) + one chunk + its index (docs/recording.md).
    bound = rawlog.MIN_FILE_BYTES + rawlog.CHUNK_BYTES + 128 * 1024
    assert all(f.stat().st_size < bound for f in files), [f.stat().st_size for f in files]

    aged = rawlog.RawRecorder.open(tmp_path / "aged", rawlog.MIN_FILE_BYTES, rawlog.MIN_AGE_S)
    first = aged.current_file
    aged.write("arm1", 1.0, b"before")
    wait_until(lambda: aged.current_file != first, 5, "a new file after max_age_s")
    aged.write("arm1", 2.0, b"after")
    aged.close()
    before, after = _raw_files(tmp_path / "aged")[:2]
    assert [m[2] for m in _raw_messages(before)] == [b"before"]
    assert b"after" in [m[2] for m in _raw_messages(after)]


def test_a_recorder_restarted_within_the_same_second_takes_the_next_name(
    tmp_path: Path,
) -> None:
    """A gateway (or a worker) restarted at once opens its first file in the second its
    last run opened one: the name is taken, the next serial number is used."""
    directory = tmp_path / "raw"
    runs: list[Path] = []
    for run in range(3):
        recorder = rawlog.RawRecorder.open(directory, 2_000_000, 3600.0)
        recorder.write("arm1", 1.0, f"run {run}".encode())
        assert recorder.current_file is not None
        runs.append(recorder.current_file)
        recorder.close()
    files = _raw_files(directory)
    assert len(set(runs)) == 3 and sorted(runs) == files
    assert [[m[2] for m in _raw_messages(f)] for f in files] == [[b"run 0"], [b"run 1"], [b"run 2"]]


def test_a_raw_recording_replays_into_a_gateways_udp_port(tmp_path: Path) -> None:
    import socket

    from gateway.app import GatewayThread
    from simulator.faults import FaultState
    from simulator.signals import Layout, SignalModel
    from simulator.spec import ArmSpec
    from testbed.gateway import Collector, gateway_config, zenoh_client

    model = SignalModel(ArmSpec(model="RM75-6F", motion=False), index=0, start_s=0.0)
    datagrams = [orjson.dumps(model.datagram(i * 0.05, Layout(), FaultState())) for i in range(40)]
    recorder = rawlog.RawRecorder.open(tmp_path / "raw", 2_000_000, 3600.0)
    for i, data in enumerate(datagrams):
        recorder.write("r1", 1_800_000_000.0 + i * 0.05, data)  # 20 Hz for 2 s
    recorder.close()
    (path,) = _raw_files(tmp_path / "raw")

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        udp_port = probe.getsockname()[1]
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as closed:
        closed.bind(("127.0.0.1", 0))
        controller_port = closed.getsockname()[1]  # nothing listens: no push, just data
    zenoh_port = free_tcp_port()
    arm = {"id": "r1", "port": controller_port, "udp_port": udp_port}
    with (
        GatewayThread(gateway_config([arm], zenoh_port=zenoh_port)),
        zenoh_client(zenoh_port) as session,
    ):
        collector = Collector()
        subscriber = session.declare_subscriber(keys.arm_key("r1", "joints"), collector)
        started = time.monotonic()
        done = subprocess.run(
            [*ARMADA, "replay", str(path), "--udp", f"127.0.0.1:{udp_port}"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        elapsed = time.monotonic() - started
        assert done.returncode == 0, done.stderr
        assert "replayed 40 datagrams of 40" in done.stderr
        wait_until(lambda: len(collector.bodies()) >= 40, 10, "the gateway's joints")
        subscriber.undeclare()
    assert elapsed >= 1.9  # 2 s of datagrams at their original timing
    bodies = collector.bodies()
    assert [b["seq"] for b in bodies] == list(range(1, 41))
    from armada.contract.protocol.decode import decode_datagram

    assert bodies[-1]["temperature_c"] == decode_datagram(datagrams[-1]).joints.temperature_c


def test_raw_replay_sends_to_loopback_only_unless_allowed(tmp_path: Path) -> None:
    from armada.tools.replay import parse_udp_targets

    assert parse_udp_targets(["127.0.0.1:9"], allow_remote=False) == {"": ("127.0.0.1", 9)}
    assert parse_udp_targets(["a1=[::1]:9"], allow_remote=False) == {"a1": ("::1", 9)}
    for bad in ("192.0.2.1:9", "localhost:9", "127.0.0.1", "127.0.0.1:0"):
        with pytest.raises(ValueError):
            parse_udp_targets([bad], allow_remote=False)
    assert parse_udp_targets(["192.0.2.1:9"], allow_remote=True) == {"": ("192.0.2.1", 9)}
    recorder = rawlog.RawRecorder.open(tmp_path / "raw", 2_000_000, 3600.0)
    recorder.write("r1", 1.0, b"{}")
    recorder.close()
    (path,) = _raw_files(tmp_path / "raw")
    for args in ([], ["--udp", "192.0.2.1:9"]):
        done = subprocess.run(
            [*ARMADA, "replay", str(path), *args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        assert done.returncode == 2 and "--udp" in done.stderr, done.stderr


RAW_FILL = """
import os, sys, time
from pathlib import Path
from armada.runtime import rawlog
recorder = rawlog.RawRecorder.open(Path(sys.argv[1]), 64_000_000, 3600.0)
for i in range(4000):
    recorder.write("arm1", 1_800_000_000.0 + i / 200, os.urandom(1000))
    time.sleep(0.0002)
recorder.close()
print(recorder.stats.written, recorder.stats.dropped, recorder.stats.write_errors)
"""


@pytest.mark.skipif(shutil.which("prlimit") is None and not os.environ.get("CI"), reason="prlimit")
def test_a_full_disk_ends_the_raw_recording_at_its_last_chunk(tmp_path: Path) -> None:
    limit = 2_500_000
    done = subprocess.run(
        ["prlimit", f"--fsize={limit}", sys.executable, "-c", RAW_FILL, str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    written, dropped, errors = (int(n) for n in done.stdout.split())
    assert errors == 1 and dropped > 0 and written + dropped == 4000
    assert "raw recording stopped" in done.stderr
    (path,) = _raw_files(tmp_path)
    assert path.stat().st_size <= limit
    messages, cut = stream_messages(path)
    assert isinstance(cut, EndOfFile) and len(messages) > 1000


def _small_recording(path: Path, prefix: str) -> list[bytes]:
    """A file as ``armada record --prefix`` writes it: joints 0.1 s apart, a token, a derived."""
    sink = mcapfile.McapSink(path=path, prefix=prefix)
    sink.open()
    key = keys.arm_key("a1", "joints", prefix)
    channel = sink.channel_for(key, mcapfile.KIND_SAMPLE)
    token = sink.channel_for(keys.alive_key("a1", prefix), mcapfile.KIND_LIVELINESS)
    derived = sink.derived_channel(record.ACTIVE_ALARMS_TOPIC, record.active_alarms_schema())
    start_ns = 1_800_000_000 * 10**9
    sink.write(token, b'{"alive":true}', start_ns, start_ns)
    sink.write(derived, b'{"alarms":[],"count":0}', start_ns, start_ns)
    bodies = [joints("a1", seq, 1_800_000_000.0 + seq / 10).encode() for seq in range(11)]
    for seq, body in enumerate(bodies):
        at_ns = start_ns + seq * 10**8
        sink.write(channel, body, at_ns, at_ns)
    sink.close()
    return bodies


def test_replay_moves_keys_to_another_prefix_keeps_time_and_loops(tmp_path: Path) -> None:
    path = tmp_path / "site.mcap"
    bodies = _small_recording(path, "site-a")
    port = free_tcp_port()
    got: list[tuple[str, bytes, float]] = []
    tokens: list[str] = []
    with peer(port) as session:
        subscriber = session.declare_subscriber(
            "**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes(), time.monotonic()))
        )
        liveliness = session.liveliness().declare_subscriber(
            "replay/arm/*/alive",
            lambda s: tokens.append(
                f"{'PUT' if s.kind == zenoh.SampleKind.PUT else 'DEL'}:{s.key_expr}"
            ),
        )
        options = ["--key-prefix", "replay", "--speed", "2", "--loop"]
        replay = Child(
            [*ARMADA, "replay", str(path), "--connect", f"tcp/127.0.0.1:{port}", *options]
        )
        try:
            wait_until(lambda: len(got) >= 3 * len(bodies), 15, "three passes")
            assert replay.stop() == 0, replay.stderr.text()
        finally:
            replay.stop(signal.SIGKILL)
        subscriber.undeclare()
        liveliness.undeclare()
    assert {key for key, _, _ in got} == {"replay/arm/a1/joints"}  # no derived, no site-a
    first = [data for _, data, _ in got[: len(bodies)]]
    assert first == bodies and [d for _, d, _ in got[len(bodies) : 2 * len(bodies)]] == bodies
    span_s = got[len(bodies) - 1][2] - got[0][2]
    assert 0.4 <= span_s < 0.9  # 1 s of recording at speed 2
    assert tokens[0] == "PUT:replay/arm/a1/alive" and "DEL:replay/arm/a1/alive" in tokens


def test_record_stops_after_its_duration_with_a_valid_file(tmp_path: Path) -> None:
    port, out = free_tcp_port(), tmp_path / "short.mcap"
    with peer(port):
        options = ["--out", str(out), "--duration", "0.5", "--keys", "nothing/here"]
        child = Child([*ARMADA, "record", "--connect", f"tcp/127.0.0.1:{port}", *options])
        assert child.proc.wait(STOP_TIMEOUT_S) == 0, child.stderr.text()
    assert "recorded 0 samples on 0 channels" in child.stderr.text()
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 0

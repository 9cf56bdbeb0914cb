"""Every tool on the bus joins a site made by ``armada certs init`` with the role it needs.

One site per module (mutual TLS and access control, key prefix ``plant-7``), one
``armada router --config <site>/router.json5`` process, a gateway-role session that
publishes arms as a gateway does, and a fleet service with ``fleet.json5``. Each tool runs
as its own process with ``--zenoh-config <site>/<role>.json5 --key-prefix plant-7``:
watch, alarms, record and foxglove as ``reader``; ack and forget as ``operator``; replay
as ``gateway`` (it publishes on ``arm/**``, which only the gateway identity may).
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from armada.contract import keys, payloads
from fleet.service import FleetThread
from testbed.fleet import (
    SyntheticArms,
    alarm_watcher,
    fleet_config,
    secured_site,
    site_router,
)
from testbed.processes import ARMADA, ArmadaProcess, run_armada
from testbed.waiting import wait_until

PREFIX = "plant-7"
OPEN_TIMEOUT_S = 10.0
TOOL_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return secured_site(tmp_path_factory.mktemp("site"), prefix=PREFIX)


@pytest.fixture(scope="module")
def router(site: Path) -> Iterator[ArmadaProcess]:
    with site_router(site) as process:
        yield process


def open_role(site: Path, role: str) -> zenoh.Session:
    """A session of the role's own config (the router may still be starting)."""
    found: list[zenoh.Session] = []

    def opened() -> bool:
        try:
            found.append(zenoh.open(zenoh.Config.from_file(str(site / f"{role}.json5"))))
        except zenoh.ZError:
            return False
        return True

    wait_until(opened, OPEN_TIMEOUT_S, f"a {role} session")
    return found[0]


@pytest.fixture(scope="module")
def gateway(site: Path, router: ArmadaProcess) -> Iterator[zenoh.Session]:
    with open_role(site, "gateway") as session:
        yield session


@pytest.fixture(scope="module")
def reader(site: Path, router: ArmadaProcess) -> Iterator[zenoh.Session]:
    with open_role(site, "reader") as session:
        yield session


@pytest.fixture(scope="module")
def fleet(
    site: Path, router: ArmadaProcess, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[None]:
    journal = tmp_path_factory.mktemp("fleet") / "journal.sqlite3"
    zenoh_section = {"config_file": str(site / "fleet.json5"), "key_prefix": PREFIX}
    with FleetThread(fleet_config(journal, zenoh=zenoh_section)):
        yield


def role_options(site: Path, role: str) -> list[str]:
    return ["--zenoh-config", str(site / f"{role}.json5"), "--key-prefix", PREFIX]


def test_watch_joins_as_a_reader(
    site: Path, gateway: zenoh.Session, reader: zenoh.Session, fleet: None
) -> None:
    with (
        alarm_watcher(reader, PREFIX) as watcher,
        SyntheticArms(gateway, ["w1"], prefix=PREFIX, period_s=0.5) as arms,
    ):
        arms.set_errors("w1", 0x100D)
        watcher.wait_for("w1", "arm_error", "raised")
        done = run_armada(
            "watch", "--plain", "--duration", "6", *role_options(site, "reader"),
            timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "w1: status idle, push streaming" in done.stdout
    assert "alarms 1 (1 critical): arm_error" in done.stdout  # the fleet service's answer


def test_alarms_as_a_reader_ack_and_forget_as_an_operator(
    site: Path, gateway: zenoh.Session, reader: zenoh.Session, fleet: None
) -> None:
    with (
        alarm_watcher(reader, PREFIX) as watcher,
        SyntheticArms(gateway, ["o1"], prefix=PREFIX, period_s=0.5) as arms,
    ):
        arms.set_errors("o1", 0x100D)
        raised = watcher.wait_for("o1", "arm_error", "raised")
        listed = run_armada(
            "alarms", "--json", "--active", "--arm", "o1", *role_options(site, "reader"),
            timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
        assert listed.returncode == 0, listed.stderr
        assert [a["id"] for a in json.loads(listed.stdout)] == [raised.id]

        # a reader may not acknowledge: the router shows it no fleet/ack (exit 3)
        refused = run_armada(
            "ack", raised.id, "--timeout", "1.5", *role_options(site, "reader"),
            timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
        assert refused.returncode == 3, refused.stderr
        acked = run_armada(
            "ack", raised.id, "--by", "op", *role_options(site, "operator"),
            timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
        assert acked.returncode == 0, acked.stderr
        assert acked.stdout.startswith(f"acknowledged {raised.id} by op")
        assert watcher.wait_for("o1", "arm_error", "acknowledged").acked_by == "op"

        forgot = run_armada(
            "forget", "o1", "--by", "op", "--reason", "retired", *role_options(site, "operator"),
            timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
        assert forgot.returncode == 0, forgot.stderr
        assert forgot.stdout.startswith("forgot o1 by op: 1 alarm(s) cleared")
        cleared = watcher.wait_for("o1", "arm_error", "cleared")
        assert (cleared.detail or {})["cleared_because"] == "arm forgotten by op: retired"


def _summary_count(text: str, pattern: str) -> int:
    found = re.search(pattern, text)
    assert found is not None, text
    return int(found[1])


def test_record_as_a_reader_and_replay_as_a_gateway(
    site: Path, gateway: zenoh.Session, reader: zenoh.Session, tmp_path: Path
) -> None:
    out = tmp_path / "site.mcap"
    record = subprocess.Popen(
        [*ARMADA, "record", "--out", str(out), "--progress", "0", *role_options(site, "reader")],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with SyntheticArms(gateway, ["r1"], prefix=PREFIX, period_s=0.1):
            wait_until(lambda: out.exists() and out.stat().st_size > 0, 15, "the recording")
            threading.Event().wait(2.0)  # two seconds of r1 on the bus, some 80 samples
        record.send_signal(signal.SIGTERM)
        _, stderr = record.communicate(timeout=TOOL_TIMEOUT_S)
    finally:
        if record.poll() is None:
            record.kill()
            record.wait()
    assert record.returncode == 0, stderr
    assert _summary_count(stderr, r"recorded (\d+) samples") > 0
    with out.open("rb") as stream:
        recorded = {channel.topic for _, channel, _ in make_reader(stream).iter_messages()}
    status_key = keys.arm_key("r1", "status", PREFIX)
    assert any(status_key in topic for topic in recorded), recorded

    got: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append(payloads.Status.decode(sample.payload.to_bytes()).arm)

    subscriber = reader.declare_subscriber(status_key, on_sample)
    try:
        replayed = run_armada(
            "replay", str(out), "--speed", "4", *role_options(site, "gateway"),
            timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
        assert replayed.returncode == 0, replayed.stderr
        assert _summary_count(replayed.stderr, r"replayed (\d+) samples") > 0
        wait_until(lambda: got, 5, "the replayed status at a reader")
    finally:
        subscriber.undeclare()
    assert set(got) == {"r1"}


def test_foxglove_serves_a_secured_site_as_a_reader(site: Path, gateway: zenoh.Session) -> None:
    with SyntheticArms(gateway, ["f1"], prefix=PREFIX, period_s=0.2):
        done = run_armada(
            "foxglove", "--listen", "127.0.0.1:0", "--duration", "3",
            *role_options(site, "reader"), timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"serving {keys.all_arms_selector(PREFIX)}" in done.stderr
    assert _summary_count(done.stderr, r"forwarded (\d+) samples") > 0

"""Mutual TLS and access control on the Zenoh bus: ``armada certs init`` and a real router.

One site per module (made at test time by ``armada.tools.certs.init_site``) and one
``armada router --config <site>/router.json5`` process; each test opens sessions with the
role configs the site holds, exactly as a gateway, a fleet service or a user program
would. The last test runs the demo in small over mTLS: simulator, gateway and fleet
service processes, a reader that receives the alarm, an operator that acknowledges it.
"""

from __future__ import annotations

import datetime
import json
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from functools import partial
from pathlib import Path

import bcrypt
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from armada.contract import keys, payloads
from armada.runtime.endpoints import exposed_without_tls
from armada.tools.certs import ROLES, access_control, init_site, render_json5, site_configs
from armada.tools.errors import CertsError
from fleet.cli import ask
from fleet.errors import UnreachableError
from testbed.configs import write_toml
from testbed.fleet import active_alarms, alarm_watcher, secured_site, site_router
from testbed.gateway import free_tcp_port
from testbed.paths import REPO
from testbed.processes import ArmadaProcess, run_armada
from testbed.waiting import wait_until

EXAMPLES = REPO / "config" / "zenoh" / "secure"
EXAMPLE_SITE = Path("/etc/armada/site")
EXAMPLE_LISTEN = "tls/armada-router.example:7447"
OPEN_TIMEOUT_S = 10.0


# --- fixtures --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return secured_site(tmp_path_factory.mktemp("site"))


@pytest.fixture(scope="module")
def router(site: Path) -> Iterator[ArmadaProcess]:
    with site_router(site) as process:
        yield process


def endpoint_of(site: Path) -> str:
    conf = json.loads(zenoh.Config.from_file(str(site / "reader.json5")).get_json("connect"))
    endpoint: str = conf["endpoints"][0]
    return endpoint


def role_config(site: Path, role: str) -> zenoh.Config:
    return zenoh.Config.from_file(str(site / f"{role}.json5"))


def open_role(site: Path, role: str) -> zenoh.Session:
    """A session with the role's own config, retried while the router is not up yet."""
    deadline = time.monotonic() + OPEN_TIMEOUT_S
    while True:
        try:
            return zenoh.open(role_config(site, role))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@contextmanager
def sessions(site: Path, *names: str) -> Iterator[dict[str, zenoh.Session]]:
    """A session per name, of the role the name starts with (``fleet``, ``fleet-2``, ...)."""
    opened: dict[str, zenoh.Session] = {}
    try:
        for name in names:
            opened[name] = open_role(site, name.partition("-")[0])
        yield opened
    finally:
        for session in opened.values():
            session.close()


class Received:
    """Payloads a subscriber got, as text, from Zenoh's thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.texts: list[str] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.texts.append(sample.payload.to_string())

    def snapshot(self) -> list[str]:
        with self._lock:
            return list(self.texts)


def answering(key: str, text: str) -> Callable[[zenoh.Query], None]:
    """A queryable's callback that answers every query with ``text`` on ``key``."""

    def reply(query: zenoh.Query) -> None:
        query.reply(key, text)

    return reply


def refused(conf: zenoh.Config) -> bool:
    """The session cannot be opened (the router is up: one attempt says it)."""
    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        return True
    session.close()
    return False


# --- armada certs init -----------------------------------------------------------------------


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_init_writes_a_ca_a_certificate_per_role_and_private_keys(tmp_path: Path) -> None:
    site = tmp_path / "site"
    done = run_armada(
        "certs", "init", str(site), "--listen", "tls/router.plant.example:7447", "--days", "30"
    )
    assert done.returncode == 0, done.stderr
    assert "a new site CA" in done.stdout
    ca = _cert(site / "ca.pem")
    assert stat.S_IMODE(site.stat().st_mode) == 0o700
    for role in ROLES:
        assert stat.S_IMODE((site / f"{role}.key").stat().st_mode) == 0o600
        cert = _cert(site / f"{role}.pem")
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert cert.issuer == ca.subject
        ca.verify_directly_issued_by(ca)
        cert.verify_directly_issued_by(ca)
        lifetime = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert datetime.timedelta(days=30) <= lifetime <= datetime.timedelta(days=30, hours=1)
        usages = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in usages
        conf = role_config(site, role)
        assert conf.get_json("scouting/multicast/enabled") == "false"
        assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
        assert conf.get_json("transport/link/tls/enable_mtls") == "true"
    assert stat.S_IMODE((site / "ca.key").stat().st_mode) == 0o600
    router = _cert(site / "router.pem")
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert names.get_values_for_type(x509.DNSName) == ["router.plant.example"]
    usages = router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.SERVER_AUTH in usages
    listen = json.loads(role_config(site, "router").get_json("listen/endpoints"))
    assert listen == ["tls/router.plant.example:7447"]
    assert role_config(site, "router").get_json("access_control/enabled") == "true"
    connect = json.loads(role_config(site, "gateway").get_json("connect/endpoints"))
    assert connect == ["tls/router.plant.example:7447"]


def test_init_again_keeps_the_ca_and_renews_the_certificates(tmp_path: Path) -> None:
    first = init_site(tmp_path, listen="tls/127.0.0.1:7447")
    ca_before = (tmp_path / "ca.pem").read_bytes()
    gateway_before = _cert(tmp_path / "gateway.pem")
    again = init_site(tmp_path, listen="tls/10.9.8.7:7447")
    assert first.new_ca and not again.new_ca
    assert (tmp_path / "ca.pem").read_bytes() == ca_before
    gateway_after = _cert(tmp_path / "gateway.pem")
    assert gateway_after.serial_number != gateway_before.serial_number
    gateway_after.verify_directly_issued_by(_cert(tmp_path / "ca.pem"))
    router = _cert(tmp_path / "router.pem")
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["10.9.8.7"]
    init_site(tmp_path, new_ca=True)
    assert (tmp_path / "ca.pem").read_bytes() != ca_before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--listen", "tcp/127.0.0.1:7447"], "expected tls/HOST:PORT"),
        (["--listen", "tls/0.0.0.0:7447"], "clients cannot connect to 0.0.0.0"),
        (["--listen", "tls/127.0.0.1:99999"], "port 1..65535"),
        (["--san", "not a name"], "neither an IP address nor a DNS name"),
        (["--key-prefix", "site/*"], "without wildcards"),
    ],
)
def test_init_refuses_what_cannot_work(tmp_path: Path, args: list[str], message: str) -> None:
    with pytest.raises(CertsError, match=message.replace("*", r"\*")):
        init_site(
            tmp_path / "site",
            listen=args[1] if args[0] == "--listen" else "tls/127.0.0.1:7447",
            extra_names=[args[1]] if args[0] == "--san" else (),
            prefix=args[1] if args[0] == "--key-prefix" else "",
        )
    assert not (tmp_path / "site").exists()


def test_shipped_examples_are_what_init_writes() -> None:
    expected = site_configs(EXAMPLE_SITE, listen=EXAMPLE_LISTEN)
    for role in ROLES:
        text = (EXAMPLES / f"{role}.json5").read_text()
        body = "".join(line for line in text.splitlines(True) if not line.startswith("//"))
        assert json.loads(body) == expected[role], role
        assert render_json5(expected[role], header="x").endswith(body)
        zenoh.Config.from_file(str(EXAMPLES / f"{role}.json5"))  # Zenoh reads it


@pytest.mark.parametrize("prefix", ["", "site-a"])
def test_forget_is_an_operator_right_like_ack(prefix: str) -> None:
    acl = access_control(prefix)
    rules = {rule["id"]: rule for rule in acl["rules"]}
    operator_only = [keys.fleet_ack_key(prefix), keys.fleet_forget_key(prefix)]
    assert rules["acknowledge-alarms"]["key_exprs"] == operator_only
    assert rules["deliver-acknowledgements"]["key_exprs"] == operator_only
    policies = {policy["id"]: policy for policy in acl["policies"]}
    granted = [p["subjects"] for p in policies.values() if "acknowledge-alarms" in p["rules"]]
    assert granted == [["operator"]]
    for rule in rules.values():  # no other rule (a reader's) reaches fleet/forget
        if rule["id"] not in ("acknowledge-alarms", "deliver-acknowledgements"):
            assert keys.fleet_forget_key(prefix) not in rule["key_exprs"], rule["id"]


def test_hash_password_prints_a_bcrypt_hash_of_standard_input() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "armada.tools.cli", "certs", "hash-password"],
        input=b"s3cret\n",
        capture_output=True,
        timeout=30,
        check=False,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr
    hashed = done.stdout.strip()
    assert hashed.startswith(b"$2b$10$")
    assert bcrypt.checkpw(b"s3cret", hashed)
    assert not bcrypt.checkpw(b"s3cret\n", hashed)


def test_exposed_without_tls_names_clear_text_listens_beyond_loopback() -> None:
    endpoints = [
        "tcp/127.0.0.1:7447",
        "tcp/[::1]:7447",
        "tcp/localhost:7447",
        "tls/0.0.0.0:7447",
        "quic/[::]:7447",
        "tcp/0.0.0.0:7447",
        "tcp/[::]:7447",
        "udp/10.1.2.3:7447",
        "ws/plant-router:8000",
        "tcp/127.0.0.1:7447#iface=lo",
    ]
    assert exposed_without_tls(endpoints) == [
        "tcp/0.0.0.0:7447",
        "tcp/[::]:7447",
        "udp/10.1.2.3:7447",
        "ws/plant-router:8000",
    ]


# --- who gets in -----------------------------------------------------------------------------


def test_only_clients_with_a_certificate_of_the_site_ca_get_in(
    router: ArmadaProcess, site: Path, tmp_path: Path
) -> None:
    with sessions(site, "reader") as opened:
        assert opened["reader"].info.routers_zid()  # the good one first: the router is up
    endpoint = endpoint_of(site)
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("scouting/multicast/enabled", "false")
    plain.insert_json5("connect/endpoints", json.dumps([endpoint.replace("tls/", "tcp/")]))
    assert refused(plain), "a plain TCP client reached the TLS port"

    no_cert = role_config(site, "reader")
    for key in ("connect_private_key", "connect_certificate"):
        no_cert.insert_json5(f"transport/link/tls/{key}", "null")
    no_cert.insert_json5("transport/link/tls/enable_mtls", "false")
    assert refused(no_cert), "a TLS client without a certificate got in"

    other = tmp_path / "other-site"
    init_site(other, listen=endpoint)
    foreign = role_config(other, "reader")
    foreign.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(site / "ca.pem")))
    assert refused(foreign), "a client with a certificate of another CA got in"
    assert refused(role_config(other, "reader")), "the client trusted another CA's router"
    with sessions(site, "reader"):  # and the router still serves the good ones
        pass
    assert router.proc.poll() is None


# --- who may publish -------------------------------------------------------------------------


def test_only_gateway_identities_publish_on_arm_keys(router: ArmadaProcess, site: Path) -> None:
    """Readers, operators and the fleet service cannot put, answer or hold tokens on arm/**.

    The observers are sessions of their own: a session delivers its own puts to its own
    subscribers without the router, so an intruder never observes.
    """
    arm = "acl-arm"
    key = keys.arm_key(arm, "status")
    intruders = ("reader", "operator", "fleet")
    with sessions(site, "gateway", "fleet-observer", "operator-observer", *intruders) as s:
        seen_by_fleet, seen_by_operator = Received(), Received()
        s["fleet-observer"].declare_subscriber(keys.arm_selector(arm=arm), seen_by_fleet)
        s["operator-observer"].declare_subscriber(keys.arm_selector(arm=arm), seen_by_operator)
        held = [s[role].liveliness().declare_token(keys.alive_key(arm)) for role in intruders]
        for role in intruders:
            s[role].declare_queryable(keys.arm_selector(arm=arm), answering(key, f"forged-{role}"))
        s["gateway"].declare_queryable(keys.arm_selector(arm=arm), answering(key, "from-gateway"))

        def both_saw_the_gateway() -> bool:
            for role in intruders:
                s[role].put(key, f"forged-{role}")
            s["gateway"].put(key, "from-gateway")
            seen = (seen_by_fleet.snapshot(), seen_by_operator.snapshot())
            return all("from-gateway" in texts for texts in seen)

        wait_until(both_saw_the_gateway, 10, "the gateway's put at the fleet and operator")
        assert set(seen_by_fleet.snapshot()) == {"from-gateway"}
        assert set(seen_by_operator.snapshot()) == {"from-gateway"}
        observer = s["fleet-observer"]
        answers = [r.ok.payload.to_string() for r in observer.get(key, timeout=3) if r.ok]
        assert answers == ["from-gateway"]

        def tokens() -> list[str]:  # as the fleet service asks: every arm's token
            replies = observer.liveliness().get(keys.alive_selector(), timeout=1)
            return [str(r.ok.key_expr) for r in replies if r.ok is not None]

        assert keys.alive_key(arm) not in tokens(), "an intruder's token reached the fleet"
        held.append(s["gateway"].liveliness().declare_token(keys.alive_key(arm)))  # kept: a
        # dropped token is undeclared
        wait_until(lambda: keys.alive_key(arm) in tokens(), 5, "the gateway's liveliness token")


def test_only_the_fleet_identity_publishes_on_fleet_keys(router: ArmadaProcess, site: Path) -> None:
    key = keys.fleet_alarm_key("acl-arm", "arm_error")
    intruders = ("gateway", "operator", "reader")
    with sessions(site, "fleet", "reader-observer", *intruders) as s:
        seen = Received()
        s["reader-observer"].declare_subscriber(keys.fleet_alarm_selector(), seen)

        def fleet_seen() -> bool:
            for role in intruders:
                s[role].put(key, f"forged-{role}")
            s["fleet"].put(key, "from-fleet")
            return "from-fleet" in seen.snapshot()

        wait_until(fleet_seen, 10, "the fleet service's put at the reader")
        assert set(seen.snapshot()) == {"from-fleet"}


# --- the demo in small, over mTLS ------------------------------------------------------------


def _gateway_toml(path: Path, site: Path, arm_port: int) -> Path:
    raw = {
        "gateway": {"id": "gw-mtls", "check_interval": 0.5},
        "zenoh": {"mode": "client", "config_file": str(site / "gateway.json5")},
        "metrics": {"listen": "127.0.0.1:0"},
    }
    arm = {"id": "mtls1", "host": "127.0.0.1", "port": arm_port, "udp_port": 0, "cycle": 10}
    write_toml(path, raw)
    with path.open("a") as file:
        file.write("[[arms]]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in arm.items()))
    return path


def _fleet_toml(path: Path, site: Path, journal: Path) -> Path:
    raw = {
        "fleet": {"id": "fleet-mtls"},
        "zenoh": {"mode": "client", "config_file": str(site / "fleet.json5")},
        "journal": {"path": str(journal)},
        "metrics": {"listen": "127.0.0.1:0"},
        "rules": {"offline_after": 1.5, "clear_after": 0.3},
    }
    return write_toml(path, raw)


def _inject(control_port: int, fault: dict[str, object]) -> None:
    with socket.create_connection(("127.0.0.1", control_port), timeout=5) as conn:
        conn.sendall(json.dumps({"arm": 0, **fault}).encode() + b"\n")
        assert json.loads(conn.makefile().readline()) == {"ok": True}


def test_demo_over_mtls_alarm_reaches_a_reader_and_only_an_operator_acknowledges(
    router: ArmadaProcess, site: Path, tmp_path: Path
) -> None:
    arm_port, control_port = free_tcp_port(), free_tcp_port()
    with ExitStack() as stack:
        processes = [
            ArmadaProcess(
                [
                    "sim",
                    "--arms",
                    "1",
                    "--base-port",
                    str(arm_port),
                    "--control-port",
                    str(control_port),
                    "--static",
                ]
            ),
            ArmadaProcess(
                ["gateway", "--config", str(_gateway_toml(tmp_path / "gw.toml", site, arm_port))]
            ),
            ArmadaProcess(
                [
                    "fleet",
                    "--config",
                    str(_fleet_toml(tmp_path / "fleet.toml", site, tmp_path / "j.sqlite3")),
                ]
            ),
        ]
        for process in processes:
            stack.callback(process.kill)
        s = stack.enter_context(sessions(site, "reader", "operator"))
        watcher = stack.enter_context(alarm_watcher(s["reader"]))
        joints = Received()
        s["reader"].declare_subscriber(keys.arm_key("mtls1", "joints"), joints)
        processes[0].stderr.wait_for("control channel")
        wait_until(joints.snapshot, 20, "the gateway's joints at the reader over mTLS")
        assert payloads.Joints.decode(joints.snapshot()[-1].encode()).arm == "mtls1"
        processes[2].stderr.wait_for("watching")

        _inject(control_port, {"fault": "arm_err", "code": 0x100D})
        raised = watcher.wait_for("mtls1", "arm_error", "raised", timeout_s=15)
        assert raised.code == 0x100D

        ack = {"id": raised.id, "by": "reader"}
        with pytest.raises(UnreachableError):
            ask(s["reader"], keys.fleet_ack_key(), ack, time.monotonic() + 1.5)
        assert [a.state for a in active_alarms(s["reader"]) if a.id == raised.id] == ["raised"]

        answers = ask(
            s["operator"], keys.fleet_ack_key(), {"id": raised.id, "by": "op"}, time.monotonic() + 5
        )
        reply = payloads.AckReply.decode(answers[0])
        assert reply.ok and reply.alarm is not None and reply.alarm.acked_by == "op"
        acked = watcher.wait_for("mtls1", "arm_error", "acknowledged", timeout_s=5)
        assert acked.acked_by == "op"

        # forgetting an arm is an operator's right too: a reader finds no service
        forget = {"arm": "mtls1", "by": "reader", "reason": "not mine"}
        with pytest.raises(UnreachableError):
            ask(s["reader"], keys.fleet_forget_key(), forget, time.monotonic() + 1.5)
        assert [a.state for a in active_alarms(s["reader"]) if a.id == raised.id] == [
            "acknowledged"
        ]
        assert not [e for e in watcher.of("mtls1") if e.state == "cleared"]
        answers = ask(
            s["operator"],
            keys.fleet_forget_key(),
            {"arm": "mtls1", "by": "op", "reason": "retired"},
            time.monotonic() + 5,
        )
        forgot = payloads.ForgetReply.decode(answers[0])
        assert forgot.ok and [e.id for e in forgot.cleared] == [raised.id]
        cleared = watcher.wait_for("mtls1", "arm_error", "cleared", timeout_s=5)
        assert (cleared.detail or {})["cleared_because"] == "arm forgotten by op: retired"
        for process in reversed(processes):
            assert process.stop() == 0, process.stderr.text()[-2000:]


def test_the_fleet_recovers_gateway_events_from_the_gateway_cache_on_a_secured_site(
    site: Path, router: ArmadaProcess
) -> None:
    """The gateway's event publishers keep a cache under ``arm/<id>/<key>/@adv/...`` that
    the fleet queries for what it missed; ``arm/**`` does not match ``@`` chunks, so the
    access control names them, or the cache is unreachable on a secured site."""
    from zenoh import ext

    from gateway.publisher import declare_event_publisher

    with sessions(site, "gateway", "fleet") as opened:
        publisher = declare_event_publisher(opened["gateway"], keys.arm_key("s1", "errors"))
        for n in range(3):
            publisher.put(f'{{"n":{n}}}'.encode())
        got = Received()
        subscriber = ext.declare_advanced_subscriber(
            opened["fleet"],
            keys.arm_selector("errors"),
            got,
            history=ext.HistoryConfig(max_samples=3),
        )
        wait_until(lambda: len(got.snapshot()) == 3, timeout_s=10, what="the cached samples")
        subscriber.undeclare()
        publisher.undeclare()
    assert got.snapshot() == ['{"n":0}', '{"n":1}', '{"n":2}']


def test_fleet_operators_and_readers_ask_a_gateways_history_and_only_a_gateway_answers(
    router: ArmadaProcess, site: Path
) -> None:
    """``arm/<id>/history`` (issue 22): every reading role may query it, and a reader's
    queryable (a forged history for the fleet's incidents) never reaches anyone."""
    key = keys.arm_history_key("acl-history")
    askers = ("fleet", "operator", "reader")
    with sessions(site, "gateway", "reader-forger", *askers) as s:
        s["reader-forger"].declare_queryable(key, answering(key, "forged"))
        s["gateway"].declare_queryable(key, answering(key, "from-gateway"))

        def answers(role: str) -> list[str]:
            selector = f"{key}?{keys.history_parameters(1.0, 2.0)}"
            return [r.ok.payload.to_string() for r in s[role].get(selector, timeout=3) if r.ok]

        for role in askers:
            wait_until(partial(_only_the_gateways, answers, role), 10, f"{role}'s history")


def _only_the_gateways(answers: Callable[[str], list[str]], role: str) -> bool:
    return answers(role) == ["from-gateway"]

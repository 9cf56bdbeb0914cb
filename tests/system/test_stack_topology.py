"""docker-compose.yml's topology as plain processes on 127.0.0.1, with the shipped configs.

``armada router`` (config/zenoh/router.json5), ``armada sim`` (the compose command), the
gateway and the fleet service (config/gateway.compose.toml and fleet.compose.toml),
Debian's Prometheus (config/prometheus/prometheus.yml with config/prometheus/rules.yml)
and Alertmanager (config/alertmanager/alertmanager.yml). Only what cannot be the same
outside Docker is rewritten: hosts and ports (to loopback ones), the journal's directory,
Prometheus' intervals (1 s) and the Alertmanager receiver's URL (a webhook of this test).

The tests share one stack and run in file order; each starts from a healthy stack except
the last, which stops the fleet service and then the gateway.
"""

from __future__ import annotations

import copy
import json
import re
import socket
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from gateway.monitor import LOSS_MIN_WINDOW_S
from testbed.alertmanager import WebhookReceiver, http_json
from testbed.configs import write_toml
from testbed.gateway import free_tcp_port, require_tool
from testbed.paths import CONFIG
from testbed.processes import ArmadaProcess, RouterProcess
from testbed.waiting import poll_until
from tests.support.deploy import (
    ALERTMANAGER_CONFIG,
    PROMETHEUS_CONFIG,
    RULES,
    command,
    dashboard_expressions,
    rule_expressions,
    rule_list,
    toml,
)

ARMS = ["arm1", "arm2", "arm3"]  # config/gateway.compose.toml, sim arms 0, 1, 2
#: The arm the Arm detail dashboard is evaluated for: the one with a six-axis sensor.
DETAIL_ARM = "arm1"
#: What the dashboards' variables stand for here (1 s scrapes).
VARIABLES = {"$arm": DETAIL_ARM, "$key_prefix": ".*", "$__rate_interval": "10s"}  # All sites
START_TIMEOUT_S = 20.0
WAIT_S = 15.0
POLL_S = 0.1


def wait_until(what: str, predicate: Callable[[], Any], timeout_s: float = WAIT_S) -> Any:
    """The first truthy value of ``predicate``, polled until ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = predicate()
        if found:
            return found
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(POLL_S)


def http_text(url: str, timeout_s: float = 5.0) -> str:
    with urllib.request.urlopen(url, timeout=timeout_s) as reply:
        body: bytes = reply.read()
    return body.decode()


def reachable(url: str) -> bool:
    try:
        http_text(url, timeout_s=2.0)
    except OSError:
        return False
    return True


# --- the processes ---------------------------------------------------------------------------


class Sim:
    """``armada sim`` as compose runs it, on loopback, with its control channel."""

    def __init__(self, control_port: int) -> None:
        loopback = {
            "--host": "--host=127.0.0.1",
            "--base-port": "--base-port=0",  # an ephemeral port per arm, read back below
            "--allow-remote-push": None,  # everything is loopback here
        }
        args = []
        for arg in command("sim")[2:]:  # after `armada sim`
            name = arg.split("=", 1)[0]
            if name not in loopback:
                args.append(arg)
            elif (replaced := loopback[name]) is not None:
                args.append(replaced)
        self.control_port = control_port
        self.process = ArmadaProcess(["sim", *args, f"--control-port={control_port}"])

    def control(self, request: dict[str, Any]) -> dict[str, Any]:
        with socket.create_connection(("127.0.0.1", self.control_port), timeout=5) as sock:
            sock.sendall(json.dumps(request).encode() + b"\n")
            reply = b""
            while not reply.endswith(b"\n"):
                chunk = sock.recv(65536)
                assert chunk, "control channel closed"
                reply += chunk
        found: dict[str, Any] = json.loads(reply)
        return found

    def inject(self, arm: int, fault: str, **params: Any) -> None:
        reply = self.control({"arm": arm, "fault": fault, **params})
        assert reply == {"ok": True}, reply

    def tcp_ports(self) -> list[int]:
        def ports() -> list[int] | None:
            try:
                return [arm["tcp_port"] for arm in self.control({"query": "arms"})["arms"]]
            except OSError:
                assert self.process.proc.poll() is None, self.process.stderr.text()
                return None

        found: list[int] = wait_until("the simulator's control channel", ports, START_TIMEOUT_S)
        return found


class Server:
    """Prometheus or Alertmanager: a Debian binary with its log in a file."""

    def __init__(self, name: str, args: list[str], log: Path, url: str) -> None:
        self.name = name
        self.url = url
        self.log = log
        with log.open("wb") as out:
            self.process = subprocess.Popen(
                [require_tool(name), *args], stdout=out, stderr=subprocess.STDOUT
            )

    def ready(self) -> bool:
        if self.process.poll() is not None:
            raise AssertionError(f"{self.name} exited: {self.log.read_text()[-3000:]}")
        return reachable(f"{self.url}/-/ready")

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


@dataclass
class Stack:
    sim: Sim
    gateway: ArmadaProcess
    fleet: ArmadaProcess
    gateway_metrics: str
    fleet_metrics: str
    prometheus: Server
    alertmanager: Server
    webhook: WebhookReceiver

    def assert_running(self) -> None:
        """Fail with its log when a process of the stack has exited."""
        processes = {"sim": self.sim.process, "gateway": self.gateway, "fleet": self.fleet}
        for name, process in processes.items():
            if process.proc.poll() is not None:
                raise AssertionError(f"{name} exited: {process.stderr.text()[-3000:]}")

    # -- Prometheus --

    def query(self, promql: str) -> list[dict[str, Any]]:
        """An instant query's result; AssertionError naming the expression if it fails."""
        url = f"{self.prometheus.url}/api/v1/query?" + urllib.parse.urlencode({"query": promql})
        try:
            reply = json.loads(http_text(url))
        except urllib.error.HTTPError as exc:  # 400 for an expression that does not parse
            raise AssertionError(f"{promql!r}: {exc.read().decode()}") from exc
        assert reply["status"] == "success", reply
        result: list[dict[str, Any]] = reply["data"]["result"]
        return result

    def firing(self, alertname: str) -> list[dict[str, str]]:
        """The labels of this Prometheus alert's firing series."""
        series = self.query(f'ALERTS{{alertname="{alertname}", alertstate="firing"}}')
        return [s["metric"] for s in series]

    # -- Alertmanager --

    def alerts(self, alertname: str, **labels: str) -> list[dict[str, Any]]:
        """Alertmanager's active (not resolved) alerts of this name and labels."""
        found: list[dict[str, Any]] = http_json(f"{self.alertmanager.url}/api/v2/alerts")
        wanted = {"alertname": alertname, **labels}
        return [a for a in found if wanted.items() <= a["labels"].items()]


def gateway_config(tmp: Path, *, router: str, metrics_port: int, sim_ports: list[int]) -> Path:
    raw = copy.deepcopy(toml(CONFIG / "gateway.compose.toml"))
    raw["zenoh"]["connect"] = [router]
    raw["metrics"]["listen"] = f"127.0.0.1:{metrics_port}"
    assert [arm["id"] for arm in raw["arms"]] == ARMS
    for arm, port in zip(raw["arms"], sim_ports, strict=True):
        arm.update(host="127.0.0.1", port=port, udp_port=0, report_ip="127.0.0.1")
    return write_toml(tmp / "gateway.toml", raw)


def fleet_config(tmp: Path, *, router: str, metrics_port: int, alertmanager: str) -> Path:
    raw = copy.deepcopy(toml(CONFIG / "fleet.compose.toml"))
    raw["zenoh"]["connect"] = [router]
    raw["metrics"]["listen"] = f"127.0.0.1:{metrics_port}"
    raw["journal"]["path"] = str(tmp / "fleet-journal.sqlite3")
    raw["alertmanager"]["url"] = alertmanager
    # the console as shipped, on loopback: its web config is mounted beside the config there
    raw["console"]["listen"] = f"127.0.0.1:{free_tcp_port()}"
    raw["console"]["web_config"] = str(CONFIG / raw["console"]["web_config"])
    return write_toml(tmp / "fleet.toml", raw)


def prometheus_config(tmp: Path, targets: dict[str, str], alertmanager: str) -> Path:
    """The shipped prometheus.yml: 1 s intervals, loopback targets, the shipped rules."""
    shipped = yaml.safe_load(PROMETHEUS_CONFIG.read_text())
    raw = copy.deepcopy(shipped)
    raw["global"].update(scrape_interval="1s", scrape_timeout="1s", evaluation_interval="1s")
    raw["rule_files"] = [str(PROMETHEUS_CONFIG.parent / name) for name in shipped["rule_files"]]
    assert raw["rule_files"] == [str(RULES)]
    raw["alerting"]["alertmanagers"][0]["static_configs"] = [{"targets": [alertmanager]}]
    assert {job["job_name"] for job in raw["scrape_configs"]} == set(targets)
    for job in raw["scrape_configs"]:
        job["static_configs"] = [{"targets": [targets[job["job_name"]]]}]
    path = tmp / "prometheus.yml"
    path.write_text(yaml.safe_dump(raw))
    return path


def alertmanager_config(tmp: Path, webhook_url: str) -> Path:
    """The shipped alertmanager.yml with its receiver pointed at this test's webhook."""
    raw = yaml.safe_load(ALERTMANAGER_CONFIG.read_text())
    (receiver,) = raw["receivers"]
    (webhook,) = receiver["webhook_configs"]
    webhook["url"] = webhook_url
    path = tmp / "alertmanager.yml"
    path.write_text(yaml.safe_dump(raw))
    return path


def metric_value(url: str, line_start: str) -> float | None:
    """The value of the first exposition line starting with ``line_start``."""
    try:
        text = http_text(url)
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(line_start):
            return float(line.rsplit(" ", 1)[1])
    return None


@contextmanager
def running_stack(tmp: Path) -> Iterator[Stack]:
    with ExitStack() as stack:
        router = RouterProcess(free_tcp_port(), "--config", str(CONFIG / "zenoh" / "router.json5"))
        stack.callback(router.kill)
        sim = Sim(free_tcp_port())
        stack.callback(sim.process.kill)
        webhook = stack.enter_context(WebhookReceiver())
        am_port = free_tcp_port()
        alertmanager = Server(
            "prometheus-alertmanager",
            [
                f"--config.file={alertmanager_config(tmp, webhook.url)}",
                f"--web.listen-address=127.0.0.1:{am_port}",
                "--cluster.listen-address=",
                f"--storage.path={tmp / 'alertmanager'}",
            ],
            tmp / "alertmanager.log",
            f"http://127.0.0.1:{am_port}",
        )
        stack.callback(alertmanager.stop)
        gateway_port, fleet_port = free_tcp_port(), free_tcp_port()
        gateway = ArmadaProcess(
            [
                "gateway",
                "--config",
                str(
                    gateway_config(
                        tmp,
                        router=router.endpoint,
                        metrics_port=gateway_port,
                        sim_ports=sim.tcp_ports(),
                    )
                ),
            ]
        )
        stack.callback(gateway.kill)
        fleet = ArmadaProcess(
            [
                "fleet",
                "--config",
                str(
                    fleet_config(
                        tmp,
                        router=router.endpoint,
                        metrics_port=fleet_port,
                        alertmanager=alertmanager.url,
                    )
                ),
            ]
        )
        stack.callback(fleet.kill)
        prom_port = free_tcp_port()
        targets = {
            "armada-gateway": f"127.0.0.1:{gateway_port}",
            "armada-fleet": f"127.0.0.1:{fleet_port}",
        }
        prometheus = Server(
            "prometheus",
            [
                f"--config.file={prometheus_config(tmp, targets, f'127.0.0.1:{am_port}')}",
                f"--storage.tsdb.path={tmp / 'prometheus'}",
                f"--web.listen-address=127.0.0.1:{prom_port}",
                "--log.level=warn",
            ],
            tmp / "prometheus.log",
            f"http://127.0.0.1:{prom_port}",
        )
        stack.callback(prometheus.stop)
        running = Stack(
            sim=sim,
            gateway=gateway,
            fleet=fleet,
            gateway_metrics=f"http://127.0.0.1:{gateway_port}/metrics",
            fleet_metrics=f"http://127.0.0.1:{fleet_port}/metrics",
            prometheus=prometheus,
            alertmanager=alertmanager,
            webhook=webhook,
        )
        wait_until("alertmanager ready", alertmanager.ready, START_TIMEOUT_S)
        wait_until("prometheus ready", prometheus.ready, START_TIMEOUT_S)
        wait_healthy(running, START_TIMEOUT_S)
        yield running


def wait_healthy(stack: Stack, timeout_s: float = WAIT_S) -> None:
    """Every arm streams, the fleet service sees them all, and Prometheus has it all."""
    stack.assert_running()

    def streaming() -> bool:
        stack.assert_running()
        up = [metric_value(stack.gateway_metrics, f'armada_arm_up{{arm="{a}"}}') for a in ARMS]
        return up == [1.0] * len(ARMS)

    wait_until("every arm streaming", streaming, timeout_s)

    def all_online() -> bool:
        stack.assert_running()
        return metric_value(stack.fleet_metrics, "armada_fleet_arms_online") == len(ARMS)

    wait_until("the fleet service sees every arm online", all_online, timeout_s)
    wait_until(
        "Prometheus: every target up and the fleet service paging",
        lambda: len(stack.query("up == 1")) == 2 and stack.query("armada_fleet:paging"),
        timeout_s,
    )


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with running_stack(tmp_path_factory.mktemp("stack")) as running:
        yield running


def substituted(expr: str) -> str:
    for name, value in VARIABLES.items():
        expr = expr.replace(name, value)
    assert "$" not in expr, expr
    return expr


def returns_data(stack: Stack, expressions: list[tuple[str, str]], timeout_s: float) -> None:
    """Every expression parses and, within ``timeout_s`` (rates need two scrapes), has data."""
    deadline = time.monotonic() + timeout_s
    for where, expr in expressions:
        while not stack.query(substituted(expr)):
            assert time.monotonic() < deadline, f"no data for {where}: {expr}"
            time.sleep(POLL_S)


def scraped_names(url: str) -> set[str]:
    """Every sample name in a live scrape (``_total`` for counters)."""
    families = text_string_to_metric_families(http_text(url))
    return {sample.name for family in families for sample in family.samples}


# --- the tests -------------------------------------------------------------------------------


def test_every_metric_the_rules_and_dashboards_name_is_in_a_live_scrape(stack: Stack) -> None:
    # the loss ratio is known once an arm has streamed for LOSS_MIN_WINDOW_S
    wait_until(
        "the loss ratio in the gateway's metrics",
        lambda: metric_value(stack.gateway_metrics, "armada_push_loss_ratio{") is not None,
        timeout_s=LOSS_MIN_WINDOW_S + 15,
    )
    # series that exist only while a fault or an alarm is active: raise one (on arm2:
    # the next test pages for arm1, in an Alertmanager group of its own)
    expressions = rule_expressions() + [
        e for name in ("fleet-overview", "arm-detail") for e in dashboard_expressions(name)
    ]
    recorded = {name for name, _ in rule_expressions() if ":" in name}
    named = {
        (where, name)
        for where, expr in expressions
        for name in re.findall(r"[A-Za-z_:][A-Za-z0-9_:]*", re.sub(r'"[^"]*"', "", expr))
        if name.startswith("armada_")
    }
    assert {name for _, name in named} >= recorded  # recording rules are used, not scraped
    live: set[str] = set()

    def every_name_live() -> bool:
        """Scraped again until all are there: some series appear only after a while (the
        loss ratio after 5 s of streaming, docs/metrics.md), which a loaded machine
        reaches later."""
        live.clear()
        live.update(scraped_names(stack.gateway_metrics) | scraped_names(stack.fleet_metrics))
        return all(name in live | recorded for _, name in named)

    # series that exist only while a fault or an alarm is active: raise one (on arm2:
    # the next test pages for arm1, in an Alertmanager group of its own)
    stack.sim.inject(1, "arm_err", code=0x100D)
    try:
        wait_until(
            "the alarm in the fleet service's metrics",
            lambda: metric_value(stack.fleet_metrics, "armada_fleet_alarms_active{") == 1.0,
        )
        poll_until(every_name_live, WAIT_S, poll_s=0.5)
    finally:
        stack.sim.inject(1, "clear")
    missing = sorted(f"{where}: {name}" for where, name in named if name not in live | recorded)
    assert not missing, "not in a live scrape:\n" + "\n".join(missing)
    wait_until(
        "the alarm cleared",
        lambda: metric_value(stack.fleet_metrics, "armada_fleet_alarms_active{") is None,
    )


def test_a_fault_fires_in_alertmanager_and_prometheus_and_resolves(stack: Stack) -> None:
    wait_healthy(stack)
    stack.sim.inject(0, "arm_err", code=0x100D)  # arm1: a collision
    (alert,) = wait_until(
        "ArmadaArmError in Alertmanager",
        lambda: stack.alerts("ArmadaArmError", arm="arm1", code=str(0x100D)),
    )
    assert alert["status"]["state"] == "active", alert  # not inhibited
    assert alert["labels"]["severity"] == "critical"
    assert alert["annotations"]["hex"] == "0x100D"
    (series,) = wait_until(
        "the fault in Prometheus",
        lambda: stack.query('armada_arm_error_active{arm="arm1", code="0x100D"} == 1'),
    )
    assert series["metric"]["text"] == alert["annotations"]["text"]
    wait_until(
        "the alarm in Prometheus",
        lambda: stack.query('armada_fleet_alarms_active{arm="arm1", kind="arm_error"} == 1'),
    )
    # with the fault and the alarm active, every dashboard query has data
    dashboards = dashboard_expressions("fleet-overview") + dashboard_expressions("arm-detail")
    returns_data(stack, dashboards, timeout_s=WAIT_S)
    # the fleet service pages: Prometheus' backstop for the same fault stays silent
    assert stack.query("armada_fleet:paging")
    assert not stack.query('ALERTS{alertname="ArmadaArmErrorsActive"}')
    # and it sees every arm the gateway streams: the per-arm arms_not_seen set is empty
    (not_seen,) = [
        rule["expr"]
        for rule in rule_list()
        if rule.get("labels", {}).get("problem") == "arms_not_seen"
    ]
    assert len(stack.query('armada_fleet_arm_online{job="armada-fleet"} == 1')) == len(ARMS)
    assert stack.query(not_seen) == []
    # the shipped route notifies the receiver (group_wait 5 s for critical alerts)
    wait_until(
        "the webhook notified",
        lambda: [
            a
            for a in stack.webhook.alerts(alarm_id=alert["labels"]["alarm_id"])
            if a["status"] == "firing"
        ],
    )
    stack.sim.inject(0, "clear")
    wait_until(
        "ArmadaArmError resolved in Alertmanager",
        lambda: not stack.alerts("ArmadaArmError", arm="arm1"),
    )
    wait_until(
        "the fault and the alarm gone from Prometheus",
        lambda: (
            not stack.query('armada_arm_error_active{arm="arm1"}')
            and not stack.query('armada_fleet_alarms_active{arm="arm1"}')
        ),
    )


#: Rule expressions that have data once the fleet service is down and the faults below
#: are injected (the others: the recording rule is checked while the service pages,
#: ArmadaGatewayDown once the gateway is stopped, ArmadaFleetDegraded only parses here).
BACKSTOP_DATA = {"ArmadaFleetDown", "ArmadaArmTelemetryStale", "ArmadaArmErrorsActive"}
BACKSTOP_DATA.add("ArmadaJointHot")


def test_with_the_fleet_service_down_the_backstops_fire_and_the_gateway_down_alert_per_arm(
    stack: Stack,
) -> None:
    wait_healthy(stack)
    rules = rule_expressions()
    paging = [(name, expr) for name, expr in rules if name == "armada_fleet:paging"]
    returns_data(stack, paging, timeout_s=WAIT_S)
    assert stack.fleet.stop() == 0, stack.fleet.stderr.text()
    wait_until("the fleet service down in Prometheus", lambda: stack.query("up == 0"))
    stack.sim.inject(0, "arm_err", code=0x100D)
    stack.sim.inject(0, "temp_ramp", joint=3, to_c=75.0, over_s=0.0)  # critical
    stack.sim.inject(1, "temp_ramp", joint=2, to_c=65.0, over_s=0.0)  # warning
    stack.sim.inject(2, "stop_push")  # arm3 goes silent
    # ArmadaArmErrorsActive fires after its 15 s and reaches Alertmanager
    (alert,) = wait_until(
        "ArmadaArmErrorsActive in Alertmanager",
        lambda: stack.alerts("ArmadaArmErrorsActive", arm="arm1", code="0x100D"),
        timeout_s=30.0,
    )
    assert alert["labels"]["severity"] == "critical"
    assert alert["status"]["state"] == "active"
    # every rule expression parses; those the scenario feeds have data
    for _, expr in rules:
        stack.query(expr)
    returns_data(stack, [(n, e) for n, e in rules if n in BACKSTOP_DATA], timeout_s=WAIT_S)
    hot = stack.query('ALERTS{alertname="ArmadaJointHot"}')
    assert {(s["metric"]["arm"], s["metric"]["severity"]) for s in hot} == {
        ("arm1", "critical"),
        ("arm2", "warning"),
    }
    for arm in ("arm1", "arm2", "arm3"):
        stack.sim.inject(ARMS.index(arm), "clear")
    wait_until(
        "ArmadaArmErrorsActive resolved in Alertmanager",
        lambda: not stack.alerts("ArmadaArmErrorsActive"),
    )
    # a gateway down: one alert series per arm it served
    assert stack.gateway.stop() == 0, stack.gateway.stderr.text()
    (gateway_down,) = [expr for name, expr in rules if name == "ArmadaGatewayDown"]
    per_arm = wait_until("ArmadaGatewayDown's expression", lambda: stack.query(gateway_down))
    assert sorted(s["metric"]["arm"] for s in per_arm) == ARMS

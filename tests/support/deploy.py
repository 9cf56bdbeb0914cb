"""What the deployment-file tests share: where the shipped files are, and reading them.

Used by tests/system/test_deploy_files.py (the files checked without a Docker engine) and
tests/system/test_stack_topology.py (the same topology run as processes).
"""

from __future__ import annotations

import json
import re
import shlex
import tomllib
from pathlib import Path
from typing import Any

import yaml

from testbed.paths import REPO

CONFIG = REPO / "config"
COMPOSE_FILE = REPO / "docker-compose.yml"
PROMETHEUS_CONFIG = CONFIG / "prometheus" / "prometheus.yml"
RULES = CONFIG / "prometheus" / "rules.yml"
RULES_TEST = CONFIG / "prometheus" / "rules_test.yml"
ALERTMANAGER_CONFIG = CONFIG / "alertmanager" / "alertmanager.yml"
DASHBOARDS = {
    "fleet-overview": CONFIG / "grafana" / "dashboards" / "fleet-overview.json",
    "arm-detail": CONFIG / "grafana" / "dashboards" / "arm-detail.json",
}
DATASOURCES = CONFIG / "grafana" / "provisioning" / "datasources" / "prometheus.yml"
DASHBOARD_PROVIDERS = CONFIG / "grafana" / "provisioning" / "dashboards" / "armada.yml"
SYSTEMD_UNITS = sorted((CONFIG / "systemd").glob("*.service"))
SERVICES = {"zenoh", "gateway", "fleet", "sim", "prometheus", "alertmanager", "grafana"}
#: Dashboard variables and what the tests put in their place.
DASHBOARD_VARIABLES = {"$arm", "$key_prefix", "$__rate_interval"}
#: Series with one value per fleet service or gateway process, not per arm: no `key_prefix`.
SERVICE_WIDE_SERIES = {
    "armada_fleet_up",
    "armada_fleet_journal_up",
    "armada_fleet_alertmanager_up",
    "armada_fleet_alertmanager_sent_total",
    "armada_fleet_alertmanager_failed_total",
    "armada_fleet_alertmanager_queued",
    "armada_fleet_alarm_transitions_total",
    "armada_udp_rejected_total",
}


def load_compose() -> dict[str, Any]:
    loaded: dict[str, Any] = yaml.safe_load(COMPOSE_FILE.read_text())
    return loaded


COMPOSE = load_compose()


def service(name: str) -> dict[str, Any]:
    found: dict[str, Any] = COMPOSE["services"][name]
    return found


def command(name: str) -> list[str]:
    found = service(name).get("command", [])
    return shlex.split(found) if isinstance(found, str) else [str(part) for part in found]


def toml(path: Path) -> dict[str, Any]:
    with path.open("rb") as file:
        return tomllib.load(file)


def rule_list() -> list[dict[str, Any]]:
    groups = yaml.safe_load(RULES.read_text())["groups"]
    return [rule for group in groups for rule in group["rules"]]


def dashboard(name: str) -> dict[str, Any]:
    loaded: dict[str, Any] = json.loads(DASHBOARDS[name].read_text())
    return loaded


def panels(board: dict[str, Any]) -> list[dict[str, Any]]:
    """Every panel, those inside rows included."""
    found = []
    for panel in board["panels"]:
        found.append(panel)
        found.extend(panel.get("panels", []))
    return found


def dashboard_expressions(name: str) -> list[tuple[str, str]]:
    """(panel title / refId, PromQL) of every target of a dashboard."""
    return [
        (f"{name}: {panel['title']} / {target['refId']}", target["expr"])
        for panel in panels(dashboard(name))
        for target in panel.get("targets", [])
    ]


def rule_expressions() -> list[tuple[str, str]]:
    return [(rule.get("alert") or rule["record"], rule["expr"]) for rule in rule_list()]


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of every line of the Dockerfile, every stage in order."""
    text = (REPO / "Dockerfile").read_text()
    logical = re.sub(r"\\\n", " ", text)
    found = []
    for raw in logical.splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            instruction, _, rest = line.partition(" ")
            found.append((instruction.upper(), rest.strip()))
    return found


def dockerfile_stages() -> list[list[tuple[str, str]]]:
    """The Dockerfile's instructions by stage, each from its FROM."""
    stages: list[list[tuple[str, str]]] = []
    for instruction in dockerfile_instructions():
        if instruction[0] == "FROM" or not stages:
            stages.append([])
        stages[-1].append(instruction)
    return stages


def build_stage_sources() -> list[str]:
    """What the build stage copies from the context: the package build's inputs."""
    copied: list[str] = []
    for name, rest in dockerfile_stages()[0]:
        if name == "COPY" and "--from" not in rest:
            *sources, _ = shlex.split(rest)
            copied.extend(sources)
    return copied

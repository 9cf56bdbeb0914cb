"""The deployment files, checked without a Docker engine.

docker-compose.yml parses, every file a service mounts exists, every ``armada`` command
parses and passes ``--check`` with the config it mounts (mapped back to the repo), and
the services name each other's hosts and ports consistently. promtool and amtool check
the Prometheus and Alertmanager configs and run the rules' unit tests; the Grafana
dashboards are valid, with unique panel ids and a PromQL target in every panel; the
Zenoh configs load with the binding and keep multicast scouting off; the Dockerfile and
the systemd units are checked as far as this machine can (systemd-analyze).

Whether the PromQL of the rules and dashboards returns data, and whether every metric
they name is in a live scrape, is tests/system/test_stack_topology.py: it runs the topology.
The dashboards against Grafana's own schema are tests/system/test_grafana_schema.py; the image
built and this compose file run under podman are tests/system/test_containers.py
(``./dev containers``, docs/containers.md).

The tools are Debian's (``prometheus``, ``prometheus-alertmanager``, ``systemd``); without
one the test skips, except in CI (``CI=true``), where it fails.
"""

from __future__ import annotations

import configparser
import importlib.metadata
import json
import os
import re
import shlex
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from urllib.parse import urlsplit

import pytest
import yaml
import zenoh
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from armada.runtime.http import serve_collector
from armada.tools.cli import build_parser
from armada.tools.router import build_router_config
from testbed.gateway import require_tool
from testbed.paths import CONFIG, REPO
from tests.support.deploy import (
    ALERTMANAGER_CONFIG,
    COMPOSE,
    COMPOSE_FILE,
    DASHBOARD_PROVIDERS,
    DASHBOARD_VARIABLES,
    DASHBOARDS,
    DATASOURCES,
    PROMETHEUS_CONFIG,
    RULES,
    RULES_TEST,
    SERVICE_WIDE_SERIES,
    SERVICES,
    SYSTEMD_UNITS,
    build_stage_sources,
    command,
    dashboard,
    dashboard_expressions,
    dockerfile_instructions,
    dockerfile_stages,
    panels,
    rule_list,
    service,
    toml,
)


def run_tool(*args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [require_tool(args[0]), *args[1:]],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


# --- the compose file ----------------------------------------------------------------------


@dataclass(frozen=True)
class Mount:
    """One entry of a service's ``volumes``: a bind mount of a repo path or a named volume."""

    source: str
    target: PurePosixPath
    read_only: bool
    bind: bool

    @property
    def host_path(self) -> Path:
        assert self.bind, f"{self.source} is a named volume"
        return (COMPOSE_FILE.parent / self.source).resolve()


def mounts(name: str) -> list[Mount]:
    found = []
    for entry in service(name).get("volumes", []):
        if isinstance(entry, str):
            source, target, *mode = entry.split(":")
            read_only = "ro" in mode
        else:
            source, target = entry["source"], entry["target"]
            read_only = bool(entry.get("read_only", False))
        bind = source.startswith((".", "/"))
        found.append(Mount(source, PurePosixPath(target), read_only, bind))
    return found


def host_path(name: str, container_path: str | PurePosixPath) -> Path:
    """Where a path inside the service's container comes from in the repo (a bind mount)."""
    path = PurePosixPath(container_path)
    candidates = [m for m in mounts(name) if path == m.target or m.target in path.parents]
    assert candidates, f"{name}: {path} is not mounted"
    mount = max(candidates, key=lambda m: len(m.target.parts))  # the innermost mount wins
    assert mount.bind, f"{name}: {path} is in the volume {mount.source}, not a repo file"
    return mount.host_path.joinpath(*path.relative_to(mount.target).parts)


def armada_services() -> list[str]:
    return sorted(name for name in COMPOSE["services"] if command(name)[:1] == ["armada"])


def flag(args: list[str], name: str) -> str:
    """The value of ``--name VALUE`` or ``--name=VALUE`` in a command line."""
    for index, arg in enumerate(args):
        if arg == name:
            return args[index + 1]
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
    raise AssertionError(f"no {name} in {args}")


def armada_config(name: str) -> tuple[PurePosixPath, Path]:
    """The container path and the repo file of the config an armada service runs with."""
    container = PurePosixPath(flag(command(name), "--config"))
    return container, host_path(name, container)


def split_endpoint(endpoint: str) -> tuple[str, int]:
    """``tcp/zenoh:7447`` -> ("zenoh", 7447)."""
    host, _, port = endpoint.partition("/")[2].rpartition(":")
    return host, int(port)


def test_compose_has_every_service_and_the_simulator_only_under_its_profile() -> None:
    assert set(COMPOSE["services"]) == SERVICES
    assert service("sim")["profiles"] == ["sim"]
    assert all("profiles" not in service(name) for name in SERVICES - {"sim"})


def test_every_image_is_pinned_and_zenohd_is_on_the_binding_release_line() -> None:
    for name in SERVICES:
        image = service(name)["image"]
        repository, _, tag = image.rpartition(":")
        assert repository and re.fullmatch(r"v?\d+\.\d+\.\d+|local", tag), f"{name}: {image}"
    zenohd = service("zenoh")["image"]
    assert zenohd.startswith("eclipse/zenoh:")
    binding = importlib.metadata.version("eclipse-zenoh").split(".")[:2]
    assert zenohd.split(":")[1].split(".")[:2] == binding, (zenohd, binding)


def test_every_mount_exists_and_configs_are_read_only() -> None:
    declared = set(COMPOSE.get("volumes") or {})
    for name in SERVICES:
        for mount in mounts(name):
            if mount.bind:
                assert mount.host_path.exists(), f"{name}: {mount.source} does not exist"
                assert mount.host_path.is_relative_to(REPO), f"{name}: {mount.source}"
                assert mount.read_only, f"{name}: {mount.source} is mounted writable"
            else:
                assert mount.source in declared, f"{name}: volume {mount.source} not declared"


def test_the_files_each_service_reads_are_mounted() -> None:
    # zenohd, Prometheus, Alertmanager: the file of --config / --config.file
    assert host_path("zenoh", flag(command("zenoh"), "--config")).is_file()
    prometheus_yml = host_path("prometheus", flag(command("prometheus"), "--config.file"))
    assert prometheus_yml == PROMETHEUS_CONFIG
    container_dir = PurePosixPath(flag(command("prometheus"), "--config.file")).parent
    for rule_file in yaml.safe_load(PROMETHEUS_CONFIG.read_text())["rule_files"]:
        assert host_path("prometheus", container_dir / rule_file) == RULES
    assert host_path("alertmanager", flag(command("alertmanager"), "--config.file")) == (
        ALERTMANAGER_CONFIG
    )
    # Grafana: provisioning, the dashboards directory its provider reads, the home page
    provisioning = host_path("grafana", "/etc/grafana/provisioning")
    assert provisioning == CONFIG / "grafana" / "provisioning"
    (provider,) = yaml.safe_load(DASHBOARD_PROVIDERS.read_text())["providers"]
    dashboards_dir = host_path("grafana", provider["options"]["path"])
    assert {p.stem for p in dashboards_dir.glob("*.json")} == set(DASHBOARDS)
    home = service("grafana")["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert host_path("grafana", home) == DASHBOARDS["fleet-overview"]
    # the armada services
    for name in armada_services():
        if "--config" in " ".join(command(name)):
            assert armada_config(name)[1].is_file()


@pytest.mark.parametrize("name", armada_services())
def test_armada_commands_parse_and_their_configs_pass_check(name: str) -> None:
    args = command(name)
    parsed = build_parser().parse_args(args[1:])  # argparse exits (fails the test) if not
    if not hasattr(parsed, "config"):
        return
    _, config = armada_config(name)
    done = subprocess.run(
        [sys.executable, "-m", "armada.tools.cli", args[1], "--check", "--config", str(config)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "valid" in done.stdout


def test_the_fleet_journal_is_in_a_writable_named_volume() -> None:
    container, host = armada_config("fleet")
    journal = PurePosixPath(toml(host)["journal"]["path"])
    in_container = journal if journal.is_absolute() else container.parent / journal
    holder = max(
        (m for m in mounts("fleet") if m.target in in_container.parents),
        key=lambda m: len(m.target.parts),
    )
    assert not holder.bind and not holder.read_only, holder


def test_services_name_each_others_hosts_and_ports() -> None:
    gateway = toml(armada_config("gateway")[1])
    fleet = toml(armada_config("fleet")[1])
    router_listen = zenoh.Config.from_file(str(host_path("zenoh", "/etc/zenoh/router.json5")))
    (router_endpoint,) = json.loads(router_listen.get_json("listen/endpoints"))
    router_port = split_endpoint(router_endpoint)[1]
    for config in (gateway, fleet):
        assert config["zenoh"]["mode"] == "client"
        assert [split_endpoint(e) for e in config["zenoh"]["connect"]] == [("zenoh", router_port)]
    assert f"127.0.0.1:{router_port}:{router_port}" in service("zenoh")["ports"]
    # the gateway's arms are the simulator's controllers, reachable over the network
    sim = build_parser().parse_args(command("sim")[1:])
    assert sim.host == "0.0.0.0" and sim.allow_remote_push
    arm_count = len(sim.arm_models) if sim.arm_models else sim.arms
    assert [(a["host"], a["port"]) for a in gateway["arms"]] == [
        ("sim", sim.base_port + i) for i in range(arm_count)
    ]
    # Prometheus scrapes what the gateway and the fleet service serve on every interface
    prometheus = yaml.safe_load(PROMETHEUS_CONFIG.read_text())
    targets = {
        job["job_name"]: [t for s in job["static_configs"] for t in s["targets"]]
        for job in prometheus["scrape_configs"]
    }
    for job, name, config in (
        ("armada-gateway", "gateway", gateway),
        ("armada-fleet", "fleet", fleet),
    ):
        host, port = config["metrics"]["listen"].rsplit(":", 1)
        assert host == "0.0.0.0", f"{name} metrics must listen beyond the container's loopback"
        assert targets[job] == [f"{name}:{port}"]
        health = service(name).get("environment", {}).get("ARMADA_HEALTH_URL")
        health = health or dockerfile_env()["ARMADA_HEALTH_URL"]
        assert urlsplit(health).port == int(port), f"{name}: health check on {health}"
    # alerts go to the alertmanager service, from Prometheus and from the fleet service
    (alertmanagers,) = prometheus["alerting"]["alertmanagers"]
    assert alertmanagers["static_configs"][0]["targets"] == ["alertmanager:9093"]
    url = urlsplit(fleet["alertmanager"]["url"])
    assert (url.hostname, url.port) == ("alertmanager", 9093)
    assert not any(a.startswith("--web.listen-address") for a in command("alertmanager"))
    # Grafana reads the prometheus service
    (datasource,) = yaml.safe_load(DATASOURCES.read_text())["datasources"]
    assert datasource["url"] == "http://prometheus:9090"
    # what is published is published on this host's loopback only
    for name in SERVICES:
        for published in service(name).get("ports", []):
            assert str(published).startswith("127.0.0.1:"), f"{name}: {published}"


# --- the image -------------------------------------------------------------------------------


def final_stage() -> list[tuple[str, str]]:
    return dockerfile_stages()[-1]


def dockerfile_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for name, rest in final_stage():
        if name == "ENV":
            for part in shlex.split(rest):
                key, equals, value = part.partition("=")
                if equals:
                    env[key] = value
    return env


def healthcheck_command() -> list[str]:
    (check,) = [rest for name, rest in final_stage() if name == "HEALTHCHECK"]
    command_json = check.split("CMD", 1)[1].strip()
    found: list[str] = json.loads(command_json)
    return found


def test_the_image_is_slim_python_and_runs_unprivileged() -> None:
    stages = [rest for name, rest in dockerfile_instructions() if name == "FROM"]
    assert all(re.match(r"python:3\.\d+-slim", stage) for stage in stages), stages
    users = [rest for name, rest in final_stage() if name == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    built = sorted(name for name in SERVICES if "build" in service(name))
    assert built == armada_services() == ["fleet", "gateway", "sim"]
    assert all(service(n)["build"] == "." for n in built)
    assert {service(n)["image"] for n in built} == {"armada-telemetry:local"}


def dockerignore_allows(path: str) -> bool:
    """Whether the build context keeps a top-level path (the file's ``*`` + ``!`` form)."""
    lines = [
        line.strip()
        for line in (REPO / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert lines[0] == "*", "the context is an allow list"
    return any(line.startswith("!") and line[1:].rstrip("/") == path for line in lines)


def test_the_image_copies_everything_the_package_build_needs() -> None:
    copied = set(build_stage_sources())
    for source in copied:
        assert (REPO / source).exists(), source
        assert dockerignore_allows(source), f"{source} is not in the build context"
    project = toml(REPO / "pyproject.toml")
    setuptools = project["tool"]["setuptools"]
    package_dirs = setuptools.get("package-dir", {})
    needed = {project["project"]["readme"], "pyproject.toml", "setup.py"}
    for package in setuptools["packages"]:
        top = package.split(".")[0]
        needed.add(package_dirs.get(package, top).split("/")[0])
    assert needed <= copied, f"not copied into the build stage: {needed - copied}"


def test_a_changed_wheel_reruns_the_run_stages_install() -> None:
    """buildah (podman build) caches ``RUN --mount=type=bind,from=build`` by its command,
    not by what the mount holds: a rebuild after a source change reused the old install
    and shipped the previous code (./dev containers found it, docs/containers.md). A COPY
    is cached by content, so the run stage copies a file the wheels change, the wheels'
    checksums, before the install."""
    build, *_, final = dockerfile_stages()
    build_runs = [rest for name, rest in build if name == "RUN"]
    compiled = next(i for i, rest in enumerate(build_runs) if "ARMADA_COMPILE=1" in rest)
    checksums = [re.search(r"sha256sum \S*\.whl > (\S+)", rest) for rest in build_runs[compiled:]]
    written = {m.group(1) for m in checksums if m}
    assert written, "the build stage writes no checksum of the finished wheels"
    install = next(
        i for i, (name, rest) in enumerate(final) if name == "RUN" and "from=build" in rest
    )
    copied = {
        shlex.split(rest)[-2]
        for name, rest in final[:install]
        if name == "COPY" and "--from=build" in rest
    }
    assert written & copied, f"the run stage copies none of {written} before its install"


def test_the_image_runs_the_hot_path_compiled_and_keeps_no_compiler() -> None:
    """The build stage compiles the wheel (setup.py, ARMADA_COMPILE=1; what that wheel
    holds is tests/gateway/test_native.py), the image installs it, and the compiler stays behind."""
    build, *_, final = dockerfile_stages()
    build_runs = " ".join(rest for name, rest in build if name == "RUN")
    assert re.search(r"apt-get install [^&]*\bgcc\b", build_runs), build_runs
    assert re.search(r"pip install [^&]*\bmypy==", build_runs), "mypyc, pinned"
    compiled = re.search(r"ARMADA_COMPILE=1 pip wheel ([^&]*)", build_runs)
    assert compiled, build_runs
    assert "--no-build-isolation" in compiled.group(1).split()
    assert build_runs.index("rm /wheels/armada_telemetry-") < compiled.start()
    final_runs = " ".join(rest for name, rest in final if name == "RUN")
    assert "gcc" not in final_runs and "mypy" not in final_runs
    # everything: the services and the tools (pyproject.toml extras)
    assert 'pip install --no-index --find-links=/wheels "armada-telemetry[all]"' in final_runs
    assert dockerignore_allows("setup.py")
    ignored = (REPO / ".dockerignore").read_text().splitlines()
    assert "**/*.so" in ignored, "a tree's own compiled modules stay out of the image"


class _OneGauge(Collector):
    def collect(self) -> Iterator[Metric]:
        family = GaugeMetricFamily("health_probe", "a scrape for the health check")
        family.add_metric([], 1.0)
        yield family


def test_the_health_check_passes_on_a_metrics_endpoint_and_fails_without_one() -> None:
    check = healthcheck_command()
    assert check[0] == "python"
    server = serve_collector(_OneGauge(), host="127.0.0.1", port=0)
    try:
        url = f"http://127.0.0.1:{server.port}/metrics"
        env = {**os.environ, "ARMADA_HEALTH_URL": url}
        done = subprocess.run([sys.executable, *check[1:]], env=env, timeout=20, check=False)
        assert done.returncode == 0
    finally:
        server.close()
    env = {**os.environ, "ARMADA_HEALTH_URL": url}  # the port is closed now
    done = subprocess.run(
        [sys.executable, *check[1:]], env=env, capture_output=True, timeout=20, check=False
    )
    assert done.returncode != 0


# --- Prometheus and Alertmanager -------------------------------------------------------------


def test_promtool_checks_the_config_and_its_rules() -> None:
    done = run_tool("promtool", "check", "config", str(PROMETHEUS_CONFIG))
    assert done.returncode == 0, done.stdout + done.stderr
    done = run_tool("promtool", "check", "rules", str(RULES))
    assert done.returncode == 0, done.stdout + done.stderr


def test_promtool_runs_the_rules_unit_tests() -> None:
    done = run_tool("promtool", "test", "rules", str(RULES_TEST))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "SUCCESS" in done.stdout


def test_the_unit_tests_fire_every_alert_rule_and_evaluate_every_recording_rule() -> None:
    tests = yaml.safe_load(RULES_TEST.read_text())["tests"]
    fired = [
        {"alertname": case["alertname"], **alert["exp_labels"]}
        for test in tests
        for case in test.get("alert_rule_test", [])
        for alert in case["exp_alerts"]
    ]
    evaluated = {case["expr"] for test in tests for case in test.get("promql_expr_test", [])}
    for rule in rule_list():
        if "record" in rule:
            assert rule["record"] in evaluated, f"{rule['record']} never evaluated"
            continue
        identity = {"alertname": rule["alert"], **rule.get("labels", {})}
        assert any(identity.items() <= alert.items() for alert in fired), (
            f"no unit test fires {identity}"
        )


def test_alerts_carry_the_labels_alertmanager_routes_and_inhibits_by() -> None:
    config = yaml.safe_load(ALERTMANAGER_CONFIG.read_text())
    severities = {
        matcher.split("=")[1].strip('"')
        for route in config["route"]["routes"]
        for matcher in route["matchers"]
    }
    alerts = [rule for rule in rule_list() if "alert" in rule]
    assert all(rule["labels"]["severity"] in severities for rule in alerts)
    # the backstop the inhibition rests on exists, and its alerts carry `arm`
    sources = {
        matcher.split("=")[1].strip('"')
        for rule in config["inhibit_rules"]
        for matcher in rule["source_matchers"]
    }
    prometheus_sources = {name for name in sources if name.startswith("ArmadaGateway")}
    assert prometheus_sources == {"ArmadaGatewayDown"}
    assert prometheus_sources <= {rule["alert"] for rule in alerts}
    tests = yaml.safe_load(RULES_TEST.read_text())["tests"]
    per_arm = {"ArmadaGatewayDown", "ArmadaArmTelemetryStale", "ArmadaArmErrorsActive"}
    per_arm.add("ArmadaJointHot")
    for alertname in per_arm:
        labels = [
            alert["exp_labels"]
            for test in tests
            for case in test.get("alert_rule_test", [])
            if case["alertname"] == alertname
            for alert in case["exp_alerts"]
        ]
        assert labels and any("arm" in found for found in labels), alertname
    done = run_tool(
        "amtool",
        "config",
        "routes",
        "test",
        f"--config.file={ALERTMANAGER_CONFIG}",
        "alertname=ArmadaGatewayDown",
        "arm=arm1",
        "severity=critical",
    )
    assert done.returncode == 0 and done.stdout.strip() == "armada-oncall", done.stdout


def test_rules_and_inhibitions_tell_arms_apart_by_key_prefix_and_arm() -> None:
    """An arm id repeats across sites (key prefixes): every join, aggregation, grouping and
    inhibition that keeps `arm` keeps `key_prefix` with it (rules_test.yml and
    test_fleet_alertmanager.py show the behaviour with two sites)."""
    config = yaml.safe_load(ALERTMANAGER_CONFIG.read_text())
    assert {"key_prefix", "arm"} <= set(config["route"]["group_by"])
    for rule in config["inhibit_rules"]:
        assert {"key_prefix", "arm"} <= set(rule["equal"]), rule
    for rule in rule_list():
        for labels in re.findall(r"\b(?:on|by)\s*\(([^)]*)\)", rule["expr"]):
            names = {name.strip() for name in labels.split(",")}
            assert "arm" not in names or "key_prefix" in names, (rule, labels)


def test_amtool_checks_the_alertmanager_config() -> None:
    done = run_tool("amtool", "check-config", str(ALERTMANAGER_CONFIG))
    assert done.returncode == 0, done.stdout + done.stderr


# --- Grafana ---------------------------------------------------------------------------------


def test_dashboards_have_unique_panel_ids_and_a_promql_target_in_every_panel() -> None:
    uids = set()
    for name in DASHBOARDS:
        board = dashboard(name)
        uids.add(board["uid"])
        ids = [panel["id"] for panel in panels(board)]
        assert len(ids) == len(set(ids)), f"{name}: duplicate panel ids"
        for panel in panels(board):
            if panel["type"] == "row":
                continue
            targets = panel.get("targets", [])
            assert targets, f"{name}: {panel['title']} has no target"
            refs = [t["refId"] for t in targets]
            assert len(refs) == len(set(refs)), f"{name}: {panel['title']}"
            for target in targets:
                assert target["expr"].strip(), f"{name}: {panel['title']}"
                assert target["datasource"] == {"type": "prometheus", "uid": "${datasource}"}
    assert len(uids) == len(DASHBOARDS)


def test_dashboard_panels_fit_the_grid_without_overlapping() -> None:
    for name in DASHBOARDS:
        cells: dict[tuple[int, int], str] = {}
        for panel in panels(dashboard(name)):
            grid = panel["gridPos"]
            assert grid["x"] >= 0 and grid["x"] + grid["w"] <= 24, panel["title"]
            for x in range(grid["x"], grid["x"] + grid["w"]):
                for y in range(grid["y"], grid["y"] + grid["h"]):
                    other = cells.setdefault((x, y), panel["title"])
                    assert other == panel["title"], f"{name}: {other} overlaps {panel['title']}"


def test_dashboards_use_only_known_variables_and_the_arm_detail_is_per_arm() -> None:
    for name in DASHBOARDS:
        for where, expr in dashboard_expressions(name):
            used = set(re.findall(r"\$\w+", expr))
            assert used <= DASHBOARD_VARIABLES, f"{where}: {used - DASHBOARD_VARIABLES}"
    variables = {v["name"]: v for v in dashboard("arm-detail")["templating"]["list"]}
    arms = 'label_values(armada_arm_info{key_prefix=~"$key_prefix"}, arm)'
    assert variables["arm"]["query"]["query"] == arms
    assert variables["datasource"]["query"] == "prometheus"
    for where, expr in dashboard_expressions("arm-detail"):
        selectors = re.findall(r"armada_\w+(?:\{[^}]*\})?", expr)
        assert all('arm="$arm"' in s for s in selectors), f"{where}: {expr}"


def test_dashboards_tell_sites_apart_by_key_prefix() -> None:
    """One Prometheus for several sites: an arm id repeats across key prefixes, so every
    per-arm selector filters on the site variable, every aggregation that keeps `arm`
    keeps `key_prefix`, and a legend that names the arm names its site (empty for a
    single site: its series have no `key_prefix`)."""
    for name in DASHBOARDS:
        board = dashboard(name)
        (site,) = [v for v in board["templating"]["list"] if v["name"] == "key_prefix"]
        assert site["query"]["query"] == "label_values(armada_arm_info, key_prefix)"
        # All must match series without the label too: a single site, or a mixed one
        assert site["includeAll"] and site["allValue"] == ".*", site
        assert site["current"]["value"] == "$__all", site
        for where, expr in dashboard_expressions(name):
            for series, labels in re.findall(r"\b(armada_\w+)(\{[^}]*\})?", expr):
                if series not in SERVICE_WIDE_SERIES:
                    assert 'key_prefix=~"$key_prefix"' in labels, f"{where}: {series}"
            for grouping in re.findall(r"\bby\s*\(([^)]*)\)", expr):
                names = {n.strip() for n in grouping.split(",")}
                assert "arm" not in names or "key_prefix" in names, f"{where}: {grouping}"
        for panel in panels(board):
            for target in panel.get("targets", []):
                legend = target.get("legendFormat", "")
                assert "{{arm}}" not in legend or "{{key_prefix}}" in legend, legend


def test_prometheus_keeps_two_sites_arms_apart_on_the_fleet_dashboard(tmp_path: Path) -> None:
    """promtool evaluates the fleet board's per-arm panels over three `arm1`s: one of a
    single site (no `key_prefix`) and one each of sites a and b. All shows three series,
    a site its own; before the site variable, the aggregations merged them into one."""
    sites = {"": 40.0, "a": 50.0, "b": 60.0}

    def labels(site: str, **more: str) -> str:
        found = {**({"key_prefix": site} if site else {}), "arm": "arm1", **more}
        return "{" + ", ".join(f'{k}="{v}"' for k, v in found.items()) + "}"

    series = []
    for site, celsius in sites.items():
        instance = f"gw-{site or 'single'}"
        for joint, offset in (("1", 0.0), ("2", -5.0)):
            series.append(
                {
                    "series": "armada_joint_temperature_celsius"
                    + labels(site, joint=joint, instance=instance),
                    "values": f"{celsius + offset}x5",
                }
            )
        for state in ("streaming", "stale", "conflict", "down", "connecting", "configuring"):
            series.append(
                {
                    "series": "armada_push_state" + labels(site, state=state, instance=instance),
                    "values": f"{1 if state == 'streaming' else 0}x5",
                }
            )
    expressions = {
        where.split(": ", 1)[1]: expr for where, expr in dashboard_expressions("fleet-overview")
    }
    hottest = expressions["Hottest joint per arm / A"]
    states = expressions["Push states / A"]
    tests = []
    for chosen, shown in ((".*", list(sites)), ("a", ["a"]), ("b", ["b"])):
        for expr, value in ((hottest, sites.__getitem__), (states, lambda _: 1.0)):
            tests.append(
                {
                    "expr": expr.replace("$key_prefix", chosen),
                    "eval_time": "1m",
                    "exp_samples": [{"labels": labels(s), "value": value(s)} for s in shown],
                }
            )
    spec = tmp_path / "sites_test.yml"
    spec.write_text(
        yaml.safe_dump(
            {
                "rule_files": [],
                "evaluation_interval": "1m",
                "tests": [{"interval": "1m", "input_series": series, "promql_expr_test": tests}],
            }
        )
    )
    done = run_tool("promtool", "test", "rules", str(spec))
    assert done.returncode == 0, done.stdout + done.stderr


#: What the issue asks each dashboard to show, as the metric each needs.
DASHBOARD_CONTENT = {
    "fleet-overview": [
        "armada_fleet_arm_online",  # arms online (per arm: a site filters them)
        "armada_fleet_alarms_active",  # active alarms by severity
        "armada_arm_error_active",  # error codes with text
        "armada_joint_temperature_celsius",  # hottest joints
        "armada_arm_receive_rate_hz",  # datagram rates
        "armada_push_loss_ratio",  # loss
        "armada_push_state",  # push states
    ],
    "arm-detail": [
        "armada_joint_temperature_celsius",
        "armada_joint_current_amperes",
        "armada_joint_voltage_volts",
        "armada_joint_position_degrees",
        "armada_force_newtons",
        "armada_push_state",
        "armada_controller_connected",  # link health
        "armada_fleet_alarms_active",  # the arm's alarm history
    ],
}


def test_dashboards_show_what_the_issue_asks() -> None:
    for name, metrics in DASHBOARD_CONTENT.items():
        text = " ".join(expr for _, expr in dashboard_expressions(name))
        missing = [m for m in metrics if not re.search(rf"\b{m}\b", text)]
        assert not missing, f"{name}: {missing}"
    severity = [e for _, e in dashboard_expressions("fleet-overview") if "(severity)" in e]
    assert severity, "active alarms by severity"


def test_grafana_provisions_the_prometheus_datasource_and_the_dashboards() -> None:
    (datasource,) = yaml.safe_load(DATASOURCES.read_text())["datasources"]
    assert datasource["type"] == "prometheus" and datasource["isDefault"] is True
    assert datasource["uid"]
    (provider,) = yaml.safe_load(DASHBOARD_PROVIDERS.read_text())["providers"]
    assert provider["type"] == "file"
    for name in DASHBOARDS:
        board = dashboard(name)
        assert board["templating"]["list"][0]["type"] == "datasource"
        assert board["tags"] == ["armada"]
        assert (
            board["title"]
            == {
                "fleet-overview": "Armada: Fleet overview",
                "arm-detail": "Armada: Arm detail",
            }[name]
        )


# --- Zenoh -----------------------------------------------------------------------------------


ZENOH_CONFIGS = sorted((CONFIG / "zenoh").glob("*.json5"))


@pytest.mark.parametrize("path", ZENOH_CONFIGS, ids=[p.name for p in ZENOH_CONFIGS])
def test_zenoh_configs_load_and_keep_multicast_scouting_off(path: Path) -> None:
    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert json.loads(conf.get_json("listen/endpoints")), "explicit listen endpoints"
    assert json.loads(conf.get_json("mode")) in ("router", "peer")


def test_the_router_config_is_a_router_that_armada_router_accepts() -> None:
    path = host_path("zenoh", flag(command("zenoh"), "--config"))
    conf, endpoints = build_router_config(listen=[], connect=[], config_file=path)
    assert json.loads(conf.get_json("mode")) == "router"
    assert endpoints == ["tcp/0.0.0.0:7447"]
    assert "--no-multicast-scouting" in command("zenoh")


# --- systemd ---------------------------------------------------------------------------------


def unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string(path.read_text())
    return parser


@pytest.mark.parametrize("path", SYSTEMD_UNITS, ids=[p.name for p in SYSTEMD_UNITS])
def test_systemd_units_are_hardened_and_run_a_valid_armada_command(
    path: Path, tmp_path: Path
) -> None:
    section = unit(path)["Service"]
    assert section["DynamicUser"] == "yes" or section.get("User") not in (None, "root")
    assert section["ProtectSystem"] == "strict"
    assert section["Restart"] == "on-failure"
    assert section["RestartPreventExitStatus"] == "2"  # an invalid config does not loop
    assert section["CapabilityBoundingSet"] == ""
    exec_start = shlex.split(section["ExecStart"])
    assert Path(exec_start[0]).name == "armada"
    parsed = build_parser().parse_args(exec_start[1:])
    assert parsed.command in ("gateway", "fleet")
    if parsed.command == "fleet":
        assert section["StateDirectory"] == "armada"
    # systemd's own checks, with ExecStart pointing at this checkout's armada
    local = tmp_path / path.name
    local.write_text(
        path.read_text().replace(exec_start[0], str(Path(sys.executable).parent / "armada"))
    )
    done = run_tool("systemd-analyze", "verify", str(local))
    assert done.returncode == 0 and not done.stderr.strip(), done.stderr
    done = run_tool("systemd-analyze", "security", "--offline=yes", "--threshold=20", str(local))
    assert done.returncode == 0, done.stdout[-2000:]

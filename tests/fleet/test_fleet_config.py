"""fleet.config: the example loads and shows every key, defaults, per-arm rules, every error."""

from __future__ import annotations

import re
import socket
import tomllib
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from armada.runtime import errors as runtime_errors
from armada.runtime.config import ZenohConfig
from fleet import config as fleet_config
from fleet.config import (
    AlertmanagerConfig,
    ArmRules,
    ConsoleConfig,
    FleetConfig,
    FleetMetricsConfig,
    FleetSection,
    JournalConfig,
    RulesConfig,
    load_fleet_config,
    parse_fleet_config,
)
from fleet.errors import ConfigError, FleetError
from gateway import app as gateway_app
from gateway import errors as gateway_errors
from testbed.paths import REPO

EXAMPLE = REPO / "config" / "fleet.example.toml"
JOURNAL = '[journal]\npath = "j.sqlite3"\n'


def write(tmp_path: Path, text: str, name: str = "fleet.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_fleet_config(path)
    return info.value


def problem_at(error: ConfigError, key: str) -> str:
    """The problem reported for ``key``; fails the test if there is none."""
    for problem in error.problems:
        if problem.key == key:
            return problem.problem
    raise AssertionError(f"no problem at {key!r} in:\n{error}")


def _toml_keys(model: type[BaseModel]) -> set[str]:
    return {field.alias or name for name, field in model.model_fields.items()}


# --- the shipped file ------------------------------------------------------------------


def test_example_config_loads() -> None:
    config = load_fleet_config(EXAMPLE)
    assert config.fleet.id == "fleet1"
    assert config.zenoh.connect == ["tcp/127.0.0.1:7447"]
    assert config.journal.path == EXAMPLE.parent / "fleet-journal.sqlite3"
    assert (config.metrics.listen_host, config.metrics.listen_port) == ("127.0.0.1", 9109)
    assert config.alertmanager.url == "http://127.0.0.1:9093"
    assert config.rules.for_arm("arm1").overtemp_crit_c == 65.0
    assert config.rules.for_arm("arm2").overtemp_crit_c == 70.0


def test_example_config_shows_every_key() -> None:
    data = tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))
    assert set(data) == _toml_keys(FleetConfig)
    assert set(data["fleet"]) == _toml_keys(FleetSection)
    assert set(data["zenoh"]) == _toml_keys(ZenohConfig)
    assert set(data["journal"]) == _toml_keys(JournalConfig)
    assert set(data["metrics"]) == _toml_keys(FleetMetricsConfig)
    assert set(data["alertmanager"]) == _toml_keys(AlertmanagerConfig)
    assert set(data["rules"]) == _toml_keys(RulesConfig)
    assert set(data["console"]) == _toml_keys(ConsoleConfig)


def test_example_config_states_each_default() -> None:
    """Every ``Default N`` in the example's comments is the model's default."""
    text = EXAMPLE.read_text(encoding="utf-8")
    defaults = {
        "overtemp_warn_c": 60,
        "overtemp_crit_c": 70,
        "hysteresis_c": 3,
        "offline_after": 2,
        "clear_after": 1,
        "predict_window": 60,
        "predict_horizon": 300,
        "resend_interval": 60,
        "timeout": 5,
        "queue_limit": 10000,
        "max_rows": 1000000,
        "max_clients": 32,
    }
    models: list[type[BaseModel]] = [ArmRules, AlertmanagerConfig, JournalConfig, ConsoleConfig]
    model_defaults = {
        field.alias or name: field.default
        for model in models
        for name, field in model.model_fields.items()
    }
    for key, value in defaults.items():
        assert model_defaults[key] == value, key
        block = text.split(f"\n{key} = ")[0].rsplit("\n\n", 1)[-1]
        assert re.search(rf"Default {value}\b", block), key


def test_shipped_config_uses_only_loopback() -> None:
    text = EXAMPLE.read_text(encoding="utf-8")
    assert "192.168." not in text
    assert all(host.startswith("127.") for host in re.findall(r"//([0-9.]+)", text))


def test_gateway_period_is_the_gateways() -> None:
    assert fleet_config.GATEWAY_PERIOD_S == gateway_app.PERIODIC_PUBLISH_S


# --- defaults and parsing --------------------------------------------------------------


def test_defaults(tmp_path: Path) -> None:
    config = parse_fleet_config({"journal": {"path": "j.sqlite3"}}, "<test>", base_dir=tmp_path)
    assert config.fleet.id == socket.gethostname()
    assert config.zenoh.mode == "peer"
    assert config.zenoh.key_prefix == ""
    assert config.journal.path == tmp_path / "j.sqlite3"
    assert config.journal.max_rows == 1_000_000
    assert (config.metrics.listen_host, config.metrics.listen_port) == ("127.0.0.1", 9109)
    assert config.alertmanager.url is None
    assert config.alertmanager.resend_interval_s == 60.0
    assert config.alertmanager.timeout_s == 5.0
    assert config.alertmanager.queue_limit == 10_000
    rules = config.rules
    assert (rules.overtemp_warn_c, rules.overtemp_crit_c, rules.hysteresis_c) == (60, 70, 3)
    assert (rules.offline_after_s, rules.clear_after_s) == (2.0, 1.0)
    assert (rules.predict_window_s, rules.predict_horizon_s) == (60.0, 300.0)
    assert rules.arms == {}
    assert rules.for_arm("any") is rules


def test_toml_names_map_to_unit_names(tmp_path: Path) -> None:
    text = (
        f"{JOURNAL}[alertmanager]\nurl = 'https://am.example:9443/am/'\nresend_interval = 5\n"
        "timeout = 0.5\n[rules]\noffline_after = 3\nclear_after = 0\npredict_window = 30\n"
        "predict_horizon = 90.5\n"
    )
    config = load_fleet_config(write(tmp_path, text))
    assert config.journal.path == tmp_path / "j.sqlite3"
    assert config.alertmanager.url == "https://am.example:9443/am"
    assert (config.alertmanager.resend_interval_s, config.alertmanager.timeout_s) == (5, 0.5)
    rules = config.rules
    assert (rules.offline_after_s, rules.clear_after_s) == (3.0, 0.0)
    assert (rules.predict_window_s, rules.predict_horizon_s) == (30.0, 90.5)


def test_per_arm_rules_merge_over_the_rules_table(tmp_path: Path) -> None:
    text = (
        f"{JOURNAL}[rules]\novertemp_warn_c = 50\nclear_after = 2\n"
        "[rules.arms.arm1]\novertemp_crit_c = 58\nhysteresis_c = 1.5\n"
        "[rules.arms.arm-2_b]\noffline_after = 10\n"
    )
    rules = load_fleet_config(write(tmp_path, text)).rules
    arm1 = rules.for_arm("arm1")
    assert (arm1.overtemp_warn_c, arm1.overtemp_crit_c, arm1.hysteresis_c) == (50, 58, 1.5)
    assert arm1.clear_after_s == 2.0  # from [rules]
    assert rules.for_arm("arm-2_b").offline_after_s == 10.0
    assert rules.for_arm("arm-2_b").overtemp_crit_c == 70.0
    assert rules.for_arm("arm3") is rules
    assert isinstance(arm1, ArmRules)


def test_zenoh_section_is_the_gateways(tmp_path: Path) -> None:
    text = f'{JOURNAL}[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447"]\n'
    text += 'key_prefix = "site/hall_1"\n'
    zenoh = load_fleet_config(write(tmp_path, text)).zenoh
    assert isinstance(zenoh, ZenohConfig)
    assert (zenoh.mode, zenoh.key_prefix) == ("client", "site/hall_1")


def test_config_is_frozen(tmp_path: Path) -> None:
    config = parse_fleet_config({"journal": {"path": "j"}}, base_dir=tmp_path)
    with pytest.raises(ValidationError):
        config.rules.overtemp_warn_c = 1  # type: ignore[misc]


def test_config_error_is_a_fleet_and_a_runtime_config_error_not_a_gateway_one(
    tmp_path: Path,
) -> None:
    error = load_error(write(tmp_path, "[fleet]\nid = 1\n"))
    assert isinstance(error, FleetError)
    assert isinstance(error, runtime_errors.ConfigError)
    assert not isinstance(error, gateway_errors.GatewayError)
    assert issubclass(gateway_errors.ConfigError, runtime_errors.ConfigError)
    assert error.source == str(tmp_path / "fleet.toml")


# --- errors ----------------------------------------------------------------------------

ERROR_CASES: list[tuple[str, str, str, str]] = [
    # (case id, file text, key, fragment of the problem)
    ("no journal", "[fleet]\nid = 'f'\n", "journal", "required key is missing"),
    ("no journal path", "[journal]\nmax_rows = 5000\n", "journal.path", "required"),
    ("unknown section", f"{JOURNAL}[rulez]\n", "rulez", "unknown key"),
    ("unknown fleet key", f"{JOURNAL}[fleet]\nname = 'x'\n", "fleet.name", "unknown key"),
    ("fleet id int", f"{JOURNAL}[fleet]\nid = 1\n", "fleet.id", "valid string"),
    ("fleet id space", f"{JOURNAL}[fleet]\nid = 'a b'\n", "fleet.id", "not a valid fleet id"),
    ("fleet id long", f"{JOURNAL}[fleet]\nid = '{'x' * 65}'\n", "fleet.id", "1..64"),
    ("journal path int", "[journal]\npath = 5\n", "journal.path", "file path string"),
    ("journal path empty", "[journal]\npath = ''\n", "journal.path", "file path string"),
    ("journal in no dir", "[journal]\npath = 'nodir/j'\n", "journal.path", "does not exist"),
    ("journal is a dir", "[journal]\npath = '.'\n", "journal.path", "is a directory"),
    ("max_rows small", f"{JOURNAL}max_rows = 999\n", "journal.max_rows", "1000"),
    ("max_rows float", f"{JOURNAL}max_rows = 1e6\n", "journal.max_rows", "valid integer"),
    ("zenoh unknown", f"{JOURNAL}[zenoh]\nmodee = 'peer'\n", "zenoh.modee", "unknown key"),
    ("zenoh client alone", f"{JOURNAL}[zenoh]\nmode = 'client'\n", "zenoh.connect", "client"),
    ("metrics port", f"{JOURNAL}[metrics]\nlisten = '127.0.0.1:70000'\n", "metrics.listen", ".."),
    ("metrics int", f"{JOURNAL}[metrics]\nlisten = 9109\n", "metrics.listen", "string"),
    ("am url ftp", f"{JOURNAL}[alertmanager]\nurl = 'ftp://h'\n", "alertmanager.url", "http"),
    ("am url no host", f"{JOURNAL}[alertmanager]\nurl = 'http://'\n", "alertmanager.url", "host"),
    ("am url port", f"{JOURNAL}[alertmanager]\nurl = 'http://h:x'\n", "alertmanager.url", "port"),
    ("am url query", f"{JOURNAL}[alertmanager]\nurl = 'http://h?a'\n", "alertmanager.url", "query"),
    ("am url int", f"{JOURNAL}[alertmanager]\nurl = 9093\n", "alertmanager.url", "URL string"),
    (
        "am resend zero",
        f"{JOURNAL}[alertmanager]\nresend_interval = 0\n",
        "alertmanager.resend_interval",
        "greater than or equal to 1",
    ),
    (
        "am timeout 61",
        f"{JOURNAL}[alertmanager]\ntimeout = 61\n",
        "alertmanager.timeout",
        "less than or equal to 60",
    ),
    (
        "am queue zero",
        f"{JOURNAL}[alertmanager]\nqueue_limit = 0\n",
        "alertmanager.queue_limit",
        "greater than or equal to 1",
    ),
    ("rules unknown", f"{JOURNAL}[rules]\nwarn = 1\n", "rules.warn", "unknown key"),
    (
        "warn as string",
        f"{JOURNAL}[rules]\novertemp_warn_c = '60'\n",
        "rules.overtemp_warn_c",
        "valid number, got string",
    ),
    (
        "warn bool",
        f"{JOURNAL}[rules]\novertemp_warn_c = true\n",
        "rules.overtemp_warn_c",
        "valid number",
    ),
    (
        "crit 151",
        f"{JOURNAL}[rules]\novertemp_crit_c = 151\n",
        "rules.overtemp_crit_c",
        "less than or equal to 150",
    ),
    (
        "warn negative",
        f"{JOURNAL}[rules]\novertemp_warn_c = -1\n",
        "rules.overtemp_warn_c",
        "greater than or equal to 0",
    ),
    ("warn nan", f"{JOURNAL}[rules]\novertemp_warn_c = nan\n", "rules.overtemp_warn_c", "finite"),
    (
        "warn above crit",
        f"{JOURNAL}[rules]\novertemp_warn_c = 80\n",
        "rules.overtemp_crit_c",
        "70 must be above overtemp_warn_c 80",
    ),
    (
        "warn equals crit",
        f"{JOURNAL}[rules]\novertemp_warn_c = 70\n",
        "rules.overtemp_crit_c",
        "must be above",
    ),
    (
        "hysteresis too wide",
        f"{JOURNAL}[rules]\nhysteresis_c = 10\n",
        "rules.hysteresis_c",
        "below overtemp_crit_c - overtemp_warn_c = 10",
    ),
    (
        "hysteresis negative",
        f"{JOURNAL}[rules]\nhysteresis_c = -1\n",
        "rules.hysteresis_c",
        "greater than or equal to 0",
    ),
    (
        "offline below the gateway period",
        f"{JOURNAL}[rules]\noffline_after = 1\n",
        "rules.offline_after",
        "greater than or equal to 1.5",
    ),
    (
        "clear_after negative",
        f"{JOURNAL}[rules]\nclear_after = -0.1\n",
        "rules.clear_after",
        "greater than or equal to 0",
    ),
    (
        "predict window short",
        f"{JOURNAL}[rules]\npredict_window = 5\n",
        "rules.predict_window",
        "greater than or equal to 10",
    ),
    (
        "predict window long",
        f"{JOURNAL}[rules]\npredict_window = 601\n",
        "rules.predict_window",
        "less than or equal to 600",
    ),
    (
        "predict horizon zero",
        f"{JOURNAL}[rules]\npredict_horizon = 0\n",
        "rules.predict_horizon",
        "greater than 0",
    ),
    (
        "bad override arm id",
        f"{JOURNAL}[rules.arms.'arm 1']\nclear_after = 2\n",
        "rules.arms.arm 1",
        "not a valid arm id",
    ),
    (
        "override unknown key",
        f"{JOURNAL}[rules.arms.arm1]\nclear_afterr = 2\n",
        "rules.arms.arm1.clear_afterr",
        "unknown key",
    ),
    (
        "override nested arms",
        f"{JOURNAL}[rules.arms.arm1.arms.arm2]\n",
        "rules.arms.arm1.arms",
        "unknown key",
    ),
    (
        "override wrong type",
        f"{JOURNAL}[rules.arms.arm1]\noffline_after = '2'\n",
        "rules.arms.arm1.offline_after",
        "valid number, got string",
    ),
    (
        "override out of range",
        f"{JOURNAL}[rules.arms.arm1]\npredict_window = 1\n",
        "rules.arms.arm1.predict_window",
        "greater than or equal to 10",
    ),
    (
        "override crit below the rules' warn",
        f"{JOURNAL}[rules.arms.arm1]\novertemp_crit_c = 55\n",
        "rules.arms.arm1.overtemp_crit_c",
        "55 must be above overtemp_warn_c 60",
    ),
    (
        "override narrows the band below the rules' hysteresis",
        f"{JOURNAL}[rules]\nhysteresis_c = 4\n[rules.arms.arm1]\novertemp_warn_c = 67\n",
        "rules.arms.arm1.hysteresis_c",
        "below overtemp_crit_c - overtemp_warn_c = 3",
    ),
    (
        "override not a table",
        f"{JOURNAL}[rules.arms]\narm1 = 5\n",
        "rules.arms.arm1",
        "expected a table of rules, got integer 5",
    ),
    ("arms not a table", f"{JOURNAL}[rules]\narms = 5\n", "rules.arms", "table"),
]


@pytest.mark.parametrize(
    ("text", "key", "fragment"),
    [case[1:] for case in ERROR_CASES],
    ids=[case[0] for case in ERROR_CASES],
)
def test_error_names_the_key(tmp_path: Path, text: str, key: str, fragment: str) -> None:
    error = load_error(write(tmp_path, text))
    assert fragment in problem_at(error, key)
    assert f"{tmp_path / 'fleet.toml'}: {key}: " in str(error)


def test_every_problem_is_reported_at_once(tmp_path: Path) -> None:
    text = (
        "[fleet]\nid = 'a b'\n[journal]\npath = 3\n[alertmanager]\ntimeout = 0\n"
        "[rules]\novertemp_warn_c = 80\n"
        "[rules.arms.a1]\nfoo = 1\n[rules.arms.a2]\nclear_after = 'x'\n"
        "[rules.arms.a3]\novertemp_crit_c = 90\nhysteresis_c = 20\n"
    )
    error = load_error(write(tmp_path, text))
    keys = {problem.key for problem in error.problems}
    assert keys == {
        "fleet.id",
        "journal.path",
        "alertmanager.timeout",
        "rules.overtemp_crit_c",
        "rules.arms.a1.foo",
        "rules.arms.a2.clear_after",
        "rules.arms.a3.hysteresis_c",
    }
    assert len(str(error).splitlines()) == len(error.problems)


def test_an_arm_table_is_not_blamed_for_the_rules_tables_mistake(tmp_path: Path) -> None:
    text = f"{JOURNAL}[rules]\novertemp_warn_c = 80\n[rules.arms.a1]\nclear_after = 2\n"
    error = load_error(write(tmp_path, text))
    assert [problem.key for problem in error.problems] == ["rules.overtemp_crit_c"]


@pytest.mark.parametrize(
    ("content", "fragment"),
    [(b"[rules\n", "invalid TOML"), (b"\xff\xfe", "not UTF-8")],
    ids=["not toml", "not utf-8"],
)
def test_whole_file_problems(tmp_path: Path, content: bytes, fragment: str) -> None:
    path = tmp_path / "fleet.toml"
    path.write_bytes(content)
    error = load_error(path)
    assert error.key == ""
    assert fragment in error.problem


def test_missing_file(tmp_path: Path) -> None:
    error = load_error(tmp_path / "absent.toml")
    assert error.key == ""
    assert "cannot read the file" in error.problem


def test_parse_names_its_source(tmp_path: Path) -> None:
    raw: dict[str, Any] = {"journal": {"path": "j"}, "rules": {"clear_after": -1}}
    with pytest.raises(ConfigError) as info:
        parse_fleet_config(raw, "<cli>", base_dir=tmp_path)
    assert str(info.value).startswith("<cli>: rules.clear_after: ")

"""gateway.config: the shipped configs load, defaults, address parsing, every error class."""

from __future__ import annotations

import socket
import tomllib
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from armada.contract.protocol.wire import CUSTOM_KEYS, PushCustom
from armada.runtime.config import ZenohConfig
from armada.runtime.errors import ConfigProblem
from gateway.config import (
    CUSTOM_SWITCHES,
    ArmConfig,
    GatewayConfig,
    GatewaySection,
    HistoryConfig,
    MetricsConfig,
    RecordingConfig,
    load_config,
    parse_config,
)
from gateway.errors import ConfigError, GatewayError
from gateway.supervisor import worker_config
from testbed.paths import REPO

EXAMPLE = REPO / "config" / "gateway.example.toml"
DEMO = REPO / "config" / "gateway.demo.toml"
ARM = '[[arms]]\nid = "arm1"\nhost = "127.0.0.1"\n'
ARM2 = '[[arms]]\nid = "arm2"\nhost = "127.0.0.1"\nport = 8081\n'  # another controller


def write(tmp_path: Path, text: str, name: str = "gw.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return info.value


def problem_at(error: ConfigError, key: str) -> ConfigProblem:
    """The problem reported for ``key``; fails the test if there is none."""
    for problem in error.problems:
        if problem.key == key:
            return problem
    raise AssertionError(f"no problem at {key!r} in:\n{error}")


# --- the shipped files -----------------------------------------------------------------


def test_example_config_loads() -> None:
    config = load_config(EXAMPLE)
    assert config.gateway.id == "gw1"
    assert config.zenoh.mode == "peer"
    assert config.zenoh.config_file is None
    assert (config.metrics.listen_host, config.metrics.listen_port) == ("127.0.0.1", 9108)
    [arm] = config.arms
    assert (arm.id, arm.host, arm.port, arm.udp_port) == ("arm1", "127.0.0.1", 8080, 8089)
    assert arm.force_coordinate == 0
    assert arm.custom == {"joint_speed": True, "arm_current_status": True}


def _toml_keys(model: type[BaseModel]) -> set[str]:
    return {field.alias or name for name, field in model.model_fields.items()}


def test_example_config_shows_every_key() -> None:
    data = tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))
    assert set(data) == _toml_keys(GatewayConfig)
    assert set(data["gateway"]) == _toml_keys(GatewaySection)
    assert set(data["zenoh"]) == _toml_keys(ZenohConfig)
    assert set(data["metrics"]) == _toml_keys(MetricsConfig)
    assert set(data["recording"]) == _toml_keys(RecordingConfig)
    assert set(data["history"]) == _toml_keys(HistoryConfig)
    # source_port has no value that means "any" in TOML: the example shows it commented
    # out (set, it would refuse the datagrams of a controller sending from another port)
    assert set(data["arms"][0]) | {"source_port"} == _toml_keys(ArmConfig)
    assert "# Example: source_port = " in EXAMPLE.read_text(encoding="utf-8")


def test_demo_config_loads() -> None:
    config = load_config(DEMO)
    assert config.zenoh.mode == "client"  # of the demo's router
    assert config.zenoh.connect == ["tcp/127.0.0.1:17447"]
    assert (config.metrics.listen_host, config.metrics.listen_port) == ("127.0.0.1", 19108)
    assert [(a.host, a.port, a.udp_port) for a in config.arms] == [
        ("127.0.0.1", 18080, 18089),
        ("127.0.0.1", 18081, 18090),
        ("127.0.0.1", 18082, 18091),
    ]


@pytest.mark.parametrize("path", [EXAMPLE, DEMO], ids=lambda p: p.name)
def test_shipped_configs_use_only_loopback(path: Path) -> None:
    assert "192.168." not in path.read_text(encoding="utf-8")


# --- defaults and parsing --------------------------------------------------------------


def test_defaults() -> None:
    config = parse_config({"arms": [{"id": "a", "host": "127.0.0.1"}]}, source="<test>")
    assert config.gateway.id == socket.gethostname()
    assert config.gateway.check_interval_s == 5.0
    assert config.gateway.connect_timeout_s == 2.0
    assert config.gateway.reply_timeout_s == 1.0
    assert config.zenoh.mode == "peer"
    assert config.zenoh.connect == []
    assert config.zenoh.listen == []
    assert config.zenoh.key_prefix == ""
    assert config.zenoh.config_file is None
    assert (config.metrics.listen_host, config.metrics.listen_port) == ("127.0.0.1", 9108)
    [arm] = config.arms
    assert arm.port == 8080
    assert arm.udp_port == 8089
    assert arm.cycle == 1
    assert arm.report_ip == "auto"
    assert arm.stale_after_s == 0.5
    assert arm.force_coordinate is None
    assert arm.custom == {}
    assert arm.relay == []


def test_toml_names_map_to_unit_names(tmp_path: Path) -> None:
    text = (
        "[gateway]\ncheck_interval = 7\nconnect_timeout = 0.25\nreply_timeout = 3.5\n"
        f"{ARM}stale_after = 2\ncycle = 100\n"
    )
    config = load_config(write(tmp_path, text))
    assert config.gateway.check_interval_s == 7.0
    assert config.gateway.connect_timeout_s == 0.25
    assert config.gateway.reply_timeout_s == 3.5
    assert config.arms[0].stale_after_s == 2.0
    assert config.arms[0].push_period_s == pytest.approx(0.5)


def test_relay_targets_ipv4_and_ipv6(tmp_path: Path) -> None:
    text = f'{ARM}relay = ["127.0.0.1:9000", "[::1]:9001", "127.0.0.2:65535"]\n'
    config = load_config(write(tmp_path, text))
    assert config.arms[0].relay == [("127.0.0.1", 9000), ("::1", 9001), ("127.0.0.2", 65535)]


@pytest.mark.parametrize(
    ("listen", "host", "port"),
    [
        ("127.0.0.1:0", "127.0.0.1", 0),
        ("[::1]:9108", "::1", 9108),
        ("localhost:19108", "localhost", 19108),
    ],
)
def test_metrics_listen(tmp_path: Path, listen: str, host: str, port: int) -> None:
    config = load_config(write(tmp_path, f'[metrics]\nlisten = "{listen}"\n{ARM}'))
    assert (config.metrics.listen_host, config.metrics.listen_port) == (host, port)


def test_zenoh_endpoints_and_prefix(tmp_path: Path) -> None:
    text = (
        '[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447", "udp/[::1]:7448"]\n'
        'listen = ["tcp/127.0.0.1:0"]\nkey_prefix = "site/hall_1"\n' + ARM
    )
    zenoh = load_config(write(tmp_path, text)).zenoh
    assert zenoh.mode == "client"
    assert zenoh.connect == ["tcp/127.0.0.1:7447", "udp/[::1]:7448"]
    assert zenoh.listen == ["tcp/127.0.0.1:0"]
    assert zenoh.key_prefix == "site/hall_1"


def test_zenoh_config_file_is_relative_to_the_toml_file(tmp_path: Path) -> None:
    (tmp_path / "conf").mkdir()
    zenoh_file = tmp_path / "conf" / "zenoh.json5"
    zenoh_file.write_text("{}\n", encoding="utf-8")
    path = write(tmp_path, f'[zenoh]\nconfig_file = "conf/zenoh.json5"\n{ARM}')
    assert load_config(path).zenoh.config_file == zenoh_file
    assert (
        parse_config(
            {"zenoh": {"config_file": "zenoh.json5"}, "arms": [{"id": "a", "host": "h"}]},
            base_dir=tmp_path / "conf",
        ).zenoh.config_file
        == zenoh_file
    )


def test_custom_uses_the_push_custom_keys(tmp_path: Path) -> None:
    assert set(CUSTOM_SWITCHES) == set(CUSTOM_KEYS) == set(PushCustom.model_fields)
    switches = {key: key != "expand_state" for key in CUSTOM_SWITCHES}
    body = ", ".join(f"{key} = {str(on).lower()}" for key, on in switches.items())
    arm = load_config(write(tmp_path, f"{ARM}custom = {{ {body} }}\n")).arms[0]
    assert arm.custom == switches
    assert PushCustom.model_validate(arm.custom).given() == switches


def test_udp_port_zero_may_repeat(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, f"{ARM}udp_port = 0\n{ARM2}udp_port = 0\n"))
    assert [arm.udp_port for arm in config.arms] == [0, 0]
    assert config.arm("arm2") is config.arms[1]


def test_config_is_frozen() -> None:
    config = parse_config({"arms": [{"id": "a", "host": "127.0.0.1"}]})
    with pytest.raises(ValidationError):
        config.arms[0].port = 1  # type: ignore[misc]


# --- errors ----------------------------------------------------------------------------

ERROR_CASES: list[tuple[str, str, str, str]] = [
    # (case id, file text, key, fragment of the problem)
    ("unknown arm key", f"{ARM}udpport = 1\n", "arms[0].udpport", "unknown key"),
    ("unknown section", f"[zenon]\nmode = 'peer'\n{ARM}", "zenon", "unknown key"),
    ("unknown gateway key", f"[gateway]\nname = 'x'\n{ARM}", "gateway.name", "unknown key"),
    ("port as string", f'{ARM}port = "8080"\n', "arms[0].port", "valid integer, got string"),
    ("port zero", f"{ARM}port = 0\n", "arms[0].port", "greater than or equal to 1"),
    ("port too big", f"{ARM}port = 65536\n", "arms[0].port", "less than or equal to 65535"),
    ("udp port negative", f"{ARM}udp_port = -1\n", "arms[0].udp_port", "greater than"),
    ("udp port bool", f"{ARM}udp_port = true\n", "arms[0].udp_port", "valid integer"),
    ("cycle zero", f"{ARM}cycle = 0\n", "arms[0].cycle", "greater than or equal to 1"),
    ("cycle 101", f"{ARM}cycle = 101\n", "arms[0].cycle", "less than or equal to 100"),
    ("cycle float", f"{ARM}cycle = 1.5\n", "arms[0].cycle", "valid integer"),
    ("stale zero", f"{ARM}stale_after = 0\n", "arms[0].stale_after", "greater than 0"),
    ("stale inf", f"{ARM}stale_after = inf\n", "arms[0].stale_after", "finite"),
    (
        "stale within period",
        f"{ARM}cycle = 2\nstale_after = 0.01\n",
        "arms[0].stale_after",
        "push period",
    ),
    ("force coordinate 3", f"{ARM}force_coordinate = 3\n", "arms[0].force_coordinate", "2"),
    ("force coordinate -1", f"{ARM}force_coordinate = -1\n", "arms[0].force_coordinate", "0"),
    ("bad ipv4 host", ARM.replace("127.0.0.1", "999.1.1.1"), "arms[0].host", "999.1.1.1"),
    ("host with space", ARM.replace("127.0.0.1", "arm one"), "arms[0].host", "host name"),
    ("host label dash", ARM.replace("127.0.0.1", "-arm.lan"), "arms[0].host", "host name"),
    ("host missing", '[[arms]]\nid = "arm1"\n', "arms[0].host", "required key is missing"),
    ("bad arm id", ARM.replace('"arm1"', '"arm 1"'), "arms[0].id", "not a valid arm id"),
    ("report_ip nope", f'{ARM}report_ip = "nope"\n', "arms[0].report_ip", "'nope'"),
    ("report_ip any", f'{ARM}report_ip = "0.0.0.0"\n', "arms[0].report_ip", "unspecified"),
    ("relay no port", f'{ARM}relay = ["1.2.3.4"]\n', "arms[0].relay[0]", "missing ':port'"),
    ("relay bare v6", f'{ARM}relay = ["::1:9000"]\n', "arms[0].relay[0]", "brackets"),
    ("relay port 0", f'{ARM}relay = ["127.0.0.1:0"]\n', "arms[0].relay[0]", "1..65535"),
    ("relay host name", f'{ARM}relay = ["localhost:9"]\n', "arms[0].relay[0]", "IP address"),
    ("relay int", f"{ARM}relay = [9000]\n", "arms[0].relay[0]", "got integer 9000"),
    ("relay as string", f'{ARM}relay = "127.0.0.1:9"\n', "arms[0].relay", "valid list"),
    (
        "relay twice",
        f'{ARM}relay = ["127.0.0.1:9000", "127.0.0.1:9000"]\n',
        "arms[0].relay[1]",
        "duplicate relay target (also relay[0])",
    ),
    (
        "relay into own udp port",
        f'{ARM}relay = ["127.0.0.1:8089"]\n',
        "arms[0].relay[0]",
        "loop",
    ),
    (
        "custom unknown",
        f"{ARM}custom = {{ joint_acc = true }}\n",
        "arms[0].custom.joint_acc",
        "unknown key",
    ),
    (
        "custom int",
        f"{ARM}custom = {{ joint_speed = 1 }}\n",
        "arms[0].custom.joint_speed",
        "valid boolean",
    ),
    (
        "custom lift and expand",
        f"{ARM}custom = {{ lift_state = true, expand_state = true }}\n",
        "arms[0].custom.expand_state",
        "not both",
    ),
    ("no arms", "[gateway]\nid = 'gw'\n", "arms", "at least one [[arms]]"),
    ("empty arms", "arms = []\n", "arms", "at least one [[arms]]"),
    ("arms not tables", 'arms = ["arm1"]\n', "arms[0]", "valid dictionary"),
    (
        "duplicate arm id",
        f"{ARM}udp_port = 1\n{ARM}udp_port = 2\n",
        "arms[1].id",
        "duplicate arm id 'arm1' (also arms[0])",
    ),
    (
        "shared udp port, one host, no source ports",
        f"{ARM}udp_port = 9000\n{ARM2}udp_port = 9000\n",
        "arms[1].source_port",
        "shares UDP port 9000 and host 127.0.0.1 with arms[0]: set source_port on each",
    ),
    (
        "shared udp port, one host, one source port",
        f"{ARM}udp_port = 9000\nsource_port = 5001\n{ARM2}udp_port = 9000\n",
        "arms[1].source_port",
        "set source_port on each",
    ),
    (
        "shared udp port, one host, one source port twice",
        f"{ARM}udp_port = 9000\nsource_port = 5001\n{ARM2}udp_port = 9000\nsource_port = 5001\n",
        "arms[1].source_port",
        "source port 5001 of 127.0.0.1 on UDP port 9000 is already arms[0] ('arm1')",
    ),
    ("source port 0", f"{ARM}source_port = 0\n", "arms[0].source_port", "greater than"),
    ("zenoh router", f'[zenoh]\nmode = "router"\n{ARM}', "zenoh.mode", "'peer' or 'client'"),
    (
        "client without connect",
        f'[zenoh]\nmode = "client"\n{ARM}',
        "zenoh.connect",
        "at least one endpoint",
    ),
    (
        "endpoint without proto",
        f'[zenoh]\nconnect = ["127.0.0.1:7447"]\n{ARM}',
        "zenoh.connect[0]",
        "<proto>/<host>:<port>",
    ),
    (
        "endpoint unknown proto",
        f'[zenoh]\nlisten = ["tpc/127.0.0.1:7447"]\n{ARM}',
        "zenoh.listen[0]",
        "unknown Zenoh protocol 'tpc'",
    ),
    (
        "endpoint without port",
        f'[zenoh]\nconnect = ["tcp/127.0.0.1"]\n{ARM}',
        "zenoh.connect[0]",
        "missing ':port'",
    ),
    (
        "connect to port 0",
        f'[zenoh]\nconnect = ["tcp/127.0.0.1:0"]\n{ARM}',
        "zenoh.connect[0]",
        "1..65535",
    ),
    (
        "endpoint bad host",
        f'[zenoh]\nlisten = ["tcp/999.0.0.1:7447"]\n{ARM}',
        "zenoh.listen[0]",
        "999.0.0.1",
    ),
    (
        "endpoints as string",
        f'[zenoh]\nlisten = "tcp/127.0.0.1:7447"\n{ARM}',
        "zenoh.listen",
        "valid list",
    ),
    ("prefix leading /", f'[zenoh]\nkey_prefix = "/a"\n{ARM}', "zenoh.key_prefix", "start or end"),
    ("prefix trailing /", f'[zenoh]\nkey_prefix = "a/"\n{ARM}', "zenoh.key_prefix", "start or"),
    ("prefix empty chunk", f'[zenoh]\nkey_prefix = "a//b"\n{ARM}', "zenoh.key_prefix", "//"),
    ("prefix wildcard", f'[zenoh]\nkey_prefix = "a/**"\n{ARM}', "zenoh.key_prefix", "'*'"),
    ("prefix dollar", f'[zenoh]\nkey_prefix = "a$b"\n{ARM}', "zenoh.key_prefix", "$"),
    (
        "zenoh file missing",
        f'[zenoh]\nconfig_file = "zenoh.json5"\n{ARM}',
        "zenoh.config_file",
        "not found",
    ),
    (
        "zenoh file is a directory",
        f'[zenoh]\nconfig_file = "."\n{ARM}',
        "zenoh.config_file",
        "not found",
    ),
    ("metrics no port", f'[metrics]\nlisten = "127.0.0.1"\n{ARM}', "metrics.listen", ":port"),
    (
        "metrics port range",
        f'[metrics]\nlisten = "127.0.0.1:99999"\n{ARM}',
        "metrics.listen",
        "0..65535",
    ),
    ("metrics int", f"[metrics]\nlisten = 9108\n{ARM}", "metrics.listen", "got integer 9108"),
    (
        "check interval zero",
        f"[gateway]\ncheck_interval = 0\n{ARM}",
        "gateway.check_interval",
        "greater than or equal to 0.1",
    ),
    (
        "timeout as string",
        f'[gateway]\nconnect_timeout = "2"\n{ARM}',
        "gateway.connect_timeout",
        "valid number",
    ),
    ("gateway id slash", f'[gateway]\nid = "a/b"\n{ARM}', "gateway.id", "not a valid gateway id"),
]


@pytest.mark.parametrize(
    ("text", "key", "fragment"),
    [case[1:] for case in ERROR_CASES],
    ids=[case[0] for case in ERROR_CASES],
)
def test_error_names_key(tmp_path: Path, text: str, key: str, fragment: str) -> None:
    path = write(tmp_path, text)
    error = load_error(path)
    assert isinstance(error, GatewayError)
    assert fragment in problem_at(error, key).problem
    assert f"{path}: {key}: " in str(error)


def test_every_problem_on_its_own_line(tmp_path: Path) -> None:
    text = (
        '[zenoh]\nmode = "router"\n'
        + ARM.replace("127.0.0.1", "999.1.1.1")
        + 'port = "8080"\n'
        + ARM2
        + "cycle = 0\nudpport = 1\n"
    )
    path = write(tmp_path, text)
    error = load_error(path)
    keys = {problem.key for problem in error.problems}
    assert keys == {
        "zenoh.mode",
        "arms[0].port",
        "arms[0].host",
        "arms[1].cycle",
        "arms[1].udpport",
    }
    lines = str(error).splitlines()
    assert len(lines) == len(error.problems)
    assert all(line.startswith(f"{path}: ") for line in lines)
    assert (error.key, error.problem) == (error.problems[0].key, error.problems[0].problem)


def test_message_format_for_dict_source() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({"arms": [{"id": "a", "host": "127.0.0.1", "port": "8080"}]}, source="<test>")
    assert str(info.value) == (
        "<test>: arms[0].port: Input should be a valid integer, got string '8080'"
    )
    assert info.value.source == "<test>"
    assert info.value.key == "arms[0].port"


def test_duplicate_id_message_exact(tmp_path: Path) -> None:
    error = load_error(write(tmp_path, f"{ARM}udp_port = 1\n{ARM}udp_port = 2\n"))
    assert str(error).endswith("arms[1].id: duplicate arm id 'arm1' (also arms[0])")


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.toml"
    error = load_error(path)
    assert error.key == ""
    assert "No such file" in error.problem
    assert str(error).startswith(f"{path}: cannot read the file")


def test_directory_is_not_a_file(tmp_path: Path) -> None:
    error = load_error(tmp_path)
    assert error.key == ""
    assert "cannot read the file" in error.problem


def test_invalid_toml_gives_line_and_column(tmp_path: Path) -> None:
    error = load_error(write(tmp_path, f"{ARM}port = 80 80\n"))
    assert error.key == ""
    assert "invalid TOML" in error.problem
    assert "line 4" in error.problem
    assert "column" in error.problem


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "gw.toml"
    path.write_bytes(ARM.encode() + b"# \xff\xfe\n")
    error = load_error(path)
    assert error.key == ""
    assert "UTF-8" in error.problem


def test_config_error_needs_a_problem() -> None:
    with pytest.raises(ValueError, match="at least one problem"):
        ConfigError("<x>", [])
    single = ConfigError.single("<x>", "", "broken")
    assert str(single) == "<x>: broken"


# --- configs that pass the types but cannot work -------------------------------------------

DURATION_CASES = [
    # (section text, key, value, fragment): a nanosecond check floods the controller, a
    # timeout of 1e300 s never fires.
    ("[gateway]\n", "check_interval", "1e-9", "greater than or equal to 0.1"),
    ("[gateway]\n", "check_interval", "0.09", "greater than or equal to 0.1"),
    ("[gateway]\n", "check_interval", "3601", "less than or equal to 3600"),
    ("[gateway]\n", "connect_timeout", "0.01", "greater than or equal to 0.05"),
    ("[gateway]\n", "connect_timeout", "1e300", "less than or equal to 60"),
    ("[gateway]\n", "reply_timeout", "0.0", "greater than or equal to 0.05"),
    ("[gateway]\n", "reply_timeout", "61", "less than or equal to 60"),
    (ARM, "stale_after", "60.5", "less than or equal to 60"),
    (ARM, "stale_after", "1e300", "less than or equal to 60"),
]


@pytest.mark.parametrize(
    ("section", "key", "given", "fragment"),
    DURATION_CASES,
    ids=[f"{case[1]}={case[2]}" for case in DURATION_CASES],
)
def test_durations_beyond_their_range_name_the_key(
    tmp_path: Path, section: str, key: str, given: str, fragment: str
) -> None:
    text = f"{section}{key} = {given}\n" + ("" if section == ARM else ARM)
    error = load_error(write(tmp_path, text))
    where = f"arms[0].{key}" if section == ARM else f"gateway.{key}"
    assert fragment in problem_at(error, where).problem


def test_durations_at_their_range_ends_load(tmp_path: Path) -> None:
    low = "[gateway]\ncheck_interval = 0.1\nconnect_timeout = 0.05\nreply_timeout = 0.05\n"
    config = load_config(write(tmp_path, f"{low}{ARM}stale_after = 0.006\n"))
    assert (config.gateway.check_interval_s, config.arms[0].stale_after_s) == (0.1, 0.006)
    high = "[gateway]\ncheck_interval = 3600\nconnect_timeout = 60\nreply_timeout = 60\n"
    config = load_config(write(tmp_path, f"{high}{ARM}stale_after = 60\n"))
    assert (config.gateway.reply_timeout_s, config.arms[0].stale_after_s) == (60.0, 60.0)


def test_the_example_documents_every_duration_range() -> None:
    text = EXAMPLE.read_text(encoding="utf-8")
    for fragment in ("0.1..3600", "0.05..60", "at most 60"):
        assert fragment in text, fragment


@pytest.mark.parametrize(
    ("first", "second"),
    [
        ("127.0.0.1", "127.0.0.1"),
        ("192.168.1.18", "::ffff:192.168.1.18"),
        ("::1", "0:0:0:0:0:0:0:1"),
        ("Arm-1.Local", "arm-1.local"),
    ],
)
def test_two_arms_on_one_controller_are_refused(tmp_path: Path, first: str, second: str) -> None:
    text = (
        f'[[arms]]\nid = "a"\nhost = "{first}"\nudp_port = 9001\n'
        f'[[arms]]\nid = "b"\nhost = "{second}"\nudp_port = 9002\n'
    )
    problem = problem_at(load_error(write(tmp_path, text)), "arms[1].host").problem
    assert f"controller {second}:8080 is already arms[0] ('a')" in problem


def test_two_arms_on_one_host_with_different_ports_load(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, f"{ARM}udp_port = 9001\n{ARM2}udp_port = 9002\n"))
    assert [(arm.host, arm.port) for arm in config.arms] == [
        ("127.0.0.1", 8080),
        ("127.0.0.1", 8081),
    ]


LISTEN_CLASH_CASES = [
    (
        "zenoh tcp on the metrics port",
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:9108"]\n{ARM}',
        "zenoh.listen[0]",
        "TCP port 9108 is also the [metrics] listen port",
    ),
    (
        "zenoh on every address, metrics on loopback",
        f'[zenoh]\nlisten = ["ws/0.0.0.0:9200"]\n[metrics]\nlisten = "127.0.0.1:9200"\n{ARM}',
        "zenoh.listen[0]",
        "TCP port 9200",
    ),
    (
        "zenoh udp on an arm's udp port",
        f'[zenoh]\nlisten = ["udp/127.0.0.1:8089"]\n{ARM}',
        "zenoh.listen[0]",
        "UDP port 8089 is also arms[0].udp_port",
    ),
    (
        "the same zenoh endpoint twice",
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7447"]\n{ARM}',
        "zenoh.listen[1]",
        "duplicate endpoint (also zenoh.listen[0])",
    ),
]


@pytest.mark.parametrize(
    ("text", "key", "fragment"),
    [case[1:] for case in LISTEN_CLASH_CASES],
    ids=[case[0] for case in LISTEN_CLASH_CASES],
)
def test_listen_addresses_that_would_clash_at_start(
    tmp_path: Path, text: str, key: str, fragment: str
) -> None:
    assert fragment in problem_at(load_error(write(tmp_path, text)), key).problem


def test_listen_ports_that_do_not_clash_load(tmp_path: Path) -> None:
    text = (
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:0", "udp/127.0.0.1:9108", "tcp/127.0.0.2:9108"]\n{ARM}'
    )
    assert len(load_config(write(tmp_path, text)).zenoh.listen) == 3


def test_arms_share_a_udp_port_told_apart_by_host_or_source_port(tmp_path: Path) -> None:
    def arm(name: str, host: str, port: int, source: str = "") -> str:
        return f'[[arms]]\nid = "{name}"\nhost = "{host}"\nport = {port}\nudp_port = 9000\n{source}'

    others = (
        arm("b", "127.0.0.2", 8080)  # its own address: told apart by it
        + arm("c", "127.0.0.1", 8081, "source_port = 5001\n")  # behind a's address ...
        + arm("d", "127.0.0.1", 8082, "source_port = 5002\n")
    )
    error = load_error(write(tmp_path, arm("a", "127.0.0.1", 8080) + others))
    # ... so a must name its source port too
    assert [p.key for p in error.problems] == ["arms[0].source_port"]
    fixed = arm("a", "127.0.0.1", 8080, "source_port = 5000\n") + others
    config = load_config(write(tmp_path, fixed))
    assert [(a.udp_port, a.source_port) for a in config.arms] == [
        (9000, 5000),
        (9000, None),
        (9000, 5001),
        (9000, 5002),
    ]


def test_workers_keep_the_arms_of_a_shared_port_together(tmp_path: Path) -> None:
    arms = "".join(
        f'[[arms]]\nid = "a{i}"\nhost = "127.0.0.{i + 1}"\nudp_port = {port}\n'
        for i, port in enumerate([9000, 9001, 9000, 0, 9001])
    )
    config = load_config(write(tmp_path, f"[gateway]\nworkers = 3\n{arms}"))
    shares = [[a.id for a in worker_config(config, i).arms] for i in range(3)]
    assert shares == [["a0", "a2"], ["a1", "a4"], ["a3"]]
    error = load_error(write(tmp_path, f"[gateway]\nworkers = 4\n{arms}"))
    problem = problem_at(error, "gateway.workers").problem
    assert "4 workers for 5 arm(s) on 3 UDP port(s)" in problem

"""The CLI tools' Zenoh client config: a file's endpoints, --connect over them, no multicast."""

from __future__ import annotations

import json
from pathlib import Path

from armada import zclient


def test_no_options_connect_to_the_local_router() -> None:
    conf = zclient.client_config([])
    assert json.loads(conf.get_json("connect/endpoints")) == [zclient.DEFAULT_CONNECT]
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_a_config_file_gives_its_endpoints_and_connect_overrides_them(tmp_path: Path) -> None:
    path = tmp_path / "reader.json5"
    path.write_text(
        '{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:7999"]},'
        " scouting: {multicast: {enabled: true}}}"
    )
    conf = zclient.client_config([], path)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    conf = zclient.client_config(["tcp/127.0.0.1:7001"], path)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert zclient.endpoints_text([], path) == f"the endpoints of {path}"

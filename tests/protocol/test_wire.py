"""The wire schemas themselves: the datagram adapter's strictness and the TCP messages."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from armada.contract.protocol.wire import (
    CUSTOM_KEYS,
    DATAGRAM_ADAPTER,
    CommandReply,
    CommandRequest,
    PushCustom,
    RealtimePushConfig,
    SetRealtimePush,
)
from testbed.paths import DATA


def test_adapter_returns_plain_dicts_and_drops_unknown_keys() -> None:
    doc = json.loads((DATA / "legacy-7dof.json").read_bytes())
    doc["joint_status"]["joint_acc"] = [0] * 7
    raw = DATAGRAM_ADAPTER.validate_json(json.dumps(doc))
    assert type(raw) is dict
    assert type(raw["joint_status"]) is dict
    assert "joint_acc" not in raw["joint_status"]
    del doc["joint_status"]["joint_acc"]
    assert raw == doc


@pytest.mark.parametrize("value", ['"1"', "1.0", "true", "null"])
def test_adapter_is_strict_about_integers(value: str) -> None:
    text = (DATA / "legacy-7dof.json").read_text().replace('"arm_err":0', f'"arm_err":{value}')
    with pytest.raises(ValidationError):
        DATAGRAM_ADAPTER.validate_json(text)


@pytest.mark.parametrize(("err", "kind"), [("[0]", list), ("0", int), ("[]", list)])
def test_err_keeps_its_shape(err: str, kind: type) -> None:
    text = (DATA / "current-7dof-plus.json").read_text().replace('"err":[0]', f'"err":{err}')
    assert type(DATAGRAM_ADAPTER.validate_json(text)["err"]) is kind


def test_set_realtime_push_wire_form() -> None:
    request = SetRealtimePush(
        cycle=2,
        port=40123,
        ip="127.0.0.1",
        force_coordinate=2,
        custom=PushCustom(joint_speed=True, hand=False),
    )
    assert request.to_wire() == {
        "command": "set_realtime_push",
        "cycle": 2,
        "enable": True,
        "port": 40123,
        "ip": "127.0.0.1",
        "force_coordinate": 2,
        "custom": {"joint_speed": True, "hand": False},
    }


def test_set_realtime_push_leaves_out_unset_options() -> None:
    body = SetRealtimePush(ip="127.0.0.1").to_wire()
    assert "custom" not in body
    assert "force_coordinate" not in body
    assert (body["cycle"], body["port"], body["enable"]) == (1, 8089, True)


@pytest.mark.parametrize(
    "bad", [{"cycle": 0}, {"port": 0}, {"port": 65536}, {"enable": "true"}, {"force_coordinate": 3}]
)
def test_set_realtime_push_refuses_bad_settings(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        SetRealtimePush.model_validate({"ip": "127.0.0.1", **bad})


def test_push_custom_knows_every_readme_key() -> None:
    custom = PushCustom.model_validate(dict.fromkeys(CUSTOM_KEYS, True))
    assert custom.given() == dict.fromkeys(CUSTOM_KEYS, True)
    assert PushCustom().given() == {}


def test_get_realtime_push_reply_of_current_firmware() -> None:
    reply = RealtimePushConfig.model_validate_json(
        '{"command":"get_realtime_push","cycle":1,"enable":true,"port":8089,'
        '"ip":"127.0.0.1","force_coordinate":2,"custom":{"joint_speed":true,"hand":false}}'
    )
    assert (reply.enable, reply.port, reply.force_coordinate) == (True, 8089, 2)
    assert reply.custom == {"joint_speed": True, "hand": False}


def test_get_realtime_push_reply_of_older_firmware() -> None:
    v156 = '{"command":"get_realtime_push","cycle":1,"enable":true,"port":8089,"ip":"127.0.0.1"}'
    assert RealtimePushConfig.model_validate_json(v156).custom is None
    v161 = v156[:-1] + ',"custom":{"joint_acc":true,"tail_end":false}}'
    assert RealtimePushConfig.model_validate_json(v161).custom == {
        "joint_acc": True,
        "tail_end": False,
    }


def test_get_realtime_push_enable_must_be_a_boolean() -> None:
    with pytest.raises(ValidationError):
        RealtimePushConfig.model_validate_json(
            '{"command":"get_realtime_push","cycle":1,"enable":1,"port":8089,"ip":"127.0.0.1"}'
        )


@pytest.mark.parametrize("state", [True, False])
def test_command_reply(state: bool) -> None:
    reply = CommandReply.model_validate_json(
        json.dumps({"command": "set_realtime_push", "state": state})
    )
    assert reply.state is state


def test_command_request_keeps_its_arguments() -> None:
    request = CommandRequest.model_validate({"command": "get_joint_degree", "extra": [1, 2]})
    assert request.command == "get_joint_degree"
    assert request.model_dump() == {"command": "get_joint_degree", "extra": [1, 2]}
    with pytest.raises(ValidationError):
        CommandRequest.model_validate({"command": ""})

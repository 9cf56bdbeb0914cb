"""Property-based tests of ``decode_datagram`` (hypothesis).

The contract under test: for any input bytes, decoding either succeeds, and then every
engineering value equals raw / divisor of the parsed JSON, every section reads without
error and every body the gateway publishes serialises with orjson, or raises
``DecodeError`` with a reason in ``DECODE_REASONS``. Nothing else escapes. Where the
damage is known (a dropped key, a value of the wrong type) the reason is too.
"""

from __future__ import annotations

import json
from typing import Any

import orjson
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from armada.contract.protocol import units
from armada.contract.protocol.decode import (
    FAST_PATH_MAX_BYTES,
    AlohaReading,
    ArmState,
    _accepted_by_msgspec,
    decode_datagram,
    decode_datagram_reference,
)
from armada.contract.protocol.errors import DECODE_REASONS, DecodeError, DecodeReason
from armada.contract.protocol.wire import (
    INT32_MAX,
    INT32_MIN,
    MAX_ERROR_CODES,
    MAX_JOINTS,
    MAX_STATUS_LENGTH,
)
from armada.runtime import payloads
from testbed.strategies import (
    ERROR_KEYS,
    EXTRA_PREFIX,
    FREE_FORM,
    REQUIRED_JOINT_KEYS,
    REQUIRED_TOP,
    STATE,
    Doc,
    Path_,
    any_datagram,
    datagrams,
    dropped,
    encode,
    hostile_values,
    in_schema,
    int32s,
    json_values,
    paths,
    replaced,
)

#: Modest on a 2-core CI machine: the whole file runs in a few seconds.
PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def decoded_or_refused(data: bytes) -> ArmState | DecodeError:
    """Decode ``data``; on success check the state against the JSON it came from."""
    try:
        state = decode_datagram(data)
    except DecodeError as exc:
        assert exc.reason in DECODE_REASONS
        return exc
    assert_consistent(state, json.loads(data))
    assert_publishable(state)
    return state


def assert_publishable(state: ArmState) -> None:
    """Every body the gateway publishes for ``state`` serialises, section by section."""
    orjson.dumps(payloads.joints_body(state.joints))
    orjson.dumps(payloads.pose_body(state.pose))
    if state.force is not None:
        orjson.dumps(payloads.force_body(state.force))
    orjson.dumps(payloads.errors_body(state))
    for _key, body in payloads.optional_sections(state):
        orjson.dumps(body)
    orjson.dumps(payloads.plus_body(state))
    orjson.dumps({"dof": state.dof, "firmware_format": state.firmware_format})
    orjson.dumps({"status": state.status})


def split_bits(flags: int) -> list[int]:
    """Reference split of joint flags: frame loss as one fault, then one code per set bit."""
    pattern = flags & 0xFFFFFFFF
    found = []
    if pattern & 0xF000 == 0xF000:
        found.append(0xF000)
        pattern &= ~0xF000
    return found + [1 << i for i in range(32) if pattern >> i & 1]


def expected_errors(doc: Doc) -> list[tuple[str, int, int | None]]:
    found: list[tuple[str, int, int | None]] = []
    err = doc.get("err")
    if err is not None:
        found += [("system", c, None) for c in (err if isinstance(err, list) else [err]) if c]
    if doc.get("arm_err"):
        found.append(("arm", doc["arm_err"], None))
    if doc.get("sys_err"):
        found.append(("system", doc["sys_err"], None))
    for joint, flags in enumerate(doc["joint_status"]["joint_err_code"], start=1):
        found += [("joint", bit, joint) for bit in split_bits(flags)]
    for key, source in (("lift_state", "lift"), ("expand_state", "expand")):
        if key in doc:
            found += [(source, bit, None) for bit in split_bits(doc[key]["err_flag"])]
    return found


def by(values: list[int], divisor: float) -> list[float]:
    return [v / divisor for v in values]


def assert_int32s(values: list[Any]) -> None:
    assert all(type(v) is int and INT32_MIN <= v <= INT32_MAX for v in values)


def assert_consistent(state: ArmState, doc: Doc) -> None:
    """Every value of ``state`` is what the README's units make of ``doc``'s raw integers."""
    js, wp = doc["joint_status"], doc["waypoint"]
    dof = len(js["joint_position"])
    assert doc["state"] == STATE
    assert state.dof == dof
    assert 1 <= dof <= MAX_JOINTS
    for key in (*REQUIRED_JOINT_KEYS, "joint_speed"):
        if key in js:
            assert len(js[key]) == dof
            assert_int32s(js[key])
    joints = state.joints
    assert joints.position_deg == by(js["joint_position"], 1000)
    assert joints.current_ma == by(js["joint_current"], 1000)
    assert joints.temperature_c == by(js["joint_temperature"], 1000)
    assert joints.voltage_v == by(js["joint_voltage"], 1000)
    assert joints.enabled == [v == 1 for v in js["joint_en_flag"]]
    assert joints.error_code == js["joint_err_code"]
    speed = js.get("joint_speed")
    assert joints.speed_raw == speed
    assert joints.speed_rpm == (None if speed is None else by(speed, units.SPEED_RAW_PER_RPM))
    pose = state.pose
    assert pose.position_m == by(wp["position"], 1e6)
    assert pose.euler_rad == by(wp["euler"], 1000)
    assert pose.quat_wxyz == by(wp["quat"], 1e6)
    assert_force(state, doc)
    assert_joint_like(state, doc)
    aloha = doc.get("aloha_state")
    assert state.aloha == (
        None if aloha is None else AlohaReading(aloha["io1_state"] == 1, aloha["io2_state"] == 1)
    )
    hand = doc.get("hand")
    if hand is None:
        assert state.hand is None
    else:
        assert state.hand is not None
        assert (state.hand.position, state.hand.angle) == (hand["hand_pos"], hand["hand_angle"])
        assert (state.hand.force_mn, state.hand.state) == (hand["hand_force"], hand["hand_state"])
        assert state.hand.error == hand["hand_err"]
    assert state.status == doc.get("arm_current_status")
    assert state.plus_state == doc.get("rm_plus_state")
    assert state.plus_base == doc.get("rm_plus_base")
    assert state.firmware_format == ("current" if "err" in doc else "legacy")
    assert [(e.source, e.code, e.joint) for e in state.errors] == expected_errors(doc)
    assert all(e.text and e.hex.startswith("0x") for e in state.errors)


def assert_force(state: ArmState, doc: Doc) -> None:
    six, one = doc.get("six_force_sensor"), doc.get("one_force_sensor")
    force = state.force
    if six is None and one is None:
        assert force is None
        return
    assert force is not None
    if six is not None:
        assert force.sensor == "six_axis"
        assert force.force_n + force.torque_nm == by(six["force"], 1000)
        assert force.external_force_n + force.external_torque_nm == by(six["zero_force"], 1000)
        assert (len(force.force_n), force.frame) == (3, six["coordinate"])
    else:
        assert one is not None
        assert force.sensor == "one_axis"
        assert (force.force_n, force.torque_nm) == (by(one["force"], 1000), [])
        assert force.external_force_n == by(one["zero_force"], 1000)
        assert force.frame == one["coordinate"]
    assert isinstance(force.frame_name, str)


def assert_joint_like(state: ArmState, doc: Doc) -> None:
    lift, expand = doc.get("lift_state"), doc.get("expand_state")
    if lift is None:
        assert state.lift is None
    else:
        assert state.lift is not None
        assert state.lift.height_m == lift["height"] / 1000
        assert state.lift.position_deg == lift["pos"] / 1000
        assert state.lift.current_ma == lift["current"]
        assert (state.lift.error_code, state.lift.enabled) == (
            lift["err_flag"],
            lift["en_flag"] == 1,
        )
    if expand is None:
        assert state.expand is None
    else:
        assert state.expand is not None
        assert state.expand.position_deg == expand["pos"] / 1000
        assert state.expand.current_ma == expand["current"]
        assert (state.expand.mode, state.expand.joint_id) == (expand["mode"], expand["joint_id"])
        assert (state.expand.error_code, state.expand.enabled) == (
            expand["err_flag"],
            expand["en_flag"] == 1,
        )
        assert isinstance(state.expand.mode_name, str)


# --- properties ---------------------------------------------------------------------------


@PROPERTY
@given(doc=datagrams())
def test_generated_datagrams_round_trip(doc: Doc) -> None:
    state = decode_datagram(encode(doc))
    assert_consistent(state, doc)


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_any_value_replaced_by_any_json(doc: Doc, data: st.DataObject) -> None:
    path = data.draw(st.sampled_from(paths(doc)), label="path")
    value = data.draw(json_values, label="value")
    decoded_or_refused(encode(replaced(doc, path, value)))


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_wrong_type_for_a_schema_integer_is_bad_type(doc: Doc, data: st.DataObject) -> None:
    leaves = [p for p in paths(doc) if in_schema(p) and type(get(doc, p)) is int]
    path = data.draw(st.sampled_from(leaves), label="path")
    wrong = (
        st.text(max_size=4)
        | st.floats(allow_nan=False, allow_infinity=False)
        | st.booleans()
        | st.none()
    )
    value = data.draw(
        wrong | st.dictionaries(st.text(max_size=3), int32s, max_size=2), label="value"
    )
    result = decoded_or_refused(encode(replaced(doc, path, value)))
    assert isinstance(result, DecodeError)
    assert result.reason == "bad_type", result


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_schema_integer_beyond_int32_is_out_of_range(doc: Doc, data: st.DataObject) -> None:
    leaves = [p for p in paths(doc) if in_schema(p) and type(get(doc, p)) is int]
    path = data.draw(st.sampled_from(leaves), label="path")
    value = data.draw(
        st.integers(INT32_MAX + 1, 2**80) | st.integers(-(2**80), INT32_MIN - 1), label="value"
    )
    result = decoded_or_refused(encode(replaced(doc, path, value)))
    assert isinstance(result, DecodeError)
    assert result.reason == "out_of_range", result


def get(doc: Doc, path: Path_) -> Any:
    node: Any = doc
    for part in path:
        node = node[part]
    return node


def drop_expectation(doc: Doc, path: Path_) -> DecodeReason | None:
    """The reason dropping ``path`` must give, None when the datagram stays valid."""
    parent, key = path[:-1], path[-1]
    if not in_schema(path):
        return None
    if isinstance(key, int):  # a list element
        return None if parent[0] in {"hand", "err"} else "bad_length"
    if parent == ():
        if key in REQUIRED_TOP:
            return "missing_field"
        if key in ERROR_KEYS:
            return None if ERROR_KEYS & (doc.keys() - {key}) else "missing_field"
        return None
    if parent == ("joint_status",) and key == "joint_speed":
        return None
    return "missing_field"


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_dropping_a_key_or_element(doc: Doc, data: st.DataObject) -> None:
    path = data.draw(st.sampled_from(paths(doc)), label="path")
    result = decoded_or_refused(encode(dropped(doc, path)))
    expected = drop_expectation(doc, path)
    if expected is None:
        assert isinstance(result, ArmState), result
    else:
        assert isinstance(result, DecodeError)
        assert result.reason == expected, result


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_truncated_anywhere_is_not_json(doc: Doc, data: st.DataObject) -> None:
    raw = encode(doc)
    end = data.draw(st.integers(0, len(raw) - 1), label="end")
    result = decoded_or_refused(raw[:end])
    assert isinstance(result, DecodeError)
    assert result.reason == "not_json"


@PROPERTY
@given(first=any_datagram, second=any_datagram, data=st.data())
def test_two_datagrams_spliced(first: Doc, second: Doc, data: st.DataObject) -> None:
    a, b = encode(first), encode(second)
    cut_a = data.draw(st.integers(0, len(a)), label="cut_a")
    cut_b = data.draw(st.integers(0, len(b)), label="cut_b")
    decoded_or_refused(a[:cut_a] + b[cut_b:])


@PROPERTY
@given(doc=any_datagram, junk=st.binary(min_size=1, max_size=8), data=st.data())
def test_random_bytes_inserted(doc: Doc, junk: bytes, data: st.DataObject) -> None:
    raw = encode(doc)
    at = data.draw(st.integers(0, len(raw)), label="at")
    decoded_or_refused(raw[:at] + junk + raw[at:])


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_random_bytes_overwritten(doc: Doc, data: st.DataObject) -> None:
    raw = bytearray(encode(doc))
    at = data.draw(st.integers(0, len(raw) - 1), label="at")
    raw[at] = data.draw(st.integers(0, 255), label="byte")
    decoded_or_refused(bytes(raw))


@PROPERTY
@given(blob=st.binary(max_size=256))
def test_arbitrary_bytes(blob: bytes) -> None:
    decoded_or_refused(blob)


@PROPERTY
@given(value=json_values)
def test_arbitrary_json(value: Any) -> None:
    result = decoded_or_refused(encode(value))
    assert isinstance(result, DecodeError)
    if not isinstance(value, dict):
        assert result.reason == "not_object"


# --- whatever is accepted can be published ------------------------------------------------

REFUSED_FOR_SIZE_OR_RANGE = frozenset({"out_of_range", "bad_length", "bad_type"})


@PROPERTY
@given(doc=any_datagram, key=st.sampled_from(sorted(FREE_FORM)), value=hostile_values)
def test_anything_in_rm_plus_is_refused_or_publishable(doc: Doc, key: str, value: Any) -> None:
    data = encode(replaced(doc, (key,), {"data": value}))
    result = decoded_or_refused(data)  # accepted: every section serialises (orjson)
    if isinstance(result, DecodeError):
        assert result.reason in REFUSED_FOR_SIZE_OR_RANGE, result
        assert result.detail.startswith(key), result


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_any_value_replaced_by_anything_hostile(doc: Doc, data: st.DataObject) -> None:
    path = data.draw(st.sampled_from(paths(doc)), label="path")
    decoded_or_refused(encode(replaced(doc, path, data.draw(hostile_values, label="value"))))


@PROPERTY
@given(
    doc=any_datagram,
    codes=st.integers(0, MAX_ERROR_CODES + 3),
    status=st.integers(0, MAX_STATUS_LENGTH + 3),
)
def test_error_list_and_status_up_to_their_bounds(doc: Doc, codes: int, status: int) -> None:
    doc = {k: v for k, v in doc.items() if k not in ERROR_KEYS}
    doc["err"] = [0x1001 + i for i in range(codes)]
    doc["arm_current_status"] = "s" * status
    result = decoded_or_refused(encode(doc))
    if codes <= MAX_ERROR_CODES and status <= MAX_STATUS_LENGTH:
        assert isinstance(result, ArmState), result
        assert len(result.system_codes) == codes
    else:
        assert isinstance(result, DecodeError)
        assert result.reason == "bad_length", result


# --- the hot path (msgspec) decides exactly as the reference (pydantic) -------------------

#: Bytes that change JSON's meaning where they land, and two that break UTF-8.
JSON_BYTES = b'{}[]",:0123456789.eE+-\\u tfnrxNaI\xff\xc3 \t\r\n'
#: Unknown values on which the two parsers were found to differ when they skip them.
SKIPPED_HAZARDS = [
    *(("[" * n) + ("]" * n) for n in (150, 198, 199, 200, 201, 260)),
    *("1" + "0" * n for n in (4290, 4299, 4300, 4301)),
    '"\\ud800"',
    '"\\udc00"',
    '"\\ud83d\\ude00"',
    '"\\u0000"',
    '"\\x"',
    "Infinity",
    "-Infinity",
    "NaN",
    "1e400",
    "-0",
    "1E+2",
]


def canonical(raw: Any) -> bytes:
    """Bytes that differ when values differ in type too (1, 1.0, True, -0.0, 0.0)."""
    return orjson.dumps(raw, option=orjson.OPT_SORT_KEYS)


def assert_same_decision(data: bytes) -> None:
    """The hot path accepts what the reference accepts, as the same dict, and refuses
    what it refuses, for the same reason with the same detail."""
    try:
        expected = decode_datagram_reference(data)
    except DecodeError as reference:
        try:
            decode_datagram(data)
        except DecodeError as got:
            assert (got.reason, got.detail) == (reference.reason, reference.detail)
        else:
            raise AssertionError(f"hot path accepted what the reference refuses: {reference}")
        return
    assert canonical(decode_datagram(data).raw) == canonical(expected.raw)


@PROPERTY
@given(doc=datagrams())
def test_hot_path_decides_every_generated_datagram(doc: Doc) -> None:
    data = encode(doc)  # json.dumps escapes non-ASCII: every generated datagram is ASCII
    if len(data) <= FAST_PATH_MAX_BYTES and data.count(b"[") + data.count(b"{") <= 200:
        assert _accepted_by_msgspec(data) is not None  # not handed to pydantic
    assert_same_decision(data)


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_hot_path_agrees_on_bytes_overwritten_inserted_or_cut(
    doc: Doc, data: st.DataObject
) -> None:
    raw = encode(doc)
    at = data.draw(st.integers(0, len(raw) - 1), label="at")
    junk = data.draw(
        st.binary(min_size=1, max_size=3)
        | st.sampled_from(list(JSON_BYTES)).map(lambda b: bytes([b])),
        label="junk",
    )
    cut = data.draw(st.integers(0, 8), label="cut")
    for mutated in (
        raw[:at] + junk + raw[at + 1 :],
        raw[:at] + junk + raw[at:],
        raw[:at] + raw[at + cut :],
    ):
        assert_same_decision(mutated)


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_hot_path_agrees_on_values_replaced_by_anything(doc: Doc, data: st.DataObject) -> None:
    path = data.draw(st.sampled_from(paths(doc)), label="path")
    value = data.draw(hostile_values | json_values, label="value")
    assert_same_decision(encode(replaced(doc, path, value)))


def with_member(text: bytes, where: Path_, member: bytes) -> bytes:
    """``member`` (``"key":value``) inserted first in the object ``where`` (() = the top)."""
    anchor = 1
    if where:
        opening = f'"{where[0]}":{{'.encode()
        anchor = text.index(opening) + len(opening)
    return text[:anchor] + member + b"," + text[anchor:]


@PROPERTY
@given(doc=any_datagram, data=st.data())
def test_hot_path_agrees_on_duplicate_keys(doc: Doc, data: st.DataObject) -> None:
    """A key sent twice: the reference keeps the last one and validates only that."""
    where = data.draw(st.sampled_from([(), ("joint_status",), ("waypoint",)]), label="where")
    node = get(doc, where)
    key = data.draw(st.sampled_from(sorted(node)), label="key")
    value = data.draw(json_values | st.just(node[key]), label="value")
    member = encode({key: value})[1:-1]
    text = encode(doc)
    assert_same_decision(with_member(text, where, member))  # the first of two
    assert_same_decision(text[: text.rindex(b"}")] + b"," + member + b"}")  # the last


@PROPERTY
@given(doc=any_datagram, hazard=st.sampled_from(SKIPPED_HAZARDS), data=st.data())
def test_hot_path_agrees_on_what_it_skips(doc: Doc, hazard: str, data: st.DataObject) -> None:
    """Unknown keys the hot path skips: deep nesting, huge integers, bad escapes, NaN."""
    where = data.draw(st.sampled_from([(), ("joint_status",), ("waypoint",)]), label="where")
    text = encode(doc)
    assert_same_decision(with_member(text, where, f'"{EXTRA_PREFIX}hazard":{hazard}'.encode()))
    assert_same_decision(with_member(text, (), f'"rm_plus_state":{{"v":{hazard}}}'.encode()))


@PROPERTY
@given(doc=any_datagram, text=st.text(max_size=12), data=st.data())
def test_hot_path_agrees_on_non_ascii_and_raw_utf8(
    doc: Doc, text: str, data: st.DataObject
) -> None:
    key = data.draw(st.sampled_from(["arm_current_status", EXTRA_PREFIX + text]), label="key")
    raw = json.dumps({**doc, key: text}, ensure_ascii=False).encode()
    assert_same_decision(raw)
    assert_same_decision(raw.replace(text.encode(), text.encode("utf-8", "surrogatepass")[:-1], 1))

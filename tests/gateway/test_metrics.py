"""The metrics collector on monitors fed decoded fixture datagrams (no network).

Each test builds a private registry over real ``ArmMonitor`` objects and reads samples
with ``registry.get_sample_value``; the clock of a monitor is a settable one, so going
stale is a matter of moving it.
"""

from __future__ import annotations

import json
import threading

import pytest
from prometheus_client import CollectorRegistry, generate_latest

from armada.contract.protocol import ArmState, DecodeError, decode_datagram
from armada.contract.protocol.codes import ARM_STATUSES
from gateway.metrics import MAX_ERROR_SERIES_PER_ARM, MAX_MODEL_LABEL_LENGTH, build_registry
from gateway.monitor import PUSH_STATES, ArmMonitor
from testbed.paths import DATA
from tests.support.datagrams import (
    RECEIVED_AT,
    STALE_AFTER_S,
    ManualClock,
    fed,
    fixture_bytes,
    fixture_variant,
    make_monitor,
)


def registry_of(*monitors: ArmMonitor) -> CollectorRegistry:
    return build_registry(list(monitors))


def value(registry: CollectorRegistry, name: str, **labels: str) -> float | None:
    return registry.get_sample_value(name, labels)


def joint(registry: CollectorRegistry, name: str, number: int, arm: str = "a1") -> float | None:
    return value(registry, name, arm=arm, joint=str(number))


# --- values of a known datagram ----------------------------------------------------------


def test_legacy_7dof_joint_values_are_exact() -> None:
    reg = registry_of(fed(fixture_bytes("legacy-7dof.json")))
    temperatures = [joint(reg, "armada_joint_temperature_celsius", j) for j in range(1, 8)]
    assert temperatures == [33.0, 35.0, 37.0, 36.0, 37.0, 39.0, 37.0]
    currents = [joint(reg, "armada_joint_current_amperes", j) for j in range(1, 8)]
    assert currents == [0.043, 2.085, 1.02, 0.001, 0.257, -0.057, 0.001]
    assert joint(reg, "armada_joint_voltage_volts", 1) == 22.0
    positions = [joint(reg, "armada_joint_position_degrees", j) for j in range(1, 8)]
    assert positions == [13.434, -69.764, 2.926, -4.742, -45.721, -0.223, -0.223]
    assert joint(reg, "armada_joint_enabled", 7) == 1.0
    assert joint(reg, "armada_joint_error_code", 3) == 0.0
    assert joint(reg, "armada_joint_temperature_celsius", 8) is None  # joints are 1..N
    assert joint(reg, "armada_joint_temperature_celsius", 0) is None
    assert joint(reg, "armada_joint_speed_rpm", 1) is None  # not pushed by this arm


def test_legacy_7dof_arm_series() -> None:
    reg = registry_of(fed(fixture_bytes("legacy-7dof.json")))
    assert value(reg, "armada_arm_up", arm="a1") == 1.0
    assert value(reg, "armada_arm_last_datagram_timestamp_seconds", arm="a1") == 1_700_000_000.25
    info = {"arm": "a1", "host": "127.0.0.1", "model": "", "dof": "7"}
    assert value(reg, "armada_arm_info", **info, firmware_format="legacy") == 1.0
    assert value(reg, "armada_arm_error_code", arm="a1") == 0.0
    assert value(reg, "armada_arm_active_errors", arm="a1") == 0.0
    assert value(reg, "armada_arm_status", arm="a1", status="idle") == 1.0
    others = [value(reg, "armada_arm_status", arm="a1", status=s) for s in ARM_STATUSES[1:]]
    assert others == [0.0] * (len(ARM_STATUSES) - 1)
    assert value(reg, "armada_arm_push_period_seconds", arm="a1") == 0.005
    assert value(reg, "armada_udp_datagrams_total", arm="a1") == 1.0
    text = generate_latest(reg).decode()
    assert "armada_arm_error_active{" not in text
    assert "armada_lift_" not in text.replace("# HELP armada_lift_", "").replace(
        "# TYPE armada_lift_", ""
    )


def test_six_axis_force_raw_and_external() -> None:
    reg = registry_of(fed(fixture_bytes("legacy-7dof.json")))

    def force(name: str, axis: str, kind: str) -> float | None:
        return value(reg, name, arm="a1", axis=axis, kind=kind)

    raw = [force("armada_force_newtons", a, "raw") for a in "xyz"]
    assert raw == [-13.0, 3.799, -22.393]
    assert [force("armada_torque_newton_meters", a, "raw") for a in "xyz"] == [
        -0.216,
        -0.408,
        0.481,
    ]
    assert [force("armada_force_newtons", a, "external") for a in "xyz"] == [
        17.476,
        10.415,
        30.827,
    ]
    assert force("armada_torque_newton_meters", "z", "external") == 0.002
    info = {"arm": "a1", "sensor": "six_axis", "frame": "work"}
    assert value(reg, "armada_force_sensor_info", **info) == 1.0


def test_joint_speed_when_pushed_and_current_firmware() -> None:
    reg = registry_of(fed(fixture_bytes("current-7dof-plus.json")))
    speeds = [joint(reg, "armada_joint_speed_rpm", j) for j in range(1, 8)]
    assert speeds == [0.0, 1.5, -3.2, 0.05, 0.0, -0.02, 12.0]
    info = {"arm": "a1", "host": "127.0.0.1", "model": "", "dof": "7"}
    assert value(reg, "armada_arm_info", **info, firmware_format="current") == 1.0
    assert value(reg, "armada_arm_status", arm="a1", status="move_J") == 1.0
    assert value(reg, "armada_arm_status", arm="a1", status="idle") == 0.0
    assert value(reg, "armada_arm_error_code", arm="a1") == 0.0  # "err":[0] is healthy


def test_faults_codes_count_and_active_series() -> None:
    data = fixture_bytes("current-6dof-faults.json")
    reg = registry_of(fed(data))
    state = decode_datagram(data)
    assert value(reg, "armada_arm_error_code", arm="a1") == 0x1001  # first of err [4097, ...]
    # 3 system codes + joint 2 (1 bit) + joint 4 (frame loss) + joint 5 (2 bits) + lift (2)
    assert value(reg, "armada_arm_active_errors", arm="a1") == 9.0 == len(state.errors)

    def active(source: str, code: str, text: str, joint: str = "") -> float | None:
        labels = {"arm": "a1", "source": source, "code": code, "text": text, "joint": joint}
        return value(reg, "armada_arm_error_active", **labels)

    assert active("system", "0x1001", "joint communication error") == 1.0
    assert active("system", "0x7777", "unknown error code") == 1.0
    assert active("joint", "0x0008", "over-temperature", "2") == 1.0
    assert active("joint", "0xF000", "communication frame loss", "4") == 1.0
    assert active("joint", "0x0001", "FOC error", "5") == 1.0
    assert active("joint", "0x0040", "over-current", "5") == 1.0
    assert active("lift", "0x0200", "position limit") == 1.0
    assert joint(reg, "armada_joint_error_code", 4) == 0xF000
    assert joint(reg, "armada_joint_enabled", 4) == 0.0
    assert value(reg, "armada_arm_status", arm="a1", status="stop") == 1.0


def test_lift_and_one_axis_force() -> None:
    reg = registry_of(fed(fixture_bytes("current-6dof-faults.json")))
    assert value(reg, "armada_lift_height_meters", arm="a1") == 0.452
    assert value(reg, "armada_lift_position_degrees", arm="a1") == 181.25
    assert value(reg, "armada_lift_current_amperes", arm="a1") == 1.375
    assert value(reg, "armada_lift_enabled", arm="a1") == 1.0
    assert value(reg, "armada_lift_error_code", arm="a1") == 516.0
    assert value(reg, "armada_force_newtons", arm="a1", axis="z", kind="raw") == -2.15
    assert value(reg, "armada_force_newtons", arm="a1", axis="z", kind="external") == 0.31
    assert value(reg, "armada_force_newtons", arm="a1", axis="x", kind="raw") is None
    assert value(reg, "armada_torque_newton_meters", arm="a1", axis="z", kind="raw") is None
    info = {"arm": "a1", "sensor": "one_axis", "frame": "sensor"}
    assert value(reg, "armada_force_sensor_info", **info) == 1.0


def test_expand_joint_and_an_integer_err() -> None:
    data = fixture_bytes("current-7dof-err-int.json")
    reg = registry_of(fed(data))
    expand = decode_datagram(data).expand
    assert expand is not None
    assert value(reg, "armada_expand_position_degrees", arm="a1") == expand.position_deg
    assert value(reg, "armada_expand_current_amperes", arm="a1") == expand.current_ma / 1000
    assert value(reg, "armada_expand_error_code", arm="a1") == expand.error_code == 0x10
    assert value(reg, "armada_expand_mode", arm="a1", mode=expand.mode_name) == 1.0
    assert value(reg, "armada_arm_status", arm="a1", status="movev_canfd") == 1.0
    labels = {"source": "expand", "code": "0x0010", "text": "start-up failed", "joint": ""}
    assert value(reg, "armada_arm_error_active", arm="a1", **labels) == 1.0


def test_unknown_status_gets_its_own_series() -> None:
    data = fixture_variant("legacy-7dof.json", arm_current_status="warp_drive")
    reg = registry_of(fed(data))
    assert value(reg, "armada_arm_status", arm="a1", status="warp_drive") == 1.0
    known = [value(reg, "armada_arm_status", arm="a1", status=s) for s in ARM_STATUSES]
    assert known == [0.0] * len(ARM_STATUSES)


def test_a_key_prefix_labels_every_series_of_an_arm_and_only_with_one() -> None:
    """An arm id is unique within its key prefix only: the rules and inhibitions name an
    arm by (key_prefix, arm), so the gateway's series carry the prefix it publishes under."""
    faulty = fixture_variant("current-7dof-plus.json", err=[4097], arm_current_status="warp")
    monitors = [fed(faulty), fed(fixture_bytes("legacy-7dof.json"), "a2")]
    prefixed = build_registry(monitors, key_prefix="hall-b/line-2")
    plain = build_registry(monitors)
    per_arm = 0
    for family in prefixed.collect():
        for sample in family.samples:
            if "arm" in sample.labels:
                per_arm += 1
                assert sample.labels["key_prefix"] == "hall-b/line-2", sample
            else:  # the gateway's own series (armada_udp_rejected)
                assert "key_prefix" not in sample.labels, sample
    assert per_arm > 200  # joints, faults, states, reasons, identity, an unknown status
    samples = [(f.name, s.labels, s.value) for f in plain.collect() for s in f.samples]
    assert not [s for s in samples if "key_prefix" in s[1]]
    relabelled = [(f.name, s.labels, s.value) for f in prefixed.collect() for s in f.samples]
    unprefixed = [
        (n, {k: v for k, v in lbl.items() if k != "key_prefix"}, v) for n, lbl, v in relabelled
    ]
    assert unprefixed == samples  # the same series and values otherwise
    assert value(prefixed, "armada_arm_up", key_prefix="hall-b/line-2", arm="a1") == 1.0
    assert value(prefixed, "armada_arm_up", arm="a1") is None


def test_a_repeated_code_is_one_series() -> None:
    data = fixture_variant("current-7dof-plus.json", err=[4097, 4097])
    text = generate_latest(registry_of(fed(data))).decode()
    assert text.count('armada_arm_error_active{arm="a1",code="0x1001"') == 1


def error_series(registry: CollectorRegistry, arm: str = "a1") -> list[dict[str, str]]:
    return [
        sample.labels
        for family in registry.collect()
        for sample in family.samples
        if sample.name == "armada_arm_error_active" and sample.labels["arm"] == arm
    ]


def test_error_series_per_arm_are_capped_and_the_cut_is_counted() -> None:
    # 32 system codes + 7 joints with every bit of an int32 set (28 faults each): 228.
    data = fixture_variant(
        "current-7dof-plus.json",
        err=list(range(0x1001, 0x1001 + 32)),
        joint_status={
            **json.loads(fixture_bytes("current-7dof-plus.json"))["joint_status"],
            "joint_err_code": [0x7FFFFFFF] * 7,
        },
    )
    state = decode_datagram(data)
    assert len(state.errors) == 32 + 7 * 28
    reg = registry_of(fed(data), fed(fixture_bytes("current-6dof-faults.json"), arm_id="a2"))
    series = error_series(reg)
    assert len(series) == MAX_ERROR_SERIES_PER_ARM
    # The first faults in ArmState.errors order are kept: every system code, then joint 1.
    assert [s["code"] for s in series[:32]] == [f"0x{c:04X}" for c in range(0x1001, 0x1021)]
    assert {s["joint"] for s in series[32:]} == {"1", "2"}
    dropped = value(reg, "armada_arm_error_series_dropped", arm="a1")
    assert dropped == len(state.errors) - MAX_ERROR_SERIES_PER_ARM
    assert value(reg, "armada_arm_active_errors", arm="a1") == len(state.errors)  # all counted
    # The cap is per arm: the other arm's faults are all there.
    assert len(error_series(reg, "a2")) == 9
    assert value(reg, "armada_arm_error_series_dropped", arm="a2") == 0.0


def test_a_healthy_arm_drops_no_error_series() -> None:
    reg = registry_of(fed(fixture_bytes("legacy-7dof.json")))
    assert value(reg, "armada_arm_error_series_dropped", arm="a1") == 0.0


def test_an_overlong_model_string_is_cut_in_its_label() -> None:
    monitor = fed(fixture_bytes("legacy-7dof.json"))
    monitor.info.model = "RM75-6F" + "x" * 60_000  # as the controller sent it
    text = generate_latest(registry_of(monitor)).decode()
    model = "RM75-6F" + "x" * (MAX_MODEL_LABEL_LENGTH - 7)
    assert f'model="{model}"' in text
    assert len(text) < 20_000


# --- staleness ---------------------------------------------------------------------------


def value_series_of(registry: CollectorRegistry) -> list[str]:
    """Names of the per-datagram value series present (not identity, link or counters)."""
    prefixes = ("armada_joint_", "armada_force_", "armada_torque_", "armada_lift_")
    names = (
        "armada_arm_error_code",
        "armada_arm_active_errors",
        "armada_arm_error_active",
        "armada_arm_error_series_dropped",
        "armada_arm_status",
    )
    return sorted(
        {
            sample.name
            for family in registry.collect()
            for sample in family.samples
            if sample.name.startswith(prefixes) or sample.name in names
        }
    )


def test_a_stale_arm_loses_its_value_series_but_keeps_identity_and_counters() -> None:
    clock = ManualClock()
    monitor = fed(fixture_bytes("current-6dof-faults.json"), clock=clock)
    monitor.counters.reassertions["stale"] = 2
    reg = registry_of(monitor)
    assert len(value_series_of(reg)) > 10
    clock.now_s += STALE_AFTER_S + 0.01
    monitor.refresh("test: clock moved")
    assert value_series_of(reg) == []
    assert value(reg, "armada_arm_up", arm="a1") == 0.0
    assert value(reg, "armada_udp_datagrams_total", arm="a1") == 1.0
    assert value(reg, "armada_push_reassertions_total", arm="a1", reason="stale") == 2.0
    assert value(reg, "armada_arm_last_datagram_timestamp_seconds", arm="a1") == 1_700_000_000.25
    info = {"arm": "a1", "host": "127.0.0.1", "model": "", "dof": "6"}
    assert value(reg, "armada_arm_info", **info, firmware_format="current") == 1.0
    assert value(reg, "armada_controller_connected", arm="a1") == 0.0
    assert value(reg, "armada_push_state", arm="a1", state=monitor.push_state) == 1.0
    # Fresh again: the series come back.
    monitor.accept(decode_datagram(fixture_bytes("current-6dof-faults.json")), RECEIVED_AT)
    assert value(reg, "armada_arm_up", arm="a1") == 1.0
    assert joint(reg, "armada_joint_temperature_celsius", 1) == 33.0
    assert value(reg, "armada_udp_datagrams_total", arm="a1") == 2.0


def test_an_arm_never_heard_from() -> None:
    monitor = make_monitor(host="arm-7.local")
    monitor.set_phase("configuring", "test")
    reg = registry_of(monitor)
    assert value(reg, "armada_arm_up", arm="a1") == 0.0
    assert value(reg, "armada_arm_last_datagram_timestamp_seconds", arm="a1") is None
    info = {"arm": "a1", "host": "arm-7.local", "model": "", "dof": "", "firmware_format": ""}
    assert value(reg, "armada_arm_info", **info) == 1.0
    assert value(reg, "armada_controller_connected", arm="a1") == 1.0
    states = {s: value(reg, "armada_push_state", arm="a1", state=s) for s in PUSH_STATES}
    assert states == {s: 1.0 if s == "configuring" else 0.0 for s in PUSH_STATES}
    assert value_series_of(reg) == []


# --- counters and link -------------------------------------------------------------------


def test_counters_follow_the_monitor() -> None:
    first = fed(fixture_bytes("legacy-6dof.json"), "a1")
    second = fed(fixture_bytes("legacy-7dof.json"), "a2")
    for bad in (b"not json", b"[1, 2]", b"{}"):
        try:
            decode_datagram(bad)
        except DecodeError as exc:
            first.reject_undecodable(bad, exc)
    first.counters.rejected = 5
    second.counters.rejected = 7
    first.counters.relay_errors = 3
    first.counters.takeovers = 2
    first.counters.tcp_lines_too_long = 1
    first.counters.publish_errors = 4
    first.counters.events_coalesced = 6
    first.counters.internal_errors = 8
    first.counters.reassertions["takeover"] = 2
    first.info.model = "RM65-B"
    first.rate_hz = 199.5
    reg = registry_of(first, second)
    assert value(reg, "armada_udp_decode_errors_total", arm="a1", reason="not_json") == 1.0
    assert value(reg, "armada_udp_decode_errors_total", arm="a1", reason="not_object") == 1.0
    assert value(reg, "armada_udp_decode_errors_total", arm="a1", reason="missing_field") == 1.0
    assert value(reg, "armada_udp_decode_errors_total", arm="a2", reason="not_json") == 0.0
    assert value(reg, "armada_udp_rejected_total", reason="unknown_source") == 12.0
    assert value(reg, "armada_udp_relay_errors_total", arm="a1") == 3.0
    assert value(reg, "armada_push_takeovers_total", arm="a1") == 2.0
    assert value(reg, "armada_controller_tcp_lines_too_long_total", arm="a1") == 1.0
    assert value(reg, "armada_zenoh_publish_errors_total", arm="a1") == 4.0
    assert value(reg, "armada_zenoh_events_coalesced_total", arm="a1") == 6.0
    assert value(reg, "armada_arm_internal_errors_total", arm="a1") == 8.0
    assert value(reg, "armada_zenoh_publish_errors_total", arm="a2") == 0.0
    assert value(reg, "armada_push_reassertions_total", arm="a1", reason="takeover") == 2.0
    assert value(reg, "armada_push_reassertions_total", arm="a1", reason="reconnect") == 0.0
    assert value(reg, "armada_arm_receive_rate_hz", arm="a1") == 199.5
    info = {"arm": "a1", "host": "127.0.0.1", "model": "RM65-B", "dof": "6"}
    assert value(reg, "armada_arm_info", **info, firmware_format="legacy") == 1.0
    assert value(reg, "armada_metrics_collect_errors_total", arm="a1") == 0.0


# --- robustness --------------------------------------------------------------------------


def test_an_unreadable_arm_is_skipped_and_counted_not_the_whole_scrape() -> None:
    broken = fed(fixture_bytes("legacy-7dof.json"), "bad")
    # A state that lies about its joints (as a half-written one might): reading fails.
    raw = decode_datagram(fixture_bytes("legacy-7dof.json")).raw
    raw["joint_status"]["joint_temperature"] = [33000]
    broken.latest = ArmState(raw)
    good = fed(fixture_bytes("legacy-6dof.json"), "good")
    reg = registry_of(broken, good)
    assert joint(reg, "armada_joint_temperature_celsius", 1, arm="good") is not None
    assert value(reg, "armada_arm_up", arm="bad") is None  # none of its samples, not half
    assert value(reg, "armada_udp_datagrams_total", arm="bad") is None
    # Each read above was a scrape; the counter counts every one that skipped the arm.
    skipped = value(reg, "armada_metrics_collect_errors_total", arm="bad")
    assert skipped is not None and skipped >= 1
    assert value(reg, "armada_metrics_collect_errors_total", arm="bad") == skipped + 1


def test_scrapes_while_another_thread_writes_the_monitor() -> None:
    states = [
        decode_datagram(fixture_bytes(n))
        for n in ("legacy-7dof.json", "current-6dof-faults.json", "current-7dof-plus.json")
    ]
    monitor = make_monitor()
    reg = registry_of(monitor)
    stop = threading.Event()

    def writer() -> None:
        n = 0
        while not stop.is_set():
            # Fresh objects each time, so the collector also races the lazy scaling.
            monitor.accept(ArmState(states[n % 3].raw), RECEIVED_AT)
            monitor.counters.reassertions["stale"] += 1
            monitor.set_phase("asserted" if n % 2 else "down", "test")
            n += 1

    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    try:
        for _ in range(200):
            assert b"armada_arm_up" in generate_latest(reg)
    finally:
        stop.set()
        thread.join(5)
    assert value(reg, "armada_metrics_collect_errors_total", arm="a1") == 0.0


@pytest.mark.parametrize("name", sorted(p.name for p in DATA.glob("*.json")))
def test_every_fixture_yields_the_full_joint_set(name: str) -> None:
    data = fixture_bytes(name)
    reg = registry_of(fed(data))
    dof = decode_datagram(data).dof
    for number in range(1, dof + 1):
        assert joint(reg, "armada_joint_temperature_celsius", number) is not None
    assert joint(reg, "armada_joint_temperature_celsius", dof + 1) is None

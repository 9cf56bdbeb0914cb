"""``armada demo``: the whole system as processes, from the checkout and from a wheel."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from armada.tools import demo
from testbed.paths import REPO

IN_CI = os.environ.get("CI") == "true"


def _have_prometheus() -> bool:
    found = shutil.which("prometheus") and shutil.which("prometheus-alertmanager")
    if not found and IN_CI:
        pytest.fail("prometheus and prometheus-alertmanager are needed in CI (./dev setup)")
    return bool(found)


def _alert_names() -> list[str]:
    """``alertname/arm`` of every alert in the demo's Alertmanager."""
    url = f"http://{demo.ALERTMANAGER}/api/v2/alerts"
    try:
        with urllib.request.urlopen(url, timeout=1.0) as response:
            alerts: list[dict[str, Any]] = json.load(response)
    except OSError:
        return []
    return [f"{a['labels'].get('alertname')}/{a['labels'].get('arm')}" for a in alerts]


def test_the_demo_shows_an_alarm_in_the_view_and_in_alertmanager() -> None:
    with_prometheus = _have_prometheus()
    proc = subprocess.Popen(
        [sys.executable, "-m", "armada.tools.cli", "demo", "--duration", "35", "--plain"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 40
        while with_prometheus and time.monotonic() < deadline and proc.poll() is None:
            seen = _alert_names()
            if "ArmadaArmError/arm2" in seen:
                break
            time.sleep(0.5)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Zenoh router      tcp/127.0.0.1:17447" in out
    assert "RAISED       arm2 arm_error 0x100D [critical] collision detected" in out, out
    assert "CLEARED      arm2 arm_error 0x100D" in out, out
    for arm in ("arm1", "arm2", "arm3"):
        assert f"{arm}: status" in out and "push streaming" in out
    if with_prometheus:
        assert "ArmadaArmError/arm2" in seen, seen
        assert f"Alertmanager      http://{demo.ALERTMANAGER}" in out


@pytest.mark.slow
def test_the_demo_runs_from_an_installed_wheel_outside_the_checkout(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
         "-w", str(wheels), str(REPO)],
        check=False, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    target = tmp_path / "site"
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
         *map(str, wheels.glob("*.whl"))],
        check=False, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {**os.environ, "PYTHONPATH": str(target)}
    probe = subprocess.run(
        [sys.executable, "-c", "import armada, armada.tools.resources as r; "
         "print(armada.__file__); print(r.config_path('demo-scenario.toml'))"],
        check=False, capture_output=True, text=True, cwd=outside, env=env, timeout=60,
    )  # fmt: skip
    assert probe.returncode == 0, probe.stderr
    module, scenario = probe.stdout.split()
    assert module.startswith(str(target)) and scenario.startswith(str(target)), probe.stdout
    run = subprocess.run(
        [sys.executable, "-m", "armada.tools.cli", "demo", "--duration", "12", "--plain"],
        check=False, capture_output=True, text=True, cwd=outside, env=env, timeout=90,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "RAISED       arm2 arm_error 0x100D" in run.stdout, run.stdout

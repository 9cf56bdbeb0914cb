"""The one-command demo runs the whole topology and prints live arm lines."""

from __future__ import annotations

import subprocess
import sys


def test_demo_streams_both_arms() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "armada.cli", "demo", "--seconds", "4"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert any(line.startswith("arm1") and "streaming" in line for line in lines), done.stdout
    assert any(line.startswith("arm2") and "streaming" in line for line in lines), done.stdout
    assert "Traceback" not in done.stderr

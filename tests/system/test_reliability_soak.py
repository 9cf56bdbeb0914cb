"""The long run (issue 12, "Long runs"), for CI's 60 s: the scenario is
testbed/reliability/soak.py (``benchmarks/reliability/soak.py --duration 3600`` the hour).
"""

from __future__ import annotations

from pathlib import Path

from testbed.reliability.soak import soak


def test_soak_ten_arms_with_faults_cycling(tmp_path: Path) -> None:
    soak(tmp_path, duration_s=60.0).assert_passed()

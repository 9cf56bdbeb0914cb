"""The image built and the compose stack run for real: ``./dev containers`` (scripts/).

It builds the image from the unmodified Dockerfile with podman, brings up the compose
stack of the ``sim`` profile with local stand-ins, and checks what a user would see
(docs/containers.md). Minutes of work, as root with apt: it runs in CI (``CI=true``,
where it installs podman itself and fails if anything is missing) or when asked for with
``ARMADA_CONTAINERS=1``; elsewhere it is skipped, saying so.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from testbed.paths import REPO

#: from scratch on two loaded cores about 6 min (docs/containers.md); a wide margin
CHECK_TIMEOUT_S = 2400


@pytest.mark.slow
@pytest.mark.timeout(CHECK_TIMEOUT_S + 60)
def test_the_image_builds_and_the_compose_stack_runs() -> None:
    if os.environ.get("CI") != "true" and os.environ.get("ARMADA_CONTAINERS") != "1":
        pytest.skip("minutes of podman builds: runs in CI, or with ARMADA_CONTAINERS=1")
    done = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "containers.py")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=CHECK_TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 0, (done.stdout + done.stderr)[-8000:]

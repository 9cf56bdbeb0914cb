"""A real Prometheus (Debian's binary) for the tests: started in a directory, queried by API."""

from __future__ import annotations

import json
import subprocess
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

from testbed.gateway import free_tcp_port


class PrometheusServer:
    """Prometheus with ``config`` (YAML text) in ``directory``; ``stop`` ends it."""

    def __init__(self, binary: str, directory: Path, config: str) -> None:
        path = directory / "prometheus.yml"
        path.write_text(config)
        self.port = free_tcp_port()
        self.log = directory / "prometheus.log"
        self._log_file = self.log.open("wb")
        self._process = subprocess.Popen(
            [
                binary,
                f"--config.file={path}",
                f"--storage.tsdb.path={directory / 'tsdb'}",
                f"--web.listen-address=127.0.0.1:{self.port}",
                "--log.level=warn",
            ],
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
        )

    def stop(self) -> None:
        self._process.terminate()
        try:
            self._process.wait(10)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait(5)
        self._log_file.close()

    def get(self, path: str) -> bytes:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}{path}", timeout=5) as reply:
            body: bytes = reply.read()
            return body

    def ready(self) -> bool:
        if self._process.poll() is not None:
            raise AssertionError(f"prometheus exited: {self.log.read_text()[-2000:]}")
        try:
            self.get("/-/ready")  # 503 (an HTTPError, an OSError) until it is
        except OSError:
            return False
        return True

    def results(self, promql: str) -> list[dict[str, Any]]:
        """An instant query's result vector (each ``{"metric": {...}, "value": [t, v]}``)."""
        path = "/api/v1/query?" + urllib.parse.urlencode({"query": promql})
        reply = json.loads(self.get(path))
        assert reply["status"] == "success", reply
        result: list[dict[str, Any]] = reply["data"]["result"]
        return result

    def targets(self) -> dict[str, tuple[str, str]]:
        """job -> (health, last error) of every active target."""
        reply = json.loads(self.get("/api/v1/targets?state=active"))
        return {
            t["labels"]["job"]: (t["health"], t["lastError"])
            for t in reply["data"]["activeTargets"]
        }

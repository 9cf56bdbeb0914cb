"""``[gateway] workers = N``: one config's arms split over N worker processes, one view.

    armada gateway --config F   (workers = N > 1: this process is the supervisor)
      |-- worker w0  (armada gateway ... --worker 0 --control-fd FD): arms[0::N]
      |-- ...                                                          ...
      `-- worker wN-1                                                  arms[N-1::N]

(by UDP port: the arms that share a ``udp_port`` are one worker's, and the ports are
dealt ``i::N``; with a port per arm, that is arms ``i::N``.)

The supervisor opens no Zenoh session: each worker opens its own from the same ``[zenoh]``
section and publishes its arms' keys as a single gateway does (every key is per arm, so
the merged view on Zenoh needs nothing more; ``[zenoh] listen`` is refused with workers,
see gateway.config). Workers are started with ``subprocess.Popen`` (fork+exec) in their
own session, so that a terminal's Ctrl-C reaches only the supervisor, which stops them.

- **Metrics**: only the supervisor listens on ``[metrics] listen`` (with its web config).
  At scrape time it sends every worker a ``Collect`` over its control channel
  (gateway.control) and renders one exposition from the answers (``FamilyMerger``: what
  merge.merge_families makes, with label dicts kept from one scrape to the next), with
  its own ``armada_gateway_worker*`` families. A worker that does not answer within
  ``scrape_timeout_s`` is left out of that scrape and counted.
- **Restarts**: a worker that exits is started again after a back-off (0.5 s doubling to
  10 s, reset once it served for 10 s), logged once per change of state and counted. One
  that exits before it ever served (e.g. a UDP port taken) stops the supervisor: exit 1,
  as a single gateway fails at start.
- **Logs**: each worker's stderr is copied line by line to the supervisor's, tagged
  ``[w<i>] ``.
- **Stop**: SIGTERM or SIGINT: SIGTERM to every worker, SIGKILL to those still running
  after ``stop_grace_s``, all within 2 s. A worker whose supervisor is gone sees EOF on its
  control channel and stops itself.
"""

from __future__ import annotations

import gc
import itertools
import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import IO

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from armada.runtime.errors import ServiceError
from armada.runtime.http import MetricsServer, serve_collector
from gateway.config import GatewayConfig, port_groups
from gateway.control import Collect, Families, Hello, Message, Ready, read_frame, write_frame
from gateway.errors import ChannelClosedError, ConfigError, ControlChannelError, GatewayError
from gateway.merge import ExportedFamily, FamilyMerger

_logger = logging.getLogger(__name__)

#: (worker index, the control socket's fd in the child) -> the worker's command line.
WorkerCommand = Callable[[int, int], list[str]]
EXIT_FAILED = 1
#: Scrapes a worker may leave unanswered before it is not even asked (a stopped worker
#: would otherwise fill its control socket, and a scrape would block on sending).
MAX_UNANSWERED = 4
#: How often the main thread looks at the stop flag (bounds the reaction to a signal).
STOP_POLL_S = 0.05


@dataclass(frozen=True, slots=True)
class SupervisorPolicy:
    """Timing of restarts, stops and scrapes (tests shorten none of them)."""

    restart_initial_s: float = 0.5
    restart_max_s: float = 10.0
    #: A worker that served this long before it exited restarts after ``restart_initial_s``.
    healthy_after_s: float = 10.0
    #: On stop, SIGKILL for the workers still running this long after their SIGTERM.
    stop_grace_s: float = 1.2
    #: A worker's answer to one scrape; later, it is left out of that scrape.
    scrape_timeout_s: float = 1.0


def worker_config(config: GatewayConfig, index: int) -> GatewayConfig:
    """Worker ``index``'s share: the UDP ports ``index::workers`` (``port_groups``: one arm
    each, or the arms that share a ``udp_port``) with their arms, in config order (with a
    port per arm: arms ``index::workers``); recording in ``<dir>/w<index>``."""
    recording = config.recording
    if recording.dir is not None:
        recording = recording.model_copy(update={"dir": recording.dir / f"w{index}"})
    groups = port_groups(config.arms)[index :: config.gateway.workers]
    arms = [config.arms[i] for i in sorted(i for group in groups for i in group)]
    return config.model_copy(update={"arms": arms, "recording": recording})


class WorkerChannel:
    """The supervisor's end of one worker's control channel; a thread reads the answers."""

    def __init__(self, sock: socket.socket, on_ready: Callable[[], None]) -> None:
        self._sock = sock
        self._on_ready = on_ready
        self._send_lock = threading.Lock()
        self._pending: dict[int, Future[list[ExportedFamily]]] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._reader = threading.Thread(target=self._read, name="armada-supervisor-control")

    def start(self, hello: Hello) -> None:
        self._reader.daemon = True
        self._reader.start()
        self._send(hello)

    def _send(self, message: Message) -> None:
        with self._send_lock:
            write_frame(self._sock, message)

    def collect(self, request_id: int) -> Future[list[ExportedFamily]]:
        """Ask for the worker's families; the future fails when the channel closes."""
        future: Future[list[ExportedFamily]] = Future()
        with self._lock:
            if self._closed:
                future.set_exception(ChannelClosedError("closed"))
                return future
            if len(self._pending) >= MAX_UNANSWERED:  # it stopped reading: do not fill its socket
                future.set_exception(TimeoutError(f"{len(self._pending)} scrapes unanswered"))
                return future
            self._pending[request_id] = future
        try:
            self._send(Collect(request_id))
        except OSError as exc:
            self._fail_pending(exc)
        return future

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self._sock.close()
        self._fail_pending(ChannelClosedError("closed"))

    def _fail_pending(self, exc: BaseException) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for future in pending.values():
            if not future.done():
                future.set_exception(ChannelClosedError(str(exc)))

    def _read(self) -> None:
        try:
            while (message := read_frame(self._sock)) is not None:
                if isinstance(message, Ready):
                    self._on_ready()
                elif isinstance(message, Families):
                    with self._lock:
                        future = self._pending.pop(message.request_id, None)
                    if future is not None and not future.done():  # else: answered too late
                        future.set_result(message.families)
        except (OSError, ControlChannelError) as exc:
            _logger.debug("control channel ended: %s", exc)
        self._fail_pending(ChannelClosedError("the worker closed its channel"))


class WorkerSlot:
    """One worker index: its process (started again when it exits), channel and counters."""

    def __init__(
        self,
        index: int,
        hello: Hello,
        *,
        command: WorkerCommand,
        policy: SupervisorPolicy,
        stopping: threading.Event,
        on_fatal: Callable[[str], None],
        log_lock: threading.Lock,
    ) -> None:
        self.index = index
        self.name = f"w{index}"
        self.arm_ids = [arm.id for arm in hello.config.arms]
        self._hello = hello
        self._command = command
        self._policy = policy
        self._stopping = stopping
        self._on_fatal = on_fatal
        self._log_lock = log_lock
        self._lock = threading.Lock()
        self.process: subprocess.Popen[bytes] | None = None
        self.channel: WorkerChannel | None = None
        #: The current process announced Ready (its arms are served).
        self.serving = False
        self.restarts = 0
        self.scrape_misses = 0
        #: Its last scrape went unanswered (logged once per change).
        self.missing = False
        self._ever_served = False
        self._served_at = 0.0
        #: Exited since it last served: the next Ready is logged as a recovery.
        self._failing = False
        self._thread = threading.Thread(target=self._run, name=f"armada-supervisor-{self.name}")

    def start(self) -> None:
        self._thread.daemon = True
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)

    def signal(self, signum: int) -> None:
        """Send ``signum`` to the current process, if it runs."""
        with self._lock:
            process = self.process
            if process is not None and process.poll() is None:
                process.send_signal(signum)

    def wait(self, timeout_s: float) -> bool:
        """Wait for the current process to exit; True when none runs."""
        process = self.process
        if process is None:
            return True
        try:
            process.wait(max(0.0, timeout_s))
        except subprocess.TimeoutExpired:
            return False
        return True

    def _run(self) -> None:
        delay_s = self._policy.restart_initial_s
        while not self._stopping.is_set():
            process = self._spawn()
            if process is None:
                return
            code = process.wait()
            self._ended()
            if self._stopping.is_set():
                return
            if not self._ever_served:
                self._on_fatal(f"worker {self.name} exited with code {code} before serving")
                return
            if self._served_at and time.monotonic() - self._served_at >= (
                self._policy.healthy_after_s
            ):
                delay_s = self._policy.restart_initial_s
            self.restarts += 1
            level = logging.DEBUG if self._failing else logging.WARNING
            self._failing = True
            _logger.log(
                level,
                "worker %s (pid %d, arms %s) exited with code %s; restarting in %.1f s",
                self.name,
                process.pid,
                ", ".join(self.arm_ids),
                code,
                delay_s,
            )
            if self._stopping.wait(delay_s):
                return
            delay_s = min(delay_s * 2, self._policy.restart_max_s)

    def _spawn(self) -> subprocess.Popen[bytes] | None:
        parent, child = socket.socketpair()
        with self._lock:
            if self._stopping.is_set():
                parent.close()
                child.close()
                return None
            try:
                process = subprocess.Popen(
                    self._command(self.index, child.fileno()),
                    stdin=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                    pass_fds=(child.fileno(),),
                    start_new_session=True,
                )
            except OSError as exc:
                parent.close()
                self._on_fatal(f"cannot start worker {self.name}: {exc}")
                return None
            finally:
                child.close()
            self.process = process
            self._served_at = 0.0
            channel = self.channel = WorkerChannel(parent, self._announced_ready)
        assert process.stderr is not None
        threading.Thread(
            target=self._copy_log,
            args=(process.stderr,),
            name=f"armada-{self.name}-log",
            daemon=True,
        ).start()
        try:
            channel.start(self._hello)
        except OSError as exc:  # it died at once: process.wait() returns next
            _logger.debug("worker %s: cannot send its configuration: %s", self.name, exc)
        return process

    def _announced_ready(self) -> None:
        self.serving = True
        self._ever_served = True
        self._served_at = time.monotonic()
        process = self.process
        pid = process.pid if process is not None else 0
        if self._failing:
            self._failing = False
            _logger.info(
                "worker %s serving again (pid %d) after %d restart(s)",
                self.name,
                pid,
                self.restarts,
            )
        else:
            _logger.debug("worker %s (pid %d) serving %s", self.name, pid, ", ".join(self.arm_ids))

    def _ended(self) -> None:
        self.serving = False
        channel, self.channel = self.channel, None
        if channel is not None:
            channel.close()

    def _copy_log(self, stream: IO[bytes]) -> None:
        """The worker's stderr, line by line, into the supervisor's, tagged ``[w<i>]``."""
        prefix = f"[{self.name}] "
        with stream:
            for line in stream:
                text = line.decode("utf-8", "replace")
                with self._log_lock:
                    sys.stderr.write(prefix + text if text.endswith("\n") else prefix + text + "\n")
                    sys.stderr.flush()


class SupervisorCollector(Collector):
    """Every worker's families, merged, plus the supervisor's own, at each scrape."""

    def __init__(self, slots: Sequence[WorkerSlot], policy: SupervisorPolicy) -> None:
        self._slots = tuple(slots)
        self._policy = policy
        self._ids = itertools.count(1)
        self._merger = FamilyMerger()
        self._frozen = False

    def collect(self) -> Iterator[Metric]:
        asked: list[tuple[WorkerSlot, Future[list[ExportedFamily]]]] = []
        for slot in self._slots:
            channel = slot.channel
            if channel is not None and slot.serving:
                asked.append((slot, channel.collect(next(self._ids))))
        deadline = time.monotonic() + self._policy.scrape_timeout_s
        exports: list[tuple[int, list[ExportedFamily]]] = []
        for slot, future in asked:
            try:
                answer = future.result(timeout=max(0.0, deadline - time.monotonic()))
                exports.append((slot.index, answer))
            except (TimeoutError, ChannelClosedError) as exc:
                slot.scrape_misses += 1
                if not slot.missing:  # logged once per change: missing, answering again
                    slot.missing = True
                    reason = str(exc) or f"no answer within {self._policy.scrape_timeout_s:g} s"
                    _logger.warning("metrics: worker %s left out of a scrape (%s)", slot.name,
                                    reason)  # fmt: skip
            else:
                if slot.missing:
                    slot.missing = False
                    _logger.info("metrics: worker %s answers scrapes again", slot.name)
        yield from self._merger.merge(exports)
        yield from self._own()
        if not self._frozen and exports and len(exports) == len(self._slots):
            self._freeze_heap()

    def _freeze_heap(self) -> None:
        """Once, after the first scrape every worker answered: collect, then move what is
        left (start-up and the merger's kept label dicts, which live as long as the
        process) out of the cyclic collector's way. Each scrape unpickles some 10,000 new
        dicts per 100 arms, and every collection they set off walked the kept ones too: the
        freeze took the supervisor's CPU per 100-arm scrape from 36-43 ms to 28-34 ms
        (``docs/gateway.md``, "Workers")."""
        self._frozen = True
        gc.collect()
        gc.freeze()
        _logger.debug("metrics: %d objects frozen after the first full scrape",
                      gc.get_freeze_count())  # fmt: skip

    def _own(self) -> Iterator[Metric]:
        workers = GaugeMetricFamily(
            "armada_gateway_workers", "Worker processes the arms are split over ([gateway] workers)"
        )
        workers.add_metric([], len(self._slots))
        up = GaugeMetricFamily(
            "armada_gateway_worker_up", "1 while the worker process runs and serves its arms",
            labels=["worker"],
        )  # fmt: skip
        arms = GaugeMetricFamily(
            "armada_gateway_worker_arms", "Arms assigned to the worker", labels=["worker"]
        )
        restarts = CounterMetricFamily(
            "armada_gateway_worker_restarts", "Times the worker exited and was started again",
            labels=["worker"],
        )  # fmt: skip
        misses = CounterMetricFamily(
            "armada_gateway_worker_scrape_misses",
            "Scrapes the worker did not answer in time (its arms were left out of them)",
            labels=["worker"],
        )
        for slot in self._slots:
            label = [str(slot.index)]
            up.add_metric(label, 1.0 if slot.serving else 0.0)
            arms.add_metric(label, len(slot.arm_ids))
            restarts.add_metric(label, slot.restarts)
            misses.add_metric(label, slot.scrape_misses)
        yield from (workers, up, arms, restarts, misses)


class Supervisor:
    """Starts the workers, serves ``/metrics``, restarts workers, stops them all."""

    def __init__(
        self,
        config: GatewayConfig,
        command: WorkerCommand,
        *,
        policy: SupervisorPolicy | None = None,
    ) -> None:
        self.config = config
        self.policy = policy or SupervisorPolicy()
        self._stop = threading.Event()
        self._stopping = threading.Event()
        self._fatal: str | None = None
        log_lock = threading.Lock()
        workers = config.gateway.workers
        self.slots = [
            WorkerSlot(
                index,
                Hello(index, workers, worker_config(config, index)),
                command=command,
                policy=self.policy,
                stopping=self._stopping,
                on_fatal=self._failed,
                log_lock=log_lock,
            )
            for index in range(workers)
        ]
        self.metrics: MetricsServer | None = None

    def stop(self) -> None:
        """Ask ``run`` to stop every worker and return (any thread, a signal handler)."""
        self._stop.set()

    def _failed(self, reason: str) -> None:
        if self._fatal is None:
            self._fatal = reason
        self._stop.set()

    def run(self) -> int:
        """Serve until ``stop()``; 0 then, 1 when it could not start or a worker never served."""
        metrics = self.config.metrics
        self._prepare_recording()
        self.metrics = serve_collector(
            SupervisorCollector(self.slots, self.policy),
            host=metrics.listen_host,
            port=metrics.listen_port,
            web_config=metrics.web_config,
        )
        scheme = "https" if self.metrics.tls else "http"
        _logger.info(
            "metrics on %s://%s:%d/metrics", scheme, metrics.listen_host, self.metrics.port
        )
        try:
            for slot in self.slots:
                slot.start()
            _logger.info(
                "gateway %s: supervisor of %d workers: %s",
                self.config.gateway.id,
                len(self.slots),
                "; ".join(f"{s.name}: {', '.join(s.arm_ids)}" for s in self.slots),
            )
            while not self._stop.wait(STOP_POLL_S):
                pass
        finally:
            self._stop_workers()
            self.metrics.close()
        if self._fatal is not None:
            _logger.error("%s; stopping every worker", self._fatal)
            return EXIT_FAILED
        _logger.info("gateway %s stopped (%d workers)", self.config.gateway.id, len(self.slots))
        return 0

    def _prepare_recording(self) -> None:
        """``[recording] dir``: one subdirectory per worker (raw file names may collide)."""
        directory = self.config.recording.dir
        if directory is None:
            return
        for slot in self.slots:
            path = Path(directory) / slot.name
            try:
                path.mkdir(exist_ok=True)
            except OSError as exc:
                raise GatewayError(f"cannot record raw datagrams in {path}: {exc}") from exc

    def _stop_workers(self) -> None:
        self._stopping.set()
        for slot in self.slots:
            slot.signal(signal.SIGTERM)
        deadline = time.monotonic() + self.policy.stop_grace_s
        for slot in self.slots:
            if not slot.wait(deadline - time.monotonic()):
                _logger.warning("worker %s did not stop within %.1f s: killed", slot.name,
                                self.policy.stop_grace_s)  # fmt: skip
                slot.signal(signal.SIGKILL)
        for slot in self.slots:
            slot.wait(0.3)
            slot.join(0.2)


def check_workers_zenoh(config: GatewayConfig, *, source: str) -> None:
    """``ConfigError`` when ``[zenoh] config_file`` makes every worker listen on its endpoints.

    ``[zenoh] listen`` itself is refused by the config's validation; a file's listen
    endpoints are only known once Zenoh reads it (nothing is opened here).
    """
    if config.zenoh.config_file is None:
        return
    from armada.runtime.session import build_zenoh_config  # noqa: PLC0415  (imports Zenoh)

    listen = json.loads(build_zenoh_config(config.zenoh).get_json("listen/endpoints"))
    if listen:
        raise ConfigError.single(
            source,
            "zenoh.config_file",
            f"{config.zenoh.config_file} listens on {json.dumps(listen)}: with [gateway] "
            f"workers = {config.gateway.workers} every worker would listen there; run "
            "`armada router` on those endpoints and make the workers its clients "
            "(docs/scale-out.md)",
        )


def run_supervisor(config: GatewayConfig, command: WorkerCommand) -> int:
    """Run the supervisor until SIGINT or SIGTERM (``armada gateway`` with workers > 1)."""
    supervisor = Supervisor(config, command)

    def request_stop(signum: int, frame: FrameType | None) -> None:
        supervisor.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, request_stop)
    try:
        return supervisor.run()
    except (GatewayError, ServiceError) as exc:
        _logger.error("%s", exc)
        return EXIT_FAILED

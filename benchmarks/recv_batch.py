"""What the receive path costs per datagram before decoding: a socket per arm, one shared
socket, and one shared socket read with ``recvmmsg`` (issue 24, directions 1 and 2).

    .venv/bin/python benchmarks/recv_batch.py [--arms 50] [--seconds 5] [--rounds 3]

A sender process (this script, ``--role sender``) pushes as ``--arms`` controllers in
phase: each of its sockets (one per arm, each bound to its own port of 127.0.0.1) sends
one ``--size`` byte datagram every 5 ms, all in one burst. This process reads them on
the gateway's event loop (``[gateway] event_loop = "auto"``) with the gateway's own
``gateway.receiver.UdpPort`` (its adaptive batch, its source routes): ``per-arm`` one
port per arm; ``shared`` one port for every arm, told apart by source port; and
``recvmmsg`` the same shared port drained by one ``recvmmsg(2)`` call per wake-up (a
small C function built here, into a temporary directory, with the C compiler and
Python's headers; skipped without them). Each arm's receiver only checks the source
(``ArmMonitor.accepts``) and counts: no decode, no publish. The figure is this
process's CPU time (user + system, ``time.process_time``) over the window divided by
the datagrams read in it, each variant once per round, alternated. Not a test.

The recvmmsg variant is a measurement, not a shipped path: the gateway has no C
extension of its own (``armada.runtime.native`` compiles Python with mypyc only).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import sysconfig
import tempfile
import time
from collections.abc import Callable, Sequence
from importlib.machinery import ExtensionFileLoader
from importlib.util import module_from_spec, spec_from_file_location
from pathlib import Path
from types import ModuleType
from typing import cast

from harness import HOST, load_average, parse_int_list

from gateway import eventloop
from gateway.monitor import ArmMonitor
from gateway.receiver import MAX_BATCH, ArmReceiver, UdpPort

PERIOD_S = 0.005
VARIANTS = ("per-arm", "shared", "recvmmsg")

RECVMMSG_C = r"""
#define PY_SSIZE_T_CLEAN
#define _GNU_SOURCE
#include <Python.h>
#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <sys/socket.h>

#define MAXB 64
#define BUFSZ 65536
static char bufs[MAXB][BUFSZ];
static struct mmsghdr msgs[MAXB];
static struct iovec iovs[MAXB];
static struct sockaddr_in addrs[MAXB];

/* recv_batch(fd, n) -> [(bytes, (ip, port)), ...]: up to n datagrams queued now. */
static PyObject *recv_batch(PyObject *self, PyObject *args) {
    int fd, n, got, i;
    if (!PyArg_ParseTuple(args, "ii", &fd, &n)) return NULL;
    if (n > MAXB) n = MAXB;
    if (n < 1) n = 1;
    for (i = 0; i < n; i++) {
        iovs[i].iov_base = bufs[i];
        iovs[i].iov_len = BUFSZ;
        memset(&msgs[i].msg_hdr, 0, sizeof(msgs[i].msg_hdr));
        msgs[i].msg_hdr.msg_iov = &iovs[i];
        msgs[i].msg_hdr.msg_iovlen = 1;
        msgs[i].msg_hdr.msg_name = &addrs[i];
        msgs[i].msg_hdr.msg_namelen = sizeof(addrs[i]);
    }
    got = recvmmsg(fd, msgs, (unsigned int)n, MSG_DONTWAIT, NULL);
    if (got < 0) {
        if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) return PyList_New(0);
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    PyObject *out = PyList_New(got);
    if (out == NULL) return NULL;
    for (i = 0; i < got; i++) {
        char ip[INET_ADDRSTRLEN];
        inet_ntop(AF_INET, &addrs[i].sin_addr, ip, sizeof ip);
        PyObject *item = Py_BuildValue("(y#(si))", bufs[i], (Py_ssize_t)msgs[i].msg_len, ip,
                                       (int)ntohs(addrs[i].sin_port));
        if (item == NULL) { Py_DECREF(out); return NULL; }
        PyList_SET_ITEM(out, i, item);
    }
    return out;
}

static PyMethodDef methods[] = {{"recv_batch", recv_batch, METH_VARARGS, NULL}, {NULL}};
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_recvmmsg", NULL, -1, methods};
PyMODINIT_FUNC PyInit__recvmmsg(void) { return PyModule_Create(&module); }
"""


def build_recvmmsg(directory: Path) -> ModuleType | None:
    """The C function above compiled into ``directory`` (None: no compiler or headers)."""
    source = directory / "_recvmmsg.c"
    source.write_text(RECVMMSG_C, encoding="utf-8")
    target = directory / f"_recvmmsg{sysconfig.get_config_var('EXT_SUFFIX')}"
    include = sysconfig.get_paths()["include"]
    command = ["cc", "-O2", "-shared", "-fPIC", f"-I{include}", str(source), "-o", str(target)]
    try:
        subprocess.run(command, check=True, capture_output=True, timeout=120)
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"recvmmsg: not built ({exc}); skipped", file=sys.stderr)
        return None
    spec = spec_from_file_location(
        "_recvmmsg", target, loader=ExtensionFileLoader("_recvmmsg", str(target))
    )
    assert spec is not None and spec.loader is not None
    found = module_from_spec(spec)
    spec.loader.exec_module(found)
    return found


class Counting:
    """An arm's receiver that only checks the source and counts (what ``UdpPort`` calls)."""

    def __init__(self, index: int, source_port: int | None) -> None:
        self.monitor = ArmMonitor(
            arm_id=f"a{index + 1}",
            host=HOST,
            stale_after_s=0.5,
            push_period_s=PERIOD_S,
            sources={HOST},
            source_port=source_port,
        )
        self.relays: list[tuple[str, int]] = []
        self.count = 0

    def attach(self, sock: object, loop: object) -> None:
        pass

    def datagram_received(self, data: bytes, addr: tuple[str, int], ts: float) -> None:
        if self.monitor.accepts(addr[0], addr[1]):
            self.count += 1


RecvBatch = Callable[[int, int], list[tuple[bytes, tuple[str, int]]]]


class RecvmmsgPort(UdpPort):
    """The shared port, drained by one ``recvmmsg`` per wake-up (up to ``MAX_BATCH``)."""

    recv_batch: RecvBatch | None = None

    def _on_readable(self) -> None:
        sock, recv_batch = self._sock, RecvmmsgPort.recv_batch
        assert sock is not None and recv_batch is not None
        route = self._route
        for data, addr in recv_batch(sock.fileno(), MAX_BATCH):
            ts = time.time()
            receiver = route(addr)
            if receiver is None:
                self.rejected += 1
            else:
                receiver.datagram_received(data, addr, ts)


def send(ports: Sequence[int], fds: Sequence[int], size: int) -> None:
    """The sender role: one socket per arm (bound by the parent, passed as ``fds``), a burst
    of one datagram each every 5 ms."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    socks = [socket.socket(fileno=fd) for fd in fds]
    targets = [(HOST, port) for port in ports]
    if len(targets) == 1:  # the shared port
        targets *= len(socks)
    payload = b"x" * size
    tick = time.monotonic()
    while True:
        for sock, target in zip(socks, targets, strict=True):
            with contextlib.suppress(OSError):  # a full buffer: the receiver is behind
                sock.sendto(payload, target)
        tick += PERIOD_S
        pause = tick - time.monotonic()
        if pause > 0:
            time.sleep(pause)


def bound_sockets(count: int) -> list[socket.socket]:
    """The sender's sockets, bound here so that their ports are known (and held) before the
    receiving side routes by them."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    for sock in socks:
        sock.bind((HOST, 0))
    return socks


async def measure(variant: str, args: argparse.Namespace) -> tuple[float, int, float]:
    """(CPU µs per datagram, datagrams in the window, % of a core) of one variant."""
    senders = bound_sockets(args.arms)
    sources = [sock.getsockname()[1] for sock in senders]
    if variant == "per-arm":
        receivers = [Counting(i, None) for i in range(args.arms)]
        ports = [UdpPort([cast(ArmReceiver, r)]) for r in receivers]
    else:
        receivers = [Counting(i, source) for i, source in enumerate(sources)]
        kind = RecvmmsgPort if variant == "recvmmsg" else UdpPort
        ports = [kind(cast(list[ArmReceiver], receivers))]
    bound = [port.open(bind_host=HOST, port=0) for port in ports]
    sender = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--role",
            "sender",
            "--ports",
            ",".join(map(str, bound)),
            "--fds",
            ",".join(str(sock.fileno()) for sock in senders),
            "--size",
            str(args.size),
        ],
        pass_fds=[sock.fileno() for sock in senders],
    )
    for sock in senders:
        sock.close()
    try:
        await asyncio.sleep(args.warmup)
        if sender.poll() is not None:
            raise SystemExit(f"the sender exited ({sender.returncode})")
        count0, cpu0, wall0 = sum(r.count for r in receivers), time.process_time(), time.monotonic()
        await asyncio.sleep(args.seconds)
        count1, cpu1, wall1 = sum(r.count for r in receivers), time.process_time(), time.monotonic()
    finally:
        sender.terminate()
        sender.wait(10)
        for port in ports:
            port.close()
    assert all(port.rejected == 0 for port in ports)
    done = count1 - count0
    return (cpu1 - cpu0) / max(done, 1) * 1e6, done, (cpu1 - cpu0) / (wall1 - wall0) * 100


async def run(args: argparse.Namespace, variants: list[str]) -> None:
    print(f"load average {' '.join(f'{v:.2f}' for v in load_average())} at the start")
    results: dict[str, list[float]] = {v: [] for v in variants}
    for round_ in range(1, args.rounds + 1):
        for variant in variants:
            us, done, pct = await measure(variant, args)
            expected = args.arms * args.seconds / PERIOD_S
            results[variant].append(us)
            print(
                f"round {round_} {variant:9s}: {us:5.2f} µs/datagram, {done} datagrams "
                f"({done / expected:.0%} of those sent), {pct:.0f}% of a core, "
                f"load {load_average()[0]:.2f}",
                flush=True,
            )
    base = results[variants[0]]
    print(f"\n| variant | µs/datagram (rounds) | / {variants[0]} (same round) |")
    print("|---|---|---|")
    for variant in variants:
        values = results[variant]
        ratios = [v / b for v, b in zip(values, base, strict=True)]
        print(
            f"| {variant} | {', '.join(f'{v:.2f}' for v in values)} | "
            f"{', '.join(f'{r:.2f}x' for r in ratios)} |"
        )
    print(f"\nload average {' '.join(f'{v:.2f}' for v in load_average())} at the end")


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--arms", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--warmup", type=float, default=2.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", type=int, default=1700, help="datagram bytes (about RM75-6F's)")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--role", choices=("sender",), help=argparse.SUPPRESS)
    parser.add_argument("--ports", type=parse_int_list, help=argparse.SUPPRESS)
    parser.add_argument("--fds", type=parse_int_list, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "sender":
        send(args.ports, args.fds, args.size)
        return 0
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    with tempfile.TemporaryDirectory(prefix="armada-recvmmsg-") as directory:
        if "recvmmsg" in variants:
            built = build_recvmmsg(Path(directory))
            if built is None:
                variants.remove("recvmmsg")
            else:
                RecvmmsgPort.recv_batch = built.recv_batch
        eventloop.run(run(args, variants), "auto")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())

"""What open consoles cost the fleet service's event loop (the alarm path), this tree beside
a baseline tree, in one run.

The alarm path runs on the fleet service's loop: a sample handed over by Zenoh waits there
for whatever else the loop is doing, and for the GIL while another thread holds it. This
script measures that wait directly, without the rest of the stack (simulator, gateway,
router) whose share of two loaded cores blurs it in ``fleet_latency.py --console N``:

    this process (one per variant and client count, its tree's modules first)
        the console (fleet/console/) on 127.0.0.1, fed a synthetic fleet of --arms arms
        (their summaries and active alarms, link and thermal samples at 1 Hz per arm),
        a change (a delivered transition) --rate times a second, as an alarming fleet;
        a probe: a thread that wakes every 2 ms and schedules a callback with
        ``call_soon_threadsafe``, as a Zenoh thread hands a sample over, and the time from
        its due time until the callback runs on the loop (the probe thread's wait for the
        GIL, then the loop's queue: what a sample waits before the alarm engine sees it)
    benchmarks/console_clients.py --clients N (another process): per client, one event
        stream and a page fetch on every change notice and every 10 s, as a page does

**Loop delay** is that time, due to run, of every probe while the clients are open
(--seconds), after a warm-up. ``--clients 0,10`` measures without and with; ``--baseline-src
DIR`` (a checkout of the code before a change, e.g. ``git archive main | tar -x -C DIR``)
runs every case in DIR's tree too, alternating with this one, ``--rounds`` times::

    .venv/bin/python benchmarks/console_loop.py --arms 50 --clients 0,10 \\
        --baseline-src /tmp/base --rounds 2

Not a test: it prints one line per case and a Markdown table (``--markdown FILE``). The
clients run on the same machine (a wall screen's browser would not): their CPU is printed.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import jinja2
import psutil
from harness import streaming_link

PROBE_PERIOD_S = 0.002
WARMUP_S = 3.0


def percentile(ordered: list[float], q: float) -> float:
    if not ordered:
        return float("nan")
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


# --- one case (a child process, its tree's modules first) ----------------------------------


async def one_case(arms: int, clients: int, seconds: float, rate: float) -> dict[str, Any]:
    # (imported here: from the tree under test, the working directory)
    from armada.contract import payloads
    from fleet.config import parse_fleet_config
    from fleet.console import Console, Sources
    from fleet.journal import Journal

    renders = [0]
    render = jinja2.Template.render

    def counted(self: jinja2.Template, *args: Any, **kwargs: Any) -> str:
        renders[0] += 1  # (either tree: the baseline's console counts no renders itself)
        return render(self, *args, **kwargs)

    jinja2.Template.render = counted  # type: ignore[method-assign]
    now = time.time()
    summaries = [
        payloads.ArmSummary(
            arm=f"a{i}",
            online=True,
            status="idle",
            push_state="streaming",
            active_alarms=1 if i % 5 == 0 else 0,
            hottest_joint=2,
            hottest_c=40.0 + i % 30,
            last_seen=now,
        )
        for i in range(1, arms + 1)
    ]
    active = [
        payloads.AlarmEvent(
            id=f"x{i:015d}",
            arm=f"a{i}",
            kind="arm_error",
            state="raised",
            severity="critical" if i % 10 == 0 else "warning",
            code=0x100D,
            hex="0x100D",
            text="collision detected",
            raised_at=now - 60,
            fleet="bench",
            detail={"source": "arm"},
        )
        for i in range(1, arms + 1)
        if i % 5 == 0
    ]

    async def refuse(*_: Any) -> Any:
        raise ValueError("read-only benchmark")

    async def no_joints(_arm: str) -> None:
        return None

    fields = {f.name for f in dataclasses.fields(Sources)}
    commands = (
        {"command": refuse} if "command" in fields else {"ack": refuse, "forget": refuse}
    )  # (a tree from before the typed ack/forget)
    sources = Sources(
        fleet_id="bench",
        key_prefix="",
        arms=lambda: list(summaries),
        active=lambda: list(active),
        joints=no_joints,
        **commands,
    )
    workdir = Path(tempfile.mkdtemp(prefix="armada-console-loop-"))
    journal = Journal.open(workdir / "journal.sqlite3")
    raw = {
        "journal": {"path": str(workdir / "journal.sqlite3")},
        "console": {"enabled": True, "listen": "127.0.0.1:0", "max_clients": 64},
    }
    console = Console(
        parse_fleet_config(raw, "<bench>").console, journal_path=journal.path, sources=sources
    )
    await console.start()
    loop = asyncio.get_running_loop()
    delays: list[float] = []
    measuring = False
    stop = threading.Event()

    def probed(due: float) -> None:
        if measuring:
            delays.append(time.perf_counter() - due)

    def prober() -> None:  # as a Zenoh thread hands a sample over, at fixed times
        due = time.perf_counter()
        while not stop.is_set():
            due += PROBE_PERIOD_S
            time.sleep(max(0.0, due - time.perf_counter()))  # (the GIL is free meanwhile)
            loop.call_soon_threadsafe(probed, due)  # needs the GIL: its wait is counted
            due = max(due, time.perf_counter() - PROBE_PERIOD_S)  # late: no catching up

    async def feed() -> None:  # an alarming fleet: a transition every 1/rate s, samples 1 Hz
        count = 0
        while True:
            await asyncio.sleep(1.0 / rate)
            count += 1
            console.transition(active[count % len(active)])
            for summary in summaries[count % 10 :: 10]:  # each arm once a second
                stamp = time.time()
                link = streaming_link(payloads, summary.arm, stamp, count)
                console.sample("link", link)
                thermal = payloads.Thermal(
                    arm=summary.arm, ts=stamp, seq=count, temperature_c=[40.0] * 6
                )
                console.sample("thermal", thermal)

    thread = threading.Thread(target=prober, daemon=True)
    thread.start()
    feeding = asyncio.create_task(feed())
    script = Path(__file__).with_name("console_clients.py")
    command = [sys.executable, str(script), console.url.rstrip("/"), "--clients", str(clients)]
    child = None
    if clients:
        child = await asyncio.create_subprocess_exec(
            *command, "--seconds", str(WARMUP_S + seconds + 5), stdout=subprocess.PIPE
        )
    await asyncio.sleep(WARMUP_S)
    me = psutil.Process()
    them = psutil.Process(child.pid) if child is not None else None
    cpu_before = me.cpu_times()
    them_before = them.cpu_times() if them is not None else None
    started = time.perf_counter()
    measuring = True
    renders_before = renders[0]
    await asyncio.sleep(seconds)
    measuring = False
    rendered = renders[0] - renders_before
    elapsed = time.perf_counter() - started
    cpu_after = me.cpu_times()
    them_after = them.cpu_times() if them is not None else None
    stop.set()
    feeding.cancel()
    printed = ""
    if child is not None:
        out, _ = await child.communicate()
        printed = out.decode().strip()
    await console.close()
    journal.close()
    ordered = sorted(delays)

    def used(after: Any, before: Any) -> float:
        seconds: float = after.user + after.system - before.user - before.system
        return seconds / elapsed * 100

    return {
        "clients": clients,
        "probes": len(ordered),
        "p50_ms": percentile(ordered, 0.5) * 1e3,
        "p99_ms": percentile(ordered, 0.99) * 1e3,
        "p999_ms": percentile(ordered, 0.999) * 1e3,
        "max_ms": ordered[-1] * 1e3 if ordered else float("nan"),
        "over_5ms": sum(1 for d in ordered if d > 0.005),
        "cpu_pct": used(cpu_after, cpu_before),
        "clients_cpu_pct": used(them_after, them_before) if them_after else 0.0,
        "renders": rendered,
        "clients_said": printed,
    }


# --- the run: variants x client counts, alternated ------------------------------------------


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--arms", type=int, default=50)
    parser.add_argument("--clients", default="0,10", help="client counts, e.g. 0,10")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured, per case")
    parser.add_argument("--rate", type=float, default=10.0, help="changes per second")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--baseline-src", type=Path, metavar="DIR")
    parser.add_argument("--markdown", type=Path, metavar="FILE")
    parser.add_argument("--json", type=Path, metavar="FILE")
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    counts = [int(c) for c in args.clients.split(",") if c.strip()]
    if args.one:  # a child: this tree's modules are the working directory's
        sys.path.insert(0, os.getcwd())
        result = asyncio.run(one_case(args.arms, counts[0], args.seconds, args.rate))
        print(json.dumps(result), flush=True)
        return 0
    here = Path(__file__).resolve().parents[1]
    variants = [("this tree", here)]
    if args.baseline_src is not None:
        base = args.baseline_src.resolve()
        if not (base / "fleet" / "console" / "app.py").is_file():
            parser.error(f"--baseline-src {base}: not a source tree with fleet/console/")
        variants.insert(0, ("baseline", base))
    results: list[dict[str, Any]] = []
    for round_ in range(1, args.rounds + 1):
        for clients in counts:
            for name, tree in variants:
                load = " ".join(f"{x:.2f}" for x in os.getloadavg())
                command = [
                    sys.executable,
                    str(Path(__file__).resolve()),
                    "--one",
                    "--arms", str(args.arms),
                    "--clients", str(clients),
                    "--seconds", str(args.seconds),
                    "--rate", str(args.rate),
                ]  # fmt: skip
                done = subprocess.run(
                    command, cwd=tree, stdout=subprocess.PIPE, text=True, check=True
                )
                result = json.loads(done.stdout.strip().splitlines()[-1])
                result.update(variant=name, round=round_, load=load)
                results.append(result)
                print(
                    f"round {round_} {name:9s} clients {clients:2d}: loop delay p50 "
                    f"{result['p50_ms']:.2f} p99 {result['p99_ms']:.2f} p99.9 "
                    f"{result['p999_ms']:.2f} max {result['max_ms']:.1f} ms, "
                    f"{result['over_5ms']} of {result['probes']} over 5 ms; CPU "
                    f"{result['cpu_pct']:.1f}% (clients {result['clients_cpu_pct']:.1f}%); "
                    f"renders {result['renders']} (measured window); load {load}",
                    flush=True,
                )
    table = markdown(results, args)
    print()
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    if args.json:
        args.json.write_text(json.dumps(results))
    return 0


def markdown(results: list[dict[str, Any]], args: argparse.Namespace) -> str:
    out = [
        "| tree | clients | round | loop delay p50 | p99 | p99.9 | max | over 5 ms "
        "| renders | service CPU | clients' CPU | load (1/5/15 min) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in results:
        out.append(
            f"| {r['variant']} | {r['clients']} | {r['round']} | {r['p50_ms']:.2f} ms "
            f"| {r['p99_ms']:.2f} ms | {r['p999_ms']:.2f} ms | {r['max_ms']:.1f} ms "
            f"| {r['over_5ms']} of {r['probes']} | {r['renders']} | {r['cpu_pct']:.1f} % "
            f"| {r['clients_cpu_pct']:.1f} % | {r['load']} |"
        )
    medians = []
    for name in dict.fromkeys(r["variant"] for r in results):
        for clients in dict.fromkeys(r["clients"] for r in results):
            mine = [r for r in results if r["variant"] == name and r["clients"] == clients]
            if mine:
                p99 = statistics.median(r["p99_ms"] for r in mine)
                medians.append(f"{name}, {clients} clients: p99 {p99:.2f} ms")
    out.append(
        f"\n{args.arms} arms, {args.rate:g} changes/s, {args.seconds:g} s measured per case "
        f"after {WARMUP_S:g} s; probe every {PROBE_PERIOD_S * 1e3:g} ms; baseline: "
        f"{args.baseline_src or 'none'}; median of rounds: " + "; ".join(medians)
    )
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.exit(main())

"""docs/reliability.md from the JSON results of faults.py, input.py and soak.py.

    .venv/bin/python benchmarks/reliability/report.py            # results/ -> docs/reliability.md
    .venv/bin/python benchmarks/reliability/report.py --check    # exit 1 if the page is stale

One row per scenario, in the issue's order: the test (CI test and the command that reruns
it at full size), what was done, the figure, the verdict; then the machine and, per row,
every check the scenario made. Nothing in the page is typed by hand: edit the scenarios
or rerun them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
RESULTS = HERE / "results"
PAGE = REPO / "docs" / "reliability.md"

#: Every row the issue asks for, in its order, and how to produce it when it is missing.
ROWS: list[tuple[str, str, str]] = [
    (
        "controller_reboot",
        "Controller reboot, ten times in a row",
        "faults.py --only controller_reboot",
    ),
    (
        "push_takeover",
        "Push taken over by another tool",
        "faults.py --only push_takeover",
    ),
    (
        "tcp_cut_udp_continues",
        "TCP link cut while UDP continues",
        "faults.py --only tcp_cut_udp_continues",
    ),
    (
        "udp_lost_tcp_stays",
        "UDP lost while TCP stays",
        "faults.py --only udp_lost_tcp_stays",
    ),
    (
        "hostile_controllers",
        "A controller that resets, never replies, or replies garbage",
        "faults.py --only hostile_controllers",
    ),
    (
        "datagram_loss_20",
        "20% datagram loss reads 20% +- 2",
        "faults.py --only datagram_loss_20",
    ),
    (
        "router_sigkill",
        "Zenoh router SIGKILLed for 10 s",
        "faults.py --only router_sigkill",
    ),
    (
        "blocked_subscriber",
        "A subscriber that blocks in its callback",
        "faults.py --only blocked_subscriber",
    ),
    (
        "fleet_sigkill",
        "Fleet service SIGKILLed mid-alarm, twenty times",
        "faults.py --only fleet_sigkill",
    ),
    (
        "alertmanager_outage",
        "Alertmanager down for 30 s",
        "faults.py --only alertmanager_outage",
    ),
    (
        "journal_full_or_read_only",
        "Disk full or a read-only journal directory",
        "faults.py --only journal_full_or_read_only",
    ),
    (
        "mutated_datagrams",
        "100,000 property-based mutated datagrams",
        "input.py --only mutated_datagrams",
    ),
    (
        "bad_datagram_flood",
        "A flood of 50,000 bad datagrams on one arm",
        "input.py --only bad_datagram_flood",
    ),
    (
        "spoofed_sources",
        "Spoofed sources",
        "input.py --only spoofed_sources",
    ),
    (
        "oversized_tcp_lines",
        "Oversized or endless TCP reply lines",
        "input.py --only oversized_tcp_lines",
    ),
    (
        "malformed_configs",
        "Malformed configs of every kind",
        "input.py --only malformed_configs",
    ),
    (
        "metrics_storm",
        "200 concurrent scrapes and 200 half-open connections",
        "input.py --only metrics_storm",
    ),
    (
        "soak",
        "Soak, CI length (60 s)",
        "soak.py --duration 60",
    ),
    (
        "soak_1h",
        "Soak, one hour",
        "soak.py --duration 3600",
    ),
]
#: Machine fields that describe the machine (the load is per run).
MACHINE_KEYS = ("cpu", "cores", "memory_gb", "kernel", "python", "zenoh", "sqlite")


def load(folder: Path) -> dict[str, dict[str, Any]]:
    found = {}
    for path in sorted(folder.glob("*.json")):
        body = json.loads(path.read_text())
        found[body["name"]] = body
    return found


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _machine(body: dict[str, Any]) -> str:
    m = body.get("machine", {})
    return (
        f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores, {m.get('memory_gb', '?')} GB, "
        f"Linux {m.get('kernel', '?')}, Python {m.get('python', '?')}, eclipse-zenoh "
        f"{m.get('zenoh', '?')}, SQLite {m.get('sqlite', '?')}"
    )


def _order(results: dict[str, dict[str, Any]]) -> list[tuple[str, str, str]]:
    """The issue's rows, each followed by further results of its scenario (other sizes)."""
    rows: list[tuple[str, str, str]] = []
    known = {name for name, _, _ in ROWS}
    for name, title, rerun in ROWS:
        rows.append((name, title, rerun))
        extra = sorted(n for n in results if n.startswith(name + "_") and n not in known)
        rows.extend(
            (n, f"{title} ({n.removeprefix(name + '_')})", results[n].get("rerun", ""))
            for n in extra
        )
    return rows


def render(results: dict[str, dict[str, Any]]) -> str:
    out = [
        "# Reliability: faults, bad input and long runs, through the running system",
        "",
        "Generated by `benchmarks/reliability/report.py` from the JSON results in",
        "`benchmarks/reliability/results/` (written by `faults.py`, `input.py` and `soak.py`",
        "there); do not edit by hand. Every row drives real processes on 127.0.0.1 (`armada",
        "sim` with its control channel, `armada gateway`, `armada router`, `armada fleet`,",
        "Debian's `prometheus-alertmanager`). Each scenario is a function of",
        "`testbed/reliability/`; its CI test (`tests/system/test_reliability_*.py`) runs it",
        "at a smaller size and fails when a check fails; the script reruns it at full size.",
        "A verdict is `pass` when every check held; a target the issue sets (e.g. under 1 s)",
        "is reported beside it, not required.",
        "",
    ]
    machines = sorted({_machine(b) for b in results.values()})
    if len(machines) == 1:
        out += [f"Machine: {machines[0]}.", ""]
    else:
        out += ["Machines:", "", *(f"- {m}" for m in machines), ""]
    out += [
        "| test | what was done | figure | verdict |",
        "|---|---|---|---|",
    ]
    for name, title, rerun in _order(results):
        body = results.get(name)
        if body is None:
            command = f"`.venv/bin/python benchmarks/reliability/{rerun}`"
            out.append(f"| **{title}**<br>rerun: {command} | not run | | not run |")
            continue
        test = body.get("test", "").split("::")[-1]
        when = (
            f"{body.get('started', '')[:16].replace('T', ' ')}, {body.get('duration_s', 0):.0f} s"
        )
        load = body.get("machine", {}).get("load_1m")
        rerun_cell = _cell(body.get("rerun", ""))
        out.append(
            f"| **{_cell(title)}**<br>CI: `{_cell(test)}`<br>rerun: `{rerun_cell}`"
            f"<br>ran {_cell(when)}, load {load} | {_cell(body.get('what', ''))} | "
            f"{_cell(body.get('figure', ''))} | {_cell(body.get('verdict', ''))} |"
        )
    out += ["", "## What each row checked", ""]
    for name, title, _ in _order(results):
        body = results.get(name)
        if body is None:
            continue
        out += [f"### {title} (`{name}`)", ""]
        out += [
            f"- {'ok' if c['ok'] else '**FAILED**'}: {_cell(c['text'])}" for c in body["checks"]
        ]
        out += [
            f"- target {'met' if t['ok'] else '**missed**'}: {_cell(t['text'])}"
            for t in body.get("targets", [])
        ]
        out += [f"- note: {_cell(n)}" for n in body.get("notes", [])]
        if len(machines) > 1:
            out.append(f"- machine: {_machine(body)}")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--page", type=Path, default=PAGE)
    parser.add_argument("--check", action="store_true", help="exit 1 if the page is not current")
    args = parser.parse_args()
    text = render(load(args.results))
    if args.check:
        current = args.page.read_text() if args.page.exists() else ""
        if current != text:
            print(f"{args.page} is not what report.py makes of {args.results}", file=sys.stderr)
            return 1
        return 0
    args.page.write_text(text)
    print(f"wrote {args.page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

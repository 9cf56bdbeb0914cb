"""``armada sim``: arguments; the runtime is imported by ``run``.

armada sim --arms 3 --base-port 8080 --model RM75-6F --sections lift,hand --print
"""

from __future__ import annotations

import argparse

from simulator.spec import (
    DEFAULT_DOF,
    DEFAULT_FIRMWARE,
    DEFAULT_FORCE,
    DOFS,
    FAMILY_DOF,
    FIRMWARES,
    FORCE_TYPES,
    SECTIONS,
    SUFFIX_FORCE,
)


def _positive(text: str) -> int:
    value = _integer(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def _integer(text: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def _port(text: str) -> int:
    value = _integer(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, not {value}")
    return value


def _arm_option(text: str) -> tuple[str, str]:
    """``MODEL`` or ``MODEL:FIRMWARE`` (e.g. ``RM65-B:legacy``)."""
    model, _, firmware = text.partition(":")
    firmware = firmware or DEFAULT_FIRMWARE
    if not model:
        raise argparse.ArgumentTypeError(f"expected MODEL[:FIRMWARE], got {text!r}")
    if firmware not in FIRMWARES:
        raise argparse.ArgumentTypeError(
            f"firmware must be {' or '.join(map(repr, FIRMWARES))}, got {firmware!r} in {text!r}"
        )
    return model, firmware


def _sections(text: str) -> frozenset[str]:
    names = {part.strip().lower() for part in text.split(",") if part.strip()}
    if names == {"all"}:
        return frozenset(SECTIONS)
    if names == {"none"}:
        return frozenset()
    unknown = names - set(SECTIONS)
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown section(s) {', '.join(sorted(unknown))}; choose from "
            f"{', '.join(SECTIONS)}, 'all' or 'none'"
        )
    return frozenset(names)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = (
        "Controller i answers TCP JSON commands on HOST:BASE_PORT+i and pushes nothing "
        'until a set_realtime_push names a target (ip "" = the connected client). '
        "Faults: --scenario file or the control channel, e.g. "
        '{"arm":0,"fault":"arm_err","code":4109} -> {"ok":true}.'
    )
    parser.add_argument(
        "--arms",
        type=_positive,
        default=1,
        metavar="N",
        help="number of simulated controllers (default: %(default)s)",
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the TCP command ports listen on (default: %(default)s)",
    )
    parser.add_argument(
        "--base-port",
        type=_port,
        default=8080,
        metavar="P",
        help="TCP port of arm 0; arm i uses P+i; 0 = an ephemeral port each (default: %(default)s)",
    )
    parser.add_argument(
        "--model",
        metavar="MODEL",
        help="product model, e.g. RM65-B, RM75-ZF, GEN72-6F: the family gives the DOF ("
        + ", ".join(f"{family} {dof}" for family, dof in FAMILY_DOF.items())
        + "), the suffix the force sensor ("
        + ", ".join(f"-{suffix} {force}" for suffix, force in SUFFIX_FORCE.items())
        + ") (default: from --dof/--force)",
    )
    parser.add_argument(
        "--arm",
        dest="arm_models",
        action="append",
        type=_arm_option,
        metavar="MODEL[:FIRMWARE]",
        help=f"one arm of this model (and firmware, default {DEFAULT_FIRMWARE}); repeat for a "
        "mixed fleet, e.g. --arm RM75-6F --arm RM65-B:legacy (replaces --arms/--model/--firmware)",
    )
    parser.add_argument(
        "--dof",
        type=int,
        choices=DOFS,
        help=f"number of joints; must agree with --model (default: {DEFAULT_DOF})",
    )
    parser.add_argument(
        "--force",
        choices=FORCE_TYPES,
        help=f"force sensor; must agree with --model (default: {DEFAULT_FORCE})",
    )
    parser.add_argument(
        "--firmware",
        choices=FIRMWARES,
        default=DEFAULT_FIRMWARE,
        help='datagram format: current ("err":[codes], rm_plus_*; what the '
        "official SDK needs) or legacy (arm_err/sys_err) (default: %(default)s)",
    )
    parser.add_argument(
        "--sections",
        type=_sections,
        default=frozenset(),
        metavar="LIST",
        help="optional devices the arms have, comma-separated from "
        f"{','.join(SECTIONS)}, or 'all' / 'none'; each is pushed only when "
        "custom enables it (default: none)",
    )
    parser.add_argument(
        "--static", action="store_true", help="constant signals (the home pose), no motion"
    )
    parser.add_argument(
        "--phases",
        type=_positive,
        default=1,
        metavar="P",
        help="spread the arms' pushes over P evenly spaced slots of the 5 ms cycle (arm i "
        "in slot i mod P), as independent controllers are; 1 = all at once, a burst of every "
        "arm's datagram each cycle (default: %(default)s, at most 50)",
    )
    parser.add_argument(
        "--scenario",
        metavar="FILE",
        help="TOML file of timed faults: [[event]] at = 2.0, arm = 0 or "
        '"all", fault = "arm_err", code = 0x100D',
    )
    parser.add_argument(
        "--control-port",
        type=_port,
        metavar="PORT",
        help="serve the control channel (JSON lines) on 127.0.0.1:PORT (default: off)",
    )
    parser.add_argument(
        "--allow-remote-push",
        action="store_true",
        help="accept set_realtime_push to non-loopback addresses (default: loopback only)",
    )
    parser.add_argument(
        "--print",
        dest="print_status",
        action="store_true",
        help="print one line per arm per second: push target, datagrams "
        "sent, status, active faults",
    )
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds (default: run until interrupted)",
    )


def run(args: argparse.Namespace) -> int:
    from simulator.app import run_cli  # noqa: PLC0415 - the runtime loads only when run

    return run_cli(args)

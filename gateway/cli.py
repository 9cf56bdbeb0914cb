"""``armada gateway``: arguments; the runtime is imported by ``run``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

EXIT_CONFIG = 2
#: The options a worker gets from its supervisor, never from a user (gateway.worker).
WORKER_OPTIONS = ("--worker", "--control-fd")
#: Options of the supervisor not passed on to its workers (everything else is).
_NOT_FORWARDED = frozenset({"help", "config", "check", "worker", "control_fd"})

_logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="gateway configuration (TOML)"
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="validate the configuration, print a summary and exit (0 valid, 2 invalid)",
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help="log at DEBUG and dump each arm's last refused datagrams once a second",
    )
    # [gateway] workers > 1: how the supervisor starts each worker (gateway.supervisor)
    parser.add_argument(WORKER_OPTIONS[0], type=int, metavar="INDEX", help=argparse.SUPPRESS)
    parser.add_argument(WORKER_OPTIONS[1], type=int, metavar="FD", help=argparse.SUPPRESS)


def worker_command(args: argparse.Namespace, index: int, control_fd: int) -> list[str]:
    """The command line of worker ``index``: this one's options (``--debug``, ...) and
    ``--log-level``, with the worker's own two."""
    command = [sys.executable, "-m", "armada.tools.cli"]
    if getattr(args, "log_level", None):
        command += ["--log-level", str(args.log_level)]
    command += ["gateway", "--config", str(Path(args.config).absolute())]
    probe = argparse.ArgumentParser(add_help=False)
    add_arguments(probe)
    for action in probe._actions:  # every option, so that a new one is forwarded too
        value = getattr(args, action.dest, None)
        if action.dest in _NOT_FORWARDED or value is None or value == action.default:
            continue
        if isinstance(action, argparse._StoreTrueAction):
            command.append(action.option_strings[0])
        else:
            command += [action.option_strings[0], str(value)]
    command += [WORKER_OPTIONS[0], str(index), WORKER_OPTIONS[1], str(control_fd)]
    return command


def run(args: argparse.Namespace) -> int:
    from armada.runtime.config import read_toml  # noqa: PLC0415
    from armada.runtime.zclient import ServiceClientOptions  # noqa: PLC0415
    from gateway.config import parse_config  # noqa: PLC0415
    from gateway.errors import ConfigError  # noqa: PLC0415

    if args.debug:
        logging.getLogger().setLevel(logging.DEBUG)
    if args.control_fd is not None:  # a worker: its config comes from the supervisor
        from gateway.worker import run_worker  # noqa: PLC0415

        return run_worker(args.worker or 0, args.control_fd, debug=args.debug)
    try:
        options = ServiceClientOptions.of(args)  # over the file's [zenoh]: they win
        data = options.over(read_toml(args.config, ConfigError))
        config = parse_config(data, source=options.source(args.config), base_dir=args.config.parent)
        if config.gateway.workers > 1:
            from gateway.supervisor import check_workers_zenoh  # noqa: PLC0415

            check_workers_zenoh(config, source=str(args.config))
    except ConfigError as exc:
        print(f"armada gateway: invalid configuration\n{exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.check:
        arms = ", ".join(f"{a.id} ({a.host}:{a.port}, udp {a.udp_port})" for a in config.arms)
        workers = config.gateway.workers
        split = f"; {workers} workers" if workers > 1 else ""
        print(f"{args.config}: valid; gateway {config.gateway.id}{split}; arms: {arms}")
        return 0
    if config.gateway.workers > 1:
        from gateway.supervisor import run_supervisor  # noqa: PLC0415

        return run_supervisor(config, lambda index, fd: worker_command(args, index, fd))
    from gateway.runner import run_until_signalled  # noqa: PLC0415

    return run_until_signalled(config, debug=args.debug)

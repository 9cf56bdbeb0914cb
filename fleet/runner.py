"""Running the fleet service as a process: signals and exit codes."""

from __future__ import annotations

import asyncio
import logging
import signal

from fleet.config import FleetConfig
from fleet.errors import FleetError
from fleet.service import FleetService

_logger = logging.getLogger(__name__)

EXIT_FAILED = 1


def run_until_signalled(config: FleetConfig) -> int:
    """Run until SIGINT or SIGTERM; 0 on a clean stop, 1 when the service failed."""
    try:
        asyncio.run(_main(config))
    except FleetError as exc:
        _logger.error("%s", exc)
        return EXIT_FAILED
    return 0


async def _main(config: FleetConfig) -> None:
    service = FleetService(config)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, service.stop)
    await service.run()

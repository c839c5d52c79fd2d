"""`asv-router`: a Zenoh router for vessels on several hosts (zenohd is not on PyPI)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys

from autopilot.bus import ZENOH_PORT_BASE, run_router
from vehicle_sim.base.cli_common import run_main


def parser() -> argparse.ArgumentParser:
    """asv-router's options."""
    p = argparse.ArgumentParser(prog="asv-router", description="Zenoh router for the fleet bus.")
    p.add_argument(
        "--listen",
        action="append",
        help=f"endpoint (default tcp/127.0.0.1:{ZENOH_PORT_BASE - 1})",
    )
    return p


def _main(argv: list[str] | None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    listen = tuple(args.listen or [f"tcp/127.0.0.1:{ZENOH_PORT_BASE - 1}"])
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # as Ctrl-C: the session closes
    with contextlib.suppress(KeyboardInterrupt):
        run_router(listen, lambda: print(f"READY {' '.join(listen)}", flush=True))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("asv-router", lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())

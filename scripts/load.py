"""Run a command on a loaded machine: one busy loop per core, started before the command
and stopped after it, whatever its outcome.

    python scripts/load.py -- python -m pytest -q
    python scripts/load.py --loops 2 -- asv-sitl --scenario paper-line --realtime --duration 300

Prints the command's wall time and exits with its exit code. The busy loops are child
processes of this script (ordinary priority, no affinity), killed by their process ids.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import subprocess
import sys
import time


def _spin() -> None:
    """A busy loop: pure CPU, no I/O, until killed."""
    x = 0
    while True:
        x = (x + 1) & 0xFFFF


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--loops", type=int, default=os.cpu_count() or 1, help="busy loops (default: one per core)"
    )
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("no command given (put it after --)")
    loops = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(args.loops)]
    for p in loops:
        p.start()
    print(f"load: {args.loops} busy loop(s), pids {[p.pid for p in loops]}", file=sys.stderr)
    started = time.monotonic()
    try:
        code = subprocess.call(command)
    except KeyboardInterrupt:
        code = 130
    finally:
        for p in loops:
            p.kill()
            p.join()
    print(
        f"load: {' '.join(command)}: exit {code}, {time.monotonic() - started:.1f} s wall",
        file=sys.stderr,
    )
    return code


if __name__ == "__main__":
    sys.exit(main())

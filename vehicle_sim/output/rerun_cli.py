"""The `rerun` command-line tool (it comes with rerun-sdk), used without importing rerun:
the SITL launcher merges the recordings of its processes with it, a standalone simulator
compacts its own.

Several processes record one run under one recording id, each into its own file with
its own entity paths (the simulator the plant, the ground station the followers'
telemetry); `merge_recordings` joins them with `rerun rrd optimize` into one file, its
chunks compacted (a real-time simulator writes a chunk per entity every wall second).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

RRD_NAME = "formation.rrd"  # in every run directory
MERGE_TIMEOUT_S = 300.0


def rerun_executable() -> str | None:
    """The `rerun` CLI of this installation (next to the Python executable), else on PATH."""
    return shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")


@dataclass(frozen=True)
class MergeResult:
    """Whether `out` was written, and a line saying what happened to the parts."""

    ok: bool
    text: str


def _rrd(exe: str, args: Sequence[str], timeout_s: float) -> tuple[int, str]:
    """(exit code, last stderr line) of `rerun rrd ARGS`, run in its own process group
    (the `rerun` wrapper starts the real binary as a child: the group ends with it, on a
    timeout or a Ctrl-C here too)."""
    proc = subprocess.Popen(
        [exe, "rrd", *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except BaseException as exc:  # a timeout, or Ctrl-C: not reaped yet, so its group is ours
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        if isinstance(exc, subprocess.TimeoutExpired):
            return -1, f"rerun rrd {args[0]} did not finish in {timeout_s:g} s"
        raise
    lines = [line for line in err.splitlines() if line.strip()]
    return proc.returncode, lines[-1] if lines else f"exit code {proc.returncode}"


def merge_recordings(
    parts: Sequence[Path], out: Path, timeout_s: float = MERGE_TIMEOUT_S
) -> MergeResult:
    """Merge those of `parts` that exist into `out`, compacted (`rerun rrd optimize
    --continue-on-error`: merged, with its chunks compacted; written next to it, then
    renamed: `out` is never half written). `out` may be one of the parts (`[out]`: the
    file compacted in place, as `asv-sim` does with its own).

    Parts that pass `rerun rrd verify` are deleted once `out` verifies. A part that does
    not (its writer was killed: no footer) is merged as far as it can be read, and every
    part is kept. If the merge fails, `out` is not written and the parts are kept.
    """
    existing = [p for p in parts if p.is_file() and p.stat().st_size > 0]
    if not existing:
        return MergeResult(False, "no recording was written")
    exe = rerun_executable()
    if exe is None:
        return MergeResult(False, "no `rerun` executable found (it comes with rerun-sdk)")
    broken = [p for p in existing if _rrd(exe, ["verify", str(p)], timeout_s)[0] != 0]
    tmp = out.with_name(f"{out.stem}.merging{out.suffix}")
    names = ", ".join(p.name for p in existing)
    try:
        code, last = _rrd(
            exe, ["optimize", "--continue-on-error", *map(str, existing), "-o", str(tmp)], timeout_s
        )
        if code == 0 and _rrd(exe, ["verify", str(tmp)], timeout_s)[0] != 0:
            code, last = 1, f"the merged file {tmp.name} does not verify"
    except BaseException:  # Ctrl-C: no half-written file left beside `out`
        tmp.unlink(missing_ok=True)
        raise
    if code != 0:
        tmp.unlink(missing_ok=True)
        return MergeResult(False, f"rerun rrd optimize failed ({last}): {names} kept")
    tmp.replace(out)
    merged = "compacted" if existing == [out] else f"merged from {names}"
    if bad := ", ".join(p.name for p in broken if p != out):  # `out` itself is replaced
        return MergeResult(True, f"{out.name}: {merged}; {bad} incomplete (writer killed?), kept")
    for p in existing:
        if p != out:
            p.unlink()
    return MergeResult(True, f"{out.name}: {merged}")

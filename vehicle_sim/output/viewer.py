"""The Rerun viewer as a process: started on 127.0.0.1 when a run asks for one
(`--spawn`), found when it already listens. Runs the `rerun` executable without
importing rerun (the recording itself is `vehicle_sim.output.recording`)."""

from __future__ import annotations

import socket
import subprocess
import time

from vehicle_sim.base.errors import ConfigError
from vehicle_sim.output.rerun_cli import rerun_executable

VIEWER_HOST = "127.0.0.1"


def listening(port: int) -> bool:
    """True if something accepts TCP connections on 127.0.0.1:port."""
    try:
        with socket.create_connection((VIEWER_HOST, port), timeout=0.2):
            return True
    except OSError:
        return False


def viewer_command(port: int) -> list[str]:
    """The command that starts a Rerun viewer serving gRPC on 127.0.0.1:port only
    (`rerun` binds 0.0.0.0 by default, and so does `rr.spawn`)."""
    exe = rerun_executable()
    if exe is None:
        raise ConfigError("--spawn: no `rerun` executable found (it comes with rerun-sdk)")
    return [exe, "--bind", VIEWER_HOST, "--port", str(port), "--expect-data-soon"]


def ensure_viewer(port: int, timeout_s: float) -> subprocess.Popen[bytes] | None:
    """The viewer listening on 127.0.0.1:port: None if one already was, else the one
    started here (detached), once it listens (a ConfigError after timeout_s)."""
    if listening(port):
        return None
    proc = subprocess.Popen(
        viewer_command(port),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # detached: the viewer stays open after the run
    )
    deadline = time.monotonic() + timeout_s
    while not listening(port):
        if proc.poll() is not None:
            raise ConfigError(f"--spawn: the Rerun viewer exited with code {proc.returncode}")
        if time.monotonic() > deadline:
            raise ConfigError(
                f"--spawn: no Rerun viewer listening on {VIEWER_HOST}:{port} after {timeout_s:g} s"
            )
        time.sleep(0.05)
    return proc

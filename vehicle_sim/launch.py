"""`asv-sitl`: start the simulator and one autopilot process per vessel, run, and
shut everything down (end of run or Ctrl-C: no orphan process, no port left bound).

Every child is `python -m <module>` of this installation, so the launcher needs
nothing on PATH. Its run directory gets each process's log, the simulator's
trajectories.csv and sim_status.json, and the metrics.json of `asv-run` plus
`real_time_factor`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from tqdm import tqdm

from autopilot.bus import ZENOH_PORT_BASE
from autopilot.link import GCS_ADDRESS, GCS_PORT_BASE
from vehicle_sim.cli_common import (
    add_scenario_options,
    output_dir,
    port_number,
    positive_float,
    run_main,
    scenario_from_args,
)
from vehicle_sim.errors import ConfigError
from vehicle_sim.run_output import fleet_metrics, read_trajectories_csv, write_metrics_json
from vehicle_sim.scenario import (
    Scenario,
)
from vehicle_sim.sitl_protocol import SIM_PORT_BASE

READY_TIMEOUT_S = 30.0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="asv-sitl",
        description="Run a formation as a SITL stack: simulator + an autopilot per vessel.",
    )
    add_scenario_options(p)
    p.add_argument("--out", type=Path, default=None, help="run directory (runs/sitl-<scenario>)")
    p.add_argument("--realtime", action="store_true", help="real-time clock instead of lockstep")
    p.add_argument("--speed", type=positive_float, default=1.0, help="real-time speed-up (1)")
    p.add_argument("--sim-port-base", type=port_number, default=SIM_PORT_BASE)
    p.add_argument("--zenoh-port-base", type=port_number, default=ZENOH_PORT_BASE)
    p.add_argument(
        "--zenoh-router",
        metavar="ENDPOINT",
        help="start asv-router on ENDPOINT (e.g. tcp/127.0.0.1:7446) and connect every "
        "autopilot only to it, as clients",
    )
    p.add_argument(
        "--gcs-port",
        type=port_number,
        default=GCS_ADDRESS[1],
        help=f"UDP port of the ground station on 127.0.0.1 ({GCS_ADDRESS[1]})",
    )
    p.add_argument(
        "--gcs-port-base",
        type=port_number,
        default=GCS_PORT_BASE,
        help=f"vessel i's ground-station link on 127.0.0.1:gcs-port-base + i ({GCS_PORT_BASE})",
    )
    p.add_argument(
        "--gcs",
        action="store_true",
        help="the ground station's live table and prompt in this terminal (default: it runs "
        "headless, recording DIR/gcs.tlog); quitting it ends the run",
    )
    p.add_argument("--autopilot-timeout", type=positive_float, default=1.0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--spawn", action="store_true", help="open a Rerun viewer (127.0.0.1) showing the run live"
    )
    return p


class Stack:
    """The child processes of one run; `stop()` ends them all."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.children: list[tuple[str, subprocess.Popen[str]]] = []
        self.lines: dict[str, list[str]] = {}  # stdout lines of the piped children
        self.events: dict[str, threading.Event] = {}
        self._logs: list[IO[str]] = []

    def start(
        self,
        name: str,
        module: str,
        args: Sequence[str],
        pipe_stdout: bool = False,
        terminal: bool = False,
    ) -> subprocess.Popen[str]:
        """Start `python -m module args`, stderr to NAME.log; stdout there too, or piped
        (pipe_stdout), or with `terminal` stdin and stdout left on this terminal."""
        log = open(self.out / f"{name}.log", "w", encoding="utf-8")  # noqa: SIM115
        self._logs.append(log)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            stdout=None if terminal else subprocess.PIPE if pipe_stdout else log,
            stderr=log,
            stdin=None if terminal else subprocess.DEVNULL,
            text=True,
            env=env,
        )
        self.children.append((name, proc))
        return proc

    def failed(self) -> tuple[str, str] | None:
        """(name, last log line) of a child that already exited with an error."""
        for name, proc in self.children:
            code = proc.poll()
            if code not in (None, 0):
                lines = (self.out / f"{name}.log").read_text(encoding="utf-8").strip().splitlines()
                return name, lines[-1] if lines else f"exit code {code}"
        return None

    def stop(self, grace_s: float = 5.0) -> None:
        for _, proc in self.children:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for _, proc in self.children:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for log in self._logs:
            log.close()


def _read_lines(stream: IO[str], lines: list[str], event: threading.Event) -> None:
    for line in stream:
        lines.append(line.strip())
        event.set()
    event.set()


def _wait_ready(stack: Stack, name: str, proc: subprocess.Popen[str]) -> None:
    """Follow proc's stdout lines (into stack.lines[name]) until it says READY."""
    lines: list[str] = []
    event = threading.Event()
    assert proc.stdout is not None
    threading.Thread(target=_read_lines, args=(proc.stdout, lines, event), daemon=True).start()
    stack.lines[name], stack.events[name] = lines, event
    deadline = time.monotonic() + READY_TIMEOUT_S
    while not any(line.startswith("READY") for line in lines):
        if (failure := stack.failed()) or proc.poll() is not None:
            who, line = failure or (name, "exited")
            raise ConfigError(f"{who} failed to start: {line}")
        if time.monotonic() > deadline:
            raise ConfigError(f"{name} did not become ready in {READY_TIMEOUT_S:g} s")
        event.wait(0.1)
        event.clear()


def _start_gcs(
    args: argparse.Namespace, scenario: Scenario, out: Path, stack: Stack
) -> subprocess.Popen[str]:
    """The ground station, listening before any vessel exists: it records DIR/gcs.tlog and
    arms every vessel in its boot mode once all are seen; headless unless --gcs."""
    gcs_args = [
        "--listen",
        f"127.0.0.1:{args.gcs_port}",
        "--tlog",
        str(out / "gcs.tlog"),
        "--start",
        "--expect",
        str(len(scenario.vessels)),
    ]
    if args.gcs:
        return stack.start("gcs", "gcs.cli", gcs_args, terminal=True)
    gcs = stack.start("gcs", "gcs.cli", [*gcs_args, "--headless"], pipe_stdout=True)
    _wait_ready(stack, "gcs", gcs)
    return gcs


def _main(argv: list[str] | None) -> int:
    args = parser().parse_args(argv)
    scenario = scenario_from_args(args)
    out = output_dir(args.out or Path("runs") / f"sitl-{scenario.name}").resolve()
    common = ["--scenario", args.scenario, "--dt", str(args.dt)]
    stack = Stack(out)
    try:
        return _run(args, scenario, out, common, stack)
    finally:
        stack.stop()


def _run(
    args: argparse.Namespace, scenario: Scenario, out: Path, common: list[str], stack: Stack
) -> int:
    gcs = _start_gcs(args, scenario, out, stack)
    clock = ["--realtime", "--speed", str(args.speed)] if args.realtime else []
    sim = stack.start(
        "sim",
        "vehicle_sim.sim_cli",
        [
            *common,
            "--duration",
            str(args.duration),
            "--port-base",
            str(args.sim_port_base),
            "--autopilot-timeout",
            str(args.autopilot_timeout),
            "--out",
            str(out),
            *clock,
            *(["--spawn"] if args.spawn else []),
        ],
        pipe_stdout=True,
    )
    _wait_ready(stack, "sim", sim)
    zenoh: list[str] = ["--zenoh-port-base", str(args.zenoh_port_base)]
    if args.zenoh_router:
        router = stack.start(
            "router", "autopilot.router_cli", ["--listen", args.zenoh_router], pipe_stdout=True
        )
        _wait_ready(stack, "router", router)
        zenoh = [
            "--zenoh-mode",
            "client",
            "--zenoh-listen",
            "none",
            "--zenoh-connect",
            args.zenoh_router,
        ]
    controller = ["--controller", args.controller] if args.controller else []
    rt = ["--realtime"] if args.realtime else []
    for v in scenario.vessels:
        stack.start(
            f"autopilot-{v.id}",
            "autopilot.cli",
            [
                *common,
                "--id",
                str(v.id),
                "--gains",
                args.gains,
                "--sim-port-base",
                str(args.sim_port_base),
                "--gcs-port-base",
                str(args.gcs_port_base),
                "--gcs-address",
                f"127.0.0.1:{args.gcs_port}",
                "--armed-at-start",
                *zenoh,
                *controller,
                *rt,
            ],
        )
    steps = round(args.duration / args.dt) + 1
    bar = tqdm(
        total=steps,
        unit="step",
        disable=args.quiet or args.gcs,  # the terminal is the ground station's
        desc=f"sitl {scenario.name}",
        file=sys.stderr,
    )
    shown = 0
    while sim.poll() is None:
        if failure := stack.failed():
            bar.close()
            raise ConfigError(f"{failure[0]} failed: {failure[1]}")
        if args.gcs and gcs.poll() is not None:
            raise KeyboardInterrupt  # the user quit the ground station: the run ends as on Ctrl-C
        stack.events["sim"].wait(0.2)
        stack.events["sim"].clear()
        progress = [line for line in stack.lines["sim"][-5:] if line.startswith("PROGRESS")]
        if progress:
            k = int(progress[-1].split()[1])
            bar.update(k - shown)
            shown = k
    bar.close()
    if sim.returncode != 0:
        raise ConfigError(f"simulator failed: {stack.failed() or sim.returncode}")
    stack.stop()
    t, ids, states, tau = read_trajectories_csv(out / "trajectories.csv")
    status = json.loads((out / "sim_status.json").read_text(encoding="utf-8"))
    metrics = fleet_metrics(scenario, t, ids, states, tau)
    header = {
        "scenario": scenario.name,
        "gains": args.gains,
        "duration_s": args.duration,
        "dt_s": args.dt,
        "wall_s": status["wall_s"],
        "real_time_factor": status["real_time_factor"],
        "lockstep": not args.realtime,
    }
    write_metrics_json(out / "metrics.json", header, metrics)
    print(
        f"{scenario.name} (SITL, {'real time' if args.realtime else 'lockstep'}): "
        f"{t[-1]:.0f} s simulated at {status['real_time_factor']:.1f}x real time -> {out}"
    )
    for m in metrics:
        print(f"  F{m.id} -> L{m.leader}: steady position error {m.steady_pos_err_rms_m:.3f} m RMS")
    print(f"  logs: {', '.join(sorted(p.name for p in out.glob('*.log')))}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("asv-sitl", lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())

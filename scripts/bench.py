#!/usr/bin/env python3
"""Benchmarks of the in-process runner and the SITL stack (plain Python: nothing here is
asserted in tests). Prints a table and writes bench.json.

    python scripts/bench.py            # the full set
    python scripts/bench.py --quick    # a reduced set, under a minute

Measures, side by side in one run: `paper-line` in-process (100 s at dt 0.01) wall time,
its speed-up over a per-vessel loop of the same closed loop (checked to give the same
states), in-process formations of 5, 50 and 500 vessels, a plain UDP round trip between
two Python processes (the floor of a lockstep exchange),
and the lockstep SITL real-time factor for formations of 5, 10 and 20 vessels, with the
wall time from a state leaving the simulator to the vessel's controls arriving.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from autopilot.fleet import FleetControl
from autopilot.gains import FormationGains, gains_by_name
from vehicle_sim.dynamics import Dynamics
from vehicle_sim.inprocess import run
from vehicle_sim.scenario import Scenario, load_scenario, parse_scenario


def vee_formation_toml(vessels: int) -> str:
    """Leader 1 on a line at 0.3 m/s and a V of followers: follower k follows k − 2
    (the first two follow the leader) at 2 m, ±45°: a tree of depth (vessels − 1) / 2."""
    lines = [
        f'name = "vee-{vessels}"',
        "[[vessels]]",
        "id = 1",
        "north_m = 0.0",
        "east_m = 0.0",
        'path = { kind = "line", speed_m_s = 0.3 }',
    ]
    for k in range(2, vessels + 1):
        side = 1 if k % 2 == 0 else -1
        leader = 1 if k <= 3 else k - 2
        depth = (k - 2) // 2 + 1
        lines += [
            "[[vessels]]",
            f"id = {k}",
            f"north_m = {-1.5 * depth:.1f}",
            f"east_m = {-side * 1.5 * depth:.1f}",
            f"leader = {leader}",
            "range_m = 2.0",
            f"bearing_deg = {side * 45.0:.1f}",
        ]
    return "\n".join(lines) + "\n"


def bench_in_process(duration_s: float) -> dict[str, float]:
    scenario = load_scenario("paper-line")
    gains = gains_by_name("default")
    run(scenario, gains, 1.0, 0.01)  # compile the kernels outside the timing
    start = time.perf_counter()
    run(scenario, gains, duration_s, 0.01)
    wall = time.perf_counter() - start
    return {"paper_line_wall_s": wall, "paper_line_duration_s": duration_s}


def per_vessel_loop_run(scenario: Scenario, gains: FormationGains, duration_s: float, dt_s: float):
    """The baseline: the same closed loop written as a loop over vessels, one controller
    and one integrator call per vessel per step (same kernels, so same trajectories)."""
    controls = [FleetControl(scenario, (v,), gains) for v in scenario.vessels]
    dynamics = Dynamics(scenario.model, scenario.perturbations)
    leader_row = [
        scenario.index[v.leader] if v.leader is not None else -1 for v in scenario.vessels
    ]
    x = scenario.initial_states()
    previous = x
    states = []
    for k in range(round(duration_s / dt_s) + 1):
        states.append(x)
        nxt = np.empty_like(x)
        for i, control in enumerate(controls):
            leader_ne = previous[[leader_row[i]], :2] if leader_row[i] >= 0 else np.zeros((0, 2))
            tau = control.step(x[i : i + 1], leader_ne, dt_s).tau
            nxt[i] = dynamics.rk4_step(k * dt_s, x[i : i + 1], tau, dt_s)[0]
        previous, x = x, nxt
    return np.array(states)


def bench_baseline(duration_s: float) -> dict[str, float]:
    scenario = load_scenario("paper-line")
    gains = gains_by_name("default")
    start = time.perf_counter()
    record = run(scenario, gains, duration_s, 0.01)
    vectorised = time.perf_counter() - start
    start = time.perf_counter()
    states = per_vessel_loop_run(scenario, gains, duration_s, 0.01)
    looped = time.perf_counter() - start
    diff = float(np.max(np.abs(states - record.states)))
    return {
        "baseline_speedup": looped / vectorised,
        "baseline_wall_s": looped,
        "baseline_max_state_difference": diff,
    }


def bench_fleet(vessels: int, duration_s: float) -> dict[str, float]:
    """In-process run of a V of `vessels` vessels: wall s, real-time factor, µs per vessel-step."""
    scenario = parse_scenario(vee_formation_toml(vessels), source=f"vee-{vessels}")
    gains = gains_by_name("default")
    run(scenario, gains, 0.1, 0.01)
    start = time.perf_counter()
    run(scenario, gains, duration_s, 0.01)
    wall = time.perf_counter() - start
    steps = round(duration_s / 0.01) + 1
    return {
        "wall_s": wall,
        "rtf": duration_s / wall,
        "us_per_vessel_step": 1e6 * wall / (steps * vessels),
    }


def bench_udp_floor(round_trips: int) -> float:
    """Median µs of a 64-byte UDP round trip between two Python processes on 127.0.0.1."""
    echo = subprocess.Popen(
        [sys.executable, "-c", _ECHO], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True
    )
    assert echo.stdout is not None
    port = int(echo.stdout.readline())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2.0)
    samples = []
    try:
        for _ in range(round_trips):
            start = time.perf_counter()
            sock.sendto(b"x" * 64, ("127.0.0.1", port))
            sock.recv(128)
            samples.append(1e6 * (time.perf_counter() - start))
    finally:
        sock.sendto(b"", ("127.0.0.1", port))
        echo.wait(5)
        sock.close()
    return float(np.median(samples))


_ECHO = """
import socket
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while True:
    data, addr = s.recvfrom(128)
    if not data:
        break
    s.sendto(data, addr)
"""


def bench_sitl(vessels: int, duration_s: float, port_base: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"vee-{vessels}.toml"
        path.write_text(vee_formation_toml(vessels), encoding="utf-8")
        out = Path(tmp) / "run"
        cmd = [
            sys.executable,
            "-m",
            "vehicle_sim.launch",
            "--scenario",
            str(path),
            "--duration",
            str(duration_s),
            "--out",
            str(out),
            "--quiet",
            "--sim-port-base",
            str(port_base),
            "--zenoh-port-base",
            str(port_base + 100),
        ]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=900)
        return json.loads((out / "sim_status.json").read_text(encoding="utf-8"))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="reduced set, under a minute")
    p.add_argument("--out", type=Path, default=Path("bench.json"))
    args = p.parse_args()
    results: dict[str, object] = {"quick": args.quick}
    print("in-process paper-line ...", file=sys.stderr)
    results.update(bench_in_process(20.0 if args.quick else 100.0))
    print("per-vessel loop baseline ...", file=sys.stderr)
    results.update(bench_baseline(10.0 if args.quick else 30.0))
    fleets = {5: 20.0, 50: 10.0} if args.quick else {5: 100.0, 50: 100.0, 500: 100.0}
    in_rtf, per_step = {}, {}
    for n, duration in fleets.items():
        print(f"in-process, {n} vessels, {duration:g} s ...", file=sys.stderr)
        r = bench_fleet(n, duration)
        in_rtf[str(n)], per_step[str(n)] = r["rtf"], r["us_per_vessel_step"]
    results["in_process_rtf"] = in_rtf
    results["us_per_vessel_step"] = per_step
    results["udp_floor_us_p50"] = bench_udp_floor(500 if args.quick else 2000)
    # simulated seconds per fleet size (bigger fleets run slower: keep the wall time bounded)
    plan = {5: 5.0} if args.quick else {5: 30.0, 10: 15.0, 20: 10.0}
    rtf: dict[str, float] = {}
    latency: dict[str, dict[str, float]] = {}
    for k, (n, duration) in enumerate(plan.items()):
        print(f"SITL lockstep, {n} vessels, {duration:g} s ...", file=sys.stderr)
        status = bench_sitl(n, duration, 24560 + 200 * k)
        rtf[str(n)] = float(status["real_time_factor"])
        latency[str(n)] = {
            "p50": status["step_latency_us_p50"],
            "p99": status["step_latency_us_p99"],
        }
    results["sitl_rtf"] = rtf
    results["sitl_duration_s"] = {str(n): d for n, d in plan.items()}
    results["step_latency_us"] = latency
    args.out.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print(f"{'measure':40s} value")
    print(
        f"{'paper-line in-process wall (s)':40s} {results['paper_line_wall_s']:.2f}"
        f"  (for {results['paper_line_duration_s']:g} s simulated)"
    )
    print(
        f"{'per-vessel loop baseline speed-up':40s} {results['baseline_speedup']:.1f}x"
        f"  (max state difference {results['baseline_max_state_difference']:.1e})"
    )
    for n in in_rtf:
        print(
            f"{'in-process, ' + n + ' vessels':40s} {in_rtf[n]:.1f}x real time,"
            f" {per_step[n]:.2f} µs per vessel-step"
        )
    print(f"{'plain UDP round trip, p50 (µs)':40s} {results['udp_floor_us_p50']:.0f}")
    for n, value in rtf.items():
        lat = latency[n]
        print(
            f"{'SITL lockstep real-time factor, ' + n + ' vessels':40s} {value:.1f}x"
            f"  (state-to-controls latency p50 {lat['p50']:.0f} µs, p99 {lat['p99']:.0f} µs)"
        )
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Benchmarks of the in-process runner and the SITL stack (plain Python: nothing here is
asserted in tests). Prints a table and writes bench.json.

    python scripts/bench.py            # the full set
    python scripts/bench.py --quick    # a reduced set, under a minute

Measures, side by side in one run: `paper-line` in-process (100 s at dt 0.01) wall time,
and the lockstep SITL real-time factor for formations of 5, 10 and 20 vessels, with the
wall time from a state leaving the simulator to the vessel's controls arriving.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from autopilot.gains import gains_by_name
from vehicle_sim.inprocess import run
from vehicle_sim.scenario import load_scenario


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

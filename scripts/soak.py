"""Soak test: fly the SITL formation for a number of simulated minutes through a mix
of faults, then print what happened.

    python scripts/soak.py --minutes 10 --out runs/soak

Faults: loss, duplication, reordering and delay on the simulator links and on the
Zenoh measurements (seeded), and, spread over the run, a follower killed and
restarted, the leader paused (its measurements go stale: the followers' failsafe),
a follower paused. The summary: faults injected, packets rejected, failsafes entered
and left, controller resets, the final formation error per follower, and whether every
process ended cleanly. Exit code 0 if the run completed with every process ending
cleanly, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from vehicle_sim.base.cli_common import positive_float
from vehicle_sim.plant.scenario import load_scenario
from vehicle_sim.wire.sitl_protocol import SIM_PORT_BASE

# What asv-autopilot's last log line says (see autopilot/cli.py)
FINAL = re.compile(
    r"down after (?P<steps>\d+) steps: (?P<resets>\d+) resets, (?P<failsafes>\d+) failsafes, "
    r"(?P<stale>\d+) stale measurements, (?P<repeated>\d+) repeated and (?P<late>\d+) late"
)


def fault_plan(scenario_name: str, duration_s: float) -> list[str]:
    """asv-sitl options: the process faults spread over the run."""
    sc = load_scenario(scenario_name)
    leader = next(v.id for v in sc.vessels if not v.is_follower)
    followers = [v.id for v in sc.followers]
    plan = []
    for k, at in enumerate(np.arange(0.1, 0.9, 0.2) * duration_s):
        kind = k % 3
        if kind == 0:
            plan += ["--kill", f"{followers[k % len(followers)]}@{at:.0f}+2"]
        elif kind == 1:
            plan += ["--pause", f"{leader}@{at:.0f}+1.5"]
        else:
            plan += ["--pause", f"{followers[(k + 1) % len(followers)]}@{at:.0f}+1.5"]
    return plan


def summarise(out: Path) -> tuple[dict[str, object], bool]:
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    status = json.loads((out / "sim_status.json").read_text(encoding="utf-8"))
    injected = (status.get("faults") or {}).get("injected") or {}
    totals: dict[str, int] = {}
    for directions in injected.values():
        for counts in directions.values():
            for what, n in counts.items():
                totals[what] = totals.get(what, 0) + n
    rejected = {vid: sum(link["rejected"].values()) for vid, link in status["links"].items()}
    autopilots: dict[str, dict[str, int]] = {}
    clean = True
    for log in sorted(out.glob("autopilot-*.log")):
        text = log.read_text(encoding="utf-8")
        final = FINAL.search(text)
        if final is None:  # the first process of a vessel killed by the plan has no last line
            vessel = log.stem.split("-")[1]
            killed = "-restart" not in log.stem and any(
                f"vessel {vessel}'s autopilot killed" in p for p in metrics["faults"]["processes"]
            )
            autopilots[log.stem] = {"ended": "killed (fault)" if killed else "NO CLEAN EXIT"}
            clean = clean and killed
            continue
        autopilots[log.stem] = {k: int(v) for k, v in final.groupdict().items()} | {
            "failsafes_left": text.count("FAILSAFE -> FORMATION"),
        }
    summary = {
        "simulated_s": status["steps"] * metrics["dt_s"],
        "steps": f"{status['steps']} of {status['planned_steps']}",
        "real_time_factor": round(status["real_time_factor"], 2),
        "process_faults": metrics["faults"]["processes"],
        "link_faults_injected": totals,
        "states_resent": status.get("resent_states"),
        "simulator_link_rejected": rejected,
        "autopilot_timeouts": status["autopilot_timeouts"],
        "autopilots": autopilots,
        "final_steady_error_m": {
            str(f["id"]): round(f["steady_pos_err_rms_m"], 3) for f in metrics["followers"]
        },
    }
    return summary, clean and status["steps"] == status["planned_steps"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=positive_float, default=5.0, help="simulated minutes (5)")
    p.add_argument("--scenario", default="paper-line")
    p.add_argument("--out", type=Path, default=Path("runs/soak"))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--link-faults", default="loss=0.05,duplicate=0.01,reorder=0.01,delay_ms=1")
    p.add_argument("--zenoh-faults", default="loss=0.02,duplicate=0.01,reorder=0.01")
    p.add_argument("--port-base", type=int, default=SIM_PORT_BASE + 20000)
    args = p.parse_args()
    duration = 60.0 * args.minutes
    base = args.port_base
    cmd = [
        sys.executable,
        "-m",
        "vehicle_sim.sitl.launch",
        "--scenario",
        args.scenario,
        "--duration",
        str(duration),
        "--out",
        str(args.out),
        "--sim-port-base",
        str(base),
        "--zenoh-port-base",
        str(base + 100),
        "--gcs-port-base",
        str(base + 200),
        "--gcs-port",
        str(base + 300),
        "--link-faults",
        args.link_faults,
        "--zenoh-faults",
        args.zenoh_faults,
        "--fault-seed",
        str(args.seed),
        *fault_plan(args.scenario, duration),
    ]
    print("running:", " ".join(cmd[2:]), file=sys.stderr)
    code = subprocess.run(cmd, check=False).returncode
    if code != 0:
        print(f"asv-sitl exited with {code}; logs in {args.out}", file=sys.stderr)
        return 1
    summary, ok = summarise(args.out)
    (args.out / "soak.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    for key, value in summary.items():
        print(f"{key:26s} {value}")
    print(f"{'verdict':26s} {'OK' if ok else 'FAILED'} (written {args.out / 'soak.json'})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

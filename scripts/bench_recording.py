#!/usr/bin/env python3
"""What recording formation.rrd costs (plain Python: nothing here is asserted in tests).
Prints a table and writes bench_recording.json.

    python scripts/bench_recording.py                  # in-process, asv-run and SITL
    python scripts/bench_recording.py --sitl-duration 0   # without the SITL stack

Side by side in one run, `paper-line` (5 vessels, 100 s at dt 0.01 s):

- in-process: the closed loop (`vehicle_sim.runs.inprocess.run`) with and without the
  recorder (`asv-run`'s calls: log_plant + log_followers of the whole run, close),
  repeated and interleaved, medians; and log_plant in 1-s chunks as the SITL
  simulator calls it; the size of each .rrd;
- `asv-run --no-figures` as a process, with and without `--no-rrd` (imports, numba
  cache, CSV and metrics included), and the time to import vehicle_sim.output.recording (that
  is rerun) in a fresh process, paid by every asv-run and asv-sim, --no-rrd or not;
- the SITL stack (`asv-sitl`, lockstep): the simulator's wall time inside the recorder
  (every log_plant call ends with a flush, so rerun's encoding and writing happen
  inside it and the lockstep waits for them), against its wall time;
- a real-time SITL recording, as its two writers leave it (the simulator's plant in a
  chunk per entity per 1 s, the ground station's telemetry at 10 Hz of simulated time
  sent every 1 s) merged as it is (`rerun rrd merge`) and as `asv-sitl` merges it
  (`merge_recordings`: `rerun rrd optimize`), side by side: MB per simulated minute and
  chunks; the compacted size must stay within `MB_PER_MINUTE_BOUND` (exit code 1 if not).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from autopilot.gains import gains_by_name
from vehicle_sim.output.recording import FormationRecorder
from vehicle_sim.output.rerun_cli import RRD_NAME, merge_recordings, rerun_executable
from vehicle_sim.plant.scenario import Scenario, load_scenario
from vehicle_sim.runs.inprocess import RunRecord, run
from vehicle_sim.runs.run_cli import log_run

SCENARIO = "paper-line"
DT_S = 0.01
MB_PER_MINUTE_BOUND = 4.0  # the compacted SITL formation.rrd, 5 vessels
TELEMETRY_PERIOD_S = 0.1  # the followers' NAMED_VALUE_FLOATs, simulated time


def record_whole(scenario: Scenario, record: RunRecord, path: Path) -> float:
    """asv-run's recording of a finished run; the recorder's wall time (init included)."""
    start = time.perf_counter()
    with FormationRecorder(path, scenario, str(uuid.uuid4())) as recorder:
        log_run(recorder, record)
    return time.perf_counter() - start


def record_chunked(
    scenario: Scenario, record: RunRecord, path: Path, recording_id: str | None = None
) -> float:
    """The SITL simulator's recording: log_plant every 1 s of simulated time."""
    every = round(1.0 / DT_S)
    start = time.perf_counter()
    with FormationRecorder(path, scenario, recording_id or str(uuid.uuid4())) as recorder:
        for a in range(0, len(record.t_s), every):
            b = a + every
            recorder.log_plant(record.t_s[a:b], record.states[a:b], record.tau[a:b])
    return time.perf_counter() - start


def bench_in_process(duration_s: float, repeats: int, tmp: Path) -> dict[str, float]:
    scenario = load_scenario(SCENARIO)
    gains = gains_by_name("default")
    record = run(scenario, gains, 1.0, DT_S)  # compile the kernels outside the timing
    record_whole(scenario, record, tmp / "warm.rrd")  # rerun's lazy imports too
    runs, whole, chunked = [], [], []
    for _ in range(repeats):
        start = time.perf_counter()
        record = run(scenario, gains, duration_s, DT_S)
        runs.append(time.perf_counter() - start)
        whole.append(record_whole(scenario, record, tmp / "whole.rrd"))
        chunked.append(record_chunked(scenario, record, tmp / "chunked.rrd"))
    run_s, whole_s, chunked_s = (float(np.median(v)) for v in (runs, whole, chunked))
    return {
        "run_wall_s": run_s,
        "recording_wall_s": whole_s,
        "recording_overhead_pct_of_run": 100 * whole_s / run_s,
        "rrd_mb": (tmp / "whole.rrd").stat().st_size / 1e6,
        "chunked_recording_wall_s": chunked_s,
        "chunked_rrd_mb": (tmp / "chunked.rrd").stat().st_size / 1e6,
    }


_IMPORT_RECORDING = """
import time
import vehicle_sim.base.errors, vehicle_sim.plant.los, vehicle_sim.plant.model
import vehicle_sim.plant.scenario
start = time.perf_counter()
import vehicle_sim.output.recording
print(time.perf_counter() - start)
"""


def _asv_run(duration_s: float, out: Path, *extra: str) -> float:
    cmd = [sys.executable, "-m", "vehicle_sim.runs.run_cli", "--scenario", SCENARIO]
    cmd += ["--duration", str(duration_s), "--out", str(out), "--no-figures", "--quiet", *extra]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=600)
    return time.perf_counter() - start


def _chunks(path: Path) -> int:
    """The file's chunk count (`rerun rrd stats`: num_chunks)."""
    exe = rerun_executable()
    assert exe is not None, "no rerun CLI"
    out = subprocess.run(
        [exe, "rrd", "stats", str(path)], capture_output=True, text=True, check=True, timeout=300
    )
    line = out.stdout.split("num_chunks = ", 1)[1].splitlines()[0]
    return int("".join(c for c in line if c.isdigit()))  # "5 378": thousands set apart


def bench_compaction(duration_s: float, tmp: Path) -> dict[str, float]:
    """A real-time SITL run's two parts, merged without and with compaction."""
    scenario = load_scenario(SCENARIO)
    record = run(scenario, gains_by_name("default"), duration_s, DT_S)
    sim, gcs, rid = tmp / "rt-sim.rrd", tmp / "rt-gcs.rrd", str(uuid.uuid4())
    record_chunked(scenario, record, sim, rid)
    every, per_s = round(TELEMETRY_PERIOD_S / DT_S), round(1.0 / DT_S)
    e = record.s - record.s_d
    with FormationRecorder(gcs, scenario, rid, primary=False) as recorder:
        for a in range(0, len(record.t_s), per_s):  # the ground station's 1-s flushes
            rows = slice(a, a + per_s, every)
            for j, fid in enumerate(record.follower_ids):
                recorder.log_follower(
                    int(fid),
                    record.t_s[rows],
                    s=record.s[rows, j],
                    s_d=record.s_d[rows, j],
                    nn_output=record.nn_output[rows, j],
                    s_e=e[rows, j],
                    varrho_hat=record.varrho_hat[rows, j],
                )
            recorder.flush()
    exe = rerun_executable()
    assert exe is not None, "no rerun CLI"
    plain, compacted = tmp / "rt-merged.rrd", tmp / "rt-compacted.rrd"
    subprocess.run([exe, "rrd", "merge", str(sim), str(gcs), "-o", str(plain)], check=True)
    result = merge_recordings([sim, gcs], compacted)  # asv-sitl's: the parts go
    assert result.ok, result.text
    minutes = duration_s / 60
    return {
        "realtime_merged_mb_per_min": plain.stat().st_size / 1e6 / minutes,
        "realtime_merged_chunks": _chunks(plain),
        "realtime_compacted_mb_per_min": compacted.stat().st_size / 1e6 / minutes,
        "realtime_compacted_chunks": _chunks(compacted),
    }


def bench_asv_run(duration_s: float, repeats: int, tmp: Path) -> dict[str, float]:
    _asv_run(duration_s, tmp / "warm")  # numba cache, page cache
    with_rrd, without = [], []
    for _ in range(repeats):
        with_rrd.append(_asv_run(duration_s, tmp / "with"))
        without.append(_asv_run(duration_s, tmp / "without", "--no-rrd"))
    w, wo = float(np.median(with_rrd)), float(np.median(without))
    imports = []
    for _ in range(repeats):  # its other imports first: what is left is rerun's
        out = subprocess.run(
            [sys.executable, "-c", _IMPORT_RECORDING], capture_output=True, text=True, check=True
        )
        imports.append(float(out.stdout))
    return {
        "asv_run_wall_s": w,
        "asv_run_no_rrd_wall_s": wo,
        "asv_run_overhead_pct": 100 * (w - wo) / wo,
        "asv_run_rrd_mb": (tmp / "with" / RRD_NAME).stat().st_size / 1e6,
        "recording_import_s": float(np.median(imports)),
    }


def bench_sitl(duration_s: float, port_base: int, tmp: Path) -> dict[str, float]:
    out = tmp / "sitl"
    cmd = [sys.executable, "-m", "vehicle_sim.sitl.launch", "--scenario", SCENARIO]
    cmd += ["--duration", str(duration_s), "--out", str(out), "--quiet"]
    cmd += ["--sim-port-base", str(port_base), "--zenoh-port-base", str(port_base + 100)]
    cmd += ["--gcs-port", str(port_base + 200), "--gcs-port-base", str(port_base + 210)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=1800)
    status = json.loads((out / "sim_status.json").read_text(encoding="utf-8"))
    recording_s, wall_s = float(status["recording_s"]), float(status["wall_s"])
    return {
        "sitl_duration_s": duration_s,
        "sitl_wall_s": wall_s,
        "sitl_real_time_factor": float(status["real_time_factor"]),
        "sitl_recording_s": recording_s,
        "sitl_recording_overhead_pct": 100 * recording_s / wall_s,
        "sitl_rrd_mb": (out / RRD_NAME).stat().st_size / 1e6,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=100.0, help="simulated s (100)")
    p.add_argument("--repeats", type=int, default=5, help="in-process and asv-run repeats (5)")
    p.add_argument(
        "--sitl-duration", type=float, default=30.0, help="simulated s of SITL, 0: skip (30)"
    )
    p.add_argument("--port-base", type=int, default=25560, help="SITL ports from here (25560)")
    p.add_argument("--out", type=Path, default=Path("bench_recording.json"))
    args = p.parse_args()
    results: dict[str, object] = {"scenario": SCENARIO, "duration_s": args.duration, "dt_s": DT_S}
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        print("in-process, with and without the recorder ...", file=sys.stderr)
        results.update(bench_in_process(args.duration, args.repeats, tmp))
        print("asv-run, with and without --no-rrd ...", file=sys.stderr)
        results.update(bench_asv_run(args.duration, max(1, args.repeats // 2 + 1), tmp))
        print("a real-time SITL recording, merged and compacted ...", file=sys.stderr)
        results.update(bench_compaction(args.duration, tmp))
        if args.sitl_duration > 0:
            print(f"SITL lockstep, {args.sitl_duration:g} s ...", file=sys.stderr)
            results.update(bench_sitl(args.sitl_duration, args.port_base, tmp))
    args.out.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    r = results
    rows = [
        ("in-process run (s)", f"{r['run_wall_s']:.3f}"),
        (
            "  + recording (s, % of the run)",
            f"{r['recording_wall_s']:.3f}  ({r['recording_overhead_pct_of_run']:.0f} %)",
        ),
        ("  formation.rrd (MB)", f"{r['rrd_mb']:.1f}"),
        (
            "  log_plant in 1-s chunks (s, MB)",
            f"{r['chunked_recording_wall_s']:.3f}, {r['chunked_rrd_mb']:.1f}",
        ),
        ("asv-run --no-figures (s)", f"{r['asv_run_wall_s']:.2f}"),
        ("asv-run --no-figures --no-rrd (s)", f"{r['asv_run_no_rrd_wall_s']:.2f}"),
        ("  recording overhead (%)", f"{r['asv_run_overhead_pct']:.1f}"),
        ("  formation.rrd (MB)", f"{r['asv_run_rrd_mb']:.1f}"),
        ("import vehicle_sim.output.recording (s)", f"{r['recording_import_s']:.2f}"),
        (
            "real-time SITL .rrd merged: MB/min, chunks",
            f"{r['realtime_merged_mb_per_min']:.2f}, {r['realtime_merged_chunks']}",
        ),
        (
            "  compacted (asv-sitl): MB/min, chunks",
            f"{r['realtime_compacted_mb_per_min']:.2f}, {r['realtime_compacted_chunks']}",
        ),
    ]
    if "sitl_wall_s" in r:
        rows += [
            (
                f"SITL {r['sitl_duration_s']:g} s: simulator wall (s), RTF",
                f"{r['sitl_wall_s']:.1f}, {r['sitl_real_time_factor']:.1f}x",
            ),
            (
                "  in the recorder (s, % of wall)",
                f"{r['sitl_recording_s']:.2f}  ({r['sitl_recording_overhead_pct']:.1f} %)",
            ),
            ("  formation.rrd (MB)", f"{r['sitl_rrd_mb']:.1f}"),
        ]
    print(f"{SCENARIO}, {args.duration:g} s at dt {DT_S} s, 5 vessels")
    for label, value in rows:
        print(f"{label:42s} {value}")
    print(f"-> {args.out}")
    if r["realtime_compacted_mb_per_min"] > MB_PER_MINUTE_BOUND:
        print(
            f"compacted SITL recording {r['realtime_compacted_mb_per_min']:.2f} MB per "
            f"simulated minute: over the bound of {MB_PER_MINUTE_BOUND:g}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

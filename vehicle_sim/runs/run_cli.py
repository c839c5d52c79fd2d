"""`asv-run`: the in-process runner (plant and all controllers in one process)."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from autopilot.gains import add_gains_option, gains_by_name
from vehicle_sim.base.cli_common import (
    SlowNotice,
    non_negative_float,
    output_dir,
    positive_int,
    run_main,
)
from vehicle_sim.base.errors import ConfigError
from vehicle_sim.output.recording_options import add_recording_options, recorder_from_args
from vehicle_sim.output.rerun_cli import RRD_NAME
from vehicle_sim.output.run_output import (
    clear_stale_outputs,
    fleet_metrics,
    summary_lines,
    write_metrics_json,
    write_trajectories_csv,
)
from vehicle_sim.plant.scenario_options import add_scenario_options, scenario_from_args
from vehicle_sim.runs.inprocess import MeasurementNoise, RunRecord, run

if TYPE_CHECKING:
    from vehicle_sim.output.recording import FormationRecorder

COMPILE_NOTICE = (
    "compiling the numba kernels (once per install: about 20 s idle, a minute or more on a "
    "busy machine; later runs load them from the cache in under a second)"
)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="asv-run",
        description="Run a scenario in one process; write metrics, trajectories, figures.",
    )
    add_scenario_options(p)
    add_gains_option(p)
    p.add_argument(
        "--noise-rho-m",
        type=non_negative_float,
        default=0.0,
        help="std of Gaussian noise on the measured range ρ, m (0)",
    )
    p.add_argument(
        "--noise-lambda-deg",
        type=non_negative_float,
        default=0.0,
        help="std of Gaussian noise on the measured LOS angle λ, degrees (0)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the measurement noise and of --vary (0)"
    )
    p.add_argument(
        "--batch",
        type=positive_int,
        metavar="N",
        help="run N variants of the scenario as one vectorised batch (README, 'Batch runs')",
    )
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="NAME=LO:HI",
        help="what the runs of a batch draw: NAME=VALUE, NAME=LO:HI or NAME=LO:HI:log",
    )
    p.add_argument("--out", type=Path, default=None, help="run directory (runs/<scenario>)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_recording_options(p)
    return p


def _record(args: argparse.Namespace, record: RunRecord, out: Path) -> None:
    """out/formation.rrd and/or the live viewer (--spawn) of a finished run."""
    recorder = recorder_from_args(args, record.scenario, out)
    if recorder is None:
        return
    with recorder:
        log_run(recorder, record)


def _main(argv: list[str] | None) -> int:
    args = parser().parse_args(argv)
    scenario = scenario_from_args(args)
    gains = gains_by_name(args.gains)
    noise = MeasurementNoise(args.noise_rho_m, math.radians(args.noise_lambda_deg), args.seed)
    if args.batch is not None:
        from vehicle_sim.runs import batch  # imported only for a batch (as are figures, rerun)

        return batch.main(args, scenario, gains, noise)
    if args.vary:
        raise ConfigError("--vary needs --batch N")
    out = output_dir(args.out or Path("runs") / scenario.name)
    clear_stale_outputs(out)
    steps = round(args.duration / args.dt) + 1
    compiling = SlowNotice(COMPILE_NOTICE, after_s=3.0)  # a warm cache loads well before
    bar: tqdm | None = None
    compile_s = start = 0.0

    def progress(k: int) -> None:
        nonlocal bar, compile_s, start
        if bar is None:  # the first step compiled the kernels (or loaded them from the cache)
            compile_s = compiling.done("kernels ready")
            bar = tqdm(
                total=steps, unit="step", disable=args.quiet, desc=scenario.name, file=sys.stderr
            )
            start = time.perf_counter()
        bar.update(k - bar.n)

    record = run(scenario, gains, args.duration, args.dt, progress=progress, noise=noise)
    wall = time.perf_counter() - start
    if bar is not None:
        bar.close()
    finite = np.isfinite(record.states).all(axis=(1, 2))
    if not finite.all():  # a failed run: what came before is kept, and said
        k = int(np.argmin(finite))
        ids, t = record.vessel_ids, record.t_s
        write_trajectories_csv(
            out / "trajectories.csv", t[:k], ids, record.states[:k], record.tau[:k]
        )
        failed = f"the state became non-finite at t = {t[k]:g} s (step {k}): the run diverged"
        write_metrics_json(out / "metrics.json", {"scenario": scenario.name, "failed": failed}, [])
        print(f"asv-run: {scenario.name}: {failed}; steps before it in {out}", file=sys.stderr)
        return 1
    write_trajectories_csv(
        out / "trajectories.csv", record.t_s, record.vessel_ids, record.states, record.tau
    )
    metrics = fleet_metrics(scenario, record.t_s, record.vessel_ids, record.states, record.tau)
    header = {
        "scenario": scenario.name,
        "gains": args.gains,
        "duration_s": args.duration,
        "dt_s": args.dt,
        "wall_s": wall,
        "compile_s": compile_s,
    }
    if noise.active:
        header["measurement_noise"] = {
            "rho_std_m": args.noise_rho_m,
            "lambda_std_deg": args.noise_lambda_deg,
            "seed": args.seed,
        }
    write_metrics_json(out / "metrics.json", header, metrics)
    _record(args, record, out)
    if not args.no_figures:
        from vehicle_sim.runs import figures  # matplotlib: only when drawing

        figures.write_all(record, out)
    print(
        f"{scenario.name}: {args.duration:g} s simulated in {wall:.2f} s wall "
        f"(kernels ready in {compile_s:.2f} s) -> {out}"
    )
    print("\n".join(summary_lines(metrics)))
    if not args.no_figures:
        print(f"  figures: {out / 'fig*.png'}")
    if not args.no_rrd:
        print(f"  recording: rerun {args.rrd or out / RRD_NAME}")
    return 0


def log_run(recorder: FormationRecorder, record: RunRecord) -> None:
    """Everything a finished in-process run (asv-run) knows: the plant and the followers."""
    recorder.log_plant(record.t_s, record.states, record.tau, flush=False)
    recorder.log_followers(
        record.t_s,
        record.s,
        record.s_d,
        record.nn_output,
        record.f_true,
        s_e=record.s - record.s_d,
        varrho_hat=record.varrho_hat,
        follower_ids=record.follower_ids,
    )


def main(argv: list[str] | None = None) -> int:
    return run_main("asv-run", lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())

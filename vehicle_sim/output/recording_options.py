"""The recording options of the console scripts that record a run (asv-run, asv-sim)
and the recorder they ask for."""

from __future__ import annotations

import argparse
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

from vehicle_sim.output.rerun_cli import RRD_NAME
from vehicle_sim.plant.scenario import Scenario

if TYPE_CHECKING:
    from vehicle_sim.output.recording import FormationRecorder


def add_recording_options(p: argparse.ArgumentParser) -> None:
    """--spawn, --no-rrd, --rrd, --recording-id: the recording options of asv-run and asv-sim."""
    p.add_argument(
        "--spawn",
        action="store_true",
        help="open a Rerun viewer (gRPC on 127.0.0.1 only) and stream the run to it",
    )
    p.add_argument("--no-rrd", action="store_true", help=f"do not write {RRD_NAME}")
    p.add_argument(
        "--rrd", type=Path, default=None, metavar="PATH", help=f"the file (DIR/{RRD_NAME})"
    )
    p.add_argument(
        "--recording-id",
        default=None,
        help="Rerun recording id (a new UUID); processes recording one run share it",
    )


def rrd_path(args: argparse.Namespace, out: Path) -> Path | None:
    """The file the options of `add_recording_options` ask for: --rrd, default
    out/formation.rrd; None with --no-rrd."""
    return None if args.no_rrd else args.rrd or out / RRD_NAME


def recorder_from_args(
    args: argparse.Namespace, scenario: Scenario, out: Path
) -> FormationRecorder | None:
    """The recorder that the options of `add_recording_options` ask for, writing
    `rrd_path`; None with --no-rrd and no --spawn."""
    if args.no_rrd and not args.spawn:
        return None
    from vehicle_sim.output.recording import FormationRecorder  # rerun: only when recording

    return FormationRecorder(
        rrd_path(args, out),
        scenario,
        args.recording_id or str(uuid.uuid4()),
        spawn=args.spawn,
    )

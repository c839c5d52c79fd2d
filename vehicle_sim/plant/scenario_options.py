"""The command-line options that name a run's scenario, shared by every console script
that loads one."""

from __future__ import annotations

import argparse

from vehicle_sim.base.cli_common import positive_float
from vehicle_sim.base.errors import ConfigError
from vehicle_sim.plant.scenario import (
    ControllerKind,
    Scenario,
    controller_kind,
    load_scenario,
    shipped_scenarios,
)


def add_scenario_options(
    p: argparse.ArgumentParser, *, duration: bool = True, controller: bool = True
) -> None:
    """--scenario, --dt and (optionally) --duration and --controller: the options that
    every process of a run must agree on (the autopilots' --gains: `autopilot.gains`)."""
    p.add_argument(
        "--scenario",
        default="paper-line",
        help=f"a shipped scenario ({', '.join(shipped_scenarios())}) or a path to a TOML file",
    )
    if duration:
        p.add_argument("--duration", type=positive_float, default=100.0, help="simulated s (100)")
    p.add_argument("--dt", type=positive_float, default=0.01, help="step in s (0.01)")
    if controller:
        p.add_argument(
            "--controller",
            choices=[k.value for k in ControllerKind],
            help="override every follower's controller",
        )


# The controller's filters are integrated by explicit Euler at the step: stable for
# dt < 2γ (γ1 = 0.03 s by default: 0.06 s); the paper and every result here use 0.01 s.
MAX_DT_S = 0.05


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario named by --scenario, with --controller applied if given; --dt checked
    against MAX_DT_S and --duration."""
    if args.dt > MAX_DT_S:
        raise ConfigError(
            f"--dt {args.dt:g} s is above {MAX_DT_S:g} s (the controller's Euler steps)"
        )
    if getattr(args, "duration", None) is not None and args.dt > args.duration:
        raise ConfigError(f"--dt {args.dt:g} s is longer than --duration {args.duration:g} s")
    scenario = load_scenario(args.scenario)
    if getattr(args, "controller", None):
        scenario = scenario.with_controller(controller_kind(args.controller))
    return scenario

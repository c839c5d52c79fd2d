"""The controllers of a set of vessels of one scenario, stepped together.

The in-process runner builds one `FleetControl` for every vessel of a scenario;
an autopilot process builds one for its single vessel. Both then call `step`
with the same inputs, so the two stacks run the same maths.

Timing (the contract both stacks keep): the command for step k uses the
vessel's own state at step k and its leader's position at step k − 1 (at step 0,
step 0): a one-step measurement delay, the time the position takes to travel
from the leader to the follower.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot.formation_controller import FormationController, FormationOutput, FormationState
from autopilot.gains import FormationGains, LeaderGains
from autopilot.leader import LeaderAutopilot, LeaderOutput, LeaderState, PathGeometry
from autopilot.los import los_measurement, wrap_angle
from vehicle_sim.model import FloatArray
from vehicle_sim.scenario import ControllerKind, Scenario, VesselSpec


@dataclass(frozen=True)
class FleetStep:
    tau: FloatArray  # (N, 2) for the vessels in `FleetControl.vessels` order
    followers: FormationOutput | None
    s: FloatArray  # (F, 2) the LOS measurement used
    s_d: FloatArray  # (F, 2) the filtered command in force at this step


class FleetControl:
    """Formation controllers of the followers and autopilots of the leaders among `vessels`."""

    def __init__(
        self,
        scenario: Scenario,
        vessels: tuple[VesselSpec, ...],
        gains: FormationGains,
        leader_gains: LeaderGains | None = None,
    ) -> None:
        self.scenario = scenario
        self.vessels = vessels
        self.followers = tuple(v for v in vessels if v.is_follower)
        self.leaders = tuple(v for v in vessels if not v.is_follower)
        position = {v.id: k for k, v in enumerate(vessels)}
        self.follower_rows = np.array([position[v.id] for v in self.followers], dtype=int)
        self.leader_rows = [position[v.id] for v in self.leaders]
        self.s_c = np.array([[v.range_m, v.bearing_rad] for v in self.followers]).reshape(-1, 2)
        self.formation = FormationController(
            gains,
            scenario.limits,
            scenario.model,
            model_based=np.array(
                [v.controller is ControllerKind.MODEL_BASED for v in self.followers], dtype=bool
            ),
            observer=np.array(
                [v.controller is ControllerKind.NN_DSC_OBSERVER for v in self.followers],
                dtype=bool,
            ),
        )
        lg = leader_gains or LeaderGains()
        self.leader_autopilots = [
            LeaderAutopilot(
                PathGeometry(v.path, np.array([[v.north_m, v.east_m]]), np.array([v.yaw_rad])),
                lg,
                scenario.limits,
                scenario.model,
            )
            for v in self.leaders
            if v.path is not None
        ]
        self.formation_state: FormationState | None = None
        self.leader_states: list[LeaderState] = [a.initial_state(1) for a in self.leader_autopilots]
        self.last_leader_outputs: list[LeaderOutput] = []

    def warm_up(self, dt_s: float) -> None:
        """One throw-away step from the start poses, then reset: compiles (or loads from
        numba's cache) every kernel before the first real step, which must be fast."""
        x0 = self.scenario.initial_states()
        rows = [self.scenario.index[v.id] for v in self.vessels]
        leaders = [self.scenario.index[v.leader] for v in self.followers if v.leader is not None]
        self.step(x0[rows], x0[leaders, :2], dt_s)
        self.reset()

    def reset(self) -> None:
        """Back to a clean state: the next step initialises every filter anew."""
        self.formation_state = None
        self.leader_states = [a.initial_state(1) for a in self.leader_autopilots]

    def step(
        self,
        own: FloatArray,
        leader_ne: FloatArray,
        dt_s: float,
        s_noise: FloatArray | None = None,
    ) -> FleetStep:
        """Commands for step k from own states (N, 6) and the followers' leader positions (F, 2).

        `s_noise` (F, 2), if given, is added to the LOS measurement [ρ m, λ rad]: the
        in-process runner's measurement-noise model.
        """
        tau = np.zeros((len(self.vessels), 2))
        out: FormationOutput | None = None
        s = np.zeros((0, 2))
        s_d = np.zeros((0, 2))
        if self.followers:
            f_own = own[self.follower_rows]
            s = los_measurement(f_own[:, :2], leader_ne)  # (8)-(10)
            if s_noise is not None:
                s = s + s_noise
                s[:, 1] = wrap_angle(s[:, 1])
            psi, nu = f_own[:, 2], f_own[:, 3:]
            if self.formation_state is None:
                ids = np.array([v.id for v in self.followers])
                self.formation_state = self.formation.initial_state(psi, nu, s, self.s_c, ids)
            s_d = self.formation_state.s_d
            self.formation_state, out = self.formation.step(
                self.formation_state, psi, nu, s, self.s_c, dt_s
            )
            tau[self.follower_rows] = out.tau
        outputs = []
        for k, (row, autopilot) in enumerate(
            zip(self.leader_rows, self.leader_autopilots, strict=True)
        ):
            x = own[row : row + 1]
            self.leader_states[k], lo = autopilot.step(
                self.leader_states[k], x[:, :2], x[:, 2], x[:, 3:], dt_s
            )
            tau[row] = lo.tau[0]
            outputs.append(lo)
        self.last_leader_outputs = outputs
        return FleetStep(tau=tau, followers=out, s=s, s_d=s_d)

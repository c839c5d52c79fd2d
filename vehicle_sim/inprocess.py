"""The fast in-process runner: plant and every vessel's controller in one loop.

It keeps the timing contract of `autopilot.fleet` (own state at step k, leader
position at step k − 1), so its trajectories are those of the SITL stack in
lockstep up to the float32 fields of the MAVLink messages. Optionally it adds
seeded Gaussian noise to the LOS measurement [ρ, λ] fed to the controllers (the
SITL stack has no measurement noise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from autopilot.fleet import FleetControl
from autopilot.gains import FormationGains, LeaderGains
from vehicle_sim.dynamics import STATE_DIM, Dynamics, generalised_force
from vehicle_sim.errors import ConfigError
from vehicle_sim.metrics import position_errors
from vehicle_sim.model import FloatArray, reduce_to_surge_yaw, surge_yaw_inertia
from vehicle_sim.scenario import Scenario


@dataclass(frozen=True)
class MeasurementNoise:
    """Zero-mean Gaussian noise on the measured s = [ρ, λ] of (10), fresh at every step."""

    rho_std_m: float = 0.0
    lambda_std_rad: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for value in (self.rho_std_m, self.lambda_std_rad):
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"measurement noise std must be finite and >= 0, got {value}")

    @property
    def active(self) -> bool:
        return self.rho_std_m > 0 or self.lambda_std_rad > 0


@dataclass(frozen=True)
class RunRecord:
    """Everything a run produced, one row per step k = 0..K−1 (t_k = k·dt)."""

    scenario: Scenario
    dt_s: float
    t_s: FloatArray  # (K,)
    vessel_ids: FloatArray  # (N,)
    states: FloatArray  # (K, N, 6) [x, y, ψ, u, v, r] at t_k
    tau: FloatArray  # (K, N, 2) applied on [t_k, t_k+1)
    follower_ids: FloatArray  # (F,)
    leader_rows: FloatArray  # (F,) row in `vessel_ids` of each follower's leader
    s: FloatArray  # (K, F, 2) measured [ρ, λ]
    s_d: FloatArray  # (K, F, 2) filtered command [ρ_d, λ_d]
    s_c: FloatArray  # (F, 2) command [ρ_c, λ_c]
    nn_output: FloatArray  # (K, F, 2) Ŵᵀσ(V̂ᵀξ)
    delta_hat: FloatArray  # (K, F, 2) the observer's Δ̂ of (O2) (0 for the robust law)
    f_true: FloatArray  # (K, F, 2) the uncertain dynamics f_i of (38) from the truth

    def follower_position_errors(self) -> FloatArray:
        """(K, F) distance of each follower to the point (ρ_c, λ_c) from its leader's position."""
        rows = {int(v): k for k, v in enumerate(self.vessel_ids)}
        return np.stack(
            [
                position_errors(
                    self.t_s,
                    self.states[:, rows[int(fid)], :2],
                    self.states[:, self.leader_rows[j], :2],
                    self.s_c[j],
                )
                for j, fid in enumerate(self.follower_ids)
            ],
            axis=1,
        )


def run(
    scenario: Scenario,
    gains: FormationGains,
    duration_s: float,
    dt_s: float,
    leader_gains: LeaderGains | None = None,
    progress: Callable[[int], None] | None = None,
    noise: MeasurementNoise | None = None,
) -> RunRecord:
    """Integrate the closed loop for `duration_s`; `progress(steps_done)` every 1 % of the run.

    With `noise`, every step's LOS measurement gets N(0, σ²) added, σ = [σ_ρ, σ_λ].
    """
    steps = round(duration_s / dt_s) + 1
    fleet = FleetControl(scenario, scenario.vessels, gains, leader_gains)
    dynamics = Dynamics(scenario.model, scenario.perturbations)
    n, f = len(scenario.vessels), len(fleet.followers)
    inertia_bar = surge_yaw_inertia(scenario.model)
    states = np.empty((steps, n, STATE_DIM))
    tau = np.empty((steps, n, 2))
    s = np.zeros((steps, f, 2))
    s_d = np.zeros((steps, f, 2))
    nn_output = np.zeros((steps, f, 2))
    delta_hat = np.zeros((steps, f, 2))
    f_true = np.zeros((steps, f, 2))
    leader_rows = np.array(
        [scenario.index[v.leader] for v in fleet.followers if v.leader is not None], dtype=int
    )
    x = scenario.initial_states()
    previous = x
    chunk = max(1, steps // 100)
    noise = noise or MeasurementNoise()
    sigma = np.array([noise.rho_std_m, noise.lambda_std_rad])
    rng = np.random.default_rng(noise.seed) if noise.active else None
    for k in range(steps):
        t = k * dt_s
        states[k] = x
        s_noise = None if rng is None else sigma * rng.standard_normal((f, 2))
        out = fleet.step(x, previous[leader_rows, :2], dt_s, s_noise)
        tau[k] = out.tau
        if out.followers is not None:
            s[k], s_d[k] = out.s, out.s_d
            nn_output[k] = out.followers.nn_output
            delta_hat[k] = out.followers.delta_hat
            nu_f = x[fleet.follower_rows, 3:]
            zero = np.zeros((f, 2))
            f_true[k] = (
                reduce_to_surge_yaw(
                    scenario.model,
                    generalised_force(scenario.model, nu_f, zero, t, scenario.perturbations),
                )
                - inertia_bar * out.followers.nu_d_dot
            )
        previous = x
        x = dynamics.rk4_step(t, x, out.tau, dt_s)
        if progress is not None and (k + 1) % chunk == 0:
            progress(k + 1)
    return RunRecord(
        scenario=scenario,
        dt_s=dt_s,
        t_s=np.arange(steps) * dt_s,
        vessel_ids=np.array([v.id for v in scenario.vessels]),
        states=states,
        tau=tau,
        follower_ids=np.array([v.id for v in fleet.followers], dtype=int),
        leader_rows=leader_rows,
        s=s,
        s_d=s_d,
        s_c=fleet.s_c,
        nn_output=nn_output,
        delta_hat=delta_hat,
        f_true=f_true,
    )

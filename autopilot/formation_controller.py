"""The adaptive NN-DSC leader-follower formation controller, eqs. (19)-(44), and the
model-based kinetic law (54) that the paper compares it with.

Pure maths, vectorised over F followers: the in-process runner steps every
follower of a scenario in one call, an autopilot process steps its one vessel
with F = 1, and both run this code. The controller sees only its own state
(ψ, ν) and the LOS measurement s = [ρ, λ] of (10): never the leader's velocity.
Its own states (command filter, ϱ̂, DSC filters, Ŵ, V̂) are continuous-time and
are advanced by one explicit Euler step per control step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot.gains import FormationGains
from autopilot.los import wrap_angle
from vehicle_sim.model import (
    ActuatorLimits,
    FloatArray,
    VesselModel,
    coriolis_damping_forces,
    reduce_to_surge_yaw,
    surge_yaw_inertia,
)

XI_DIM = 8  # ξ = [u, v, r, u_e, r_e, u̇_d, ṙ_d, 1] of (38)


@dataclass(frozen=True)
class FormationState:
    """Internal states of F followers' controllers."""

    s_d: FloatArray  # (F, 2) filtered command [ρ_d, λ_d] (command filter, Section V)
    varrho_hat: FloatArray  # (F, 2) ϱ̂ of (20)
    psi_d: FloatArray  # (F,) ψ_d of (23), unwrapped
    u_d: FloatArray  # (F,) u_d of (23)
    r_d: FloatArray  # (F,) r_d of (30)
    w_hat: FloatArray  # (F, l, 2) Ŵ of (39)/(42)
    v_hat: FloatArray  # (F, 8, l) V̂ of (39)/(42)


@dataclass(frozen=True)
class FormationOutput:
    """What one control step produced, for the actuators and for telemetry."""

    tau: FloatArray  # (F, 2) [τ_u N, τ_r N·m] after saturation
    tau_command: FloatArray  # (F, 2) before saturation
    s_e: FloatArray  # (F, 2) [ρ − ρ_d, λ − λ_d] of (15)
    nu_e: FloatArray  # (F, 2) ν̄_e = [u_e, r_e]
    nn_output: FloatArray  # (F, 2) Ŵᵀσ(V̂ᵀξ), the NN's estimate of f_i of (38)
    nu_d_dot: FloatArray  # (F, 2) [u̇_d, ṙ_d] of (23), (30), as in ξ and (54)


@dataclass(frozen=True)
class _Virtual:
    s_e: FloatArray
    s_d_dot: FloatArray
    varrho_hat_dot: FloatArray
    psi_bar: FloatArray
    u_bar: FloatArray


class FormationController:
    """The control law of F followers with common gains, limits and nominal model.

    `model_based[f]` selects (54) instead of (41) for follower f; both share the
    kinematic part (19)-(30) and the pseudo-control hedging.
    """

    def __init__(
        self,
        gains: FormationGains,
        limits: ActuatorLimits,
        model: VesselModel,
        model_based: FloatArray,
    ) -> None:
        self.gains = gains
        self.limits = limits
        self.model = model
        self.model_based = np.asarray(model_based, dtype=bool)
        self._k_s = np.asarray(gains.k_s)
        self._delta = np.asarray(gains.delta)
        self._k_nu = np.asarray(gains.k_nu)
        self._pch_inertia = np.asarray(gains.pch_inertia)
        self._inertia_bar = surge_yaw_inertia(model)

    @property
    def count(self) -> int:
        return int(self.model_based.shape[0])

    def initial_state(
        self,
        psi: FloatArray,
        nu: FloatArray,
        s: FloatArray,
        s_c: FloatArray,
        vessel_ids: FloatArray,
    ) -> FormationState:
        """Start in the measured geometry, filters at their first virtual controls.

        s_d(0) = s(0), ϱ̂ = 0, Ŵ = 0 (Section V) and V̂ small seeded random per
        vessel id (zero when v_init_std = 0), ψ_d(0) = ψ̄(0), u_d(0) = ū(0),
        r_d(0) = r̄(0): see controller_notes.md, pitfalls 1 and 7.
        """
        g = self.gains
        n, neurons = self.count, g.hidden_neurons
        v_hat = np.empty((n, XI_DIM, neurons))
        for f, vessel_id in enumerate(np.asarray(vessel_ids, dtype=int)):
            rng = np.random.default_rng([g.seed, int(vessel_id)])
            v_hat[f] = g.v_init_std * rng.standard_normal((XI_DIM, neurons))
        s_d = np.array(s, dtype=float)
        varrho_hat = np.zeros((n, 2))
        virtual = self._virtual(s, s_d, s_c, varrho_hat, psi_ref=np.asarray(psi, dtype=float))
        psi_e = wrap_angle(psi - virtual.psi_bar)
        return FormationState(
            s_d=s_d,
            varrho_hat=varrho_hat,
            psi_d=virtual.psi_bar,
            u_d=virtual.u_bar,
            r_d=-g.k_r * psi_e,
            w_hat=np.zeros((n, neurons, 2)),
            v_hat=v_hat,
        )

    def _virtual(
        self,
        s: FloatArray,
        s_d: FloatArray,
        s_c: FloatArray,
        varrho_hat: FloatArray,
        psi_ref: FloatArray,
    ) -> _Virtual:
        """Kinematic step: (15), (19)-(22)."""
        g = self.gains
        s_e = s - s_d  # (15)
        s_e[:, 1] = wrap_angle(s_e[:, 1])
        command_gap = s_c - s_d
        command_gap[:, 1] = wrap_angle(command_gap[:, 1])
        s_d_dot = g.command_filter_c * command_gap  # ṡ_d of s_d = c/(s + c)·s_c
        rho = s[:, 0]
        se_b = np.stack((-s_e[:, 0], -s_e[:, 1] / rho), axis=1)  # s_eᵀB = Bᵀs_e (B diagonal)
        y1 = np.tanh(se_b / self._delta)  # diagonal of Y1 in (17)
        a = s_d_dot - self._k_s * s_e
        # (19): ω̄ = B⁻¹(ṡ_d − k_s s_e) − Y1 ϱ̂, with B⁻¹ = diag(−1, −ρ)
        omega_bar = np.stack((-a[:, 0], -rho * a[:, 1]), axis=1) - y1 * varrho_hat
        varrho_hat_dot = g.gamma_varrho * (y1 * se_b - g.k_varrho * varrho_hat)  # (20)
        lam = s[:, 1]
        # (21), unwrapped against ψ_ref (pitfall 2)
        offset = wrap_angle(lam + np.arctan2(omega_bar[:, 1], omega_bar[:, 0]) - psi_ref)
        if g.reverse_surge:
            offset = offset - np.pi * np.sign(offset) * (np.abs(offset) > 0.5 * np.pi)
        speed = np.hypot(omega_bar[:, 0], omega_bar[:, 1])
        offset = np.where(speed < g.omega_deadband_m_s, 0.0, offset)
        psi_bar = psi_ref + offset
        a_bar = psi_bar - lam
        u_bar = np.cos(a_bar) * omega_bar[:, 0] + np.sin(a_bar) * omega_bar[:, 1]  # (22)
        return _Virtual(s_e, s_d_dot, varrho_hat_dot, psi_bar, u_bar)

    def step(
        self,
        state: FormationState,
        psi: FloatArray,
        nu: FloatArray,
        s: FloatArray,
        s_c: FloatArray,
        dt_s: float,
    ) -> tuple[FormationState, FormationOutput]:
        """One control step from own yaw ψ (F,), own ν (F, 3) and measured s (F, 2)."""
        g = self.gains
        vir = self._virtual(s, state.s_d, s_c, state.varrho_hat, state.psi_d)
        psi_d_dot = (vir.psi_bar - state.psi_d) / g.gamma1_s  # (23)
        u_d_dot = (vir.u_bar - state.u_d) / g.gamma2_s  # (23)
        psi_e = wrap_angle(psi - state.psi_d)  # (24)
        r_bar = psi_d_dot - g.k_r * psi_e  # (29)
        r_d_dot = (r_bar - state.r_d) / g.gamma3_s  # (30)
        nu_e = np.stack((nu[:, 0] - state.u_d, nu[:, 2] - state.r_d), axis=1)  # (24), (31)
        nu_d_dot = np.stack((u_d_dot, r_d_dot), axis=1)

        # (39): σ̂ = σ(V̂ᵀξ), ξ of (38)
        xi = np.concatenate((nu, nu_e, nu_d_dot, np.ones((nu.shape[0], 1))), axis=1)
        z = np.einsum("fkl,fk->fl", state.v_hat, xi)
        sigma = 1.0 / (1.0 + np.exp(-z))
        sigma_prime = sigma * (1.0 - sigma)  # diagonal of σ̂'
        nn_output = np.einsum("flj,fl->fj", state.w_hat, sigma)
        # h_i of (41); ‖ξŴᵀσ̂'‖_F is read as ‖ξ‖·‖Ŵᵀσ̂'‖_F (the outer-product norm)
        w_sigma_prime = state.w_hat * sigma_prime[:, :, None]
        sigma_prime_z = sigma_prime * z
        h = (
            g.k_h
            * (
                np.einsum("fk,fk->f", xi, xi)
                * np.einsum("flj,flj->f", w_sigma_prime, w_sigma_prime)
                + np.einsum("fl,fl->f", sigma_prime_z, sigma_prime_z)
                + 1.0
            )[:, None]
            * nu_e
        )
        tau_nn = -nn_output - self._k_nu * nu_e - h  # (41)
        if self.model_based.any():
            # (54): τ̄ = M̄[u̇_d, ṙ_d] + C̄ν + D̄ν − k_ν ν̄_e with the exact model
            tau_mb = (
                self._inertia_bar * nu_d_dot
                + reduce_to_surge_yaw(self.model, coriolis_damping_forces(self.model, nu))
                - self._k_nu * nu_e
            )
            tau_command = np.where(self.model_based[:, None], tau_mb, tau_nn)
        else:
            tau_command = tau_nn
        tau = self.limits.clip(tau_command)
        # Pseudo-control hedging: move the references by the acceleration the
        # saturated actuators cannot deliver, so ν̄_e and the NN do not wind up.
        hedge = (tau_command - tau) / self._pch_inertia

        # (42)
        w_dot = g.gamma_w * (
            np.einsum("fl,fj->flj", sigma - sigma_prime_z, nu_e) - g.k_w * state.w_hat
        )
        we = np.einsum("flj,fj->fl", state.w_hat, nu_e) * sigma_prime  # ν̄_eᵀŴᵀσ̂'
        v_dot = g.gamma_v * (np.einsum("fk,fl->fkl", xi, we) - g.k_v * state.v_hat)

        new_state = FormationState(
            s_d=state.s_d + dt_s * vir.s_d_dot,
            varrho_hat=state.varrho_hat + dt_s * vir.varrho_hat_dot,
            psi_d=state.psi_d + dt_s * psi_d_dot,
            u_d=state.u_d + dt_s * (u_d_dot - hedge[:, 0]),
            r_d=state.r_d + dt_s * (r_d_dot - hedge[:, 1]),
            w_hat=state.w_hat + dt_s * w_dot,
            v_hat=state.v_hat + dt_s * v_dot,
        )
        output = FormationOutput(
            tau=tau,
            tau_command=tau_command,
            s_e=vir.s_e,
            nu_e=nu_e,
            nn_output=nn_output,
            nu_d_dot=nu_d_dot,
        )
        return new_state, output

"""Closed-form vessel dynamics (1)-(2) for N vessels at once and the fixed-step RK4 integrator.

The state of N vessels is an array of shape (N, 6): [x, y, ψ, u, v, r] per row
(north m, east m, yaw rad, surge m/s, sway m/s, yaw rate rad/s). The control
τ̄ = [τ_u, τ_r] (N, 2) is held constant over a step (zero-order hold, as a
sampled autopilot applies it). Pure maths: no I/O.
"""

from __future__ import annotations

import numpy as np

from vehicle_sim.model import (
    FloatArray,
    Perturbations,
    VesselModel,
    coriolis_damping_forces,
    environmental_disturbance,
    unmodelled_dynamics,
)

STATE_DIM = 6


def generalised_force(
    model: VesselModel,
    nu: FloatArray,
    tau: FloatArray,
    t_s: float,
    perturbations: Perturbations,
) -> FloatArray:
    """Right-hand side of M ν̇ = τ + τ_w − C(ν)ν − D(ν)ν − g(ν), eq. (2); shape (N, 3)."""
    force = -coriolis_damping_forces(model, nu)
    force[:, 0] += tau[:, 0]
    force[:, 2] += tau[:, 1]
    if perturbations.unmodelled:
        force -= unmodelled_dynamics(nu)
    if perturbations.disturbance:
        force += environmental_disturbance(t_s)
    return force


class Dynamics:
    """ẋ = f(t, x, τ) of N vessels of one model, with M⁻¹ precomputed."""

    def __init__(self, model: VesselModel, perturbations: Perturbations) -> None:
        self.model = model
        self.perturbations = perturbations
        inertia = np.array(
            [[model.m11, 0.0, 0.0], [0.0, model.m22, model.m23], [0.0, model.m32, model.m33]]
        )
        self._inertia_inv_t = np.linalg.inv(inertia).T

    def derivative(self, t_s: float, state: FloatArray, tau: FloatArray) -> FloatArray:
        """ẋ = [J(ψ)ν, M⁻¹(τ + τ_w − C(ν)ν − D(ν)ν − g(ν))], eqs. (1)-(2), shape (N, 6)."""
        out = np.empty_like(state)
        psi, u, v = state[:, 2], state[:, 3], state[:, 4]
        c, s = np.cos(psi), np.sin(psi)
        out[:, 0] = u * c - v * s  # (3)
        out[:, 1] = u * s + v * c  # (4)
        out[:, 2] = state[:, 5]  # (5)
        force = generalised_force(self.model, state[:, 3:], tau, t_s, self.perturbations)
        np.matmul(force, self._inertia_inv_t, out=out[:, 3:])
        return out

    def nu_dot(self, t_s: float, state: FloatArray, tau: FloatArray) -> FloatArray:
        """ν̇ alone (N, 3): the body accelerations at (t, x, τ)."""
        return (
            generalised_force(self.model, state[:, 3:], tau, t_s, self.perturbations)
            @ self._inertia_inv_t
        )

    def rk4_step(self, t_s: float, state: FloatArray, tau: FloatArray, dt_s: float) -> FloatArray:
        """One classical fourth-order Runge-Kutta step of length dt_s."""
        half = 0.5 * dt_s
        k1 = self.derivative(t_s, state, tau)
        k2 = self.derivative(t_s + half, state + half * k1, tau)
        k3 = self.derivative(t_s + half, state + half * k2, tau)
        k4 = self.derivative(t_s + dt_s, state + dt_s * k3, tau)
        return state + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

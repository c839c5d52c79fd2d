"""Closed-form vessel dynamics (1)-(2) for N vessels at once and the fixed-step RK4 integrator.

The state of N vessels is an array of shape (N, 6): [x, y, ψ, u, v, r] per row
(north m, east m, yaw rad, surge m/s, sway m/s, yaw rate rad/s). The control
τ̄ = [τ_u, τ_r] (N, 2) is held constant over a step (zero-order hold, as a
sampled autopilot applies it). The integrator is compiled (numba): one call
per step for the whole fleet. Pure maths: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vehicle_sim.model import (
    FloatArray,
    ModelParams,
    Perturbations,
    VesselModel,
    disturbance_force,
    hull_force,
    unmodelled_force,
)

STATE_DIM = 6


@njit(cache=True)
def _derivative(
    p: ModelParams,
    inertia_inv: FloatArray,
    t_s: float,
    state: FloatArray,
    tau: FloatArray,
    unmodelled: bool,
    disturbance: bool,
    out: FloatArray,
) -> None:
    """ẋ = [J(ψ)ν, M⁻¹(τ + τ_w − C(ν)ν − D(ν)ν − g(ν))], eqs. (1)-(2), into out (N, 6)."""
    w = disturbance_force(t_s) if disturbance else (0.0, 0.0, 0.0)
    for i in range(state.shape[0]):
        psi, u, v, r = state[i, 2], state[i, 3], state[i, 4], state[i, 5]
        c, s = math.cos(psi), math.sin(psi)
        out[i, 0] = u * c - v * s  # (3)
        out[i, 1] = u * s + v * c  # (4)
        out[i, 2] = r  # (5)
        h = hull_force(p, u, v, r)
        g = unmodelled_force(u, v, r) if unmodelled else (0.0, 0.0, 0.0)
        f0 = tau[i, 0] + w[0] - h[0] - g[0]
        f1 = w[1] - h[1] - g[1]
        f2 = tau[i, 1] + w[2] - h[2] - g[2]
        for k in range(3):
            out[i, 3 + k] = inertia_inv[k, 0] * f0 + inertia_inv[k, 1] * f1 + inertia_inv[k, 2] * f2


@njit(cache=True)
def _rk4(
    p: ModelParams,
    inertia_inv: FloatArray,
    t_s: float,
    state: FloatArray,
    tau: FloatArray,
    dt_s: float,
    unmodelled: bool,
    disturbance: bool,
) -> FloatArray:
    """One classical fourth-order Runge-Kutta step of length dt_s."""
    k1 = np.empty_like(state)
    k2 = np.empty_like(state)
    k3 = np.empty_like(state)
    k4 = np.empty_like(state)
    half = 0.5 * dt_s
    _derivative(p, inertia_inv, t_s, state, tau, unmodelled, disturbance, k1)
    _derivative(p, inertia_inv, t_s + half, state + half * k1, tau, unmodelled, disturbance, k2)
    _derivative(p, inertia_inv, t_s + half, state + half * k2, tau, unmodelled, disturbance, k3)
    _derivative(p, inertia_inv, t_s + dt_s, state + dt_s * k3, tau, unmodelled, disturbance, k4)
    return state + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def generalised_force(
    model: VesselModel,
    nu: FloatArray,
    tau: FloatArray,
    t_s: float,
    perturbations: Perturbations,
) -> FloatArray:
    """Right-hand side of M ν̇ = τ + τ_w − C(ν)ν − D(ν)ν − g(ν), eq. (2); shape (N, 3)."""
    n = nu.shape[0]
    state = np.zeros((n, STATE_DIM))
    state[:, 3:] = nu
    out = np.empty((n, STATE_DIM))
    _derivative(
        model.params,
        np.eye(3),
        t_s,
        state,
        np.ascontiguousarray(tau, dtype=float),
        perturbations.unmodelled,
        perturbations.disturbance,
        out,
    )
    return out[:, 3:]


class Dynamics:
    """ẋ = f(t, x, τ) of N vessels of one model, with M⁻¹ precomputed."""

    def __init__(self, model: VesselModel, perturbations: Perturbations) -> None:
        self.model = model
        self.perturbations = perturbations
        inertia = np.array(
            [[model.m11, 0.0, 0.0], [0.0, model.m22, model.m23], [0.0, model.m32, model.m33]]
        )
        self._inertia_inv = np.linalg.inv(inertia)

    def derivative(self, t_s: float, state: FloatArray, tau: FloatArray) -> FloatArray:
        out = np.empty_like(state, dtype=float)
        pert = self.perturbations
        _derivative(
            self.model.params,
            self._inertia_inv,
            t_s,
            np.ascontiguousarray(state, dtype=float),
            np.ascontiguousarray(tau, dtype=float),
            pert.unmodelled,
            pert.disturbance,
            out,
        )
        return out

    def nu_dot(self, t_s: float, state: FloatArray, tau: FloatArray) -> FloatArray:
        """ν̇ alone (N, 3): the body accelerations at (t, x, τ)."""
        return self.derivative(t_s, state, tau)[:, 3:]

    def rk4_step(self, t_s: float, state: FloatArray, tau: FloatArray, dt_s: float) -> FloatArray:
        pert = self.perturbations
        return _rk4(
            self.model.params,
            self._inertia_inv,
            float(t_s),
            np.ascontiguousarray(state, dtype=float),
            np.ascontiguousarray(tau, dtype=float),
            float(dt_s),
            pert.unmodelled,
            pert.disturbance,
        )

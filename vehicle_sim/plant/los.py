"""Line-of-sight (LOS) range and angle between a follower and its leader, eqs. (8)-(14).

Pure maths, vectorised over followers. Positions are NED (north m, east m).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vehicle_sim.base.arrays import FloatArray


def wrap_angle(angle_rad: FloatArray | float) -> FloatArray:
    """Wrap to [−π, π)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def wrap(angle_rad: float) -> float:
    """Wrap one angle to [−π, π), for the compiled kernels."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


RHO_MIN_M = 1e-3  # a follower on top of its leader: ρ held here (B(ρ) of (12) has 1/ρ)


@njit(cache=True)
def los_measurement(follower_ne: FloatArray, leader_ne: FloatArray) -> FloatArray:
    """s = [ρ, λ] of (10) from positions alone: (8) range, (9) angle; shape (F, 2).

    ρ is at least RHO_MIN_M (the laws divide by it). Compiled, so that the kernels call
    it too."""
    s = np.empty((follower_ne.shape[0], 2))
    for f in range(follower_ne.shape[0]):
        dx = leader_ne[f, 0] - follower_ne[f, 0]
        dy = leader_ne[f, 1] - follower_ne[f, 1]
        s[f, 0], s[f, 1] = max(math.hypot(dx, dy), RHO_MIN_M), math.atan2(dy, dx)
    return s


def los_rate(follower: FloatArray, leader: FloatArray) -> FloatArray:
    """ṡ = B(ω + Δ) of (12), from both vessels' full states [x, y, ψ, u, v, r] (F, 6).

    Uses the leader's velocity, so it is for analysis and tests only: the
    controller never calls it (it is the truth against which Δ is estimated).
    """
    s = los_measurement(follower[:, :2], leader[:, :2])
    return np.einsum(
        "fij,fj->fi", b_matrix(s[:, 0]), omega(follower, s) + delta(follower, leader, s)
    )


def b_matrix(rho_m: FloatArray) -> FloatArray:
    """B = diag(−1, −1/ρ) of (12), shape (F, 2, 2)."""
    b = np.zeros((*rho_m.shape, 2, 2))
    b[:, 0, 0] = -1.0
    b[:, 1, 1] = -1.0 / rho_m
    return b


def omega(follower: FloatArray, s: FloatArray) -> FloatArray:
    """ω = u_i[cos(ψ_i − λ), sin(ψ_i − λ)] of (12), shape (F, 2)."""
    a = follower[:, 2] - s[:, 1]
    return follower[:, 3, None] * np.stack((np.cos(a), np.sin(a)), axis=1)


def delta(follower: FloatArray, leader: FloatArray, s: FloatArray) -> FloatArray:
    """Δ_i of (12): the leader's motion and the follower's sway seen on the LOS, shape (F, 2)."""
    lam = s[:, 1]
    aj = leader[:, 2] - lam
    ai = follower[:, 2] - lam
    uj, vj, vi = leader[:, 3], leader[:, 4], follower[:, 4]
    return np.stack(
        (
            -uj * np.cos(aj) + vj * np.sin(aj) - vi * np.sin(ai),
            -uj * np.sin(aj) - vj * np.cos(aj) + vi * np.cos(ai),
        ),
        axis=1,
    )


def formation_point(
    leader_ne: FloatArray, range_m: FloatArray, bearing_rad: FloatArray
) -> FloatArray:
    """Where the follower must be for s = [range, bearing]: inverse of (8)-(9), shape (F, 2)."""
    return leader_ne - range_m[:, None] * np.stack(
        (np.cos(bearing_rad), np.sin(bearing_rad)), axis=1
    )

"""The leader's guidance: a path (line, sinusoid, circle, waypoints) followed by LOS
path-following guidance and a speed/heading autopilot. Pure maths, vectorised over
L leaders that follow copies of one path (each from its own start pose).

Every path starts at the leader's initial position and heading χ0 (so it starts on
its path) and is a curve c(a) in NED, a being the path parameter; the leader tracks
the closest point by one Gauss-Newton step per control step and steers to
ψ_ref = χ(a) − atan(e/Δ), e its cross-track error to starboard, Δ the lookahead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot.gains import LeaderGains
from autopilot.los import wrap_angle
from vehicle_sim.model import ActuatorLimits, FloatArray, VesselModel, damping


@dataclass(frozen=True)
class LinePath:
    """Straight line along the initial heading."""

    speed_m_s: float


@dataclass(frozen=True)
class SinePath:
    """Sinusoid about the initial heading: offset A·sin(2π·a/λ) to starboard."""

    speed_m_s: float
    amplitude_m: float
    wavelength_m: float


@dataclass(frozen=True)
class CirclePath:
    """Circle tangent to the initial heading; clockwise (turning to starboard) if radius > 0."""

    speed_m_s: float
    radius_m: float


@dataclass(frozen=True)
class WaypointPath:
    """Polyline from the start position through NED waypoints, then straight on."""

    speed_m_s: float
    waypoints_ne: tuple[tuple[float, float], ...]


Path = LinePath | SinePath | CirclePath | WaypointPath


class PathGeometry:
    """c(a) and c'(a) of one path for L leaders with start positions p0 (L, 2), headings χ0 (L,)."""

    def __init__(self, path: Path, p0: FloatArray, chi0: FloatArray) -> None:
        self.path = path
        self.p0 = np.asarray(p0, dtype=float)
        self.t0 = np.stack((np.cos(chi0), np.sin(chi0)), axis=1)  # along the initial heading
        self.n0 = np.stack((-np.sin(chi0), np.cos(chi0)), axis=1)  # to starboard
        if isinstance(path, WaypointPath):
            pts = np.concatenate(
                (
                    self.p0[:, None, :],
                    np.broadcast_to(path.waypoints_ne, (len(self.p0), len(path.waypoints_ne), 2)),
                ),
                axis=1,
            )
            seg = np.diff(pts, axis=1)
            length = np.hypot(seg[..., 0], seg[..., 1])
            self._pts = pts
            self._seg_dir = seg / length[..., None]
            self._cum = np.concatenate(
                (np.zeros((len(self.p0), 1)), np.cumsum(length, axis=1)), axis=1
            )

    def point_and_tangent(self, a: FloatArray) -> tuple[FloatArray, FloatArray]:
        p = self.path
        if isinstance(p, LinePath):
            return self.p0 + a[:, None] * self.t0, self.t0
        if isinstance(p, SinePath):
            k = 2.0 * np.pi / p.wavelength_m
            off = p.amplitude_m * np.sin(k * a)
            d_off = p.amplitude_m * k * np.cos(k * a)
            return (
                self.p0 + a[:, None] * self.t0 + off[:, None] * self.n0,
                self.t0 + d_off[:, None] * self.n0,
            )
        if isinstance(p, CirclePath):
            phi = a / p.radius_m
            c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
            # start tangent t0, centre at p0 + R·n0 (R < 0: to port)
            point = self.p0 + p.radius_m * (s * self.t0 + (1.0 - c) * self.n0)
            return point, c * self.t0 + s * self.n0
        # WaypointPath: arc-length parameter, linear beyond the last point
        rows = np.arange(len(self.p0))
        seg = np.minimum(
            np.sum(a[:, None] >= self._cum[:, 1:-1], axis=1), self._seg_dir.shape[1] - 1
        )
        direction = self._seg_dir[rows, seg]
        point = self._pts[rows, seg] + (a - self._cum[rows, seg])[:, None] * direction
        return point, direction


@dataclass(frozen=True)
class LeaderState:
    path_param: FloatArray  # (L,) a
    surge_integral: FloatArray  # (L,) ∫(U − u) dt, m
    heading_integral: FloatArray  # (L,) ∫ψ_e dt, rad·s


@dataclass(frozen=True)
class LeaderOutput:
    tau: FloatArray  # (L, 2)
    heading_ref_rad: FloatArray  # (L,)
    cross_track_m: FloatArray  # (L,)


class LeaderAutopilot:
    def __init__(
        self,
        geometry: PathGeometry,
        gains: LeaderGains,
        limits: ActuatorLimits,
        model: VesselModel,
    ) -> None:
        self.geometry = geometry
        self.gains = gains
        self.limits = limits
        speed = geometry.path.speed_m_s
        d11 = damping(model, np.array([[speed, 0.0, 0.0]]))[0][0]
        self._surge_feedforward_n = float(d11 * speed)  # drag at the path speed

    def initial_state(self, count: int) -> LeaderState:
        zeros = np.zeros(count)
        return LeaderState(zeros, zeros.copy(), zeros.copy())

    def step(
        self,
        state: LeaderState,
        position_ne: FloatArray,
        psi: FloatArray,
        nu: FloatArray,
        dt_s: float,
    ) -> tuple[LeaderState, LeaderOutput]:
        g = self.gains
        point, tangent = self.geometry.point_and_tangent(state.path_param)
        gap = position_ne - point
        # one Gauss-Newton step towards the closest point of the path
        a = state.path_param + np.einsum("li,li->l", gap, tangent) / np.einsum(
            "li,li->l", tangent, tangent
        )
        point, tangent = self.geometry.point_and_tangent(a)
        gap = position_ne - point
        chi = np.arctan2(tangent[:, 1], tangent[:, 0])
        cross = -np.sin(chi) * gap[:, 0] + np.cos(chi) * gap[:, 1]
        heading_ref = chi - np.arctan(cross / g.lookahead_m)
        heading_err = wrap_angle(heading_ref - psi)
        speed_err = self.geometry.path.speed_m_s - nu[:, 0]
        tau_command = np.stack(
            (
                self._surge_feedforward_n
                + g.surge_kp * speed_err
                + g.surge_ki * state.surge_integral,
                g.heading_kp * heading_err
                - g.heading_kd * nu[:, 2]
                + g.heading_ki * state.heading_integral,
            ),
            axis=1,
        )
        tau = self.limits.clip(tau_command)
        free = tau == tau_command  # conditional integration: no wind-up while saturated
        new_state = LeaderState(
            path_param=a,
            surge_integral=state.surge_integral + dt_s * speed_err * free[:, 0],
            heading_integral=state.heading_integral + dt_s * heading_err * free[:, 1],
        )
        return new_state, LeaderOutput(tau, heading_ref, cross)

"""The paths a leader can be given in a scenario: what the path is, not how it is
followed (the leader's guidance, `autopilot.leader`, turns them into its kernel's arrays).

Every path starts at the leader's initial position and heading.
"""

from __future__ import annotations

from dataclasses import dataclass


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

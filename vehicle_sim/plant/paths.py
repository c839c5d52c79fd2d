"""The paths a leader can be given in a scenario: what the path is, not how it is
followed (the leader's guidance, `autopilot.leader`, turns them into its kernel's arrays).

Every path starts at the leader's initial position and heading.
"""

from __future__ import annotations

import enum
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


class PathEnd(enum.Enum):
    """What a waypoint path does after its last waypoint."""

    CONTINUE = "continue"  # straight on along the last leg, at its speed
    STOP = "stop"  # come to rest at the last waypoint and hold it


@dataclass(frozen=True)
class WaypointPath:
    """Polyline from the start position through NED waypoints.

    Leg k runs from the previous point (the start position for k = 0) to waypoints_ne[k]
    at leg_speeds_m_s[k] (empty: speed_m_s on every leg); after the last waypoint, `end`.
    """

    speed_m_s: float
    waypoints_ne: tuple[tuple[float, float], ...]
    leg_speeds_m_s: tuple[float, ...] = ()
    end: PathEnd = PathEnd.CONTINUE

    def __post_init__(self) -> None:
        if self.leg_speeds_m_s and len(self.leg_speeds_m_s) != len(self.waypoints_ne):
            raise ValueError("leg_speeds_m_s needs one speed per waypoint (or none)")

    @property
    def leg_speeds(self) -> tuple[float, ...]:
        """The speed of every leg, m/s."""
        return self.leg_speeds_m_s or (self.speed_m_s,) * len(self.waypoints_ne)


Path = LinePath | SinePath | CirclePath | WaypointPath

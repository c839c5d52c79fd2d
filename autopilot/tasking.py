"""What a formation leader flies: the one place that decides it (pure logic, no I/O).

In LEADER_PATH (Rover's AUTO) a leader flies its mission from the current item, or,
with no mission, the scenario's path; in GUIDED the point a ground station gave; in
RTL its start position (HOME_POSITION). Each task but the scenario's path becomes a
`WaypointPath` that starts where the leader is, with a speed per leg and a stop at
the end, which the autopilot hands to `FleetControl.set_leader_path`. The scenario's
path keeps its geometry (a new speed changes only its speed, and the leader flies on
from where it is along it).

The speed in force starts at the scenario path's and is changed by DO_CHANGE_SPEED,
as a command in any mode or as a mission item once the leader passes it; it persists
across modes (`-2` brings back the scenario's speed).

`progress` follows the flight: a waypoint is reached when the leader is within its
acceptance radius or has passed it along the path; the mission then moves on to the
next NAV item (the DO_CHANGE_SPEED items on the way take effect) and ends, stopped
and holding at its last point, after its last NAV item or at a NAV_RETURN_TO_LAUNCH.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from autopilot.geo import GeoOrigin
from autopilot.mission import DEFAULT_RADIUS_M, DEFAULT_SPEED, NO_CHANGE, MissionItem
from vehicle_sim.plant.paths import Path, PathEnd, WaypointPath
from vehicle_sim.wire.modes import Mode
from vehicle_sim.wire.sitl_protocol import mavlink

MIN_LEG_M = 0.05  # a waypoint nearer than this to the previous point is reached at once


@dataclass(frozen=True)
class Leg:
    """One waypoint of a task: the mission item it comes from (None: a guided target or
    home), where it is, its acceptance radius, its speed, the arc length at its end."""

    seq: int | None
    north_m: float
    east_m: float
    radius_m: float
    speed_m_s: float
    arc_m: float


@dataclass(frozen=True)
class Plan:
    """A path for the leader: `path` from start_ne with heading start_heading_rad;
    keep_progress: the leader flies on from where it is along it (the scenario's path)."""

    path: Path
    start_ne: tuple[float, float]
    start_heading_rad: float
    keep_progress: bool
    legs: tuple[Leg, ...] = ()


@dataclass(frozen=True)
class Reached:
    """What `progress` found: a mission item reached (seq), a task finished (done)."""

    seq: int | None
    done: bool


class LeaderTasking:
    """A leader's task in each mode, its speed in force and its progress (see the module
    docstring); `make_plan` gives the path to fly, `progress` what it reached."""

    def __init__(
        self,
        scenario_path: Path,
        home_ne: tuple[float, float],
        home_heading_rad: float,
        origin: GeoOrigin,
    ) -> None:
        self.scenario_path = scenario_path
        self.home_ne = home_ne
        self.home_heading_rad = home_heading_rad
        self.origin = origin
        self.default_speed = scenario_path.speed_m_s
        self.speed = self.default_speed  # the speed in force
        self.guided: tuple[float, float] | None = None  # the GUIDED target (north, east m)
        self.plan: Plan | None = None
        self._leg = 0  # the leg flown now (index into plan.legs)
        self.done = False  # the task of the plan is finished (the leader is stopped there)

    def change_speed(self, value: float) -> None:
        """A checked DO_CHANGE_SPEED value (`mission.speed_setting`)."""
        if value == DEFAULT_SPEED:
            self.speed = self.default_speed
        elif value != NO_CHANGE:
            self.speed = value

    def make_plan(
        self,
        mode: Mode,
        items: tuple[MissionItem, ...],
        current: int,
        position_ne: tuple[float, float],
        heading_rad: float,
    ) -> Plan | None:
        """The path of `mode` from where the leader is (None: it has nothing to fly, so
        zero thrust: GUIDED without a target, a finished mission's last point reached)."""
        self._leg, self.done = 0, False
        if mode == Mode.LEADER_PATH and len(items) <= 1:
            path = self.scenario_path
            if path.speed_m_s != self.speed:
                path = replace(path, speed_m_s=self.speed)
            self.plan = Plan(path, self.home_ne, self.home_heading_rad, keep_progress=True)
            return self.plan
        legs: list[tuple[int | None, float, float, float, float]] = []
        if mode == Mode.LEADER_PATH:
            legs = self._mission_legs(items, current)
        elif mode == Mode.GUIDED and self.guided is not None:
            legs = [(None, *self.guided, DEFAULT_RADIUS_M, self.speed)]
        elif mode == Mode.RTL:
            legs = [(None, *self.home_ne, DEFAULT_RADIUS_M, self.speed)]
        self.plan = _waypoint_plan(legs, position_ne, heading_rad)
        return self.plan

    def _mission_legs(
        self, items: tuple[MissionItem, ...], current: int
    ) -> list[tuple[int | None, float, float, float, float]]:
        speed = self.speed
        legs: list[tuple[int | None, float, float, float, float]] = []
        for item in items[max(current, 1) :]:
            if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and item.param2 != NO_CHANGE:
                speed = self.default_speed if item.param2 == DEFAULT_SPEED else item.param2
            elif item.command == mavlink.MAV_CMD_NAV_WAYPOINT:
                north, east = self.origin.to_ne(item.latitude_deg, item.longitude_deg)
                legs.append((item.seq, north, east, item.radius_m, speed))
            elif item.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                legs.append((item.seq, *self.home_ne, DEFAULT_RADIUS_M, speed))
                break  # the mission ends at home
        return legs

    def progress(
        self, position_ne: tuple[float, float], path_param: float, items: tuple[MissionItem, ...]
    ) -> list[Reached]:
        """The legs reached since the last call (at most one per leg, in order)."""
        plan = self.plan
        out: list[Reached] = []
        if plan is None or self.done or not plan.legs:
            return out
        while self._leg < len(plan.legs):
            leg = plan.legs[self._leg]
            near = math.hypot(position_ne[0] - leg.north_m, position_ne[1] - leg.east_m)
            if near > leg.radius_m and path_param < leg.arc_m:
                break
            self._leg += 1
            if leg.seq is not None:  # the speed items passed on the way now take effect
                nxt = plan.legs[self._leg].seq if self._leg < len(plan.legs) else len(items)
                for item in items[leg.seq + 1 : nxt]:
                    if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                        self.change_speed(item.param2)
            self.done = self._leg == len(plan.legs)
            out.append(Reached(leg.seq, self.done))
        return out

    @property
    def next_seq(self) -> int | None:
        """The mission item flown to now (None: not flying a mission)."""
        plan = self.plan
        if plan is None or self._leg >= len(plan.legs):
            return None
        return plan.legs[self._leg].seq


def _waypoint_plan(
    legs: list[tuple[int | None, float, float, float, float]],
    position_ne: tuple[float, float],
    heading_rad: float,
) -> Plan | None:
    """A stopping WaypointPath from position_ne through the legs' points."""
    points: list[tuple[float, float]] = []
    speeds: list[float] = []
    kept: list[Leg] = []
    last, arc = position_ne, 0.0
    for seq, north, east, radius, speed in legs:
        step = math.hypot(north - last[0], east - last[1])
        # a point on top of the previous one has no leg of its own, nor has a first point
        # within its acceptance radius of the leader (it is reached: no turning back to it)
        if step >= MIN_LEG_M and (points or step > radius):
            points.append((north, east))
            speeds.append(speed)
            arc += step
            last = (north, east)
        kept.append(Leg(seq, north, east, radius, speed, arc))
    if not kept:
        return None
    if not points:  # already there: a tiny leg ahead so the path exists; reached at once
        ahead = (
            last[0] + MIN_LEG_M * math.cos(heading_rad),
            last[1] + MIN_LEG_M * math.sin(heading_rad),
        )
        points, speeds = [ahead], [kept[0].speed_m_s]
    path = WaypointPath(speeds[0], tuple(points), tuple(speeds), PathEnd.STOP)
    return Plan(path, position_ne, heading_rad, keep_progress=False, legs=tuple(kept))

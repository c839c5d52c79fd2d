"""The autopilot's modes: the custom_mode of its HEARTBEAT.

The vessel is an ArduPilot Rover boat (HEARTBEAT autopilot ARDUPILOTMEGA, type
SURFACE_BOAT), so the numbers are ArduPilot Rover's where a Rover mode means the same
thing: MAVProxy, QGroundControl (its ArduRover plugin) and MAVSDK (its ArduPilot Rover
table) show them by name and switch them:

  HOLD        (4)  zero thrust, the hull drifts to a stop (Rover's HOLD on a boat);
  FORMATION   (6)  a follower with its formation law on (Rover's FOLLOW);
  LEADER_PATH (10) a formation leader flying its mission, or without one the
                   scenario's path (Rover's AUTO);
  RTL         (11) a leader going back to its start position (HOME_POSITION), then
                   stopping there;
  GUIDED      (15) a leader going to the point a ground station gave, then stopping
                   there (zero thrust until it has one);
  FAILSAFE    (14) a follower whose leader is lost: zero thrust until the
                   leader's positions return (not in Rover's table; it cannot be
                   commanded, only entered).
"""

from __future__ import annotations

import enum


class Mode(enum.IntEnum):
    """The vessels' modes as HEARTBEAT.custom_mode carries them (Rover's numbers)."""

    HOLD = 4
    FORMATION = 6
    LEADER_PATH = 10
    RTL = 11
    FAILSAFE = 14
    GUIDED = 15

    @classmethod
    def from_name(cls, name: str) -> Mode:
        """The mode of a name as a user types it: the names above, or Rover's FOLLOW/AUTO."""
        key = name.strip().upper().replace("-", "_")
        key = {"FOLLOW": "FORMATION", "AUTO": "LEADER_PATH", "STANDBY": "HOLD"}.get(key, key)
        try:
            return cls[key]
        except KeyError:
            known = ", ".join(m.name for m in cls)
            raise ValueError(f"unknown mode {name!r} (known: {known})") from None


def mode_name(custom_mode: int) -> str:
    """The name of a HEARTBEAT custom_mode, or Mode(<n>) as pymavlink writes unknown ones."""
    try:
        return Mode(custom_mode).name
    except ValueError:
        return f"Mode({custom_mode})"

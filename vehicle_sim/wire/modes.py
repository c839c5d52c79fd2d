"""The autopilot's modes: the custom_mode of its HEARTBEAT.

The numbers are ArduPilot Rover's where a Rover mode means the same thing (a boat
reports MAV_TYPE_SURFACE_BOAT, for which MAVProxy and QGroundControl use Rover's
mode names), so a ground station shows HOLD, FOLLOW and AUTO without a plugin:

  HOLD        (4)  zero thrust, the hull drifts to a stop (Rover's HOLD on a boat);
  FORMATION   (6)  a follower with its formation law on (Rover's FOLLOW);
  LEADER_PATH (10) a formation leader following its path (Rover's AUTO);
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
    FAILSAFE = 14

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

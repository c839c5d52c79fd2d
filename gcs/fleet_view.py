"""What the ground station knows of each vehicle, updated from its MAVLink messages.

Pure logic, no I/O: `updated(view, msg, now_s)` returns the new frozen view of a
vehicle after one of its messages; `changes(old, new)` the events worth a log line
(MAVProxy's "ARMED", "Mode HOLD"); `ParamTable` a vehicle's parameters as received.
Times (`now_s`, `heard_s`) are the ground station's monotonic wall clock in s;
`sim_time_s` is the vehicle's simulated time (time_boot_ms).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from vehicle_sim.wire.modes import Mode, mode_name
from vehicle_sim.wire.sitl_protocol import mavlink

LINK_LOST_S = 5.0  # no message for this long: the link is lost (4-5 missed heartbeats)
COLUMNS = (
    "id",
    "mode",
    "armed",
    "north m",
    "east m",
    "speed m/s",
    "heading °",
    "Δρ m",
    "Δλ °",
    "link s",
)
_NATURAL = (Mode.FORMATION, Mode.LEADER_PATH)  # the modes a vessel boots in


def text_field(raw: str | bytes) -> str:
    """A MAVLink char[] field (param_id, name, text) as a str without trailing NULs."""
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
    return text.split("\x00", 1)[0]


@dataclass(frozen=True)
class VehicleView:
    """One vehicle as the ground station last heard it (NaN: not heard yet)."""

    system_id: int
    heard_s: float  # monotonic s of its last message
    custom_mode: int | None = None
    armed: bool = False
    system_status: int | None = None
    natural_mode: Mode | None = None  # the mode "start" puts it back in: its boot mode
    north_m: float = math.nan
    east_m: float = math.nan
    speed_m_s: float = math.nan
    heading_deg: float = math.nan
    rho_err_m: float = math.nan  # ρ − ρ_d (followers)
    lam_err_rad: float = math.nan  # λ − λ_d (followers)
    sim_time_s: float = math.nan

    @property
    def mode_name(self) -> str:
        return "-" if self.custom_mode is None else mode_name(self.custom_mode)

    def link_age_s(self, now_s: float) -> float:
        return now_s - self.heard_s

    def lost(self, now_s: float) -> bool:
        return self.link_age_s(now_s) > LINK_LOST_S

    def row(self, now_s: float) -> tuple[str, ...]:
        """The cells of its line in the live table, in the order of COLUMNS."""
        age = self.link_age_s(now_s)
        return (
            str(self.system_id),
            self.mode_name,
            "ARMED" if self.armed else "disarmed",
            _fmt(self.north_m, "{:.1f}"),
            _fmt(self.east_m, "{:.1f}"),
            _fmt(self.speed_m_s, "{:.2f}"),
            _fmt(self.heading_deg, "{:.0f}"),
            _fmt(self.rho_err_m, "{:+.2f}"),
            _fmt(math.degrees(self.lam_err_rad), "{:+.1f}"),
            f"LOST {age:.0f}" if self.lost(now_s) else f"{age:.1f}",
        )


def _fmt(value: float, spec: str) -> str:
    return spec.format(value) if math.isfinite(value) else "-"


def updated(view: VehicleView, msg: mavlink.MAVLink_message, now_s: float) -> VehicleView:
    """The view after one message from this vehicle."""
    kind = msg.get_type()
    view = replace(view, heard_s=now_s)
    if kind == "HEARTBEAT":
        natural = view.natural_mode
        if msg.custom_mode in _NATURAL:
            natural = Mode(msg.custom_mode)
        return replace(
            view,
            custom_mode=msg.custom_mode,
            armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
            system_status=msg.system_status,
            natural_mode=natural,
        )
    if kind == "LOCAL_POSITION_NED":
        return replace(
            view,
            north_m=msg.x,
            east_m=msg.y,
            speed_m_s=math.hypot(msg.vx, msg.vy),
            sim_time_s=msg.time_boot_ms / 1000.0,
        )
    if kind == "ATTITUDE":
        return replace(view, heading_deg=math.degrees(msg.yaw) % 360.0)
    if kind == "NAMED_VALUE_FLOAT":
        name = text_field(msg.name)
        if name == "rho_err":  # only followers send it
            natural = view.natural_mode or Mode.FORMATION
            return replace(view, rho_err_m=msg.value, natural_mode=natural)
        if name == "lam_err":
            return replace(view, lam_err_rad=msg.value)
    return view


def changes(old: VehicleView | None, new: VehicleView) -> list[str]:
    """Log lines for what changed: detection, arming, mode."""
    vid = new.system_id
    if old is None:
        return [f"vehicle {vid} detected"]
    out = []
    if new.armed != old.armed:
        out.append(f"vehicle {vid}: {'ARMED' if new.armed else 'DISARMED'}")
    if new.custom_mode != old.custom_mode and new.custom_mode is not None:
        out.append(f"vehicle {vid}: mode {new.mode_name}")
    return out


@dataclass(frozen=True)
class ParamTable:
    """A vehicle's parameters as received in PARAM_VALUE messages."""

    count: int | None = None  # param_count, once heard
    values: Mapping[str, float] = field(default_factory=dict)
    indices: frozenset[int] = frozenset()  # the param_index values received

    @property
    def complete(self) -> bool:
        return self.count is not None and len(self.indices) >= self.count

    def missing(self) -> list[int]:
        """Indices not received yet (empty until param_count is known)."""
        return [] if self.count is None else sorted(set(range(self.count)) - self.indices)

    def with_value(self, msg: mavlink.MAVLink_param_value_message) -> ParamTable:
        name = text_field(msg.param_id)
        indices = self.indices
        if 0 <= msg.param_index < msg.param_count:
            indices = indices | {msg.param_index}
        return ParamTable(msg.param_count, {**self.values, name: msg.param_value}, indices)

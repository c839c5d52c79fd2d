"""The vessel as a ground station sees it: MAVLink messages out, requests in.

Pure encoding and decoding (the socket is `autopilot.link.GroundLink`; the
autopilot `autopilot.vessel` carries the requests out). What a vessel sends:

- HEARTBEAT (1 Hz and on every mode change): MAV_TYPE_SURFACE_BOAT,
  MAV_AUTOPILOT_GENERIC, base_mode CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed,
  custom_mode from `vehicle_sim.wire.modes`, system_status STANDBY (disarmed), ACTIVE
  (armed) or CRITICAL (FAILSAFE);
- SYS_STATUS (1 Hz); ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT and, for a
  follower, NAMED_VALUE_FLOAT rho_err (ρ − ρ_d, m), lam_err (λ − λ_d, rad), nn_u,
  nn_r (the NN outputs Ŵᵀσ of (38)), varrho_0, varrho_1 (ϱ̂ of (20)) at 10 Hz;
  time_boot_ms is the *simulated* time of the last state;
- STATUSTEXT for events; COMMAND_ACK; PARAM_VALUE.

What it answers (messages addressed to its system id, or to 0 = everyone; others
are not for it and are ignored, counted): COMMAND_LONG ARM_DISARM (400) and
DO_SET_MODE (176), SET_MODE, PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink import mavextra

from autopilot.params import ParamTable, VesselSettings
from vehicle_sim.base.arrays import FloatArray
from vehicle_sim.wire.modes import Mode
from vehicle_sim.wire.sitl_protocol import encode_heartbeat, encode_statustext, mavlink

# The sensors a ground station checks in SYS_STATUS (MAVProxy warns of a fence breach
# unless the geofence reads healthy): all present, enabled and healthy in simulation.
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_GEOFENCE
)


@dataclass(frozen=True)
class GeoOrigin:
    """Latitude/longitude of the local frame's origin (north = x, east = y)."""

    latitude_deg: float = 63.4400  # Trondheimsfjorden
    longitude_deg: float = 10.4000

    def __post_init__(self) -> None:
        if not (-90 <= self.latitude_deg <= 90 and -180 <= self.longitude_deg <= 180):
            raise ValueError("origin latitude must be in [-90, 90] and longitude in [-180, 180]")


@dataclass(frozen=True)
class Telemetry:
    """One snapshot of a vessel for its ground station."""

    time_usec: int  # simulated time of the state
    state: FloatArray  # (6,) [x north m, y east m, ψ rad, u m/s, v m/s, r rad/s]
    formation_error: FloatArray | None = None  # (2,) [ρ − ρ_d m, λ − λ_d rad]
    nn_output: FloatArray | None = None  # (2,)
    varrho_hat: FloatArray | None = None  # (2,)


# --- requests a ground station can make ------------------------------------------------


@dataclass(frozen=True)
class ArmRequest:
    """A ground station's arm or disarm command for this vessel."""

    arm: bool
    command: int  # what to acknowledge: MAV_CMD_COMPONENT_ARM_DISARM


@dataclass(frozen=True)
class ModeRequest:
    """A ground station's mode change for this vessel (custom_mode to validate)."""

    mode: int  # custom_mode asked for (validated by the autopilot)
    command: int  # MAV_CMD_DO_SET_MODE, or the SET_MODE message id


@dataclass(frozen=True)
class ParamListRequest:
    """PARAM_REQUEST_LIST: stream every parameter."""


@dataclass(frozen=True)
class ParamReadRequest:
    """PARAM_REQUEST_READ of one parameter, by name or (name empty) by index."""

    name: str
    index: int


@dataclass(frozen=True)
class ParamSetRequest:
    """PARAM_SET of one parameter; always answered with the value in force."""

    name: str
    value: float


@dataclass(frozen=True)
class Refusal:
    """A request for this vessel that is refused at once: acknowledge with `result`."""

    command: int
    result: int
    reason: str


@dataclass(frozen=True)
class NotForUs:
    """A valid message that is not a request for this vessel: ignored, counted by reason."""

    reason: str


Request = (
    ArmRequest
    | ModeRequest
    | ParamListRequest
    | ParamReadRequest
    | ParamSetRequest
    | Refusal
    | NotForUs
)

# Messages a ground station sends that need no answer (its heartbeat is the GCS
# link's liveness; the others are stream requests this vessel does not implement).
_QUIET = {"HEARTBEAT", "REQUEST_DATA_STREAM", "SYSTEM_TIME", "TIMESYNC", "PING"}


def _param_id(raw: str | bytes) -> str:
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
    return text.split("\x00", 1)[0]


def decode_request(msg: mavlink.MAVLink_message, system_id: int, component_id: int) -> Request:
    """What a ground-station message asks of this vessel."""
    kind = msg.get_type()
    if kind in _QUIET:
        return NotForUs(f"{kind} (no answer needed)")
    target_system = getattr(msg, "target_system", None)
    if target_system is None:
        return NotForUs(f"unexpected message type {kind}")
    target_component = getattr(msg, "target_component", 0)
    if target_system not in (0, system_id) or target_component not in (0, component_id):
        return NotForUs(f"{kind} for another target")
    if kind == "COMMAND_LONG":
        return _decode_command(msg)
    if kind == "SET_MODE":
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Refusal(mavlink.MAVLINK_MSG_ID_SET_MODE, mavlink.MAV_RESULT_DENIED, "no mode")
        return ModeRequest(msg.custom_mode, mavlink.MAVLINK_MSG_ID_SET_MODE)
    if kind == "PARAM_REQUEST_LIST":
        return ParamListRequest()
    if kind == "PARAM_REQUEST_READ":
        return ParamReadRequest(_param_id(msg.param_id), msg.param_index)
    if kind == "PARAM_SET":
        return ParamSetRequest(_param_id(msg.param_id), float(msg.param_value))
    return NotForUs(f"unexpected message type {kind}")


def _decode_command(msg: mavlink.MAVLink_command_long_message) -> Request:
    cmd = msg.command
    if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        if msg.param1 not in (0.0, 1.0):  # also refuses NaN
            return Refusal(cmd, mavlink.MAV_RESULT_DENIED, f"arm param1 {msg.param1} not 0 or 1")
        return ArmRequest(msg.param1 == 1.0, cmd)
    if cmd == mavlink.MAV_CMD_DO_SET_MODE:
        base, custom = msg.param1, msg.param2
        if not (math.isfinite(base) and math.isfinite(custom)) or custom != round(custom):
            return Refusal(cmd, mavlink.MAV_RESULT_DENIED, "mode is not a number")
        if not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Refusal(cmd, mavlink.MAV_RESULT_DENIED, "only custom modes are supported")
        return ModeRequest(int(custom), cmd)
    return Refusal(cmd, mavlink.MAV_RESULT_UNSUPPORTED, f"command {cmd} is not supported")


# --- messages a vessel sends ---------------------------------------------------------------


def _int16(x: float) -> int:
    """A cm/s field of GLOBAL_POSITION_INT (int16), saturated rather than overflowed."""
    return max(-32768, min(32767, round(x)))


class VehicleInterface:
    """Encodes one vessel's messages for its ground station."""

    def __init__(self, codec: mavlink.MAVLink, origin: GeoOrigin, params: ParamTable) -> None:
        self.codec = codec
        self.origin = origin
        self.params = params

    def heartbeat(self, mode: Mode, armed: bool) -> bytes:
        if mode == Mode.FAILSAFE:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
        return encode_heartbeat(self.codec, armed, int(mode), status)

    def sys_status(self) -> bytes:
        msg = self.codec.sys_status_encode(
            _SENSORS, _SENSORS, _SENSORS, 0, 12000, -1, -1, 0, 0, 0, 0, 0, 0
        )
        return msg.pack(self.codec)

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> bytes:
        return encode_statustext(self.codec, text, severity)

    def command_ack(self, command: int, result: int) -> bytes:
        return self.codec.command_ack_encode(command, result).pack(self.codec)

    def param_value(self, settings: VesselSettings, index: int) -> bytes:
        spec = self.params.specs[index]
        msg = self.codec.param_value_encode(
            spec.name.encode("ascii"),
            self.params.value(settings, index),
            mavlink.MAV_PARAM_TYPE_REAL32,
            len(self.params),
            index,
        )
        return msg.pack(self.codec)

    def telemetry(self, t: Telemetry) -> list[bytes]:
        """ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT (+ the follower's values)."""
        c = self.codec
        ms = t.time_usec // 1000 % 2**32
        x, y, psi, u, v, r = (float(a) for a in t.state)
        yaw = math.atan2(math.sin(psi), math.cos(psi))
        vn = u * math.cos(psi) - v * math.sin(psi)  # ṗ = R(ψ)ν of (1), NED
        ve = u * math.sin(psi) + v * math.cos(psi)
        lat, lon = mavextra.gps_offset(self.origin.latitude_deg, self.origin.longitude_deg, y, x)
        heading_cdeg = round(math.degrees(yaw) * 100) % 36000
        out = [
            c.attitude_encode(ms, 0.0, 0.0, yaw, 0.0, 0.0, r).pack(c),
            c.local_position_ned_encode(ms, x, y, 0.0, vn, ve, 0.0).pack(c),
            c.global_position_int_encode(
                ms,
                round(lat * 1e7),
                round(lon * 1e7),
                0,
                0,
                _int16(vn * 100),
                _int16(ve * 100),
                0,
                heading_cdeg,
            ).pack(c),
        ]
        named: list[tuple[bytes, float]] = []
        if t.formation_error is not None:
            named += [(b"rho_err", t.formation_error[0]), (b"lam_err", t.formation_error[1])]
        if t.nn_output is not None:
            named += [(b"nn_u", t.nn_output[0]), (b"nn_r", t.nn_output[1])]
        if t.varrho_hat is not None:
            named += [(b"varrho_0", t.varrho_hat[0]), (b"varrho_1", t.varrho_hat[1])]
        for name, value in named:
            if math.isfinite(value):
                out.append(c.named_value_float_encode(ms, name, float(value)).pack(c))
        return out

"""The mission microservice of a vessel: pure protocol logic, no I/O.

MAVLink's mission protocol for the mission type MISSION (FENCE and RALLY are answered
as empty: a download gets a count of 0, an upload MAV_MISSION_UNSUPPORTED), with
ArduPilot's conventions, since the vessel is an ArduPilot Rover boat: item 0 is the
home position and is not flown; AUTO starts at item 1.

- upload: MISSION_COUNT -> the vessel asks for each item with MISSION_REQUEST_INT
  (again after ITEM_TIMEOUT_S, at most UPLOAD_TRIES times) -> MISSION_ITEM_INT (or the
  float MISSION_ITEM) -> MISSION_ACK. Every item is checked as it arrives; the first bad
  one ends the upload with its MAV_MISSION_RESULT and the mission in force is kept.
  Only a complete, valid upload replaces it. One upload at a time: a second partner
  gets MAV_MISSION_DENIED while the first is under way.
- download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT (or
  MISSION_REQUEST) per item -> MISSION_ITEM_INT (MISSION_ITEM) -> the partner's
  MISSION_ACK.
- MISSION_CLEAR_ALL, MISSION_SET_CURRENT (answered with MISSION_CURRENT).

Items flown (`autopilot.tasking` turns them into the leader's path): NAV_WAYPOINT
(param2 the acceptance radius, 0: DEFAULT_RADIUS_M), DO_CHANGE_SPEED (param2 m/s; −1
no change and −2 the default speed, as common.xml defines them), NAV_RETURN_TO_LAUNCH
(back to home; the mission ends there). A vessel that takes no missions (a follower)
answers every upload with MAV_MISSION_DENIED and downloads with a count of 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil, mavwp

from autopilot.geo import GeoOrigin
from vehicle_sim.base.errors import ConfigError
from vehicle_sim.wire.sitl_protocol import mavlink

MAX_ITEMS = 1000  # a larger MISSION_COUNT: MAV_MISSION_NO_SPACE
DEFAULT_RADIUS_M = 2.0  # acceptance radius of a NAV_WAYPOINT whose param2 is 0 (WP_RADIUS)
MAX_RADIUS_M = 1000.0
MAX_RANGE_M = 10_000.0  # a position farther than this from the origin is out of range
SPEED_MAX_M_S = 1.0  # above what the hull reaches at full thrust (0.95 m/s, Do & Pan)
ITEM_TIMEOUT_S = 1.0
UPLOAD_TRIES = 5

GLOBAL_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
NAV_COMMANDS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
COMMANDS = (*NAV_COMMANDS, mavlink.MAV_CMD_DO_CHANGE_SPEED)
NO_CHANGE = -1.0  # DO_CHANGE_SPEED's "no change"
DEFAULT_SPEED = -2.0  # DO_CHANGE_SPEED's "back to the default speed"


def speed_setting(value: float) -> float:
    """A DO_CHANGE_SPEED speed (param2): a speed in (0, SPEED_MAX_M_S], NO_CHANGE or
    DEFAULT_SPEED; anything else raises ValueError saying why."""
    if value in (NO_CHANGE, DEFAULT_SPEED):
        return value
    if not (math.isfinite(value) and 0.0 < value <= SPEED_MAX_M_S):
        raise ValueError(f"speed {value} m/s is not in (0, {SPEED_MAX_M_S:g}] (or -1, -2)")
    return value


def check_position(origin: GeoOrigin, latitude_deg: float, longitude_deg: float) -> str:
    """Why a target position cannot be flown to ("" if it can)."""
    if not (math.isfinite(latitude_deg) and -90.0 <= latitude_deg <= 90.0):
        return f"latitude {latitude_deg} out of range"
    if not (math.isfinite(longitude_deg) and -180.0 <= longitude_deg <= 180.0):
        return f"longitude {longitude_deg} out of range"
    north, east = origin.to_ne(latitude_deg, longitude_deg)
    if math.hypot(north, east) > MAX_RANGE_M:
        return f"position more than {MAX_RANGE_M:g} m from the origin"
    return ""


@dataclass(frozen=True)
class MissionItem:
    """One item as MISSION_ITEM_INT carries it (x, y: degE7 in global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @classmethod
    def from_message(cls, msg: mavlink.MAVLink_message) -> MissionItem:
        """From MISSION_ITEM_INT, or MISSION_ITEM (float degrees; NaN stays invalid)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            x = _deg_e7(x) if msg.frame in GLOBAL_FRAMES else _clamp_int(x)
            y = _deg_e7(y) if msg.frame in GLOBAL_FRAMES else _clamp_int(y)
        return cls(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,
            float(msg.param1),
            float(msg.param2),
            float(msg.param3),
            float(msg.param4),
            int(x),
            int(y),
            float(msg.z),
        )

    @property
    def latitude_deg(self) -> float:
        return self.x / 1e7

    @property
    def longitude_deg(self) -> float:
        return self.y / 1e7

    @property
    def radius_m(self) -> float:
        return self.param2 if self.param2 > 0 else DEFAULT_RADIUS_M

    def message(self, target: tuple[int, int], as_float: bool) -> mavlink.MAVLink_message:
        """MISSION_ITEM_INT (or, as_float, MISSION_ITEM) for the partner `target`."""
        args = (self.param1, self.param2, self.param3, self.param4)
        common = (self.seq, self.frame, self.command, self.current, self.autocontinue)
        if as_float:
            glob = self.frame in GLOBAL_FRAMES
            x = self.x / 1e7 if glob else float(self.x)
            y = self.y / 1e7 if glob else float(self.y)
            return mavlink.MAVLink_mission_item_message(*target, *common, *args, x, y, self.z)
        return mavlink.MAVLink_mission_item_int_message(
            *target, *common, *args, self.x, self.y, self.z
        )


# An invalid coordinate that still fits MISSION_ITEM_INT's int32: refused by validate_item
_INVALID_E7 = 2**31 - 1


def _deg_e7(value: float) -> int:
    if not math.isfinite(value) or abs(value) > 180.0:
        return _INVALID_E7
    return round(value * 1e7)


def _clamp_int(value: float) -> int:
    return round(value) if math.isfinite(value) and abs(value) < 2**31 else _INVALID_E7


def validate_item(item: MissionItem, origin: GeoOrigin) -> int:
    """The MAV_MISSION_RESULT for one uploaded item (MAV_MISSION_ACCEPTED if it is good).
    Item 0 is home (ArduPilot's convention): only its frame and command are checked."""
    if item.command not in COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED
    if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
        try:
            speed_setting(item.param2)
        except ValueError:
            return mavlink.MAV_MISSION_INVALID_PARAM2
        return mavlink.MAV_MISSION_ACCEPTED
    if item.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH or item.seq == 0:
        return mavlink.MAV_MISSION_ACCEPTED
    if item.frame not in GLOBAL_FRAMES:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    if not (math.isfinite(item.param2) and 0.0 <= item.param2 <= MAX_RADIUS_M):
        return mavlink.MAV_MISSION_INVALID_PARAM2
    if not (-90e7 <= item.x <= 90e7):
        return mavlink.MAV_MISSION_INVALID_PARAM5_X
    if not (-180e7 <= item.y <= 180e7):
        return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    if check_position(origin, item.latitude_deg, item.longitude_deg):
        return mavlink.MAV_MISSION_INVALID_PARAM5_X
    return mavlink.MAV_MISSION_ACCEPTED


Address = tuple[str, int]


@dataclass(frozen=True)
class Partner:
    """The ground station at the other end of a transaction."""

    system: int
    component: int
    address: Address

    @property
    def target(self) -> tuple[int, int]:
        return self.system, self.component


@dataclass
class _Upload:
    partner: Partner
    count: int
    items: list[MissionItem] = field(default_factory=list)
    asked_at: float = 0.0
    tries: int = 0


@dataclass(frozen=True)
class Outgoing:
    """A message to send to one address."""

    message: mavlink.MAVLink_message
    address: Address


@dataclass
class MissionResult:
    """What one message (or a tick) did: what to send, what changed, what was refused."""

    out: list[Outgoing] = field(default_factory=list)
    mission_changed: bool = False  # a new (or cleared) mission is in force
    current_changed: bool = False  # the current item was set by a ground station
    refused: str = ""  # why a request was refused ("" if none was)


MISSION_MESSAGES = {
    "MISSION_COUNT",
    "MISSION_ITEM",
    "MISSION_ITEM_INT",
    "MISSION_REQUEST_LIST",
    "MISSION_REQUEST",
    "MISSION_REQUEST_INT",
    "MISSION_ACK",
    "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
}


class MissionProtocol:
    """The mission store of one vessel and its protocol state (see the module docstring).

    `takes_missions` False: a vessel that flies no missions (a follower)."""

    def __init__(self, origin: GeoOrigin, takes_missions: bool) -> None:
        self.origin = origin
        self.takes_missions = takes_missions
        self.items: tuple[MissionItem, ...] = ()
        self.current = 0  # the current item's seq
        self._upload: _Upload | None = None

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    def set_current(self, seq: int) -> bool:
        """Make `seq` the current item; False (nothing changes) if there is no such item
        to fly (home, item 0, is not one)."""
        if not 1 <= seq < len(self.items):
            return False
        self.current = seq
        return True

    def handle(self, msg: mavlink.MAVLink_message, partner: Partner, now_s: float) -> MissionResult:
        kind = msg.get_type()
        mission_type = getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        result = MissionResult()
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION and kind != "MISSION_ACK":
            self._other_type(kind, msg, partner, mission_type, result)
            return result
        if kind == "MISSION_COUNT":
            self._count(msg.count, partner, now_s, result)
        elif kind in ("MISSION_ITEM", "MISSION_ITEM_INT"):
            self._item(msg, partner, now_s, result)
        elif kind == "MISSION_REQUEST_LIST":
            count = len(self.items)
            self._send(
                result, mavlink.MAVLink_mission_count_message(*partner.target, count, 0), partner
            )
        elif kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            if 0 <= msg.seq < len(self.items):
                item = self.items[msg.seq].message(partner.target, kind == "MISSION_REQUEST")
                self._send(result, item, partner)
            else:
                self._ack(result, partner, mavlink.MAV_MISSION_INVALID_SEQUENCE)
                result.refused = f"mission item {msg.seq} requested, {len(self.items)} held"
        elif kind == "MISSION_CLEAR_ALL":
            if self.items:
                self.items, self.current = (), 0
                result.mission_changed = True
            self._ack(result, partner, mavlink.MAV_MISSION_ACCEPTED)
        elif kind == "MISSION_SET_CURRENT":
            if self.set_current(msg.seq):
                result.current_changed = True
            else:
                result.refused = f"no mission item {msg.seq} to make current"
            self._send(result, self.current_message(False), partner)
        return result  # MISSION_ACK: the end of a download, nothing to do

    def tick(self, now_s: float) -> MissionResult:
        """Ask again for an item that did not come; give up after UPLOAD_TRIES asks."""
        result = MissionResult()
        up = self._upload
        if up is None or now_s - up.asked_at < ITEM_TIMEOUT_S:
            return result
        if up.tries >= UPLOAD_TRIES:
            self._upload = None
            self._ack(result, up.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED)
            result.refused = f"mission upload: item {len(up.items)} never came"
            return result
        self._ask(up, now_s, result)
        return result

    def current_message(self, complete: bool) -> mavlink.MAVLink_message:
        """MISSION_CURRENT: the current item, the number of items, the mission's state."""
        total = len(self.items)
        if total <= 1:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif complete:
            state = mavlink.MISSION_STATE_COMPLETE
        else:
            state = mavlink.MISSION_STATE_ACTIVE
        return mavlink.MAVLink_mission_current_message(self.current, total, state, 0)

    # --- the steps of a transaction -------------------------------------------------------

    def _other_type(
        self,
        kind: str,
        msg: mavlink.MAVLink_message,
        partner: Partner,
        mission_type: int,
        result: MissionResult,
    ) -> None:
        """FENCE, RALLY (and any other type): held empty, uploads unsupported."""
        if kind == "MISSION_REQUEST_LIST":
            reply = mavlink.MAVLink_mission_count_message(*partner.target, 0, mission_type)
            self._send(result, reply, partner)
        elif kind == "MISSION_CLEAR_ALL":
            self._ack(result, partner, mavlink.MAV_MISSION_ACCEPTED, mission_type)
        elif kind in ("MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT"):
            self._ack(result, partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
            result.refused = f"mission type {mission_type} upload (only missions are kept)"
        elif kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            self._ack(result, partner, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)

    def _count(self, count: int, partner: Partner, now_s: float, result: MissionResult) -> None:
        up = self._upload
        if up is not None and up.partner != partner:
            self._ack(result, partner, mavlink.MAV_MISSION_DENIED)
            result.refused = "mission upload while another one is under way"
            return
        if not self.takes_missions:
            self._ack(result, partner, mavlink.MAV_MISSION_DENIED)
            result.refused = "mission upload to a vessel that flies no missions (a follower)"
        elif count == 0:
            self._ack(result, partner, mavlink.MAV_MISSION_INVALID)
            result.refused = "mission of 0 items (MISSION_CLEAR_ALL clears)"
        elif count > MAX_ITEMS:
            self._ack(result, partner, mavlink.MAV_MISSION_NO_SPACE)
            result.refused = f"mission of {count} items (at most {MAX_ITEMS})"
        else:
            self._upload = _Upload(partner, count)
            self._ask(self._upload, now_s, result)
            return
        self._upload = None

    def _item(
        self, msg: mavlink.MAVLink_message, partner: Partner, now_s: float, result: MissionResult
    ) -> None:
        up = self._upload
        if up is None or up.partner != partner:
            result.refused = "mission item outside an upload"
            return
        if msg.seq != len(up.items):  # a repeat or one out of order: ask for the one wanted
            self._ask(up, now_s, result, count_try=False)
            return
        item = MissionItem.from_message(msg)
        verdict = validate_item(item, self.origin)
        if verdict != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            self._ack(result, partner, verdict)
            result.refused = f"mission item {item.seq} (command {item.command}): result {verdict}"
            return
        up.items.append(item)
        if len(up.items) < up.count:
            up.tries = 0
            self._ask(up, now_s, result)
            return
        self._upload = None
        self.items = tuple(up.items)
        self.current = 1 if len(self.items) > 1 else 0
        result.mission_changed = True
        self._ack(result, partner, mavlink.MAV_MISSION_ACCEPTED)

    def _ask(
        self, up: _Upload, now_s: float, result: MissionResult, count_try: bool = True
    ) -> None:
        seq = len(up.items)
        self._send(
            result,
            mavlink.MAVLink_mission_request_int_message(*up.partner.target, seq, 0),
            up.partner,
        )
        up.asked_at = now_s
        up.tries += 1 if count_try else 0

    @staticmethod
    def _send(result: MissionResult, message: mavlink.MAVLink_message, partner: Partner) -> None:
        result.out.append(Outgoing(message, partner.address))

    def _ack(
        self,
        result: MissionResult,
        partner: Partner,
        verdict: int,
        mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION,
    ) -> None:
        ack = mavlink.MAVLink_mission_ack_message(*partner.target, verdict, mission_type)
        self._send(result, ack, partner)


def read_mission_file(path: Path, origin: GeoOrigin) -> tuple[MissionItem, ...]:
    """A QGC WPL 110 file (what MAVProxy's `wp save` writes), read with pymavlink's
    mavwp and checked item by item as an upload is; a bad file raises ConfigError."""
    mavutil.set_dialect("common")  # mavwp builds its items with mavutil's (MAVLink 2) dialect
    loader = mavwp.MAVWPLoader()
    try:
        loader.load(str(path))
    except (OSError, ValueError, IndexError, mavwp.MAVWPError) as exc:
        raise ConfigError(f"mission file {path}: {exc}") from None
    items = tuple(MissionItem.from_message(loader.wp(i)) for i in range(loader.count()))
    if not 1 <= len(items) <= MAX_ITEMS:
        raise ConfigError(f"mission file {path}: {len(items)} items (1 to {MAX_ITEMS})")
    for item in items:
        verdict = validate_item(item, origin)
        if verdict != mavlink.MAV_MISSION_ACCEPTED:
            name = mavlink.enums["MAV_MISSION_RESULT"][verdict].name
            raise ConfigError(
                f"mission file {path}: item {item.seq} (command {item.command}): {name}"
            )
    return items

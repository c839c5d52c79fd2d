"""The autopilot's MAVLink link to the simulator: one UDP socket on 127.0.0.1.

Receives ODOMETRY (the vessel's state at a simulator step) and answers with
HIL_ACTUATOR_CONTROLS; sends a HEARTBEAT at 1 Hz, which is also how the
simulator learns where this autopilot is. Anything else is counted and logged
once per reason: a datagram that is not MAVLink, a message from another system
than the simulator, an unexpected type, non-finite values.
"""

from __future__ import annotations

import logging
import socket

from vehicle_sim.model import ActuatorLimits
from vehicle_sim.sitl_protocol import (
    AUTOPILOT_COMPONENT_ID,
    SIM_SYSTEM_ID,
    ActuatorFrame,
    LinkStats,
    ProtocolError,
    StateFrame,
    decode_state,
    encode_actuators,
    encode_heartbeat,
    encode_statustext,
    mavlink,
    new_codec,
    parse_datagram,
)

log = logging.getLogger("asv-autopilot.link")


class SimulatorLink:
    def __init__(
        self, host: str, sim_port: int, vessel_id: int, limits: ActuatorLimits, lockstep: bool
    ) -> None:
        self.sim_address = (host, sim_port)
        self.limits = limits
        self.lockstep = lockstep
        self.codec = new_codec(vessel_id, AUTOPILOT_COMPONENT_ID)
        self._parser = new_codec(vessel_id, AUTOPILOT_COMPONENT_ID)
        self.stats = LinkStats()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))

    def close(self) -> None:
        self.sock.close()

    def _send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.sim_address)
        except OSError as exc:
            log.debug("send failed: %s", exc)

    def send_heartbeat(self, armed: bool, custom_mode: int = 0) -> None:
        self._send(encode_heartbeat(self.codec, armed, custom_mode))

    def send_statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> None:
        self._send(encode_statustext(self.codec, text, severity))

    def send_actuators(self, frame: ActuatorFrame) -> None:
        self._send(encode_actuators(self.codec, frame, self.limits, self.lockstep))

    def _reject(self, reason: str) -> None:
        if self.stats.reject(reason):
            log.warning("simulator link: ignoring %s (logged once)", reason)

    def receive_state(self, timeout_s: float) -> StateFrame | None:
        """The newest valid state from the simulator, or None after timeout_s.

        States that queued up while this autopilot was busy are skipped: in real time
        they are stale, in lockstep the simulator has stopped waiting for them. It
        answers the newest one, as a real autopilot drops stale frames.
        """
        self.sock.settimeout(timeout_s)
        state = None
        while True:
            try:
                data = self.sock.recv(2048)
            except (TimeoutError, BlockingIOError):
                return state
            except OSError as exc:
                log.debug("receive failed: %s", exc)
                return state
            newest = self._decode(data)
            if newest is not None:
                state = newest
                self.sock.settimeout(0.0)  # drain what is queued, keep the newest

    def _decode(self, data: bytes) -> StateFrame | None:
        self.stats.received += 1
        messages = parse_datagram(self._parser, data)
        if not messages:
            self._reject("datagram that is not MAVLink")
        state = None
        for msg in messages:
            if msg is None or isinstance(msg, mavlink.MAVLink_bad_data):
                self._reject("datagram that is not MAVLink")
            elif msg.get_srcSystem() != SIM_SYSTEM_ID:
                self._reject("message from an unexpected system id")
            elif msg.get_type() != "ODOMETRY":
                self._reject(f"unexpected message type {msg.get_type()}")
            else:
                try:
                    state = decode_state(msg)
                except ProtocolError as exc:
                    self._reject(str(exc))
        return state

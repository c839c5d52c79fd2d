"""One vessel's autopilot: its controller, its modes and its leader-lost failsafe.

The loop is written against two small interfaces, the simulator link and the
fleet bus, so that tests can drive it with in-memory fakes; the process
(`autopilot.cli`) gives it the real UDP link and Zenoh bus.

Modes (custom_mode of the HEARTBEAT):
  LEADER_PATH (3)  a formation leader following its path;
  FORMATION   (2)  a follower with its formation law on;
  FAILSAFE    (4)  a follower whose leader is lost: zero thrust (the hull drifts
                   to a stop, as ArduPilot Rover's HOLD on a boat) until the
                   leader's positions return; then its controller restarts clean.
A simulator whose time goes backwards or whose reset counter changes is a
restarted simulator: the controller restarts clean too.
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from autopilot.bus import LeaderSample
from autopilot.fleet import FleetControl
from autopilot.gains import FormationGains
from vehicle_sim.scenario import Scenario
from vehicle_sim.sitl_protocol import ActuatorFrame, StateFrame

log = logging.getLogger("asv-autopilot")


class Mode(enum.IntEnum):
    STANDBY = 0
    FORMATION = 2
    LEADER_PATH = 3
    FAILSAFE = 4


class Link(Protocol):
    def receive_state(self, timeout_s: float) -> StateFrame | None: ...
    def send_actuators(self, frame: ActuatorFrame) -> None: ...
    def send_heartbeat(self, armed: bool, custom_mode: int = 0) -> None: ...
    def send_statustext(self, text: str) -> None: ...


class Bus(Protocol):
    @property
    def leader_alive(self) -> bool: ...
    @property
    def latest(self) -> LeaderSample | None: ...
    def leader_sample(self, time_usec: int, wait_s: float) -> LeaderSample | None: ...
    def publish_position(self, time_usec: int, north_m: float, east_m: float) -> None: ...
    def publish_hello(self, north_m: float, east_m: float) -> None: ...
    def poll_leader_heard(self) -> bool: ...
    def forget_leader_history(self) -> None: ...


@dataclass(frozen=True)
class AutopilotConfig:
    dt_s: float = 0.01
    lockstep: bool = True
    leader_timeout_s: float = 1.0  # wall s without leader positions before the failsafe
    lockstep_wait_s: float = 0.2  # wall s to wait for the leader's sample of step k − 1
    heartbeat_period_s: float = 1.0


class VesselAutopilot:
    def __init__(
        self,
        scenario: Scenario,
        vessel_id: int,
        gains: FormationGains,
        config: AutopilotConfig,
        link: Link,
        bus: Bus,
    ) -> None:
        self.spec = scenario.vessel(vessel_id)
        self.config = config
        self.link = link
        self.bus = bus
        self.fleet = FleetControl(scenario, (self.spec,), gains)
        self.fleet.warm_up(config.dt_s)  # before the first HEARTBEAT: step 0 must be fast
        self.armed = True
        self.mode = Mode.FORMATION if self.spec.is_follower else Mode.LEADER_PATH
        self.last_time_usec: int | None = None
        self.reset_counter: int | None = None
        self.steps = 0
        self.resets = 0
        self.failsafes = 0
        self.stale_measurements = 0
        self._dt_us = round(config.dt_s * 1e6)
        self._last_heartbeat = 0.0

    def _set_mode(self, mode: Mode, why: str) -> None:
        if mode != self.mode:
            log.warning("vessel %d: %s -> %s (%s)", self.spec.id, self.mode.name, mode.name, why)
            self.mode = mode
            self.link.send_statustext(f"{mode.name}: {why}")
            self._last_heartbeat = 0.0
            self.heartbeat_due()

    def _reset(self, why: str) -> None:
        log.warning("vessel %d: controller reset (%s)", self.spec.id, why)
        self.fleet.reset()
        self.bus.forget_leader_history()
        self.resets += 1

    def heartbeat_due(self) -> None:
        now = time.monotonic()
        if now - self._last_heartbeat >= self.config.heartbeat_period_s:
            self.link.send_heartbeat(self.armed, int(self.mode))
            self._last_heartbeat = now

    def _leader_position(self, time_usec: int) -> np.ndarray | None:
        """The leader's position for this step (step k − 1), or None: leader lost."""
        wanted = max(time_usec - self._dt_us, 0)
        wait = self.config.lockstep_wait_s if self.config.lockstep else 0.0
        sample = self.bus.leader_sample(wanted, wait)
        if sample is None:
            latest = self.bus.latest
            fresh = (
                latest is not None
                and time.monotonic() - latest.received_monotonic_s < self.config.leader_timeout_s
            )
            if not (self.bus.leader_alive and fresh):
                return None
            sample = latest
            self.stale_measurements += 1
        return np.array([[sample.north_m, sample.east_m]])

    def on_state(self, frame: StateFrame) -> ActuatorFrame:
        """One control step for the state of simulator step time_usec."""
        t = frame.time_usec
        if self.last_time_usec is not None and (
            t <= self.last_time_usec or frame.reset_counter != self.reset_counter
        ):
            self._reset("simulator time went backwards or the simulator restarted")
        dt = self.config.dt_s
        if self.last_time_usec is not None and 0 < t - self.last_time_usec <= 10 * self._dt_us:
            dt = (t - self.last_time_usec) / 1e6  # frames lost in real-time mode: a longer step
        self.last_time_usec = t
        self.reset_counter = frame.reset_counter
        own = frame.state[None, :]
        self.bus.publish_position(t, float(own[0, 0]), float(own[0, 1]))
        tau = np.zeros(2)
        if self.spec.is_follower:
            leader_ne = self._leader_position(t)
            if leader_ne is None:
                if self.mode != Mode.FAILSAFE:
                    self.failsafes += 1
                    self._set_mode(Mode.FAILSAFE, f"leader {self.spec.leader} lost: zero thrust")
            else:
                if self.mode == Mode.FAILSAFE:
                    self._reset(f"leader {self.spec.leader} back")
                    self._set_mode(Mode.FORMATION, f"leader {self.spec.leader} regained")
                tau = self.fleet.step(own, leader_ne, dt).tau[0]
        else:
            tau = self.fleet.step(own, np.zeros((0, 2)), dt).tau[0]
        self.steps += 1
        return ActuatorFrame(t, tau, self.armed)

    def run(self, should_stop: Callable[[], bool]) -> None:
        """Serve the simulator until should_stop() is true.

        Until the first state arrives it publishes hello samples, and a follower
        sends no HEARTBEAT (so the simulator does not start) before its leader's
        samples reach it.
        """
        started = False
        while not should_stop():
            if not started:
                self.bus.publish_hello(self.spec.north_m, self.spec.east_m)
            if started or not self.spec.is_follower or self.bus.poll_leader_heard():
                self.heartbeat_due()
            frame = self.link.receive_state(timeout_s=0.1 if not started else 0.5)
            if frame is None:
                continue
            started = True
            self.link.send_actuators(self.on_state(frame))

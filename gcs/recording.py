"""The ground station's recording (`asv-gcs --rrd PATH --scenario NAME`): what only the
followers' controllers know, from their telemetry, into a Rerun file of its own.

`TelemetryRecording.handle(msg)` takes every message of a vehicle the ground station
knows (`GcsLink`'s `on_message`) and writes, through `vehicle_sim.output.recording`'s
`FormationRecorder` (the module that imports rerun), per follower of the scenario and at
its simulated time time_boot_ms / 1000 (`sim_time`, as the simulator's recording):

| NAMED_VALUE_FLOAT | entities | what |
|---|---|---|
| rho, lam | `/series/{rho,lambda}/measured/<id>` | the controller's s: ρ (m), λ (deg) |
| rho_err, lam_err | `/series/{rho_err,lambda_err}/error/<id>` | ρ − ρ_d (m), λ − λ_d (deg) |
| (both of the above) | `/series/{rho,lambda}/filtered/<id>` | s_d = s − (s − s_d) |
| nn_u, nn_r | `/series/{nn_u,nn_r}/nn/<id>` | Ŵᵀσ of (39) |
| varrho_0, varrho_1 | `/series/{varrho_0,varrho_1}/estimate/<id>` | ϱ̂ of (20) (m/s) |

Each pair once both values of one time_boot_ms have come (a message each); s_d once s
and s − s_d of one time_boot_ms have. The vessels send them every 0.1 s of simulated
time (`autopilot.vehicle_interface`). f_i of (38) is the simulator's to record (it has
the plant's forces, and each follower's ν̇_d comes with its controls).

Commands set at run time (`param set <id> FORM_RANGE_M|FORM_BEAR_DEG`): the simulator's
recording draws the scenario's ρ_c, λ_c (`/series/{rho,lambda}/command`, `/map/targets`)
and cannot know of a change. A PARAM_VALUE of FORM_RANGE_M or FORM_BEAR_DEG that differs
from the value in force (at first the scenario's; refused sets and `param show` echo it)
starts, for that follower, `/series/{rho,lambda}/command_set/<id>`: the old command at
the latest simulated time heard from it, then the command in force with each of its
rho_err samples, so the line ramps over the telemetry period in which the change took
effect; and `/map/targets/<id>` (unlabelled, as the plant's), its formation point from each
LOCAL_POSITION_NED of its leader. Messages of vehicles that are not followers of the
scenario are not recorded.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from pathlib import Path

import numpy as np

from gcs.fleet_view import text_field
from vehicle_sim.base.closable import Closable
from vehicle_sim.base.interrupts import interrupts_deferred
from vehicle_sim.output.recording import FormationRecorder
from vehicle_sim.plant.scenario import Scenario
from vehicle_sim.wire.sitl_protocol import mavlink

log = logging.getLogger("asv-gcs")

# NAMED_VALUE_FLOAT name -> (log_follower argument, column)
_PAIRS: dict[str, tuple[str, int]] = {
    "rho": ("s", 0),
    "lam": ("s", 1),
    "rho_err": ("s_e", 0),
    "lam_err": ("s_e", 1),
    "nn_u": ("nn_output", 0),
    "nn_r": ("nn_output", 1),
    "varrho_0": ("varrho_hat", 0),
    "varrho_1": ("varrho_hat", 1),
}
_COMMANDS = ("FORM_RANGE_M", "FORM_BEAR_DEG")  # [ρ_c m, λ_c deg]: the column is the index
_TIMED = ("NAMED_VALUE_FLOAT", "LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT")


class TelemetryRecording(Closable):
    """The followers' telemetry of one run of `scenario` into the Rerun file `path`, under
    `recording_id` (the simulator's, for `rerun rrd merge`; default a new UUID).

    Rows are buffered per entity and sent as columns every `flush_period_s` of wall time
    (and at `close`): one chunk per entity per period, not one per sample; a killed
    ground station loses at most that much."""

    def __init__(
        self,
        path: Path,
        scenario: Scenario,
        recording_id: str | None = None,
        flush_period_s: float = 1.0,
    ) -> None:
        # a part of the simulator's recording: its blueprint and name are the simulator's
        self.recorder = FormationRecorder(
            path, scenario, recording_id or str(uuid.uuid4()), primary=False
        )
        self.flush_period_s = flush_period_s
        followers = scenario.followers
        self._leader = {v.id: v.leader for v in followers}
        # the command in force, as the parameters say it: [ρ_c m, λ_c deg]
        self._command = {v.id: [v.range_m, math.degrees(v.bearing_rad)] for v in followers}
        self._set: set[int] = set()  # followers whose command was changed at run time
        self._halves: dict[tuple[int, str], tuple[int, list[float]]] = {}
        # the latest complete s or s_e pair of each follower not yet matched by the other
        self._complete: dict[tuple[int, str], tuple[int, np.ndarray]] = {}
        # rows not sent yet, per (follower, log_follower argument or "target"): (t_s, values)
        # ("target": [leader north, leader east, ρ_c, λ_c])
        self._rows: dict[tuple[int, str], list[tuple[float, np.ndarray]]] = {}
        self._time_ms: dict[int, int] = {}  # the latest time_boot_ms of each vehicle
        self._ignored: set[int] = set()
        self._next_flush_s = time.monotonic() + flush_period_s

    def _command_rad(self, vessel_id: int) -> np.ndarray:
        range_m, bearing_deg = self._command[vessel_id]
        return np.array([range_m, math.radians(bearing_deg)])

    def _add(self, vessel_id: int, name: str, t_s: float, values: np.ndarray) -> None:
        self._rows.setdefault((vessel_id, name), []).append((t_s, values))

    def handle(self, msg: mavlink.MAVLink_message) -> None:
        """Record what `msg`, from a vehicle the ground station knows, says."""
        sysid, kind = msg.get_srcSystem(), msg.get_type()
        if kind in _TIMED:
            self._time_ms[sysid] = msg.time_boot_ms
        if kind == "LOCAL_POSITION_NED":
            t_s = msg.time_boot_ms / 1000.0
            for fid in sorted(self._set):
                if self._leader[fid] == sysid:
                    self._add(fid, "target", t_s, np.array([msg.x, msg.y, *self._command_rad(fid)]))
        elif (
            kind == "NAMED_VALUE_FLOAT" and text_field(msg.name) in _PAIRS and self._follower(sysid)
        ):
            self._named_value(sysid, msg)
        elif (
            kind == "PARAM_VALUE"
            and text_field(msg.param_id) in _COMMANDS
            and self._follower(sysid)
        ):
            self._param_value(sysid, text_field(msg.param_id), msg.param_value)
        if time.monotonic() >= self._next_flush_s:
            self.flush()

    def _follower(self, sysid: int) -> bool:
        if sysid in self._command:
            return True
        if sysid not in self._ignored:
            self._ignored.add(sysid)
            log.warning(
                "vehicle %d is not a follower of %s: its values are not recorded",
                sysid,
                self.recorder.scenario.name,
            )
        return False

    def _named_value(self, sysid: int, msg: mavlink.MAVLink_named_value_float_message) -> None:
        name, col = _PAIRS[text_field(msg.name)]
        key = (sysid, name)
        ms, values = self._halves.get(key, (msg.time_boot_ms, [math.nan, math.nan]))
        if ms != msg.time_boot_ms:  # the other half of the earlier time never came
            ms, values = msg.time_boot_ms, [math.nan, math.nan]
        values[col] = msg.value
        if not all(math.isfinite(v) for v in values):
            self._halves[key] = (ms, values)
            return
        del self._halves[key]
        self._add(sysid, name, ms / 1000.0, np.array(values))
        if name == "s_e" and sysid in self._set:
            self._add(sysid, "s_c", ms / 1000.0, self._command_rad(sysid))
        if name in ("s", "s_e"):
            self._filtered(sysid, name, ms, np.array(values))

    def _filtered(self, sysid: int, name: str, ms: int, values: np.ndarray) -> None:
        """s_d = s − s_e (λ_d wrapped to (−π, π]) once both pairs of one time_boot_ms came."""
        other = "s_e" if name == "s" else "s"
        ms_other, other_values = self._complete.pop((sysid, other), (None, None))
        if ms_other != ms or other_values is None:
            self._complete[(sysid, name)] = (ms, values)
            return
        s, s_e = (values, other_values) if name == "s" else (other_values, values)
        s_d = s - s_e
        s_d[1] = math.remainder(s_d[1], 2 * math.pi)
        self._add(sysid, "s_d", ms / 1000.0, s_d)

    def _param_value(self, sysid: int, name: str, value: float) -> None:
        col = _COMMANDS.index(name)
        in_force = self._command[sysid]
        if not math.isfinite(value) or math.isclose(value, in_force[col], rel_tol=1e-6):
            return
        t_s = self._time_ms.get(sysid, 0) / 1000.0
        self._add(sysid, "s_c", t_s, self._command_rad(sysid))  # the command until now
        in_force[col] = value
        self._set.add(sysid)
        log.info("vehicle %d: %s = %g after t = %.2f s (recorded)", sysid, name, value, t_s)

    def flush(self) -> None:
        """Send the buffered rows and write them to the file (a Ctrl-C waits for the end:
        interrupted half-way, the rows taken out of the buffer would be lost)."""
        self._next_flush_s = time.monotonic() + self.flush_period_s
        with interrupts_deferred():
            rows, self._rows = self._rows, {}
            for (vid, name), samples in rows.items():
                t = np.array([t_s for t_s, _ in samples])
                values = np.array([v for _, v in samples])
                if name == "target":
                    self.recorder.log_target(vid, t, values[:, :2], values[:, 2:])
                else:
                    self.recorder.log_follower(vid, t, **{name: values})
            self.recorder.flush()

    def close(self) -> None:
        """Send what is buffered and close the file (it gets its footer)."""
        try:
            self.flush()
        finally:
            self.recorder.close()

"""Runs ground-station commands against the fleet, through the link.

`Station.run(command)` sends at once (a command line typed at the prompt);
`Station.step()` polls the link, reports what ended and advances the script (the
--start and --cmd lines), whose lines run one after another, each once the vehicles
it names have been seen: a system id once that vehicle has sent a HEARTBEAT, `all`,
`start` and `stop` once `expect` vehicles have (1 without --expect). Every outcome
and event is a log line (logger "asv-gcs").
"""

from __future__ import annotations

import fnmatch
import functools
import logging
from collections import deque
from collections.abc import Callable, Sequence

from gcs.commands import (
    HELP,
    Arm,
    Command,
    Help,
    ParamSet,
    ParamShow,
    Quit,
    SetMode,
    Start,
    Stop,
    describe,
    target_of,
)
from gcs.link import (
    GcsLink,
    ParamListRequest,
    ParamReadRequest,
    ParamSetRequest,
    Request,
    arm_request,
    mode_request,
)
from vehicle_sim.wire.modes import Mode

log = logging.getLogger("asv-gcs")


class Job:
    """The requests of one command and what to do once they have all succeeded."""

    def __init__(self, requests: Sequence[Request], then: Callable[[], None] | None = None):
        self.requests = list(requests)
        self.then = then

    @property
    def done(self) -> bool:
        return all(r.outcome is not None for r in self.requests)

    def finish(self) -> None:
        """Run `then` if every request succeeded (their failures are already logged)."""
        if self.then and all(r.outcome is not None and r.outcome.ok for r in self.requests):
            self.then()


class Station:
    """The fleet's commands: the prompt's (`run`) and the script's (`step`)."""

    def __init__(self, link: GcsLink, expect: int | None, script: Sequence[Command] = ()):
        self.link = link
        self.expect = expect or 1
        self.quit = False
        self.failures = 0  # requests and commands that did not succeed
        self._script = deque(script)
        self._script_job: Job | None = None
        self._waiting_for: Command | None = None  # the script line whose wait was logged
        self._jobs: list[Job] = []

    # ---------------------------------------------------------------- running commands

    def run(self, command: Command) -> Job:
        """Start `command` now; its outcome is logged by a later `step()`."""
        job = self._dispatch(command)
        if job.done:
            job.finish()
        else:
            self._jobs.append(job)
        return job

    def _targets(self, target: int | None) -> list[int]:
        if target is not None:
            return [target]
        if not self.link.vehicles:
            self._fail("no vehicle seen yet")
        return sorted(self.link.vehicles)

    def _submit(self, requests: list[Request], then: Callable[[], None] | None = None) -> Job:
        return Job([self.link.submit(r) for r in requests], then)

    def _dispatch(self, command: Command) -> Job:
        match command:
            case Arm(target, arm):
                return self._submit([arm_request(v, arm) for v in self._targets(target)])
            case SetMode(target, mode):
                return self._submit([mode_request(v, mode) for v in self._targets(target)])
            case ParamSet(target, name, value):
                targets = self._targets(target)
                return self._submit([ParamSetRequest(v, name, value) for v in targets])
            case ParamShow(target, pattern) if command.single:
                return self._submit([ParamReadRequest(target, pattern)])
            case ParamShow(target, pattern):
                show = functools.partial(self._show_params, target, pattern)
                table = self.link.params.get(target)
                if table is not None and table.complete:
                    return Job([], show)
                return self._submit([ParamListRequest(target)], show)
            case Start():
                return self._submit(self._start_requests())
            case Stop():
                return self._submit([mode_request(v, Mode.HOLD) for v in self._targets(None)])
            case Help():
                for line in HELP.splitlines():
                    log.info(line)
            case Quit():
                self.quit = True
        return Job([])

    def _start_requests(self) -> list[Request]:
        """Per vehicle: back to its boot mode if it left it, then arm (sent together: the
        link keeps their order, so the vehicle takes the mode before the thrust)."""
        requests: list[Request] = []
        for vid in self._targets(None):
            view = self.link.vehicles[vid]
            if view.natural_mode is None:
                log.warning("vehicle %d: boot mode unknown (never seen in it): arming only", vid)
            elif view.custom_mode != view.natural_mode:
                requests.append(mode_request(vid, view.natural_mode))
            requests.append(arm_request(vid, True))
        return requests

    def _show_params(self, target: int, pattern: str) -> None:
        values = self.link.params[target].values  # complete: the listing succeeded
        names = sorted(n for n in values if fnmatch.fnmatchcase(n, pattern))
        if not names:
            self._fail(f"vehicle {target}: no parameter matches {pattern}")
        for name in names:
            log.info("vehicle %d: %-16s %g", target, name, values[name])

    def _fail(self, text: str) -> None:
        self.failures += 1
        log.warning(text)

    # ---------------------------------------------------------------- the loop

    def step(self, timeout_s: float = 0.0) -> None:
        """Poll the link (waiting up to timeout_s), report what ended, run the script."""
        for request in self.link.poll(timeout_s):
            assert request.outcome is not None
            if request.outcome.ok:
                log.info(request.outcome.text)
            else:
                self._fail(request.outcome.text)
        for job in [j for j in self._jobs if j.done]:
            self._jobs.remove(job)
            job.finish()
        self._advance_script()

    def _ready(self, command: Command) -> bool:
        if isinstance(command, Help | Quit):
            return True
        target = target_of(command)
        if target is not None:
            return target in self.link.addresses
        return len(self.link.addresses) >= self.expect

    def _advance_script(self) -> None:
        while self._script and (self._script_job is None or self._script_job.done):
            command = self._script[0]
            if not self._ready(command):
                if self._waiting_for is not command:
                    self._waiting_for = command
                    target = target_of(command)
                    what = f"{self.expect} vehicle(s)" if target is None else f"vehicle {target}"
                    log.info("waiting for %s before: %s", what, describe(command))
                return
            self._script.popleft()
            self._script_job = self.run(command)

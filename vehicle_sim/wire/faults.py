"""Faults as a tool: loss, duplication, reordering and delay of datagrams (seeded), and
killed or paused processes.

Pure logic, no I/O: a `FaultInjector` takes what a link would send (or just received)
and says what to deliver now and what later; the links (`vehicle_sim.sitl.sim_link` for
the simulator's MAVLink links, `autopilot.bus` for the Zenoh measurements) apply it.
The same seed gives the same faults. `ProcessFault` is what the launcher does to an
autopilot process at a given simulated time.
"""

from __future__ import annotations

import enum
import math
from collections import Counter
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from vehicle_sim.base.errors import ConfigError

T = TypeVar("T")


@dataclass(frozen=True)
class LinkFaults:
    """Faults injected on a link: loss, duplication, reordering, delay (seeded)."""

    loss: float = 0.0  # probability that a datagram is dropped
    duplicate: float = 0.0  # probability that it is delivered twice
    reorder: float = 0.0  # probability that it is held back and delivered after the next one
    delay_s: float = 0.0  # extra latency of every datagram (wall s)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            p = getattr(self, name)
            if not (math.isfinite(p) and 0.0 <= p <= 1.0):
                raise ConfigError(f"fault rate {name} must be in [0, 1], got {p}")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0.0):
            raise ConfigError(f"fault delay must be a finite number >= 0 s, got {self.delay_s}")

    @property
    def active(self) -> bool:
        return bool(self.loss or self.duplicate or self.reorder or self.delay_s)

    @classmethod
    def parse(cls, text: str, seed: int = 0) -> LinkFaults:
        """`loss=0.1,duplicate=0.01,reorder=0.01,delay_ms=5` (any subset)."""
        values: dict[str, float] = {}
        for item in filter(None, (part.strip() for part in text.split(","))):
            key, sep, value = item.partition("=")
            try:
                number = float(value)
            except ValueError:
                number = math.nan
            if not sep or key not in ("loss", "duplicate", "reorder", "delay_ms"):
                raise ConfigError(
                    f"fault {item!r}: expected loss=P, duplicate=P, reorder=P or delay_ms=MS"
                )
            if not math.isfinite(number):
                raise ConfigError(f"fault {item!r}: {value!r} is not a finite number")
            values[key] = number
        delay_ms = values.pop("delay_ms", 0.0)
        return cls(**values, delay_s=delay_ms / 1000.0, seed=seed)


class FaultInjector(Generic[T]):
    """One direction of one link. `push` an item when the link would deliver it; it
    returns the items to deliver now, in order; `due` returns the delayed ones whose
    time has come. `counts` says what was done."""

    def __init__(self, faults: LinkFaults, stream: int = 0) -> None:
        self.faults = faults
        self.rng = np.random.default_rng([faults.seed, stream])
        self.counts: Counter[str] = Counter()
        self._held: T | None = None
        self._delayed: list[tuple[float, T]] = []

    def push(self, item: T, now_s: float) -> list[T]:
        f = self.faults
        if f.loss and self.rng.random() < f.loss:
            self.counts["lost"] += 1
            return self.due(now_s)
        out = [item]
        if f.duplicate and self.rng.random() < f.duplicate:
            self.counts["duplicated"] += 1
            out.append(item)
        if self._held is not None:
            out.append(self._held)  # the held one goes after this one: reordered
            self._held = None
        elif f.reorder and self.rng.random() < f.reorder:
            self.counts["reordered"] += 1
            self._held = out.pop(0)
        if f.delay_s:
            self._delayed.extend((now_s + f.delay_s, x) for x in out)
            return self.due(now_s)
        return out

    def due(self, now_s: float) -> list[T]:
        if not self._delayed:
            return []
        ready = [x for t, x in self._delayed if t <= now_s]
        self._delayed = [(t, x) for t, x in self._delayed if t > now_s]
        return ready

    def next_due_s(self) -> float | None:
        """Wall time of the next delayed item, if any."""
        return min(t for t, _ in self._delayed) if self._delayed else None


class ProcessAction(enum.Enum):
    """What `--kill` and `--pause` do to an autopilot process."""

    KILL = "kill"  # SIGKILL; restarted after `for_s` if given
    PAUSE = "pause"  # SIGSTOP; SIGCONT after `for_s`


@dataclass(frozen=True)
class ProcessFault:
    """A fault on one vessel's autopilot process at simulated time `at_s`."""

    action: ProcessAction
    vessel_id: int
    at_s: float
    for_s: float | None = None  # wall s until the restart (kill) or SIGCONT (pause)

    @classmethod
    def parse(cls, action: ProcessAction, text: str) -> ProcessFault:
        """`ID@T` or `ID@T+D`: vessel ID at simulated second T, for D wall seconds."""
        vessel, at, rest = text.partition("@")
        start, plus, duration = rest.partition("+")
        try:
            fault = cls(action, int(vessel), float(start), float(duration) if plus else None)
        except ValueError:
            raise ConfigError(
                f"--{action.value} {text!r}: expected ID@T or ID@T+D (vessel id, simulated "
                "s, wall s)"
            ) from None
        if not at or not (math.isfinite(fault.at_s) and fault.at_s >= 0):
            raise ConfigError(f"--{action.value} {text!r}: T must be a time >= 0 s")
        if fault.for_s is not None and not (math.isfinite(fault.for_s) and fault.for_s > 0):
            raise ConfigError(f"--{action.value} {text!r}: D must be a duration > 0 s")
        if action is ProcessAction.PAUSE and fault.for_s is None:
            raise ConfigError(f"--pause {text!r}: say for how long, ID@T+D")
        return fault

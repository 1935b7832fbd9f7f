"""Executing an absolute plan, as a pure state machine the control cycle steps
(:mod:`niuts_daemon.absolute_plan` wires it into the daemon's cycle).

Per spot: MOVE to its joints, SETTLE (the focus within ``tolerance_mm`` of the spot for
``settle_s``), IRRADIATE (request the spot's level while the image-based monitoring holds and
the focus stays within tolerance; the dwell counts only cycles in which power was really on,
as the cycle reports it back), COOL for the spot's cooling time, then the next spot; DONE after
the last. A focus that leaves the tolerance for longer than ``reposition_s`` while irradiating
sends the spot back to MOVE (its dwell so far is kept). A move that takes longer than
``move_timeout_s``, or :meth:`PlanExecutor.abort`, ends the plan ABORTED with the reason.

The executor only *requests* power: the cycle's safety verdict stays the last word, and the
executor learns whether power was on from the next :class:`Observation`. Its record of each
spot (the mean focus position while power was on, the delivered seconds, the energy in
level-seconds) is what ``niuts plan evaluate --delivered`` reads. An interval between two steps
longer than ``max_interval_s`` is credited only that long: the cycle's off path cuts the power
of a late cycle by then. After a pause (the cycle stopped stepping it: a STOP, a fault),
:meth:`PlanExecutor.resume` makes the spot settle again before any more power.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from niuts_daemon.planning.plan import Plan


class Phase(Enum):
    """Where the executor is in the current spot."""

    MOVE = "move"
    SETTLE = "settle"
    IRRADIATE = "irradiate"
    COOL = "cool"
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True)
class ExecParams:
    """Tolerances and times of execution (mm, s)."""

    tolerance_mm: float = 0.5
    settle_s: float = 0.5
    reposition_s: float = 1.0
    move_timeout_s: float = 30.0
    max_interval_s: float = 0.1


@dataclass(frozen=True)
class Observation:
    """What the cycle saw this time: the measured focus (base mm, from the joints' feedback),
    whether the image-based monitoring holds (frames fresh, correlation of the target region
    against the planning image above threshold), whether power was on since the last step and
    at which level (what the cycle wrote; 0 when unknown), and, when it went off during the
    interval, for how long it had been on (``on_s``; None: the whole interval)."""

    t: float
    focus_mm: tuple[float, float, float]
    monitor_ok: bool
    power_on: bool
    level: float = 0.0
    on_s: float | None = None


@dataclass(frozen=True)
class Command:
    """What the executor asks for: joint targets (None when done), a power level, and why."""

    spot: int
    phase: Phase
    joints: tuple[float, ...] | None
    level: float
    reason: str


@dataclass
class SpotRecord:
    """What was delivered at one spot."""

    planned_s: float
    delivered_s: float = 0.0
    energy_level_s: float = 0.0
    focus_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def focus_mm(self) -> list[float] | None:
        """The mean focus while power was on (None if it never was)."""
        return (self.focus_sum / self.delivered_s).tolist() if self.delivered_s > 0 else None


class PlanExecutor:
    """Steps through a plan, one :class:`Observation` per control cycle."""

    def __init__(self, plan: Plan, params: ExecParams | None = None):
        if not plan.spots:
            raise ValueError("the plan has no spots")
        self.plan = plan
        self.p = params or ExecParams()
        self.spot = 0
        self.phase = Phase.MOVE
        self.since: float | None = None  # when the current phase (or out-of-tolerance spell) began
        self.off_since: float | None = None
        self.last_t: float | None = None
        self.reason = ""
        self.prev_spot = 0  # the spot of the last command: power on since then was delivered there
        self.records = [SpotRecord(s.duration_s) for s in plan.spots]

    def abort(self, reason: str) -> Command:
        """End the plan now: no more power, no more moves."""
        self.phase, self.reason = Phase.ABORTED, reason
        return Command(self.spot, self.phase, None, 0.0, reason)

    def step(self, obs: Observation) -> Command:
        """The command for this cycle, given what the cycle observed."""
        dt = 0.0 if self.last_t is None else min(max(0.0, obs.t - self.last_t), self.p.max_interval_s)
        self.last_t = obs.t
        if obs.power_on:  # power was on since the last command: it went to that command's spot
            if obs.on_s is not None:
                dt = min(dt, max(0.0, obs.on_s))
            prev = self.records[self.prev_spot]
            prev.delivered_s += dt
            prev.energy_level_s += dt * obs.level
            prev.focus_sum += dt * np.asarray(obs.focus_mm, dtype=float)
        cmd = self._next(obs)
        self.prev_spot = cmd.spot
        return cmd

    def _next(self, obs: Observation) -> Command:
        if self.phase in (Phase.DONE, Phase.ABORTED):
            return Command(self.spot, self.phase, None, 0.0, self.reason)
        spot = self.plan.spots[self.spot]
        rec = self.records[self.spot]
        err = float(np.linalg.norm(np.asarray(obs.focus_mm) - np.asarray(spot.focus_mm)))
        near = err <= self.p.tolerance_mm
        if self.since is None:
            self.since = obs.t
        if self.phase == Phase.MOVE:
            if near:
                self._enter(Phase.SETTLE, obs.t)
            elif obs.t - self.since > self.p.move_timeout_s:
                return self.abort(f"spot {self.spot}: focus still {err:.2f} mm off after {self.p.move_timeout_s:g} s")
        if self.phase == Phase.SETTLE:
            if not near:
                self._enter(Phase.MOVE, obs.t)
            elif obs.t - self.since >= self.p.settle_s:
                self._enter(Phase.IRRADIATE, obs.t)
        if self.phase == Phase.IRRADIATE:
            if rec.delivered_s >= spot.duration_s - 1e-9:
                self._enter(Phase.COOL, obs.t)
            elif not near:
                self.off_since = obs.t if self.off_since is None else self.off_since
                if obs.t - self.off_since > self.p.reposition_s:
                    self._enter(Phase.MOVE, obs.t)
                return Command(self.spot, self.phase, spot.joints, 0.0, f"focus {err:.2f} mm off the spot")
            else:
                self.off_since = None
                if not obs.monitor_ok:
                    return Command(self.spot, self.phase, spot.joints, 0.0, "image monitoring does not hold")
                return Command(self.spot, self.phase, spot.joints, spot.level, "irradiating")
        if self.phase == Phase.COOL and obs.t - self.since >= spot.cooling_s:
            if self.spot + 1 == len(self.plan.spots):
                self.phase, self.reason = Phase.DONE, "all spots delivered"
                return Command(self.spot, self.phase, None, 0.0, self.reason)
            self.spot += 1
            self._enter(Phase.MOVE, obs.t)
            spot = self.plan.spots[self.spot]
        return Command(self.spot, self.phase, spot.joints, 0.0, self.phase.value)

    def resume(self, t: float) -> None:
        """After a pause (no steps for a while: the robot may have been moved, the dwell went on
        or not): the interval since the last step is not credited, and a spot that was settling
        or irradiating moves and settles again. Cooling goes on counting from where it began."""
        self.last_t = None
        if self.phase in (Phase.SETTLE, Phase.IRRADIATE):
            self._enter(Phase.MOVE, t)
        elif self.phase == Phase.MOVE:
            self.since, self.off_since = t, None

    @property
    def finished(self) -> bool:
        """DONE or ABORTED: nothing more is commanded."""
        return self.phase in (Phase.DONE, Phase.ABORTED)

    def completed(self) -> int:
        """How many spots have had their whole duration (those before the current one, and the
        current one once it cools or the plan is done)."""
        n = self.spot + (1 if self.phase in (Phase.COOL, Phase.DONE) else 0)
        return min(n, len(self.records))

    def _enter(self, phase: Phase, t: float) -> None:
        self.phase, self.since, self.off_since = phase, t, None

    def delivered_json(self) -> dict:
        """The record ``niuts plan evaluate --delivered`` reads."""
        return {
            "spots": [
                {
                    "focus_mm": r.focus_mm(),
                    "delivered_s": round(r.delivered_s, 6),
                    "planned_s": r.planned_s,
                    "energy_level_s": round(r.energy_level_s, 6),
                }
                for r in self.records
            ],
            "phase": self.phase.value,
            "reason": self.reason,
        }

    def write_delivered(self, path: str | Path) -> None:
        """Write :meth:`delivered_json` to a file."""
        Path(path).write_text(json.dumps(self.delivered_json(), indent=1))

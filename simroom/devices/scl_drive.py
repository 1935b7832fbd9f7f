"""A simulated Applied Motion SCL servo drive on a pseudo-terminal (the RS-232 axis, J1).

Speaks the SCL subset the driver uses (:mod:`drivers.motion.scl`): ``RV`` (revision), ``EG``
(steps per revolution), ``VE`` / ``AC`` / ``DE`` (speed rev/s, acceleration rev/s^2), ``ME`` /
``MD`` (motor enable / disable), ``DI`` + ``FP`` (absolute move), ``SK`` (stop and kill the
buffer), ``IE`` (immediate encoder position, signed decimal steps), ``SC`` (status code, 4 hex
digits), ``AL`` (alarm code, 4 hex digits), ``AR`` (alarm reset). Replies end in CR: ``%``
(done), ``*`` (buffered), ``?N`` (refused), ``XX=value`` for queries.

Axis dynamics: trapezoidal moves at ``VE``/``AC`` within the drive's own limits; a move
commanded while one runs starts at the speed the motor has (:func:`move_segments`). Fault knobs
(:attr:`mode`): ``"ok"``, ``"silent"`` (no replies), ``"garbage"`` (random bytes),
``"truncated"`` (half a reply, no CR), ``"slow"`` (each reply ``slow_s`` late),
``"wrong_form"`` (ASCII replies of the wrong form: ``IE=12.5E3``, ``#`` for an acknowledgement);
:attr:`late_next` (that many replies ``slow_s`` late, then on time again); and
:meth:`alarm` (a drive fault: disabled, status bit 0x0004, alarm code set).
"""

from __future__ import annotations

import math
import os
import random
import threading
import time
from collections.abc import Callable

from drivers.motion.scl import (  # the status bits, as the driver reads them
    SC_ALARM,
    SC_ENABLED,
    SC_FAULT,
    SC_IN_POSITION,
    SC_MOVING,
)
from simroom.devices.pty import PtyDevice


def move_segments(distance: float, v0: float, vmax: float, amax: float) -> list[tuple[float, float]]:
    """A move of ``distance`` that starts at velocity ``v0`` and ends at rest, at speeds up to
    ``vmax`` and accelerations of ``amax``: (duration, acceleration) segments. Heading away, or
    too fast to stop within the distance: brake to rest first, then a move from rest."""
    if vmax <= 0 or amax <= 0:
        return []
    segments: list[tuple[float, float]] = []
    if v0 and (distance * v0 < 0 or v0 * v0 / (2 * amax) > abs(distance)):
        t_stop = abs(v0) / amax
        segments.append((t_stop, -math.copysign(amax, v0)))
        distance -= v0 * t_stop / 2
        v0 = 0.0
    if distance == 0:
        return segments
    s = math.copysign(1.0, distance)
    dist, u = abs(distance), abs(v0)
    if u > vmax:  # slower first (within the distance: stopping from u fits, so from vmax does)
        t_slow = (u - vmax) / amax
        segments.append((t_slow, -s * amax))
        dist -= (u + vmax) / 2 * t_slow
        u = vmax
    peak = math.sqrt(amax * dist + u * u / 2)  # accelerate from u to the peak, then brake to rest
    if peak <= vmax:
        segments += [((peak - u) / amax, s * amax), (peak / amax, -s * amax)]
    else:
        cruise = (dist - (vmax * vmax - u * u) / (2 * amax) - vmax * vmax / (2 * amax)) / vmax
        segments += [((vmax - u) / amax, s * amax), (cruise, 0.0), (vmax / amax, -s * amax)]
    return [(d, a) for d, a in segments if d > 0]


class SimSclDrive(PtyDevice):
    """An SCL servo drive on :attr:`path`: the command subset the driver uses, trapezoidal moves, fault knobs."""

    def __init__(self, position_steps: int = 0, max_rps: float = 3.4, max_accel_rps2: float = 50.0):
        super().__init__()
        self.mode = "ok"
        self.slow_s = 0.3
        self.late_next = 0  # this many of the next replies come slow_s late (then on time again)
        self.enabled = False
        self.alarm_code = 0
        self.eg = 20000
        self.ve, self.ac = 1.0, 10.0
        self.max_rps, self.max_acc = max_rps, max_accel_rps2
        self._di = 0
        self._lock = threading.Lock()
        self._from = float(position_steps)
        self._to = float(position_steps)
        self._v0 = 0.0
        self._segments: list[tuple[float, float]] = []
        self._t0 = time.monotonic()
        self.commands: list[str] = []

    def _workers(self) -> list[tuple[str, Callable[[], None]]]:
        return [("sim-scl", self._serve)]

    def alarm(self, code: int = 0x0002) -> None:
        """A drive fault (default 0x0002, position limit): the motor is disabled."""
        with self._lock:
            self._freeze()
            self.alarm_code = code
            self.enabled = False

    # -- dynamics -----------------------------------------------------------------------
    def _limits(self) -> tuple[float, float]:
        """Speed (steps/s) and acceleration (steps/s^2): VE and AC within the drive's own limits."""
        return min(self.ve, self.max_rps) * self.eg, min(self.ac, self.max_acc) * self.eg

    def _state(self, now: float) -> tuple[float, float, bool]:
        """Position (steps), velocity (steps/s) along the current move, and whether it is moving."""
        p, v, t = self._from, self._v0, now - self._t0
        for duration, acc in self._segments:
            if t < duration:
                return p + v * t + 0.5 * acc * t * t, v + acc * t, True
            p, v, t = p + v * duration + 0.5 * acc * duration * duration, v + acc * duration, t - duration
        return self._to, 0.0, False

    def _profile(self, now: float) -> tuple[float, bool]:
        """Position (steps) along the current move, and whether it is moving."""
        pos, _v, moving = self._state(now)
        return pos, moving

    def _move(self, now: float, target: float) -> None:
        """Start a move to ``target`` from where the motor is, at the speed it has: a motor cannot
        drop its speed at once, so a new move while one runs blends into it (it brakes first
        when it is heading away or too fast to stop in time), trapezoidal at VE/AC."""
        pos, vel, _moving = self._state(now)
        self._from, self._v0, self._t0, self._to = pos, vel, now, target
        self._segments = move_segments(target - pos, vel, *self._limits())

    def _freeze(self) -> None:
        pos, _ = self._profile(time.monotonic())
        self._from = self._to = pos
        self._v0, self._segments = 0.0, []
        self._t0 = time.monotonic()

    @property
    def position(self) -> int:
        """The motor's position now, steps."""
        with self._lock:
            return int(round(self._profile(time.monotonic())[0]))

    # -- the protocol -------------------------------------------------------------------
    def _reply(self, line: str) -> str:
        cmd, arg = line[:2].upper(), line[2:]
        now = time.monotonic()
        with self._lock:
            pos, moving = self._profile(now)
            if cmd == "RV":
                return "RV=107"
            if cmd == "IE":
                return f"IE={int(round(pos))}"
            if cmd == "SC":
                code = (SC_ENABLED if self.enabled else 0) | (SC_MOVING if moving else SC_IN_POSITION)
                if self.alarm_code:
                    code |= SC_FAULT | SC_ALARM
                return f"SC={code:04X}"
            if cmd == "AL":
                return f"AL={self.alarm_code:04X}"
            try:
                value = float(arg) if arg else None
            except ValueError:
                return "?4"  # a parameter that is not a number
            if cmd in ("EG", "VE", "AC", "DE", "DI"):
                if value is None:
                    return "?3"  # too few parameters
                return self._set_parameter(cmd, value)
            if cmd == "ME":
                if self.alarm_code:
                    return "?7"  # cannot process: alarm present
                self.enabled = True
                return "%"
            if cmd == "MD":
                self._freeze()
                self.enabled = False
                return "%"
            if cmd == "FP":
                if not self.enabled:
                    return "?7"
                self._move(now, float(self._di))
                return "*"
            if cmd == "SK":
                self._freeze()
                return "%"
            if cmd == "AR":
                self.alarm_code = 0
                return "%"
        return "?3" if len(cmd) == 2 and cmd.isalpha() else "?1"

    def _set_parameter(self, cmd: str, value: float) -> str:
        """One of the commands that take a number (EG, VE, AC/DE, DI): its reply (lock held)."""
        if cmd == "EG":
            if not 200 <= value <= 51200 * 8:
                return "?5"
            self.eg = int(value)
            return "%"
        if cmd == "VE":
            if not 0 < value <= self.max_rps:
                return "?5"  # out of range
            self.ve = value
            return "%"
        if cmd in ("AC", "DE"):
            if not 0 < value <= self.max_acc:
                return "?5"
            self.ac = value
            return "%"
        if cmd == "DI":
            self._di = int(value)
            return "%"
        return "?1"  # not reached: the caller passes only the commands above

    def _serve(self) -> None:
        buf = b""
        for _, data in self._chunks():
            buf += data
            while b"\r" in buf:
                raw, buf = buf.split(b"\r", 1)
                line = raw.decode("ascii", "replace").strip()
                self.commands.append(line)
                reply = self._reply(line)
                mode = self.mode
                if mode == "silent":
                    continue
                if mode == "slow":
                    time.sleep(self.slow_s)
                elif self.late_next > 0:
                    self.late_next -= 1
                    time.sleep(self.slow_s)
                if mode == "garbage":
                    out = bytes(random.randrange(256) for _ in range(6)) + b"\r"
                elif mode == "wrong_form":  # well-framed ASCII that is not what the command allows
                    out = (f"{reply[:2]}=12.5E3" if "=" in reply else "#").encode() + b"\r"
                elif mode == "truncated":
                    out = reply[: max(1, len(reply) // 2)].encode()
                else:
                    out = (reply + "\r").encode()
                try:
                    os.write(self._master, out)
                except OSError:
                    return

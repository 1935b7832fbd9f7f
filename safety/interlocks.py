"""The interlock verdict: a pure function of the facts of one cycle.

Power may be above zero only if every condition holds. The verdict lists every condition
that failed, so the audit log says exactly why power is off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class InterlockInputs:
    """Everything the verdict depends on, for one cycle."""

    irradiating: bool  # the operator armed and fired, and nothing has stopped it since
    requested_level: float  # what the power stage asks for, fraction of full scale
    planes_trusted: tuple[bool, ...]
    min_correlation: float  # lowest peak correlation over the planes (NaN when unknown)
    correlation_threshold: float
    servo_error_mm: float | None
    error_limit_mm: float
    frames_fresh: bool
    last_deadline_met: bool
    drives_ok: bool
    off_path_ready: bool  # the cycle watchdog runs and holds its own connection to the output
    latched_faults: tuple[str, ...]
    drives_in_doubt: bool  # an axis's late reply was tolerated and it has not answered in time since
    # why the power stage asked for no power though the plan has a level (the power law's
    # reasons: error_bound_unknown, acting_error_over_limit, ...); () names it no_power_requested;
    # given with a level, they are a contradiction and forbid it
    withheld: tuple[str, ...] = ()


#: the reasons that say the power stage asked for no power: no plan level, a level out of
#: range, or the power stage's own (``InterlockInputs.withheld``: the power law's, the acting
#: error's); mostly what another reason of the same cycle leads to (a lost target has no bound)
POWER_STAGE_REASONS = frozenset(
    {
        "no_power_requested",
        "level_out_of_range",
        "error_bound_unknown",
        "error_bound_over_limit",
        "servo_error_unknown",
        "servo_error_near_limit",
        "acting_error_unknown",
        "acting_error_over_limit",
    }
)


@dataclass(frozen=True, slots=True)
class Verdict:
    """What the power output may do this cycle."""

    level: float
    enable: bool
    reasons: tuple[str, ...]  # every failed condition; empty when power is allowed

    @property
    def allowed(self) -> bool:
        """No condition failed: power may be on at this level."""
        return not self.reasons


OFF = Verdict(0.0, False, ("off",))


def evaluate(i: InterlockInputs) -> Verdict:
    """Power level and enable allowed for this cycle, with the reasons when it is zero."""
    r = []
    if not i.irradiating:
        r.append("not_irradiating")
    if not (math.isfinite(i.requested_level) and 0.0 < i.requested_level <= 1.0):
        if i.requested_level == 0.0:
            r.extend(i.withheld or ("no_power_requested",))
        else:
            r.append("level_out_of_range")
    elif i.withheld:  # the power stage names a reason for no power yet asks for some: in doubt, none
        r.extend(i.withheld)
    if not i.planes_trusted or not all(i.planes_trusted):
        r.append("tracking_not_trusted")
    if not (math.isfinite(i.min_correlation) and i.min_correlation >= i.correlation_threshold):
        r.append("correlation_low")
    if i.servo_error_mm is None or not math.isfinite(i.servo_error_mm) or i.servo_error_mm > i.error_limit_mm:
        r.append("servo_error_over_limit")
    if not i.frames_fresh:
        r.append("frames_stale")
    if not i.last_deadline_met:
        r.append("deadline_missed")
    if not i.drives_ok:
        r.append("drive_not_ok")
    if i.drives_in_doubt:
        r.append("drive_reply_late")
    if not i.off_path_ready:
        r.append("watchdog_not_ready")
    if i.latched_faults:
        r.append("fault_latched")
    if r:
        return Verdict(0.0, False, tuple(r))
    return Verdict(float(i.requested_level), True, ())


def screen_plane(
    trusted: bool, score: float, correlation_threshold: float, plane_error_mm: float | None, power_limit_mm: float
) -> str | None:
    """One plane's frame, judged alone the moment it is tracked (the other plane's may still be
    on its way): the reason it already forbids power, or None. Each reason implies a failed
    condition of :func:`evaluate` for the whole cycle: a plane not trusted, its correlation
    under the threshold, or its own view of the servo error (never more than the 3-D error)
    at or past ``power_limit_mm``, where the power law gives zero. So an early off is never
    undone by the cycle's verdict."""
    if not trusted:
        return "tracking_not_trusted"
    if not (math.isfinite(score) and score >= correlation_threshold):
        return "correlation_low"
    if plane_error_mm is None or not math.isfinite(plane_error_mm) or plane_error_mm >= power_limit_mm:
        return "servo_error_over_limit"
    return None

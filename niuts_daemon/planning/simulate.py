"""A plan executed offline on a simulated 5-DOF robot, with the ground truth of where power went.

The robot's joints move toward the executor's joint targets at their ``max_speed`` (Table 2),
the true focus is their forward kinematics, and the executor sees it through a measurement
with Gaussian noise (``noise_mm``, the tracking/encoder error). Power is on in a cycle only if
the executor asked for it and the interlocks of the cycle would allow it (monitoring holds,
the *measured* focus within tolerance). Image monitoring can drop out (``dropouts``: start, length
in s). The result is the executor's record and, beside it, the truth: for every spot the true
focus while power was on, which is what ``niuts plan evaluate --delivered`` should be judged on.

This is the issue's execution check without the daemon; in the daemon the cycle steps the same
executor with the room's (or the robot's) real feedback.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from niuts_daemon.planning.execute import ExecParams, Observation, Phase, PlanExecutor
from niuts_daemon.planning.plan import Plan


@dataclass
class SimResult:
    """The executor (its record), the true delivered record, and the run's duration."""

    executor: PlanExecutor
    truth: dict
    duration_s: float
    power_on_s: float


def simulate(
    plan: Plan,
    kin=None,
    dt: float = 1 / 30,
    noise_mm: float = 0.2,
    dropouts: tuple[tuple[float, float], ...] = (),
    params: ExecParams | None = None,
    seed: int = 0,
    t_max: float = 3600.0,
) -> SimResult:
    """Run the plan to DONE (or ABORTED, or t_max) on the simulated robot."""
    if kin is None:
        from niuts_daemon.robot import five_dof

        kin = five_dof.FiveDofParallel(five_dof.robot())
    rng = np.random.default_rng(seed)
    ex = PlanExecutor(plan, params)
    q = np.asarray(plan.spots[0].joints, dtype=float).copy()
    q[1:] += 5.0  # start a little away from the first spot
    vmax = kin.limits.vmax
    true_sum = [np.zeros(3) for _ in plan.spots]
    true_s = [0.0 for _ in plan.spots]
    power = False
    last_spot = 0
    t = 0.0
    on_s = 0.0
    while t < t_max:
        focus = kin.forward(q)[:3, 3]
        if power:  # the interval that just ended had power: it went where the focus truly was
            true_sum[last_spot] += dt * focus
            true_s[last_spot] += dt
            on_s += dt
        measured = focus + rng.normal(0.0, noise_mm, 3)
        monitor = not any(a <= t < a + d for a, d in dropouts)
        cmd = ex.step(Observation(t, tuple(measured), monitor, power))
        if cmd.phase in (Phase.DONE, Phase.ABORTED):
            break
        err = float(np.linalg.norm(measured - np.asarray(plan.spots[cmd.spot].focus_mm)))
        power = cmd.level > 0 and monitor and err <= ex.p.tolerance_mm
        last_spot = cmd.spot
        if cmd.joints is not None:
            step = np.asarray(cmd.joints) - q
            q = q + np.clip(step, -vmax * dt, vmax * dt)
        t += dt
    truth = {
        "spots": [
            {
                "focus_mm": (s / d).tolist() if d > 0 else None,
                "delivered_s": round(d, 6),
                "planned_s": sp.duration_s,
            }
            for s, d, sp in zip(true_sum, true_s, plan.spots, strict=True)
        ]
    }
    return SimResult(ex, truth, t, on_s)

#!/usr/bin/env python3
"""The follow-and-irradiate loop in simulated time: where the servo error comes from, and what
each power law makes of it (duty against the true error), free of the machine's load.

``bench/treatment.py`` runs the real thing (the room, the daemon, every transport) and so
measures whatever the machine's load does to it. This bench keeps only the loop's own
dynamics, with the daemon's real stages: the breathing (:mod:`simroom.patient`), a frame every
period captured at ``t_k`` and estimated ``--latency-ms`` later with Gaussian tracking noise
(``--noise-mm`` per axis, each plane's in-plane view from the same noisy error), the
breathing-pattern forecast (:class:`BreathingPredictor`), the servo (:func:`stages.servo`, with
or without the velocity feed-forward), drives that reach each setpoint by linear interpolation
over the next period (CiA 402 cyclic synchronous position; the room's command-to-motion of one
period), and the power law (the margin law, or :class:`PredictedErrorLaw`), whose level acts
from its write to the next. The true error (focus to target) is sampled every millisecond.

Per case: the servo error's distribution, its parts (p95: how far the target moves during
the frame's age, the forecast's error at its horizon, and the command's own error: where it
puts the focus against where the target is when the drive gets there), and per power law the duty, the true error while on (median,
p99, max) and the time on with the error over the limit.

    python bench/duty_model.py --json bench/results/duty_model.json
    python bench/duty_model.py --amplitudes 15 --rates 30 --seconds 60 --sweep
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]

import numpy as np  # noqa: E402

from niuts_daemon.power_law import PredictedErrorLaw  # noqa: E402
from niuts_daemon.robot import kinematics  # noqa: E402
from niuts_daemon.stages import ServoState, TargetEstimate, power_request, servo  # noqa: E402
from niuts_daemon.stats import write_json  # noqa: E402
from niuts_daemon.tracking.forecast import BreathingPredictor  # noqa: E402
from simroom.patient import Breathing, BreathingParams  # noqa: E402

LIMIT = 1.5
KIN = kinematics.build(kinematics.xyz_robot())
VMAX = np.full(3, 45.2)
AMAX = np.full(3, 500.0)
NORMALS = (np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))  # the centre and the lateral plane


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else None


def simulate(amp: float, rate: float, gain: float, ff: bool, laws: dict, args, seed: int = 1) -> dict:
    """One case: (the servo's figures, per law name its duty and true error while on)."""
    rng = np.random.default_rng(seed)
    br = Breathing(BreathingParams((amp, 0.1 * amp, 0.4 * amp), 4.0, 2, 0.1, seed=seed))
    P = 1.0 / rate
    lat = args.latency_ms / 1e3
    focus0 = KIN.forward(np.zeros(3))[:3, 3]
    target = lambda t: focus0 + br.displacement(t)  # noqa: E731  (the tracked tissue starts at the focus)
    pred = BreathingPredictor(rate)
    st = ServoState()
    q_from, q_to, t_cmd = np.zeros(3), np.zeros(3), 0.0
    level = {k: 0.0 for k in laws}
    recent = {k: [] for k in laws}
    pl = {
        k: PredictedErrorLaw(LIMIT, P, confidence=v[1], model_margin_mm=v[2], adaptive=v[3] if len(v) > 3 else False)
        for k, v in laws.items()
        if v[0] == "predicted"
    }
    n = int(args.seconds * rate)
    settle = int(args.settle * rate)
    fine = []  # (true error, per law: on) at each millisecond after the settle time
    parts = {"age": [], "prediction": [], "at_effect": []}

    def q_at(t):  # the drive interpolates to its setpoint over one period from the command
        a = min(max((t - t_cmd) / P, 0.0), 1.0)
        return q_from + (q_to - q_from) * a

    for k in range(n):
        t_cap = k * P
        t_est = t_cap + lat
        # the millisecond samples up to this cycle's write: the last write's levels act in them
        if k > 0:
            for t in np.arange(t_est - P, t_est, 1e-3):
                if k >= settle:
                    e = float(np.linalg.norm(target(t) - KIN.forward(q_at(t))[:3, 3]))
                    fine.append((e, *(level[x] > 0 for x in laws)))
        focus_cap = KIN.forward(q_at(t_cap))[:3, 3]
        e_true = target(t_cap) - focus_cap
        e_meas = e_true + rng.normal(0.0, args.noise_mm, 3)
        views = tuple(float(np.linalg.norm(e_meas - nn * float(nn @ e_meas))) for nn in NORMALS)
        est = TargetEstimate(True, e_meas, focus_cap + e_meas, focus_cap, 0.0, 0.9, plane_errors_mm=views)
        pred.add(t_cap, est.target_mm)
        horizon = (t_est - t_cap) + (args.lead_ff_ms if ff else args.lead_ms) / 1e3
        predicted = pred.predict(horizon) if pred.ready else None
        gv = None
        if ff:
            ahead = pred.predict(horizon + P) if predicted is not None else None
            gv = (ahead - predicted) / P if ahead is not None else st.velocity
        st, cmd = servo(
            st, est, q_at(t_est), KIN, VMAX, gain, P, True, t=t_cap, lead_s=horizon, amax=AMAX,
            predicted=predicted, goal_velocity=gv,
        )  # fmt: skip
        if k >= settle and predicted is not None:
            goal_t = t_cap + horizon
            parts["age"].append(float(np.linalg.norm(target(t_est) - target(t_cap))))
            parts["prediction"].append(float(np.linalg.norm(predicted - target(goal_t))))
            # where the command puts the focus against where the target is when the drive gets there
            parts["at_effect"].append(float(np.linalg.norm(KIN.forward(cmd.setpoint)[:3, 3] - target(t_est + P))))
        q_from, q_to, t_cmd = q_at(t_est), np.asarray(cmd.setpoint, float), t_est
        for x, (kind, *_rest) in laws.items():
            if kind == "margin":
                level[x] = power_request(0.5, est, LIMIT - _rest[1], recent=tuple(recent[x][-2:]))
                recent[x].append(est.worst_error_mm)
            else:
                pl[x].observe(t_cap, est.error_mm)
                level[x] = pl[x].level(0.5, est)
                pl[x].wrote(t_est, t_cap)
    f = np.asarray(fine, dtype=float)
    err = f[:, 0]
    out = {
        "breathing_pp_mm": amp,
        "frame_rate_hz": rate,
        "gain": gain,
        "feed_forward": ff,
        "servo_error_mm": {
            "median": _pct(err, 50),
            "p95": _pct(err, 95),
            "p99": _pct(err, 99),
            "max": float(err.max()),
        },
        "parts_p95_mm": {k: _pct(v, 95) for k, v in parts.items()},
        "laws": {},
    }
    for i, x in enumerate(laws):
        on = f[:, 1 + i] > 0
        e_on = err[on]
        out["laws"][x] = {
            "duty": float(on.mean()),
            "true_error_on_mm": {
                "median": _pct(e_on, 50),
                "p99": _pct(e_on, 99),
                "max": float(e_on.max()) if len(e_on) else None,
            },
            "on_ms_over_limit": int((e_on > LIMIT).sum()),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the cases, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--amplitudes", default="10,15,25", help="breathing peak to peak along the body axis, mm")
    ap.add_argument("--rates", default="15,30", help="frame rates, frames/s")
    ap.add_argument("--seconds", type=float, default=120.0, help="simulated time per case, s")
    ap.add_argument("--settle", type=float, default=15.0, help="not scored: the forecast's pattern fills, s")
    ap.add_argument("--noise-mm", type=float, default=0.08, help="tracking noise per axis (sigma), mm")
    ap.add_argument("--latency-ms", type=float, default=22.0, help="capture to the cycle's write, ms")
    ap.add_argument("--lead-ms", type=float, default=20.0, help="servo.lead_s without feed-forward, ms")
    ap.add_argument(
        "--lead-ff-ms",
        type=float,
        default=0.0,
        help="servo.lead_s with feed-forward, ms: the feed-forward step already times the command for the end of "
        "the drive's interpolation period, so only a delay beyond it belongs here",
    )
    ap.add_argument("--gain15", type=float, default=0.4)
    ap.add_argument("--gain30", type=float, default=0.7)
    ap.add_argument("--feed-forward", choices=("both", "yes", "no"), default="both", help="servo.feed_forward cases")
    ap.add_argument("--sweep", action="store_true", help="also the predicted law at several confidences and margins")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    laws = {
        "margin": ("margin", None, 0.6),
        "predicted": ("predicted", 0.9, 0.5),
    }
    if args.sweep:
        for c in (0.9, 0.99, 0.999):
            for m in (0.0, 0.1, 0.25, 0.5):
                laws[f"predicted c={c} m={m}"] = ("predicted", c, m)
    cases = []
    print(
        "| breathing | fps | feed-forward | servo err median / p99 / max mm | law | duty % | true err on median / p99 / max mm | on ms > limit |"
    )
    print("| --- | ---: | --- | --- | --- | ---: | --- | ---: |")
    for rate in [float(x) for x in args.rates.split(",")]:
        gain = args.gain15 if rate <= 20 else args.gain30
        for amp in [float(x) for x in args.amplitudes.split(",")]:
            for ff in {"both": (False, True), "yes": (True,), "no": (False,)}[args.feed_forward]:
                r = simulate(amp, rate, gain, ff, laws, args)
                cases.append(r)
                s = r["servo_error_mm"]
                for x, lw in r["laws"].items():
                    e = lw["true_error_on_mm"]
                    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
                    print(
                        f"| {amp:g} mm | {rate:g} | {'yes' if ff else 'no'} | {s['median']:.2f} / {s['p99']:.2f} / {s['max']:.2f} "
                        f"| {x} | {100 * lw['duty']:.1f} | {fmt(e['median'])} / {fmt(e['p99'])} / {fmt(e['max'])} | {lw['on_ms_over_limit']} |",
                        flush=True,
                    )
    if args.json:
        write_json(args.json, {"args": vars(args), "cases": cases})
    return 0


if __name__ == "__main__":
    sys.exit(main())

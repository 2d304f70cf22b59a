"""Closed-loop latency and cost of TN-MPC + UKF/EKF against the MPC on the analytic model and the LQR.

    .venv/bin/python tools/bench_control.py [--runs 5] [--model DIR] [--starts 20]

1. Latency: per control step, estimator update + MPC solve (the `step_ms` of `tnctl control`),
   over whole 5 s episodes from the paper's start; the median and p95 of each run, then the
   median over `--runs` runs; and what each part costs (estimator, batched rollout + Jacobian,
   QP, the rest of the MPC).
2. Micro-benchmarks in the same process: one TN step at batch 1 and at the rollout's batch
   `1 + N m`, and the box QP of a recorded episode solved by the numpy active-set solver vs the same
   algorithm written with torch ops (the baseline that chose numpy).
3. Closed-loop cost (`tnctl control --json` "cost") on the same scenarios for TN-MPC + UKF, TN-MPC
   + EKF, TN-MPC + UKF without the terminal cost, the MPC on the analytic model with full state and
   the full-state LQR: regulation from the paper's start and tracking to theta1 = 0.7, theta2 = -1.4.
4. Success rate from `--starts` random starts (|theta| <= 0.15 rad, at rest, estimator from zero),
   at the default measurement noise and at twice it.

Prints tables and one JSON line. The machine is shared: quote medians.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import os
import statistics
import time

import numpy as np
import torch

from tnctl.experiments.control_settings import ControlSettings
from tnctl.sim.model import PlantSpec
from tnctl.experiments.closed_loop import load_tn, run_control
from tnctl.control.controllers import TIMING_PARTS
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.qp import solve_box_qp

PERIOD_MS = 10.0
STEP, STEP_CPU = TIMING_PARTS.index("step"), TIMING_PARTS.index("step_cpu")


def latency(net, estimator: str, runs: int, duration: float) -> dict:
    per_run = []
    for seed in range(runs):
        res = run_control(ControlSettings(controller="mpc", estimator=estimator, duration=duration, seed=seed), tn=net)
        t = res.trace.arrays()["timing"] * 1e3
        per_run.append(
            {
                "median": float(np.median(t[:, STEP])),
                "p95": float(np.percentile(t[:, STEP], 95)),
                "cpu_median": float(np.median(t[:, STEP_CPU])),
                "cpu_p95": float(np.percentile(t[:, STEP_CPU], 95)),
                "parts": {p: float(np.median(t[:, i])) for i, p in enumerate(TIMING_PARTS)},
                "success": res.metrics["success"],
            }
        )
    med = statistics.median(r["median"] for r in per_run)
    p95 = statistics.median(r["p95"] for r in per_run)
    cpu_med = statistics.median(r["cpu_median"] for r in per_run)
    cpu_p95 = statistics.median(r["cpu_p95"] for r in per_run)
    parts = {p: statistics.median(r["parts"][p] for r in per_run) for p in TIMING_PARTS}
    parts["mpc_other"] = parts["mpc"] - parts["rollout"] - parts["qp"]
    return {
        "step_ms_median": med,
        "step_ms_p95": p95,
        "step_cpu_ms_median": cpu_med,
        "step_cpu_ms_p95": cpu_p95,
        "fraction_of_period": med / PERIOD_MS,
        "parts_ms_median": parts,
        "per_run_median_ms": [r["median"] for r in per_run],
        "all_succeeded": all(r["success"] for r in per_run),
    }


def _median_us(fn, n: int = 300, reps: int = 7) -> float:
    for _ in range(20):
        fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(out)


def torch_box_qp(h: torch.Tensor, g: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, max_iter: int = 30) -> torch.Tensor:
    """The baseline: `tnctl.control.mpc.solve_box_qp`'s primal-dual active set written with torch ops."""
    z = torch.linalg.solve(h, -g)
    up, low = z > hi, z < lo
    if not bool((up | low).any()):
        return z
    dinv = 1.0 / torch.diagonal(h)
    for _ in range(max_iter):
        free = ~(up | low)
        z = torch.where(up, hi, lo)
        fi, ai = free.nonzero().squeeze(1), (~free).nonzero().squeeze(1)
        if len(fi):
            z[fi] = torch.linalg.solve(h[fi][:, fi], -(g[fi] + h[fi][:, ai] @ z[ai]))
        lam = -(h @ z + g)
        lam[fi] = 0.0
        est = z + lam * dinv
        new_up, new_low = est > hi + 1e-12, est < lo - 1e-12
        if bool((new_up == up).all()) and bool((new_low == low).all()):
            break
        up, low = new_up, new_low
    return torch.clamp(z, lo, hi)


def micro(net) -> dict:
    from tnctl.control.mpc import MPC
    from tnctl.control.targets import make_target
    from tnctl.models.adapted import AdaptedTN

    lo, hi = np.array([-1.5, -1.5]), np.array([1.5, 1.5])
    adapted = AdaptedTN(net)
    cfg = MPCConfig()
    nb = 1 + cfg.horizon * 2
    out = {}
    with torch.inference_mode():
        for b in (1, nb):
            x = torch.zeros(b, 4, dtype=torch.float64)
            u = torch.zeros(b, 2, dtype=torch.float64)
            out[f"tn_step_batch{b}_us"] = _median_us(lambda x=x, u=u: net.step(x, u))
            out[f"adapted_tn_step_batch{b}_us"] = _median_us(lambda x=x, u=u: adapted.step(x, u))
    # QPs of a real episode: record them by wrapping the solver once.
    mpc = MPC(adapted, lo, hi, make_target(adapted, np.zeros(2), lo, hi), cfg)
    problems = []
    x = np.array([0.1, -0.1, 0.0, 0.0])
    u_prev = np.zeros(2)
    with torch.inference_mode():
        for _ in range(150):
            plan = mpc._plan.copy()
            xp, jac = mpc._rollout(x, plan)
            err = xp - mpc._xt_v
            wj = mpc._w_big @ jac
            b = mpc._b_eff.copy()
            b[:2] += mpc._s0 @ u_prev
            problems.append((jac.T @ wj + mpc._hu_reg, wj.T @ err + mpc._hu @ plan - b, mpc._lo_v - plan, mpc._hi_v - plan))
            sol = mpc.solve(x, u_prev)
            u_prev = sol.u
            x = adapted.step(torch.from_numpy(x)[None], torch.from_numpy(u_prev)[None])[0].numpy()
    # a few with active bounds, as in a saturated transient
    problems += [(h, g * 50.0, lo_, hi_) for h, g, lo_, hi_ in problems[:20]]
    tp = [tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in p) for p in problems]
    out["qp_numpy_us"] = _median_us(lambda: [solve_box_qp(*p) for p in problems], n=3) / len(problems)
    out["qp_torch_us"] = _median_us(lambda: [torch_box_qp(*p) for p in tp], n=3) / len(problems)
    out["qp_torch_over_numpy"] = out["qp_torch_us"] / out["qp_numpy_us"]
    dev = max(float(np.abs(solve_box_qp(*p)[0] - torch_box_qp(*q).numpy()).max()) for p, q in zip(problems, tp, strict=True))
    out["qp_numpy_vs_torch_max_abs_diff"] = dev
    out["rollout_jacobian_us"] = _median_us(lambda: mpc._rollout(x, mpc._plan))
    return out


def costs(net, duration: float) -> dict:
    from tnctl.sim.analytic import LagrangianModel
    from tnctl.sim.dynamics import AnalyticDynamics
    from tnctl.sim.model import build
    from tnctl.sim.params import PhysicalParams

    analytic = AnalyticDynamics(LagrangianModel(PhysicalParams.from_model(build().model)), substeps=2)
    scenarios = {"regulation": (0.0, 0.0), "tracking": (0.7, -1.4)}
    # (settings, model): the TN rows against the analytic-model rows separate the cost of learning;
    # the estimator rows against the full-state rows the cost of estimation.
    variants = {
        "tn_mpc_ukf": ({"controller": "mpc", "estimator": "ukf"}, net),
        "tn_mpc_ekf": ({"controller": "mpc", "estimator": "ekf"}, net),
        "tn_mpc_ukf_no_terminal": ({"controller": "mpc", "estimator": "ukf", "mpc": MPCConfig(terminal=False)}, net),
        "tn_mpc_full_state": ({"controller": "mpc", "estimator": "none"}, net),
        "analytic_mpc_ukf": ({"controller": "mpc", "estimator": "ukf"}, analytic),
        "mpc_analytic_full_state": ({"controller": "mpc-analytic"}, None),
        "lqr_full_state": ({"controller": "lqr"}, None),
    }
    out: dict = {}
    for sname, target in scenarios.items():
        out[sname] = {}
        for vname, (kw, model) in variants.items():
            m = run_control(ControlSettings(target=target, duration=duration, **kw), tn=model).metrics
            keys = ("success", "settle_time_s", "cost", "torque_saturation_fraction", "fallbacks", "steady_offset", "estimate_bias")
            out[sname][vname] = {k: m[k] for k in keys}
        base = out[sname]["lqr_full_state"]["cost"]
        for v in out[sname].values():
            v["cost_over_lqr"] = v["cost"] / base
    return out


def success_rate(net, starts: int, duration: float) -> dict:
    rng = np.random.default_rng(2024)
    thetas = rng.uniform(-0.15, 0.15, (starts, 2))
    out = {}
    for label, noise in (("default_noise", 0.002), ("twice_noise", 0.004)):
        res = []
        for i, th in enumerate(thetas):
            m = run_control(
                ControlSettings(init=(th[0], th[1], 0.0, 0.0), duration=duration, seed=100 + i, plant=PlantSpec(meas_noise=noise)), tn=net
            ).metrics
            res.append((m["success"], m["settle_time_s"], m["fallbacks"], m["torques_within_limits"]))
        ok = [r[0] for r in res]
        settle = [r[1] for r in res if r[0] and r[1] is not None]
        out[label] = {
            "meas_noise": noise,
            "success_rate": float(np.mean(ok)),
            "successes": int(sum(ok)),
            "starts": starts,
            "settle_time_s_max": max(settle) if settle else None,
            "fallbacks": int(sum(r[2] for r in res)),
            "torques_within_limits": all(r[3] for r in res),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="latency runs (episodes) per estimator")
    ap.add_argument("--duration", type=float, default=5.0, help="episode length, s")
    ap.add_argument("--model", default=None, help="Tustin-Net folder (default: the shipped model)")
    ap.add_argument("--starts", type=int, default=20, help="random starts for the success rate (0: skip)")
    ap.add_argument("--skip-costs", action="store_true", help="latency and micro-benchmarks only")
    args = ap.parse_args()
    torch.set_num_threads(1)
    net = load_tn(args.model)
    result: dict = {"runs": args.runs, "duration_s": args.duration, "model": args.model or "assets/models/tn_nominal"}
    result["load_average_start"] = os.getloadavg()
    result["latency"] = {est: latency(net, est, args.runs, args.duration) for est in ("ukf", "ekf")}
    result["micro"] = micro(net)
    if not args.skip_costs:
        result["cost"] = costs(net, args.duration)
    if args.starts:
        result["random_starts"] = success_rate(net, args.starts, args.duration)
    result["load_average_end"] = os.getloadavg()

    la0, la1 = result["load_average_start"][0], result["load_average_end"][0]
    print(f"latency per control step (estimator + MPC), median over {args.runs} episodes of {args.duration:g} s")
    print(f"(machine load average {la0:.2f} at the start, {la1:.2f} at the end, 2 cores)")
    head = f"{'estimator':10}{'median ms':>11}{'p95 ms':>9}{'of 10 ms':>10}{'CPU med':>9}{'CPU p95':>9}"
    print(head + f"{'estim.':>9}{'rollout':>9}{'QP':>8}{'MPC rest':>10}")
    for est, r in result["latency"].items():
        p = r["parts_ms_median"]
        print(
            f"{est:10}{r['step_ms_median']:11.3f}{r['step_ms_p95']:9.3f}{100 * r['fraction_of_period']:9.1f}%"
            f"{r['step_cpu_ms_median']:9.3f}{r['step_cpu_ms_p95']:9.3f}"
            f"{p['estimator']:9.3f}{p['rollout']:9.3f}{p['qp']:8.3f}{p['mpc_other']:10.3f}"
        )
    mi = result["micro"]
    print("\nmicro-benchmarks (us, median)")
    for k, v in mi.items():
        print(f"  {k:36}{v:12.4g}")
    if "cost" in result:
        print("\nclosed-loop cost (sum of e'Qe + (u-u_ss)'R(u-u_ss), Q=diag(10,10,1,1), R=I), nominal plant")
        print(f"{'scenario':12}{'controller':26}{'success':>8}{'settle s':>9}{'cost':>10}{'/ LQR':>8}{'offset th1':>12}{'offset th2':>12}")
        for s, rows in result["cost"].items():
            for v, r in rows.items():
                st = "-" if r["settle_time_s"] is None else f"{r['settle_time_s']:.2f}"
                off = r["steady_offset"]
                print(
                    f"{s:12}{v:26}{r['success']!s:>8}{st:>9}{r['cost']:10.3f}{r['cost_over_lqr']:8.3f}"
                    f"{off['shoulder']:12.2e}{off['elbow']:12.2e}"
                )
    if "random_starts" in result:
        print(f"\nsuccess from {args.starts} random starts |theta| <= 0.15 rad (TN-MPC + UKF, estimator from zero)")
        for label, r in result["random_starts"].items():
            n_ok, slow = f"{r['successes']}/{r['starts']}", r["settle_time_s_max"]
            print(
                f"  {label:14} meas noise {r['meas_noise']:.3f} rad: {n_ok}, slowest settle {slow} s, "
                f"fallbacks {r['fallbacks']}, torques within limits: {r['torques_within_limits']}"
            )
    print(json.dumps(result, default=float))


if __name__ == "__main__":
    main()

"""The general QP solvers on the MPC's own QPs: DAQP against ProxQP (proxsuite's dense backend).

Collects every QP that the constrained MPC (`tnctl.control.mpc`) solves in closed loop on the double
pendulum's analytic model (state bounds, a slew limit, both; horizons 5 and 20), then solves each one again
with both solvers: time per solve (median over repeats, then median and p95 over the QPs), failures (no
optimum reported, a constraint violated by more than 1e-8, or an objective above the best feasible one's by
more than 1e-6 relative + 1e-3, the slack price times that tolerance). Prints a table and one JSON line.

    PYTHONPATH=. python tools/bench_qp.py [--repeats 7] [--steps 150]

ProxQP is not a tnctl dependency (`pip install proxsuite`); without it only DAQP is timed.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from collections.abc import Callable

import numpy as np
import torch

import tnctl.control.mpc as mpc_module
from tnctl.control.mpc import MPC
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.qp import DAQP_SETTINGS
from tnctl.control.targets import make_target
from tnctl.sim.analytic import LagrangianModel, PhysicalParams
from tnctl.sim.dynamics import AnalyticDynamics
from tnctl.sim.model import PlantSpec, build

QP = tuple[np.ndarray, ...]  # h, g, lb, ub, a, bl, bu
#: Infinite bounds for ProxQP, which wants finite numbers (its own convention for "none").
PROX_INF = 1e20
#: Both solvers are asked for 1e-9 feasibility; a violation beyond 1e-8 is a failure (at the slack price 1e5,
#: 1e-6 of violation buys 0.1 in objective: a "better" objective from an infeasible point means nothing).
FEAS_TOL, OBJ_TOL = 1e-8, 1e-6
#: What that feasibility tolerance can buy in objective at the slack price: two feasible solutions this close
#: in objective are the same optimum.
OBJ_SLACK = MPCConfig().constraint_penalty * FEAS_TOL


def solve_daqp(qp: QP) -> tuple[np.ndarray, bool]:
    import daqp

    h, g, lb, ub, a, bl, bu = qp
    z, _, flag, _ = daqp.solve(h, g, a, np.concatenate([ub, bu]), np.concatenate([lb, bl]), **DAQP_SETTINGS)
    return np.asarray(z), flag == 1


def solve_prox(qp: QP, closest_feasible: bool = False) -> tuple[np.ndarray, bool]:
    """ProxQP, dense; with `closest_feasible` its `primal_infeasibility_solving` mode, since with the defaults it
    declares the MPC's penalised QPs (slack price 1e5) primal infeasible although DAQP solves them."""
    import proxsuite

    h, g, lb, ub, a, bl, bu = qp
    fin = np.clip
    res = proxsuite.proxqp.dense.solve(
        H=h, g=g, A=None, b=None, C=a, l=fin(bl, -PROX_INF, PROX_INF), u=fin(bu, -PROX_INF, PROX_INF),
        l_box=fin(lb, -PROX_INF, PROX_INF), u_box=fin(ub, -PROX_INF, PROX_INF), eps_abs=1e-9, eps_rel=0.0, max_iter=1000,
        primal_infeasibility_solving=closest_feasible,
    )  # fmt: skip
    good = (proxsuite.proxqp.PROXQP_SOLVED, proxsuite.proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
    return np.asarray(res.x), res.info.status in good


SOLVERS: dict[str, Callable[[QP], tuple[np.ndarray, bool]]] = {
    "daqp": solve_daqp,
    "proxsuite": solve_prox,
    "proxsuite-pis": lambda qp: solve_prox(qp, closest_feasible=True),
}
if importlib.util.find_spec("proxsuite") is None:
    SOLVERS = {"daqp": solve_daqp}


def collect(steps: int) -> dict[str, list[QP]]:
    """The QPs of closed-loop runs of the constrained MPC, by scenario."""
    plant = build(PlantSpec())
    dyn = AnalyticDynamics(LagrangianModel(PhysicalParams.from_model(plant.model)), substeps=2)
    lo, hi = plant.mechanism.torque_min, plant.mechanism.torque_max
    target = make_target(dyn, np.zeros(2), lo, hi)
    scenarios = {
        "bounds N=5": MPCConfig(state_lo=(-np.inf, -0.01), state_hi=(np.inf, 0.01)),
        "slew N=5": MPCConfig(du_max=(0.05, 0.05)),
        "both N=5": MPCConfig(state_lo=(-0.35, -0.01), state_hi=(0.35, 0.01), du_max=(0.1, 0.1)),
        "both N=20": MPCConfig(horizon=20, state_lo=(-0.35, -0.01), state_hi=(0.35, 0.01), du_max=(0.1, 0.1)),
    }
    out: dict[str, list[QP]] = {}
    real = mpc_module.solve_qp
    for name, cfg in scenarios.items():
        qps: list[QP] = []

        def record(*qp: np.ndarray, _qps: list[QP] = qps) -> tuple[np.ndarray, int, bool]:
            _qps.append(tuple(np.array(v, dtype=float) for v in qp))
            return real(*qp)

        mpc_module.solve_qp = record  # type: ignore[assignment]
        try:
            mpc = MPC(dyn, lo, hi, target, cfg)
            x, u = np.array([0.3, 0.0, 0.0, 0.0]), np.zeros(2)
            for _ in range(steps):
                sol = mpc.solve(x, u)
                u = sol.u
                with torch.inference_mode():
                    x = dyn.step(torch.from_numpy(x)[None], torch.from_numpy(u)[None])[0].numpy().copy()
        finally:
            mpc_module.solve_qp = real
        out[name] = qps
    return out


def objective(qp: QP, z: np.ndarray) -> float:
    h, g = qp[0], qp[1]
    return float(0.5 * z @ h @ z + g @ z)


def infeasibility(qp: QP, z: np.ndarray) -> float:
    _, _, lb, ub, a, bl, bu = qp
    az = a @ z
    return float(max(np.max(lb - z, initial=0), np.max(z - ub, initial=0), np.max(bl - az, initial=0), np.max(az - bu, initial=0)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--steps", type=int, default=150)
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for scenario, qps in collect(args.steps).items():
        times: dict[str, list[float]] = {s: [] for s in SOLVERS}
        fails = dict.fromkeys(SOLVERS, 0)
        for qp in qps:
            sols = {}
            for name, solve in SOLVERS.items():
                runs = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    z, ok = solve(qp)
                    runs.append(time.perf_counter() - t0)
                times[name].append(float(np.median(runs)))
                sols[name] = (z, ok)
            best = min(objective(qp, z) for z, ok in sols.values() if ok and infeasibility(qp, z) <= FEAS_TOL)
            for name, (z, ok) in sols.items():
                bad_obj = objective(qp, z) > best + OBJ_TOL * max(1.0, abs(best)) + OBJ_SLACK
                if not ok or not np.all(np.isfinite(z)) or infeasibility(qp, z) > FEAS_TOL or bad_obj:
                    fails[name] += 1
        nz, nrows = qps[0][0].shape[0], qps[0][4].shape[0]
        for name in SOLVERS:
            t = np.array(times[name]) * 1e6
            rows.append({
                "scenario": scenario, "variables": nz, "rows": nrows, "qps": len(qps), "solver": name,
                "median_us": float(np.median(t)), "p95_us": float(np.percentile(t, 95)), "failures": fails[name],
            })  # fmt: skip
    print(f"{'scenario':<12} {'vars':>5} {'rows':>5} {'QPs':>5} {'solver':<14} {'median us':>10} {'p95 us':>10} {'failures':>9}")
    for r in rows:
        print(
            f"{r['scenario']:<12} {r['variables']:>5} {r['rows']:>5} {r['qps']:>5} {r['solver']:<14} {r['median_us']:>10.1f} "
            f"{r['p95_us']:>10.1f} {r['failures']:>9}"
        )
    print(json.dumps({"bench": "qp", "repeats": args.repeats, "rows": rows}))


if __name__ == "__main__":
    main()

"""The general QP (DAQP) against KKT and scipy, and the MPC's state bounds, slew limit and fallback on it."""

import numpy as np
import pytest
import torch
from scipy.optimize import Bounds, LinearConstraint, minimize

import tnctl.control.mpc as mpc_module
from tnctl.control.mpc import MPC
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.qp import solve_qp, solve_qp_duals
from tnctl.control.targets import make_target
from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.dynamics import AnalyticDynamics
from tnctl.sim.errors import ConfigError

LO, HI = np.array([-1.5, -1.5]), np.array([1.5, 1.5])


def random_qp(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A strictly convex QP whose unconstrained minimiser lies well outside a box and some rows (so both bind)."""
    n, p = int(rng.integers(3, 9)), int(rng.integers(2, 6))
    m = rng.normal(size=(n, n))
    h = m @ m.T + 0.1 * np.eye(n)
    g = rng.normal(scale=5.0, size=n)
    lb, ub = -rng.uniform(0.2, 1.0, n), rng.uniform(0.2, 1.0, n)
    lb[rng.random(n) < 0.2] = -np.inf  # some one-sided bounds
    a = rng.normal(size=(p, n))
    bl, bu = -rng.uniform(0.1, 0.5, p), rng.uniform(0.1, 0.5, p)  # z = 0 is feasible: the problem is too
    bu[rng.random(p) < 0.3] = np.inf
    return h, g, lb, ub, a, bl, bu


def kkt_residual(qp: tuple[np.ndarray, ...], z: np.ndarray, lam: np.ndarray) -> dict[str, float]:
    h, g, lb, ub, a, bl, bu = qp
    n = len(z)
    lam_b, lam_r = lam[:n], lam[n:]
    az = a @ z
    stat = h @ z + g + lam_b + a.T @ lam_r  # DAQP's sign: lam > 0 at an upper bound, < 0 at a lower one
    prim = max(np.max(lb - z), np.max(z - ub), np.max(bl - az), np.max(az - bu), 0.0)
    gap_b = np.where(lam_b > 0, ub - z, np.where(lam_b < 0, z - lb, 0.0))
    gap_r = np.where(lam_r > 0, bu - az, np.where(lam_r < 0, az - bl, 0.0))
    comp = float(np.max(np.abs(np.concatenate([lam_b * gap_b, lam_r * gap_r]))))
    return {"stationarity": float(np.max(np.abs(stat))), "primal": float(prim), "complementarity": comp}


def test_general_qp_meets_kkt_and_matches_scipy_on_300_binding_problems():
    rng = np.random.default_rng(0)
    done = tried = restarts = 0
    while done < 300:
        tried += 1
        assert tried < 3000, f"only {done} problems with binding box and rows in {tried} draws"
        qp = random_qp(rng)
        h, g, lb, ub, a, bl, bu = qp
        z, lam, _, ok = solve_qp_duals(*qp)
        assert ok
        n = len(z)
        if not (np.any(lam[:n] != 0) and np.any(lam[n:] != 0)):
            continue  # not both kinds binding: draw again
        res = kkt_residual(qp, z, lam)
        scale = 1.0 + np.max(np.abs(g))
        assert res["stationarity"] < 1e-9 * scale and res["primal"] < 1e-9 and res["complementarity"] < 1e-8 * scale, res
        # the reference: scipy's SLSQP from the origin, told nothing of DAQP's answer; where its line search gives
        # up (now and then), SLSQP again from scipy's interior-point solution (trust-constr, accurate to ~1e-6 only)
        low, up = np.isfinite(bl), np.isfinite(bu)
        cons = [{"type": "ineq", "fun": lambda x, a=a[low], b=bl[low]: a @ x - b, "jac": lambda x, a=a[low]: a},
                {"type": "ineq", "fun": lambda x, a=a[up], b=bu[up]: b - a @ x, "jac": lambda x, a=a[up]: -a}]  # fmt: skip
        box = [(lo if np.isfinite(lo) else None, hi) for lo, hi in zip(lb, ub, strict=True)]

        def f(x, h=h, g=g):
            return 0.5 * x @ h @ x + g @ x

        def slsqp(x0, h=h, g=g, box=box, cons=cons, f=f):
            opts = {"ftol": 1e-12, "maxiter": 500}
            return minimize(f, x0, jac=lambda x: h @ x + g, method="SLSQP", bounds=box, constraints=cons, options=opts)

        ref = slsqp(np.zeros(n))
        if not ref.success:
            ip = minimize(
                f, np.zeros(n), jac=lambda x, h=h, g=g: h @ x + g, hess=lambda x, h=h: h, method="trust-constr",
                bounds=Bounds(lb, ub), constraints=[LinearConstraint(a, bl, bu)], options={"gtol": 1e-10, "maxiter": 5000},
            )  # fmt: skip
            ref, restarts = slsqp(ip.x), restarts + 1
        assert ref.success, ref.message
        f_z, f_ref = f(z), float(ref.fun)
        assert abs(f_z - f_ref) <= 1e-9 * (1.0 + abs(f_ref)), (f_z, f_ref)
        assert np.max(np.abs(z - ref.x)) < 1e-4
        done += 1
    assert restarts < 30  # SLSQP from the origin judged almost all of them


def test_general_qp_reports_an_infeasible_problem_as_not_converged():
    h, g = np.eye(2), np.zeros(2)
    a = np.array([[1.0, 1.0]])
    _, _, ok = solve_qp(h, g, -np.ones(2), np.ones(2), a, np.array([3.0]), np.array([4.0]))  # |z| <= 1 but z1 + z2 >= 3
    assert not ok


@pytest.fixture(scope="module")
def analytic(params):
    return AnalyticDynamics(LagrangianModel(params), substeps=2)


def run(dyn, cfg: MPCConfig, x0, steps: int, theta=(0.0, 0.0)):
    """Closed loop of the MPC on its own model: true positions, applied torques, solutions."""
    mpc = MPC(dyn, LO, HI, make_target(dyn, np.asarray(theta, float), LO, HI), cfg)
    x, u = np.asarray(x0, dtype=float), np.zeros(2)
    xs, us, sols = [x], [], []
    for _ in range(steps):
        sol = mpc.solve(x, u)
        u = sol.u
        with torch.inference_mode():
            x = dyn.step(torch.from_numpy(x)[None], torch.from_numpy(u)[None])[0].numpy().copy()
        xs.append(x)
        us.append(u)
        sols.append(sol)
    return np.array(xs), np.array(us), sols, mpc


BOUND = 0.01  # rad on the elbow; from shoulder 0.3 rad the unconstrained MPC swings the elbow to 0.018
ELBOW = MPCConfig(state_lo=(-np.inf, -BOUND), state_hi=(np.inf, BOUND))


@pytest.mark.slow
def test_a_state_bound_keeps_predicted_and_actual_elbow_inside_where_the_unconstrained_mpc_leaves(analytic):
    x0 = (0.3, 0.0, 0.0, 0.0)
    free, _, free_sols, _ = run(analytic, MPCConfig(), x0, 200)
    assert np.max(np.abs(free[:, 1])) > 1.5 * BOUND
    assert all(s.predicted_violation == 0.0 and not s.active for s in free_sols)
    xs, _, sols, mpc = run(analytic, ELBOW, x0, 200)
    assert mpc.fallbacks == 0 and all(s.qp_converged for s in sols)
    assert np.max(np.abs(xs[:, 1])) <= BOUND + 1e-9  # the model is the plant: prediction = truth
    assert max(s.predicted_violation for s in sols) <= 1e-9
    assert max(np.max(np.abs(s.predicted[1:, 1])) for s in sols) <= BOUND + 1e-9
    assert sum(s.active for s in sols) >= 5  # the bound was pressed against
    assert np.max(np.abs(xs[-1])) < 0.01  # and the pendulum still comes up


def test_the_soft_bound_stays_feasible_and_its_penalty_is_exact(analytic):
    # Target beyond the bound: at the default price the plan stops at the bound, at a low price it pays to cross.
    target = (0.0, 0.05)
    exact = run(analytic, ELBOW, (0.0, 0.0, 0.0, 0.0), 60, theta=target)[2]
    assert max(s.predicted_violation for s in exact) <= 1e-9 and exact[-1].active
    cheap_cfg = MPCConfig(state_lo=(-np.inf, -BOUND), state_hi=(np.inf, BOUND), constraint_penalty=1.0)
    cheap = run(analytic, cheap_cfg, (0.0, 0.0, 0.0, 0.0), 60, theta=target)[2]
    v = cheap[-1].predicted_violation
    assert np.isfinite(v) and 1e-4 < v < 0.04 and not any(s.fallback for s in cheap)
    # A start outside the bound, moving out: no plan can be inside at step 1; the slack takes it, no fallback.
    outside = run(analytic, ELBOW, (0.0, 0.03, 0.0, 0.5), 1)[2][0]
    assert not outside.fallback and outside.qp_converged and 0.0 < outside.predicted_violation < 0.1
    assert np.all(np.isfinite(outside.plan)) and outside.active


@pytest.mark.slow
def test_the_slew_limit_holds_exactly_in_the_applied_torques(analytic):
    du = np.array([0.05, 0.05])
    x0 = (0.2, -0.2, 0.0, 0.0)
    _, free_u, _, _ = run(analytic, MPCConfig(), x0, 80)
    free_inc = np.abs(np.diff(np.vstack([np.zeros(2), free_u]), axis=0))
    assert np.all(free_inc.max(axis=0) > 2 * du)
    _, us, sols, mpc = run(analytic, MPCConfig(du_max=tuple(du)), x0, 80)
    inc = np.abs(np.diff(np.vstack([np.zeros(2), us]), axis=0))  # u_{-1} = 0, the controller's start
    assert np.all(inc <= du + 1e-12) and mpc.fallbacks == 0
    assert np.all(np.abs(np.diff(sols[10].plan, axis=0)) <= du + 1e-12)  # the plan too
    assert np.all(inc.max(axis=0) >= du - 1e-9)  # the limit was reached


def test_no_bounds_take_the_box_qp_bit_for_bit(analytic, monkeypatch):
    ref = run(analytic, MPCConfig(), (0.1, -0.1, 0.0, 0.0), 20)

    def refuse(*args):
        raise AssertionError("the general QP ran without constraints")

    monkeypatch.setattr(mpc_module, "solve_qp", refuse)
    infinite = MPCConfig(state_lo=(-np.inf, -np.inf), state_hi=(np.inf, np.inf), du_max=(np.inf, np.inf), angular=(True, True))
    for cfg in (MPCConfig(), infinite):
        xs, us, sols, _ = run(analytic, cfg, (0.1, -0.1, 0.0, 0.0), 20)
        np.testing.assert_array_equal(xs, ref[0])
        np.testing.assert_array_equal(us, ref[1])
        assert all(s.predicted_violation == 0.0 and not s.active for s in sols)


def test_a_failing_general_qp_falls_back_to_the_shifted_plan(analytic, monkeypatch):
    mpc = MPC(analytic, LO, HI, make_target(analytic, np.zeros(2), LO, HI), ELBOW)
    first = mpc.solve(np.array([0.1, 0.0, 0.0, 0.0]), np.zeros(2))
    monkeypatch.setattr(mpc_module, "solve_qp", lambda *a: (np.full(a[0].shape[0], np.nan), 3, False))
    sol = mpc.solve(np.array([0.1, 0.0, 0.0, 0.0]), first.u)
    assert sol.fallback and mpc.fallbacks == 1 and np.all(np.isfinite(sol.plan)) and np.all(np.isfinite(sol.predicted))
    np.testing.assert_array_equal(sol.plan[:-1], first.plan[1:])


def test_the_wrap_mask_leaves_an_unmarked_position_unwrapped(analytic):
    # Target 2 pi away on the shoulder: wrapped, the error is 0 (no effort); unwrapped, it is 2 pi (full torque).
    target = make_target(analytic, np.zeros(2), LO, HI)
    x = np.array([2 * np.pi, 0.0, 0.0, 0.0])
    wrapped = MPC(analytic, LO, HI, target, MPCConfig()).solve(x, np.zeros(2))
    linear = MPC(analytic, LO, HI, target, MPCConfig(angular=(False, True))).solve(x, np.zeros(2))
    assert np.max(np.abs(wrapped.u)) < 0.1 and np.max(np.abs(linear.u)) > 1.0


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"state_lo": (0.1, -1.0), "state_hi": (0.0, 1.0)}, "state_lo > state_hi for joint 0"),
        ({"state_lo": (np.nan, -1.0), "state_hi": (1.0, 1.0)}, "no NaN"),
        ({"state_lo": (-1.0,), "state_hi": (1.0, 1.0)}, "one bound per joint each"),
        ({"du_max": (-0.1, 0.1)}, "du_max must be >= 0"),
        ({"constraint_penalty": 0.0}, "constraint_penalty must be finite and > 0"),
        ({"angular": (1, 0)}, "list of booleans"),
    ],
)
def test_bad_constraint_options_are_one_line_errors(options, match):
    with pytest.raises(ConfigError, match=match) as err:
        MPCConfig(**options)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"state_lo": (-1.0, -1.0, -1.0), "state_hi": (1.0, 1.0, 1.0)}, "state_lo needs one value per joint"),
        ({"du_max": (0.1,)}, "du_max needs one value per actuator"),
        ({"angular": (True,)}, "angular needs one flag per joint"),
    ],
)
def test_constraint_options_of_the_wrong_size_are_refused_by_the_mpc(analytic, options, match):
    with pytest.raises(ConfigError, match=match):
        MPC(analytic, LO, HI, make_target(analytic, np.zeros(2), LO, HI), MPCConfig(**options))

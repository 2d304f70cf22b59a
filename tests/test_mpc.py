"""The MPC against independent truth: scipy's bounded least squares, the discrete LQR, the analytic model."""

import numpy as np
import pytest
import torch
from scipy.linalg import solve_discrete_are
from scipy.optimize import lsq_linear

from tnctl.control.mpc import MPC, linearize, terminal_weight
from tnctl.control.mpc_config import COST_PARTS, MPCConfig
from tnctl.control.qp import solve_box_qp
from tnctl.control.targets import Target, make_target, steady_state_torque
from tnctl.models.adapted import AdaptedTN
from tnctl.models.tustin import TustinNet
from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.dynamics import AnalyticDynamics
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRController, discretize_zoh

LO, HI = np.array([-1.5, -1.5]), np.array([1.5, 1.5])


@pytest.fixture(scope="module")
def lagrange(params):
    return LagrangianModel(params)


@pytest.fixture(scope="module")
def analytic(lagrange):
    return AnalyticDynamics(lagrange, substeps=2)


class AffineModel:
    """x+ = xt + A (x - xt) + B (u - us): a linear model with equilibrium (xt, us), batched torch."""

    n_dof = 2
    dt = 0.01

    def __init__(self, a, b, xt, us):
        self.a, self.b = torch.as_tensor(a), torch.as_tensor(b)
        self.xt, self.us = torch.as_tensor(xt), torch.as_tensor(us)

    def step(self, x, u):
        return self.xt + (x - self.xt) @ self.a.T + (u - self.us) @ self.b.T


@pytest.fixture(scope="module")
def upright_ab(lagrange):
    a, b = lagrange.linearize(np.zeros(4), np.zeros(2))
    return discretize_zoh(a, b, 0.01)


def condensed_qp_plan(a, b, x0, xt, us, u_prev, cfg, p_term, lo, hi):
    """The MPC problem written out by hand as bounded least squares and solved by scipy (BVLS)."""
    n, m = b.shape
    N = cfg.horizon
    # x_k - xt = A^k e0 + sum_{j<k} A^{k-1-j} B (u_j - us)
    phi = np.zeros((N * n, N * m))
    free = np.zeros(N * n)
    e0 = x0 - xt
    for k in range(1, N + 1):
        free[(k - 1) * n : k * n] = np.linalg.matrix_power(a, k) @ e0
        for j in range(k):
            phi[(k - 1) * n : k * n, j * m : (j + 1) * m] = np.linalg.matrix_power(a, k - 1 - j) @ b
    weights = [np.diag(cfg.q)] * (N - 1) + [p_term]
    rows, rhs = [], []
    for k, w in enumerate(weights):
        lk = np.linalg.cholesky(w).T  # lk' lk = w
        rows.append(lk @ phi[k * n : (k + 1) * n])
        # residual lk (free_k + phi_k (U - us) ) where U enters through phi applied to (U - us)
        rhs.append(-lk @ (free[k * n : (k + 1) * n] - phi[k * n : (k + 1) * n] @ np.tile(us, N)))
    sr = np.sqrt(np.diag(cfg.r))
    for k in range(N):
        row = np.zeros((m, N * m))
        row[:, k * m : (k + 1) * m] = sr
        rows.append(row)
        rhs.append(sr @ us)
    ss = np.sqrt(np.diag(cfg.r_rate))
    for k in range(N):
        row = np.zeros((m, N * m))
        row[:, k * m : (k + 1) * m] = ss
        if k > 0:
            row[:, (k - 1) * m : k * m] = -ss
        rows.append(row)
        rhs.append(ss @ u_prev if k == 0 else np.zeros(m))
    res = lsq_linear(np.vstack(rows), np.concatenate(rhs), bounds=(np.tile(lo, N), np.tile(hi, N)), method="bvls", tol=1e-14)
    return res.x.reshape(N, m)


# -- the QP -------------------------------------------------------------------------------------
def test_box_qp_equals_scipy_bounded_least_squares():
    rng = np.random.default_rng(0)
    n_active = 0
    for _ in range(300):
        n = int(rng.integers(1, 13))
        a = rng.standard_normal((n + 3, n)) * rng.uniform(0.1, 10, n)  # badly scaled columns
        bvec = rng.standard_normal(n + 3) * 3
        lo = -rng.uniform(0.05, 1.0, n)
        hi = rng.uniform(0.05, 1.0, n)
        z, its, ok = solve_box_qp(a.T @ a, -a.T @ bvec, lo, hi, max_iter=50)
        ref = lsq_linear(a, bvec, bounds=(lo, hi), method="bvls", tol=1e-14).x
        assert ok and its <= 50
        assert np.all(z >= lo) and np.all(z <= hi)
        np.testing.assert_allclose(z, ref, atol=1e-8)
        n_active += int(np.sum(np.isclose(ref, lo) | np.isclose(ref, hi)))
    assert n_active > 300  # the bounds did bind


# -- the MPC on a linear model ---------------------------------------------------------------------
@pytest.mark.parametrize("horizon", [1, 3, 5])
def test_unconstrained_linear_mpc_first_move_is_the_lqr(upright_ab, horizon):
    a, b = upright_ab
    q, r = (10.0, 10.0, 1.0, 1.0), (1.0, 1.0)
    model = AffineModel(a, b, np.zeros(4), np.zeros(2))
    cfg = MPCConfig(horizon=horizon, q=q, r=r)
    mpc = MPC(model, LO * 100, HI * 100, Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0), cfg)
    p = solve_discrete_are(a, b, np.diag(q), np.diag(r))
    k = np.linalg.solve(np.diag(r) + b.T @ p @ b, b.T @ p @ a)
    np.testing.assert_allclose(mpc.stage_weights[-1], p, rtol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(0, 0.05, 4)
        mpc.reset()
        sol = mpc.solve(x, np.zeros(2))
        np.testing.assert_allclose(sol.u, -k @ x, rtol=1e-6, atol=1e-9)
        # the whole plan is the LQR's closed-loop sequence
        xs = x.copy()
        for j in range(horizon):
            np.testing.assert_allclose(sol.plan[j], -k @ xs, rtol=1e-5, atol=1e-8)
            xs = a @ xs + b @ sol.plan[j]


@pytest.mark.parametrize("terminal", [True, False])
def test_linear_mpc_equals_the_constrained_qp(upright_ab, terminal):
    a, b = upright_ab
    xt, us = np.array([0.2, -0.3, 0.0, 0.0]), np.array([0.4, -0.2])
    model = AffineModel(a, b, xt, us)
    cfg = MPCConfig(horizon=5, q=(10.0, 5.0, 1.0, 0.5), r=(1.0, 2.0), r_rate=(0.5, 0.1), terminal=terminal)
    lo, hi = np.array([-0.2, -0.5]), np.array([0.6, 0.1])
    mpc = MPC(model, lo, hi, Target(xt[:2], xt, us, 0.0), cfg)
    p_term = solve_discrete_are(a, b, np.diag(cfg.q), np.diag(cfg.r)) if terminal else np.diag(cfg.q)
    rng = np.random.default_rng(2)
    n_bound = 0
    for _ in range(8):
        x0 = xt + np.concatenate([rng.normal(0, 0.3, 2), rng.normal(0, 2.0, 2)])
        u_prev = rng.uniform(lo, hi)
        mpc.reset()
        sol = mpc.solve(x0, u_prev)
        ref = condensed_qp_plan(a, b, x0, xt, us, u_prev, cfg, p_term, lo, hi)
        np.testing.assert_allclose(sol.plan, ref, atol=1e-7)
        assert not sol.fallback and sol.qp_converged
        n_bound += int(np.sum(np.isclose(ref, lo) | np.isclose(ref, hi)))
    assert n_bound >= 8  # the comparison covered active bounds


def test_cost_parts_add_up_and_equal_the_rollout_of_the_plan(upright_ab):
    a, b = upright_ab
    xt, us = np.array([0.1, 0.2, 0.0, 0.0]), np.array([0.3, 0.1])
    model = AffineModel(a, b, xt, us)
    cfg = MPCConfig(horizon=4, q=(3.0, 2.0, 0.5, 0.25), r=(1.0, 0.5), r_rate=(0.2, 0.3))
    mpc = MPC(model, LO, HI, Target(xt[:2], xt, us, 0.0), cfg)
    x0, u_prev = np.array([0.3, 0.0, 0.5, -0.4]), np.array([0.2, -0.1])
    sol = mpc.solve(x0, u_prev)
    assert sol.cost["total"] == pytest.approx(sum(sol.cost[p] for p in COST_PARTS), rel=1e-14)
    xs = [x0]
    for u in sol.plan:
        xs.append(xt + a @ (xs[-1] - xt) + b @ (u - us))
    xs = np.array(xs)
    np.testing.assert_allclose(sol.predicted, xs, atol=1e-9)
    e = xs - xt
    p = solve_discrete_are(a, b, np.diag(cfg.q), np.diag(cfg.r))
    q = np.diag(cfg.q)
    assert sol.cost["state"] == pytest.approx(sum(e[k] @ q @ e[k] for k in range(1, 4)), rel=1e-7)
    assert sol.cost["terminal"] == pytest.approx(e[4] @ p @ e[4], rel=1e-6)
    assert sol.cost["effort"] == pytest.approx(sum((u - us) @ np.diag(cfg.r) @ (u - us) for u in sol.plan), rel=1e-12)
    du = np.diff(np.vstack([u_prev, sol.plan]), axis=0)
    assert sol.cost["increment"] == pytest.approx(sum(d @ np.diag(cfg.r_rate) @ d for d in du), rel=1e-12)


# -- the MPC on the nonlinear analytic model ------------------------------------------------------------
def test_near_upright_first_move_agrees_with_the_lqr(analytic, lagrange):
    """The MPC linearises its own model (finite differences); tnctl.sim.lqr uses complex-step + exact ZOH."""
    target = make_target(analytic, np.zeros(2), LO, HI)
    mpc = MPC(analytic, LO, HI, target, MPCConfig(iterations=3))
    lqr = LQRController(lagrange)
    # same Riccati solution (2 RK4 substeps vs exact ZOH: 1e-5 relative)
    np.testing.assert_allclose(mpc.stage_weights[-1], lqr.riccati, rtol=1e-4)
    rng = np.random.default_rng(3)
    for scale in (1e-3, 1e-2):
        for _ in range(3):
            x = rng.normal(0, scale, 4)
            mpc.reset()
            u = mpc.solve(x, np.zeros(2)).u
            ref = lqr(x)
            assert np.linalg.norm(u - ref) <= 2e-3 * np.linalg.norm(ref) + 1e-12, (scale, u, ref)


@pytest.mark.slow
def test_linearize_equals_complex_step_with_exact_hold(analytic, lagrange):
    x, u = np.array([0.3, -0.5, 0.4, -0.2]), np.array([0.2, -0.1])
    a, b = linearize(AnalyticDynamics(lagrange, substeps=10), x, u)
    # The discrete Jacobian of RK4 is not the ZOH of the continuous one away from rest, so compare
    # with finite differences of the analytic RK45 solution instead (independent integrator).
    eps = 1e-6
    ref = np.empty((4, 6))
    for j in range(6):
        z = np.concatenate([x, u])
        zp, zm = z.copy(), z.copy()
        zp[j] += eps
        zm[j] -= eps
        fp = lagrange.simulate_rk45(zp[:4], zp[None, 4:], 0.01)[-1]
        fm = lagrange.simulate_rk45(zm[:4], zm[None, 4:], 0.01)[-1]
        ref[:, j] = (fp - fm) / (2 * eps)
    np.testing.assert_allclose(np.hstack([a, b]), ref, atol=1e-5)


@pytest.mark.parametrize(
    "cfg",
    [
        MPCConfig(),
        MPCConfig(horizon=1),
        MPCConfig(horizon=12, terminal=False, r_rate=(0.5, 0.5)),
        MPCConfig(horizon=3, iterations=4, r=(0.01, 0.01)),
    ],
)
def test_constraints_always_hold(analytic, cfg):
    target = make_target(analytic, np.array([0.3, -0.4]), LO, HI)
    mpc = MPC(analytic, LO, HI, target, cfg)
    rng = np.random.default_rng(4)
    for _ in range(25):
        x = np.concatenate([rng.uniform(-np.pi, np.pi, 2), rng.uniform(-8, 8, 2)])
        sol = mpc.solve(x, rng.uniform(LO, HI))
        assert np.all(np.isfinite(sol.plan)) and np.all(np.isfinite(sol.predicted))
        assert np.all(sol.plan >= LO) and np.all(sol.plan <= HI)
        assert np.array_equal(sol.u, sol.plan[0])


@pytest.mark.slow
def test_warm_start_reduces_iterations(analytic):
    """Along a closed-loop run, the shifted previous plan needs fewer Gauss-Newton iterations than a
    cold start (u_ss throughout), and one real-time iteration from it lands closer to the optimum."""
    target = make_target(analytic, np.zeros(2), LO, HI)
    cfg = MPCConfig(horizon=5, iterations=30, tol=1e-6)
    warm, cold = MPC(analytic, LO, HI, target, cfg), MPC(analytic, LO, HI, target, cfg)
    rti_warm, rti_cold = (MPC(analytic, LO, HI, target, MPCConfig(horizon=5)) for _ in range(2))
    x = np.array([0.35, -0.4, 0.0, 0.0])
    u_prev = np.zeros(2)
    its_warm, its_cold, gap_warm, gap_cold = [], [], [], []
    for _ in range(15):
        s_warm = warm.solve(x, u_prev)
        cold.reset()
        s_cold = cold.solve(x, u_prev)
        np.testing.assert_allclose(s_warm.plan, s_cold.plan, atol=1e-5)  # the same optimum
        its_warm.append(s_warm.iterations)
        its_cold.append(s_cold.iterations)
        gap_warm.append(np.abs(rti_warm.solve(x, u_prev).plan - s_warm.plan).max())
        rti_cold.reset()
        gap_cold.append(np.abs(rti_cold.solve(x, u_prev).plan - s_warm.plan).max())
        u_prev = s_warm.u
        with torch.inference_mode():
            x = analytic.step(torch.from_numpy(x[None]), torch.from_numpy(u_prev[None]))[0].numpy()
    assert max(its_cold) < 30  # converged
    assert np.mean(its_warm[1:]) < np.mean(its_cold[1:]) - 0.5, (its_warm, its_cold)
    assert np.mean(gap_warm[1:]) < 0.5 * np.mean(gap_cold[1:]), (gap_warm, gap_cold)


class Breakable:
    """Wraps a model; returns NaN while `broken`."""

    def __init__(self, inner):
        self.inner, self.n_dof, self.dt, self.broken = inner, inner.n_dof, inner.dt, False

    def step(self, x, u):
        out = self.inner.step(x, u)
        return out * float("nan") if self.broken else out


def test_fallback_returns_the_shifted_plan_and_counts(analytic):
    model = Breakable(analytic)
    target = make_target(model, np.zeros(2), LO, HI)
    mpc = MPC(model, LO, HI, target, MPCConfig(horizon=5))
    x = np.array([0.2, -0.2, 0.1, 0.0])
    first = mpc.solve(x, np.zeros(2))
    assert not first.fallback
    model.broken = True
    bad = mpc.solve(x, first.u)
    assert bad.fallback and mpc.fallbacks == 1
    np.testing.assert_array_equal(bad.plan[:-1], first.plan[1:])
    np.testing.assert_array_equal(bad.plan[-1], first.plan[-1])
    assert np.all(np.isfinite(bad.u)) and np.all(np.isfinite(bad.predicted))
    nan_state = mpc.solve(np.full(4, np.nan), bad.u)
    assert nan_state.fallback and mpc.fallbacks == 2 and np.all(np.isfinite(nan_state.u))
    model.broken = False
    ok = mpc.solve(x, nan_state.u)
    assert not ok.fallback and mpc.fallbacks == 2


def test_forward_difference_jacobian_matches_autograd():
    torch.manual_seed(0)
    tn = TustinNet().double()
    with torch.no_grad():
        tn.head.weight.mul_(100)  # a net with real dynamics, not the near-identity init
    target = Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0)
    mpc = MPC(tn, LO, HI, target, MPCConfig(horizon=5, terminal=False))
    x0 = np.array([0.2, -0.1, 0.5, -0.3])
    u = np.random.default_rng(5).uniform(-1, 1, 10)
    xp, jac = mpc._rollout(x0, u)

    def rollout(uu):
        x = torch.from_numpy(x0)[None]
        out = []
        for k in range(5):
            x = tn.step(x, uu[2 * k : 2 * k + 2][None])
            out.append(x[0])
        return torch.cat(out)

    ref = torch.autograd.functional.jacobian(rollout, torch.from_numpy(u)).numpy()
    np.testing.assert_allclose(xp, rollout(torch.from_numpy(u)).detach().numpy(), atol=1e-14)
    assert np.abs(ref).max() > 1e-3
    np.testing.assert_allclose(jac, ref, atol=1e-6 * np.abs(ref).max())


# -- the adaptable Tustin-Net --------------------------------------------------------------------------
def test_adapted_tn_with_its_own_head_is_the_tn_and_follows_psi_in_place():
    torch.manual_seed(1)
    tn = TustinNet().double()
    adapted = AdaptedTN(tn)
    x = torch.randn(7, 4, dtype=torch.float64)
    u = torch.randn(7, 2, dtype=torch.float64)
    with torch.no_grad():
        ref = tn.step(x, u)
        torch.testing.assert_close(adapted.step(x, u), ref, rtol=0, atol=1e-15)
        psi = tn.head_parameters.clone() + 0.01 * torch.randn(tn.head_parameters.shape, dtype=torch.float64)
        ptr = adapted.psi.data_ptr()
        adapted.set_psi(psi)
        assert adapted.psi.data_ptr() == ptr  # copied in place: nothing rebuilt
        torch.testing.assert_close(adapted.step(x, u), tn.step_with_head(x, u, psi.expand(7, -1)), rtol=0, atol=1e-15)
        assert not torch.allclose(adapted.step(x, u), ref)
        adapted.set_psi(psi.numpy())  # numpy in works too
        torch.testing.assert_close(adapted.step(x, u), tn.step_with_head(x, u, psi.expand(7, -1)), rtol=0, atol=1e-15)


def test_mpc_on_adapted_tn_equals_mpc_on_tn():
    torch.manual_seed(2)
    tn = TustinNet().double()
    target = Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0)
    cfg = MPCConfig(terminal=False)
    a, b = MPC(tn, LO, HI, target, cfg), MPC(AdaptedTN(tn), LO, HI, target, cfg)
    x = np.array([0.1, -0.1, 0.2, 0.0])
    sa, sb = a.solve(x, np.zeros(2)), b.solve(x, np.zeros(2))
    np.testing.assert_allclose(sa.plan, sb.plan, atol=1e-10)


# -- targets ------------------------------------------------------------------------------------
def test_steady_state_torque_is_the_holding_torque(analytic, lagrange):
    for theta in ([0.0, 0.0], [0.7, -1.4], [-0.3, 0.9]):
        u, res = steady_state_torque(analytic, np.array(theta))
        np.testing.assert_allclose(u, lagrange.holding_torque(np.array(theta)), atol=1e-9)
        assert res < 1e-12


def test_unreachable_target_is_refused_with_the_torque_it_needs(analytic, lagrange):
    with pytest.raises(ConfigError, match="unreachable") as err:
        make_target(analytic, np.array([1.5, 0.0]), LO, HI, "--target")
    need = lagrange.holding_torque(np.array([1.5, 0.0]))
    assert f"{need[0]:.4f}"[:6] in str(err.value) and "\n" not in str(err.value)


def test_a_model_that_cannot_hold_the_target_is_refused():
    class Drift:
        n_dof, dt = 2, 0.01

        def step(self, x, u):
            return x + 0.01  # no torque holds anything

    with pytest.raises(ConfigError, match="cannot hold"):
        make_target(Drift(), np.zeros(2), LO, HI)


def test_terminal_weight_is_the_lqr_riccati_solution(analytic, lagrange):
    target = make_target(analytic, np.array([0.7, -1.4]), LO, HI)
    p = terminal_weight(analytic, target, (10.0, 10.0, 1.0, 1.0), (1.0, 1.0))
    lqr = LQRController(lagrange, np.array([0.7, -1.4]))
    np.testing.assert_allclose(p, lqr.riccati, rtol=1e-4)


# -- configuration ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"horizon": 2.5}, "horizon must be an integer >= 1"),
        ({"q": (10.0, -1.0, 1.0, 1.0)}, "MPCConfig.q weights must be finite and >= 0"),
        ({"r_rate": (0.0, float("nan"))}, "MPCConfig.r_rate"),
        ({"r": (0.0, 1.0)}, "r must be > 0 for the Riccati terminal cost"),
        ({"iterations": 0}, "iterations must be an integer >= 1"),
        ({"fd_eps": 0.0}, "fd_eps must be > 0"),
    ],
)
def test_bad_config_is_one_line(kwargs, needle):
    with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")) as err:
        MPCConfig(**kwargs)
    assert "\n" not in str(err.value)


def test_weights_must_fit_the_model(analytic):
    target = Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0)
    with pytest.raises(ConfigError, match=r"MPCConfig\.q needs 4 weights"):
        MPC(analytic, LO, HI, target, MPCConfig(q=(1.0, 1.0)))
    with pytest.raises(ConfigError, match="lo < hi"):
        MPC(analytic, HI, LO, target)


def test_near_upright_tn_mpc_first_move_is_the_lqr_of_the_tns_linearisation():
    """On the shipped Tustin-Net: the LQR designed (scipy) on the net's own linearisation at its
    steady state gives the same first move as the MPC with the terminal cost, near the target."""
    from tnctl.models.checkpoint import load_model

    net = AdaptedTN(load_model())
    target = make_target(net, np.zeros(2), LO, HI)
    cfg = MPCConfig()
    mpc = MPC(net, LO, HI, target, cfg)
    a, b = linearize(net, target.x, target.u)
    p = solve_discrete_are(a, b, np.diag(cfg.q), np.diag(cfg.r))
    k = np.linalg.solve(np.diag(cfg.r) + b.T @ p @ b, b.T @ p @ a)
    rng = np.random.default_rng(6)
    for _ in range(4):
        dx = rng.normal(0, 1e-3, 4)
        mpc.reset()
        u = mpc.solve(target.x + dx, target.u).u
        ref = target.u - k @ dx
        assert np.linalg.norm(u - ref) <= 1e-3 * np.linalg.norm(k @ dx), (u, ref)  # measured 1e-4: O(|dx|)

"""The control package on mechanisms other than the fully actuated double pendulum: n joints, m < n actuators.

Independent truth: the finite-horizon LQR by a backward Riccati recursion in numpy (linear models),
the analytic model's own holding torque, and closed-loop stabilisation on an acrobot.
"""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.linalg import solve_discrete_are
from scipy.optimize import brentq

from tnctl.control.controllers import EstimatorMPC, FullStateMPC
from tnctl.control.hooks import RefreshSteadyState
from tnctl.control.mpc import MPC, linearize
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.sizes import mechanism_sizes
from tnctl.control.targets import Target, describe_angles, make_target, steady_state_torque
from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.dynamics import AnalyticDynamics
from tnctl.sim.errors import ConfigError

#: The acrobot's elbow needs more than the pendulum's 1.5 N m to catch the unactuated shoulder.
ACRO_LO, ACRO_HI = np.array([-10.0]), np.array([10.0])


class Acrobot:
    """The analytic double pendulum with only the elbow actuated: `u (B, 1)` is the elbow torque."""

    n_dof, n_u = 2, 1

    def __init__(self, inner: AnalyticDynamics) -> None:
        self.inner, self.dt = inner, inner.dt

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.inner.step(x, torch.cat([torch.zeros_like(u), u], dim=1))  # no shoulder torque


class Linear:
    """x+ = A x + B u, batched torch; `n_dof = A.shape[0] / 2`, `n_u = B.shape[1]`."""

    dt = 0.01

    def __init__(self, a: np.ndarray, b: np.ndarray) -> None:
        self.n_dof, self.n_u = a.shape[0] // 2, b.shape[1]
        self.a, self.b = torch.as_tensor(a), torch.as_tensor(b)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ self.a.T + u @ self.b.T


def chain(n: int, actuated: list[int], dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """A linearised n-link chain held upright (Euler-discretised): unstable, coupled through a stiffness
    matrix; torques on the `actuated` joints only."""
    k = 20.0 * np.eye(n) - 8.0 * (np.eye(n, k=1) + np.eye(n, k=-1))  # gravity against neighbour coupling
    ac = np.block([[np.zeros((n, n)), np.eye(n)], [k, -0.1 * np.eye(n)]])
    bc = np.zeros((2 * n, len(actuated)))
    for j, i in enumerate(actuated):
        bc[n + i, j] = 1.0
    return np.eye(2 * n) + dt * ac, dt * bc


def finite_horizon_lqr(a, b, q, r, p_n, horizon):
    """Feedback gains `K_0 .. K_{N-1}` of min sum_{k=1}^{N-1} x'Qx + x_N' P_N x_N + sum_{k<N} u'Ru, by the backward
    Riccati recursion (`u_k = -K_k x_k`)."""
    p, gains = p_n, []
    for _ in range(horizon):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        gains.append(k)
        p = q + a.T @ p @ (a - b @ k)
    return gains[::-1]


@pytest.fixture(scope="module")
def acrobot(params):
    """The plant's links, elbow actuated only."""
    return Acrobot(AnalyticDynamics(LagrangianModel(params), substeps=1))


@pytest.fixture(scope="module")
def textbook_acrobot(params):
    """The plant's links without joint damping, elbow actuated only: the textbook acrobot."""
    links = {k: dataclasses.replace(getattr(params, k), damping=0.0) for k in ("link1", "link2")}
    return Acrobot(AnalyticDynamics(LagrangianModel(dataclasses.replace(params, **links)), substeps=1))


@pytest.fixture(scope="module")
def lagrange(params):
    return LagrangianModel(params)


# -- sizes and options --------------------------------------------------------------------------------
def test_sizes_come_from_the_model_and_default_to_one_actuator_per_joint(acrobot):
    class Old:  # a model written before n_u
        n_dof, dt = 3, 0.01

    assert mechanism_sizes(acrobot) == (2, 1)
    assert mechanism_sizes(Old()) == (3, 3)
    bad = Linear(*chain(2, [0, 1]))
    bad.n_u = 3
    with pytest.raises(ConfigError, match="1 <= n_u <= n_dof"):
        mechanism_sizes(bad)


def test_for_mechanism_defaults():
    assert MPCConfig.for_mechanism(2, 2) == MPCConfig()
    cfg = MPCConfig.for_mechanism(3, 1, horizon=8)
    assert (cfg.q, cfg.r, cfg.r_rate, cfg.horizon) == ((10.0, 10.0, 10.0, 1.0, 1.0, 1.0), (1.0,), (0.0,), 8)
    assert MPCConfig.for_mechanism(3).r == (1.0, 1.0, 1.0)
    for n, m in ((0, None), (2, 3), (2, 0)):
        with pytest.raises(ConfigError, match="for_mechanism needs"):
            MPCConfig.for_mechanism(n, m)
    with pytest.raises(ConfigError, match=r"MPCConfig\.r weights"):
        MPCConfig.for_mechanism(2, 1, r=(-1.0,))


@pytest.mark.parametrize(
    ("cfg", "needle"),
    [
        (MPCConfig(), r"MPCConfig\.r needs 1 weights \(one per actuator of a 2-joint, 1-actuator model\), got 2"),
        (MPCConfig.for_mechanism(2, 1, q=(1.0, 1.0)), r"MPCConfig\.q needs 4 weights \(one per state"),
        (MPCConfig.for_mechanism(2, 1, r_rate=(0.0, 0.0)), r"MPCConfig\.r_rate needs 1 weights.*for_mechanism\(2, 1\)"),
    ],
)
def test_weights_of_the_wrong_size_are_one_line(acrobot, cfg, needle):
    target = make_target(acrobot, np.zeros(2), ACRO_LO, ACRO_HI)
    with pytest.raises(ConfigError, match=needle) as err:
        MPC(acrobot, ACRO_LO, ACRO_HI, target, cfg)
    assert "\n" not in str(err.value)


def test_without_config_the_mpc_takes_the_defaults_of_its_size(acrobot):
    mpc = MPC(acrobot, ACRO_LO, ACRO_HI, make_target(acrobot, np.zeros(2), ACRO_LO, ACRO_HI))
    assert mpc.config == MPCConfig.for_mechanism(2, 1)
    assert (mpc.n_dof, mpc.n_state, mpc.n_input) == (2, 4, 1)


# -- a linear model: the MPC is the finite-horizon LQR ---------------------------------------------------
@pytest.mark.parametrize(("n", "actuated"), [(3, [2]), (3, [0, 2]), (2, [1])])
@pytest.mark.parametrize("terminal", [False, True])
@pytest.mark.parametrize("horizon", [1, 4])
def test_unconstrained_linear_mpc_is_the_finite_horizon_lqr(n, actuated, terminal, horizon):
    a, b = chain(n, actuated)
    m = b.shape[1]
    model = Linear(a, b)
    cfg = MPCConfig.for_mechanism(n, m, horizon=horizon, terminal=terminal, q=tuple(np.linspace(1.0, 5.0, 2 * n)), r=(0.3,) * m)
    big = np.full(m, 1e6)  # inactive bounds
    mpc = MPC(model, -big, big, Target(np.zeros(n), np.zeros(2 * n), np.zeros(m), 0.0), cfg)
    q, r = np.diag(cfg.q), np.diag(cfg.r)
    p_n = solve_discrete_are(a, b, q, r) if terminal else q
    gains = finite_horizon_lqr(a, b, q, r, p_n, horizon)
    rng = np.random.default_rng(7)
    for _ in range(4):
        x = rng.normal(0, 0.05, 2 * n)
        mpc.reset()
        sol = mpc.solve(x, np.zeros(m))
        assert sol.plan.shape == (horizon, m) and sol.predicted.shape == (horizon + 1, 2 * n)
        ref = -gains[0] @ x
        np.testing.assert_allclose(sol.u, ref, rtol=1e-6, atol=1e-9 * max(1.0, np.abs(ref).max()))
        xs = x.copy()
        for k in range(horizon):  # the whole plan is the closed-loop sequence of the time-varying gains
            np.testing.assert_allclose(sol.plan[k], -gains[k] @ xs, rtol=1e-5, atol=1e-8)
            xs = a @ xs + b @ sol.plan[k]
        np.testing.assert_allclose(sol.predicted[-1], xs, atol=1e-9)


def test_terminal_cost_of_a_pair_that_is_not_stabilisable_is_one_line():
    """Joint 1 is an inverted pendulum of its own: the elbow's torque never reaches it."""
    a, b = chain(2, [1])
    a[2, 1] = a[3, 0] = 0.0  # decouple the joints
    model = Linear(a, b)
    target = Target(np.zeros(2), np.zeros(4), np.zeros(1), 0.0)
    with pytest.raises(ConfigError, match=r"terminal cost at theta1=0, theta2=0: .*not stabilisable with its 1 actuator") as err:
        MPC(model, np.array([-1.0]), np.array([1.0]), target, MPCConfig.for_mechanism(2, 1))
    assert "\n" not in str(err.value)
    MPC(model, np.array([-1.0]), np.array([1.0]), target, MPCConfig.for_mechanism(2, 1, terminal=False))  # Q instead: fine


# -- targets of an under-actuated model -------------------------------------------------------------
def test_acrobot_holds_upright_with_no_torque(acrobot):
    u, res = steady_state_torque(acrobot, np.zeros(2))
    assert u.shape == (1,) and abs(u[0]) < 1e-12 and res < 1e-14
    target = make_target(acrobot, np.zeros(2), ACRO_LO, ACRO_HI)
    assert target.u.shape == (1,) and target.x.shape == (4,)


def test_acrobot_holds_a_balanced_pose_with_the_analytic_elbow_torque(acrobot, lagrange):
    """Bent at the elbow, the acrobot balances where its centre of mass is above the shoulder: there the
    analytic holding torque needs nothing at the shoulder, and its elbow part is what the solver finds."""
    th2 = 0.6
    th1 = brentq(lambda t: lagrange.holding_torque(np.array([t, th2]))[0], -1.0, 1.0, xtol=1e-15)
    theta = np.array([th1, th2])
    truth = lagrange.holding_torque(theta)
    assert abs(th1) > 0.05 and abs(truth[1]) > 0.05  # not the trivial pose
    target = make_target(acrobot, theta, ACRO_LO, ACRO_HI)
    np.testing.assert_allclose(target.u, truth[1:], atol=1e-8)
    assert target.residual < 1e-9


def test_a_target_the_actuators_cannot_hold_is_one_line(acrobot):
    with pytest.raises(ConfigError, match=r"^--target theta1=0\.5, theta2=0 cannot be held at rest: with only actuators") as err:
        make_target(acrobot, np.array([0.5, 0.0]), ACRO_LO, ACRO_HI, "--target")
    msg = str(err.value)
    assert "['u1'] (1 of 2 joints)" in msg and "rad per step" not in msg.split("drifts by")[0] and "\n" not in msg
    with pytest.raises(ConfigError, match=r"shoulder=0\.5, elbow=0 cannot be held at rest: with only actuators \['elbow'\]"):
        make_target(acrobot, np.array([0.5, 0.0]), ACRO_LO, ACRO_HI, names=("shoulder", "elbow"), actuators=("elbow",))


def test_an_acrobot_target_beyond_the_torque_limit_is_refused(acrobot, lagrange):
    th2 = 1.2
    th1 = brentq(lambda t: lagrange.holding_torque(np.array([t, th2]))[0], -1.5, 1.5, xtol=1e-15)
    need = lagrange.holding_torque(np.array([th1, th2]))[1]
    lim = 0.5 * abs(need)
    with pytest.raises(ConfigError, match="unreachable: holding it needs torques") as err:
        make_target(acrobot, np.array([th1, th2]), np.array([-lim]), np.array([lim]))
    assert f"{need:.4f}"[:5] in str(err.value)


def test_describe_angles_default_and_named():
    assert describe_angles(np.array([0.7, -1.4])) == "theta1=0.7, theta2=-1.4"
    assert describe_angles(np.array([0.7, -1.4, 0.0]), ("hip", "knee", "ankle")) == "hip=0.7, knee=-1.4, ankle=0"
    assert Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0, names=("a", "b")).describe() == "a=0, b=0"


# -- the MPC on the acrobot, in closed loop ----------------------------------------------------------------
@pytest.mark.parametrize(
    ("which", "offset"),
    [
        ("textbook_acrobot", 0.02),
        # The plant's 0.1 N m s/rad on the unactuated shoulder leaves a far smaller basin: from 2e-3 rad the
        # default MPC falls, the unsaturated LQR of the same linearisation already from 1e-3 rad.
        ("acrobot", 1e-3),
    ],
)
@pytest.mark.slow
def test_mpc_with_the_elbow_alone_stabilises_the_acrobot(request, which, offset):
    model = request.getfixturevalue(which)
    target = make_target(model, np.zeros(2), ACRO_LO, ACRO_HI)
    ctrl = FullStateMPC(MPC(model, ACRO_LO, ACRO_HI, target, MPCConfig.for_mechanism(2, 1)))
    x = np.array([offset, 0.0, 0.0, 0.0])
    steps = 400
    with torch.inference_mode():
        for k in range(steps):
            u = ctrl(0.01 * k, x[:2], x)
            assert u.shape == (1,) and ACRO_LO[0] <= u[0] <= ACRO_HI[0]
            x = model.step(torch.from_numpy(x[None]), torch.from_numpy(u[None]))[0].numpy()
    assert np.all(np.abs(x[:2]) < 1e-3) and np.all(np.abs(x[2:]) < 1e-2), x
    arrays = ctrl.trace.arrays()
    assert arrays["plan"].shape == (steps, 5, 1) and arrays["predicted"].shape == (steps, 6, 4)
    assert ctrl.mpc.fallbacks == 0
    # the elbow really worked: the shoulder swung out far beyond its start before coming back
    assert np.max(np.abs(arrays["estimate"][:, 0])) > 3 * offset


class PassThrough:
    """An 'estimator' whose measurement is the whole state (records the torques it is given)."""

    def __init__(self, n_state: int) -> None:
        self.x = torch.zeros(n_state, dtype=torch.float64)
        self.inputs: list[np.ndarray] = []

    def reset(self, x0, P0=None) -> None:
        self.x = x0.clone()

    def step(self, u_prev, y) -> None:
        self.inputs.append(u_prev.numpy().copy())
        self.x = y.clone()


def test_estimator_mpc_and_refresh_hook_work_with_one_actuator(acrobot, lagrange):
    th2 = 0.6
    th1 = brentq(lambda t: lagrange.holding_torque(np.array([t, th2]))[0], -1.0, 1.0, xtol=1e-15)
    theta = np.array([th1, th2])
    solved = make_target(acrobot, theta, ACRO_LO, ACRO_HI)
    cold = Target(theta, solved.x, np.zeros(1), 0.0)  # the hook starts from no torque and finds it
    mpc = MPC(acrobot, ACRO_LO, ACRO_HI, solved, MPCConfig.for_mechanism(2, 1))
    hook = RefreshSteadyState(mpc, acrobot, cold)
    est = PassThrough(4)
    ctrl = EstimatorMPC(est, mpc, hooks=[hook])  # type: ignore[arg-type]
    x = solved.x.copy()
    for k in range(5):
        u = ctrl(0.01 * k, x, x)
        assert u.shape == (1,)
    assert all(v.shape == (1,) for v in est.inputs)
    np.testing.assert_allclose(hook.u_ss, solved.u, atol=1e-8)
    np.testing.assert_allclose(u, solved.u, atol=1e-6)  # at the target, the MPC holds it


def test_linearize_sizes_with_fewer_actuators(acrobot):
    a, b = linearize(acrobot, np.zeros(4), np.zeros(1))
    assert a.shape == (4, 4) and b.shape == (4, 1)
    assert abs(b[2, 0]) > 0 and abs(b[3, 0]) > 0  # the elbow torque moves both joints (inertial coupling)


def test_a_model_whose_torque_moves_nothing_keeps_the_steady_state_torque():
    """An adapted model can go degenerate mid-run (the torque's effect on it gone): the refresh leaves the MPC's
    steady-state torque where it was instead of raising (it once ended a whole robustness table)."""
    from tnctl.control.targets import SteadyStateSolver

    class Deaf:
        n_dof, n_u, dt = 1, 1, 0.01

        def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return x * 0.5  # no torque in it

    u, _ = SteadyStateSolver(Deaf(), np.zeros(1)).iterate(np.array([0.3]))
    assert np.isnan(u).all()
    u_ss, _ = steady_state_torque(Deaf(), np.zeros(1), u0=np.array([0.3]))
    np.testing.assert_array_equal(u_ss, [0.3])  # no step taken

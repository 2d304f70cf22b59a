"""iLQR (`tnctl.control.ilqr`): on a linear model with a quadratic cost it is the finite-horizon LQR (a Riccati
recursion written here); within torque limits it keeps them; on a pendulum too weak to lift itself it plans a swing
that ends upright."""

import numpy as np
import pytest
import torch

from tnctl.control.ilqr import ILQRConfig, plan_trajectory
from tnctl.sim.errors import ConfigError

DT = 0.01


class Linear:
    """`x' = A x + B u`: a double integrator per joint, two joints, two inputs."""

    n_dof, n_u, dt = 2, 2, DT

    def __init__(self) -> None:
        self.a = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
        self.b = np.vstack([0.5 * DT**2 * np.eye(2), DT * np.eye(2)])

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ torch.from_numpy(self.a).T + u @ torch.from_numpy(self.b).T


class Pendulum:
    """A point-mass pendulum, angle from upright, one RK4 step per period: `theta'' = (g / l) sin(theta) + u / (m l^2)`."""

    n_dof, n_u, dt = 1, 1, DT
    g, length, m = 9.81, 0.5, 1.0

    def _f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[:, 1], self.g / self.length * torch.sin(x[:, 0]) + u[:, 0] / (self.m * self.length**2)], 1)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        h = self.dt
        k1 = self._f(x, u)
        k2 = self._f(x + 0.5 * h * k1, u)
        k3 = self._f(x + 0.5 * h * k2, u)
        k4 = self._f(x + h * k3, u)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def finite_horizon_lqr(a, b, q, r, qf, x0, steps):
    """The optimal torques of the linear-quadratic problem, by the backward Riccati recursion and a forward pass."""
    p, gains = qf, []
    for _ in range(steps):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
        gains.append(k)
    x, us = x0, []
    for k in reversed(gains):
        u = -k @ x
        us.append(u)
        x = a @ x + b @ u
    return np.array(us)


def test_on_a_linear_model_it_is_the_finite_horizon_lqr():
    model = Linear()
    cfg = ILQRConfig(q=(10.0, 10.0, 1.0, 1.0), r=(0.1, 0.1), qf=(100.0, 100.0, 10.0, 10.0), tol=1e-12)
    x0 = np.array([0.3, -0.2, 0.0, 0.1])
    plan = plan_trajectory(model, x0, np.zeros(4), np.zeros(2), -np.full(2, 1e3), np.full(2, 1e3), 60, cfg, angular=(False, False))
    truth = finite_horizon_lqr(model.a, model.b, np.diag(cfg.q), np.diag(cfg.r), np.diag(cfg.qf), x0, 60)
    np.testing.assert_allclose(plan.u, truth, atol=1e-6)
    assert plan.converged and plan.iterations <= 3  # Newton's method on a quadratic: one step, then no decrease
    assert all(b <= a for a, b in zip(plan.costs, plan.costs[1:], strict=False))


def test_the_torques_keep_the_limits_and_the_gains_track_the_plan():
    model = Linear()
    cfg = ILQRConfig(q=(10.0, 10.0, 1.0, 1.0), r=(0.01, 0.01), qf=(100.0, 100.0, 10.0, 10.0))
    x0 = np.array([1.0, -1.0, 0.0, 0.0])
    plan = plan_trajectory(model, x0, np.zeros(4), np.zeros(2), np.array([-2.0, -0.5]), np.array([2.0, 0.5]), 150, cfg)
    assert np.all(plan.u >= -2.0) and np.all(plan.u <= 2.0) and np.all(np.abs(plan.u[:, 1]) <= 0.5)
    assert np.isclose(np.abs(plan.u[:, 1]).max(), 0.5, atol=1e-3)  # the tight limit binds
    # Following the gains from the plan's own start reproduces the plan.
    x = x0.copy()
    for k in range(plan.steps):
        u = plan.torque(k, x)
        x = model.step(torch.from_numpy(x[None]), torch.from_numpy(u[None])).numpy()[0]
    np.testing.assert_allclose(x, plan.x[-1], atol=1e-9)


@pytest.mark.slow
def test_a_pendulum_too_weak_to_lift_itself_swings_up():
    model = Pendulum()
    limit = 0.5 * model.m * model.g * model.length  # half the torque that holds it horizontal: it must pump
    cfg = ILQRConfig(q=(0.1, 0.01), r=(0.05,), qf=(1000.0, 100.0), iterations=300)
    u_init = 0.5 * limit * np.sign(np.sin(np.arange(200) * DT * 2 * np.pi / 1.4))[:, None]  # a push at about the swing's period
    plan = plan_trajectory(model, np.array([np.pi, 0.0]), np.zeros(2), np.zeros(1), [-limit], [limit], 200, cfg, u_init=u_init)
    final = np.array([np.angle(np.exp(1j * plan.x[-1, 0])), plan.x[-1, 1]])
    assert plan.converged and np.abs(final).max() < 0.05, (final, plan.iterations, plan.cost)
    assert np.abs(plan.u).max() <= limit and np.abs(plan.u).max() > 0.99 * limit  # it uses the whole, and only the, limit


@pytest.mark.slow
def test_the_speed_bound_slows_the_swing_and_it_still_arrives():
    model = Pendulum()
    limit = 0.5 * model.m * model.g * model.length
    u_init = 0.5 * limit * np.sign(np.sin(np.arange(200) * DT * 2 * np.pi / 1.4))[:, None]
    peaks = {}
    for v_max in (None, 5.0):
        cfg = ILQRConfig(q=(0.1, 0.01), r=(0.05,), qf=(1000.0, 100.0), iterations=300, v_max=None if v_max is None else (v_max,))
        plan = plan_trajectory(model, np.array([np.pi, 0.0]), np.zeros(2), np.zeros(1), [-limit], [limit], 200, cfg, u_init=u_init)
        assert abs(np.angle(np.exp(1j * plan.x[-1, 0]))) < 0.05 and abs(plan.x[-1, 1]) < 0.5, (v_max, plan.x[-1])
        peaks[v_max] = float(np.abs(plan.x[:, 1]).max())
    assert peaks[None] > 5.5 and peaks[5.0] < peaks[None] - 0.3, peaks  # the unbounded swing is faster than the bound


def test_a_position_bound_keeps_the_plan_inside_it():
    """A double integrator thrown forward overshoots before it returns; a soft bound on that joint's position (a
    cart's track end) keeps the overshoot near it, the unbounded joint alike in both."""
    model = Linear()
    x0 = np.array([0.0, 0.0, 2.0, 2.0])
    peaks = []
    for p_hi in (None, (0.15, np.inf)):
        cfg = ILQRConfig(q=(10.0, 10.0, 1.0, 1.0), r=(0.1, 0.1), qf=(100.0, 100.0, 10.0, 10.0), p_hi=p_hi, iterations=100)
        plan = plan_trajectory(model, x0, np.zeros(4), np.zeros(2), -np.full(2, 20.0), np.full(2, 20.0), 100, cfg, angular=(False, False))
        peaks.append(plan.x[:, :2].max(axis=0))
    free, bounded = peaks
    assert free[0] > 0.25 and bounded[0] < 0.16, peaks  # the bound holds to 1 cm, where the free plan goes 10 cm past it
    assert abs(bounded[1] - free[1]) < 1e-3 * free[1], peaks  # the other joint's plan is unchanged


def test_bad_settings_are_one_line():
    with pytest.raises(ConfigError, match=r"ILQRConfig\.v_max needs one speed > 0 per velocity"):
        ILQRConfig(q=(1.0, 1.0), r=(1.0,), qf=(1.0, 1.0), v_max=(0.0,))
    with pytest.raises(ConfigError, match=r"ILQRConfig\.r must be"):
        ILQRConfig(q=(1.0, 1.0), r=(0.0,), qf=(1.0, 1.0))
    with pytest.raises(ConfigError, match="2n weights"):
        ILQRConfig(q=(1.0,), r=(1.0,), qf=(1.0, 1.0))
    with pytest.raises(ConfigError, match="state and 1 torque weights for a model of 4 and 2"):
        plan_trajectory(
            Linear(), np.zeros(4), np.zeros(4), np.zeros(2), [-1, -1], [1, 1], 10, ILQRConfig(q=(1.0,) * 4, r=(1.0,), qf=(1.0,) * 4)
        )

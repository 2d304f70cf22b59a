"""The RTS smoother behind `--init smooth`: equal to filterpy's on a linear model, accurate with an exact model."""

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from tnctl.estimation.smoothing import SmootherConfig, rts_smooth
from tnctl.learning.collect_config import CollectConfig
from tnctl.learning.collection import collect
from tnctl.learning.windows import ls_initial_state
from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.dynamics import AnalyticDynamics
from tnctl.sim.errors import ConfigError

DT = 0.01


def _linear_system() -> tuple[np.ndarray, np.ndarray]:
    """A damped, coupled 2-DOF oscillator discretised with forward Euler: `x+ = F x + G u`."""
    stiff = np.array([[-20.0, 5.0], [5.0, -12.0]])
    damp = np.array([[-0.8, 0.1], [0.1, -0.5]])
    a = np.block([[np.zeros((2, 2)), np.eye(2)], [stiff, damp]])
    b = np.vstack([np.zeros((2, 2)), np.array([[3.0, -1.0], [0.0, 2.0]])])
    return np.eye(4) + DT * a, DT * b


def test_equals_filterpy_kalman_filter_and_rts_smoother_on_a_linear_model(rng):
    f, g = _linear_system()
    cfg = SmootherConfig(meas_std=0.01, q_theta_std=1e-4, q_omega_std=0.05, p0_theta_std=0.02, p0_omega_std=2.0)
    e, t = 3, 150
    x = np.zeros((e, t + 1, 4))
    x[:, 0] = rng.normal(size=(e, 4))
    for k in range(t):
        x[:, k + 1] = x[:, k] @ f.T + rng.normal(scale=[1e-4, 1e-4, 0.05, 0.05], size=(e, 4))
    y = x[:, :, :2] + 0.01 * rng.normal(size=(e, t + 1, 2))
    u = np.zeros((e, t, 2))  # filterpy's rts_smoother has no input term
    ft, gt = torch.as_tensor(f), torch.as_tensor(g)
    ours = rts_smooth(lambda xx, uu: xx @ ft.T + uu @ gt.T, torch.as_tensor(y), torch.as_tensor(u), cfg).numpy()

    q = np.diag([cfg.q_theta_std**2] * 2 + [cfg.q_omega_std**2] * 2)
    for i in range(e):
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.F, kf.Q, kf.H, kf.R = f, q, np.hstack([np.eye(2), np.zeros((2, 2))]), cfg.meas_std**2 * np.eye(2)
        kf.x = np.r_[y[i, 0], 0.0, 0.0]
        kf.P = np.diag([cfg.p0_theta_std**2] * 2 + [cfg.p0_omega_std**2] * 2)
        means, covs = [], []
        for k in range(t + 1):
            if k:
                kf.predict()
            kf.update(y[i, k])
            means.append(kf.x.copy())
            covs.append(kf.P.copy())
        ref, *_ = kf.rts_smoother(np.array(means), np.array(covs), Fs=[f] * (t + 1), Qs=[q] * (t + 1))
        np.testing.assert_allclose(ours[i], ref, rtol=0, atol=1e-9)


@pytest.fixture(scope="module")
def lqr_data(nominal):
    cfg = CollectConfig(n_open_loop=2, n_lqr=4, n_lqr_target=2, duration=2.0, train_seconds=1.0, release=(0.3, 0.6))
    return collect(nominal, cfg, seed=5)


def test_with_the_exact_model_it_recovers_velocities_the_local_fit_cannot(lqr_data, params):
    """Truth is the plant's own state. On LQR episodes (white torque noise) the centred least-squares fit
    mistakes the torques for noise; the smoother, which knows them, does not, and its velocity error
    is not correlated with the torque (the bias `--init smooth` removes)."""
    ds = lqr_data
    dyn = AnalyticDynamics(LagrangianModel(params), substeps=2)
    y, u, truth = (torch.as_tensor(a) for a in (ds.measurement, ds.torque, ds.true_state))
    xs = rts_smooth(dyn.step, y, u, SmootherConfig(meas_std=ds.meta["meas_noise"], q_theta_std=1e-6, q_omega_std=1e-3))
    ls = ls_initial_state(y, ds.dt, 3)
    closed = torch.as_tensor(ds.kind) > 0
    inner = slice(20, -20)  # away from the ends, where a smoother has one-sided data
    err_s = (xs - truth)[closed][:, inner]
    err_ls = (ls - truth[:, 3:-3])[closed][:, inner]
    rms = lambda v: float(v.pow(2).mean().sqrt())  # noqa: E731
    assert rms(err_s[..., :2]) < 0.5 * ds.meta["meas_noise"]
    assert rms(err_s[..., 2:]) < 0.02 * rms(err_ls[..., 2:]), (rms(err_s[..., 2:]), rms(err_ls[..., 2:]))
    err_k = (xs - truth)[closed][:, :-1][:, inner]  # the state at sample k against the torque u[k] that follows it
    corr = np.corrcoef(err_k[..., 2].flatten().numpy(), u[closed][:, inner, 0].flatten().numpy())[0, 1]
    assert abs(corr) < 0.1, corr


def test_a_diverging_episode_is_nan_and_the_others_are_not(lqr_data, params):
    ds = lqr_data
    dyn = AnalyticDynamics(LagrangianModel(params), substeps=2)
    y = torch.as_tensor(ds.measurement).clone()
    y[1, 50] = float("nan")
    xs = rts_smooth(dyn.step, y, torch.as_tensor(ds.torque), SmootherConfig())
    assert torch.isnan(xs[1]).all() and torch.isfinite(xs[[0, *range(2, len(y))]]).all()


def test_an_episode_whose_predicted_covariance_is_singular_is_nan_and_the_others_are_not():
    """A model that blows up with a rank-one Jacobian past |theta| > 5 (as a net far outside its data can): the
    predicted covariance of that episode is exactly singular in float64 (the process noise lost beside 1e30)."""

    def step(x, u):
        out = x.clone()
        out[:, :2] = x[:, :2] + 0.01 * x[:, 2:]
        gone = (x[:, :2].abs() > 5).any(1, keepdim=True)
        out[:, 2:] = torch.where(gone, 1e15 * x.sum(1, keepdim=True).expand(-1, 2), x[:, 2:])
        return out

    y = torch.zeros(3, 61, 2, dtype=torch.float64)
    y[1, 30:] = 10.0  # episode 1 jumps past the threshold
    xs = rts_smooth(step, y, torch.zeros(3, 60, 1, dtype=torch.float64), SmootherConfig())
    assert torch.isnan(xs[1]).all() and torch.isfinite(xs[[0, 2]]).all()
    assert float(xs[[0, 2]].abs().max()) < 1e-9  # the others: at rest where they were measured


def test_config_refuses_non_positive_noise():
    with pytest.raises(ConfigError, match="q_omega_std must be > 0"):
        SmootherConfig(q_omega_std=0.0)

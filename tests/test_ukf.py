"""The torch UKF against filterpy's UnscentedKalmanFilter and the Kalman filter; robustness; gradients; config errors."""

import math
import warnings

import numpy as np
import pytest
import torch
from conftest import CFG, ROBUST_CASES, T64, LinearModel, ToyPendulum, random_tn, run_torch, simulate
from filterpy.kalman import JulierSigmaPoints as FpJulier
from filterpy.kalman import KalmanFilter, UnscentedKalmanFilter
from filterpy.kalman import MerweScaledSigmaPoints as FpMerwe

from tnctl.estimation.base import Estimator, MeasurementRejected
from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.sigma_points import MerweScaledSigmaPoints
from tnctl.estimation.ukf import UKF
from tnctl.models.tustin import TustinNet
from tnctl.sim.conventions import wrap_angle
from tnctl.sim.errors import ConfigError

H = np.hstack([np.eye(2), np.zeros((2, 2))])


# -- filterpy's side of the comparisons -----------------------------------------------------------------
def np_fx(model):
    def fx(s, dt, u):
        with torch.no_grad():
            return model.step(torch.tensor(s)[None], torch.tensor(u)[None])[0].numpy()

    return fx


def filterpy_ukf(model, cfg: EstimatorConfig, x0, **kw) -> UnscentedKalmanFilter:
    pts = FpMerwe(4, cfg.alpha, cfg.beta, cfg.kappa) if cfg.sigma_points == "merwe" else FpJulier(4, cfg.kappa)
    f = UnscentedKalmanFilter(dim_x=4, dim_z=2, dt=model.dt, hx=lambda s: s[:2], fx=np_fx(model), points=pts, **kw)
    f.x, f.P = np.array(x0, float), np.array(cfg.P0)
    f.Q, f.R = np.array(cfg.Q), np.array(cfg.R)
    return f


# -- equivalence ---------------------------------------------------------------------------------
@pytest.mark.parametrize("model_name", ["toy", "tn"])
@pytest.mark.parametrize(
    "points", [dict(sigma_points="merwe", alpha=1.0, beta=2.0, kappa=0.0), dict(sigma_points="merwe", alpha=0.1, beta=2.0, kappa=1.0),
               dict(sigma_points="julier", kappa=1.0)],
)  # fmt: skip
def test_ukf_equals_filterpy_after_100_cycles(model_name, points, rng):
    model = ToyPendulum() if model_name == "toy" else random_tn(1)
    cfg = EstimatorConfig(**{**CFG.__dict__, **points})
    x_true, us, ys = simulate(model, [0.4, -0.3, 0.5, -0.8], 100, rng)
    x0 = [ys[0, 0], ys[0, 1], 0.0, 0.0]  # a wrong initial estimate: zero velocity
    ours_x, ours_P = run_torch(UKF(model, cfg), x0, us, ys)
    ref = filterpy_ukf(model, cfg, x0)
    for k in range(100):
        ref.predict(u=us[k])
        ref.update(ys[k + 1])
    np.testing.assert_allclose(ours_x, ref.x, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ours_P, ref.P, rtol=0, atol=1e-8)
    # The comparison has teeth: the filter tracks the truth, and the covariance is far from its start.
    assert np.abs(ours_x - x_true[-1]).max() < 0.2
    assert np.abs(ours_P - np.array(cfg.P0)).max() > 1e-2


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_linear_model_equals_the_kalman_filter(kind, rng):
    model = LinearModel(rng)
    _x_true, us, ys = simulate(model, [0.1, -0.2, 0.3, 0.0], 100, rng)
    ours_x, ours_P = run_torch(make_estimator(kind, model, CFG), [0.0, 0.0, 0.0, 0.0], us, ys)
    kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=2)
    kf.F, kf.B, kf.H = model.A, model.B, H
    kf.Q, kf.R, kf.P = np.array(CFG.Q), np.array(CFG.R), np.array(CFG.P0)
    kf.x = np.zeros(4)
    for k in range(100):
        kf.predict(u=us[k])
        kf.update(ys[k + 1])
    np.testing.assert_allclose(ours_x, kf.x, atol=1e-10)
    np.testing.assert_allclose(ours_P, kf.P, atol=1e-10)


def np_circular_mean(sigmas, wm):
    out = wm @ sigmas
    out[:2] = np.arctan2(wm @ np.sin(sigmas[:, :2]), wm @ np.cos(sigmas[:, :2]))
    return out


def np_wrap(a, b):
    d = np.asarray(a - b, dtype=float).copy()
    d[:2] = (d[:2] + np.pi) % (2 * np.pi) - np.pi
    return d


def test_angle_wrapping_near_pi_equals_filterpy_with_circular_functions(rng):
    """Hanging pendulum near theta = +-pi, measurements wrapped into [-pi, pi): they jump by 2 pi."""
    model = ToyPendulum()
    cfg = EstimatorConfig(**{**CFG.__dict__, "wrap_angles": True, "P0": (0.05**2, 0.05**2, 0.5, 0.5)})
    x_true, us, ys = simulate(model, [math.pi - 0.02, math.pi + 0.03, 0.4, -0.5], 100, rng, u_scale=0.3)
    ys = ((ys + np.pi) % (2 * np.pi)) - np.pi
    assert (ys[:, 0] > 3.0).any() and (ys[:, 0] < -3.0).any()  # the measurements cross the cut
    x0 = [ys[0, 0], ys[0, 1], 0.0, 0.0]
    ours_x, ours_P = run_torch(UKF(model, cfg), x0, us, ys)
    ref = filterpy_ukf(model, cfg, x0, x_mean_fn=np_circular_mean, z_mean_fn=lambda s, w: np_circular_mean(np.c_[s, s], w)[:2],
                       residual_x=np_wrap, residual_z=lambda a, b: np_wrap(np.r_[a, 0, 0], np.r_[b, 0, 0])[:2])  # fmt: skip
    for k in range(100):
        ref.predict(u=us[k])
        ref.update(ys[k + 1])
    np.testing.assert_allclose(wrap_angle(torch.tensor(ours_x[:2] - ref.x[:2])).numpy(), 0.0, atol=1e-8)
    np.testing.assert_allclose(ours_x[2:], ref.x[2:], atol=1e-8)
    np.testing.assert_allclose(ours_P, ref.P, atol=1e-8)
    assert np.abs(wrap_angle(torch.tensor(ours_x[:2] - x_true[-1, :2])).numpy()).max() < 0.02
    assert np.abs(ours_x[2:] - x_true[-1, 2:]).max() < 0.5

    # Without wrapping the same data break the filter: every 2 pi jump of a measurement kicks the velocities.
    def worst_velocity_error(cfg: EstimatorConfig) -> float:
        est = UKF(model, cfg)
        est.reset(torch.tensor(x0))
        return max(float((est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))[2:] - torch.tensor(x_true[k + 1, 2:])).abs().max())
                   for k in range(100) if k >= 20)  # fmt: skip

    good, naive = worst_velocity_error(cfg), worst_velocity_error(CFG)
    assert good < 0.5 and naive > 5 * good, (good, naive)


# -- robustness ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["ukf", "ekf"])
@pytest.mark.slow
def test_10000_updates_with_bad_settings_outliers_and_nan_never_break(kind, rng):
    model = random_tn(2, head_std=0.005)
    x_true, us, ys = simulate(model, [0.2, -0.1, 0.0, 0.0], 10_000 // len(ROBUST_CASES) + 1, rng)
    ys[100] = [1e3, -1e3]  # outliers
    ys[200] = [1e12, 5.0]
    ys[300] = [float("nan"), 0.0]
    total = 0
    for name, (over, tracks) in ROBUST_CASES.items():
        est = make_estimator(kind, model, EstimatorConfig(**{**CFG.__dict__, "wrap_angles": True, **over}))
        est.reset(torch.tensor([ys[0, 0], ys[0, 1], 0.0, 0.0]))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for k in range(len(us)):
                x = est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
                assert torch.isfinite(x).all() and torch.isfinite(est.P).all(), (name, k)
                total += 1
        assert est.skipped == 1, name
        assert any(issubclass(w.category, MeasurementRejected) for w in caught)
        evals = torch.linalg.eigvalsh(est.P)
        assert float(evals.min()) >= -1e-9 * float(evals.abs().max()), name  # still a covariance
        if tracks:  # after the outliers it follows the truth again (the measurement noise is 0.002 rad)
            assert np.abs(wrap_angle(est.state[:2] - torch.tensor(x_true[-1, :2])).numpy()).max() < 0.05, name
    assert total >= 10_000


def test_nan_measurement_is_rejected_not_absorbed(rng):
    model = random_tn(3)
    _, us, ys = simulate(model, [0.2, -0.1, 0.0, 0.0], 20, rng)
    a, b = UKF(model, CFG), UKF(model, CFG)
    for est in (a, b):
        est.reset(torch.tensor([ys[0, 0], ys[0, 1], 0.0, 0.0]))
        for k in range(10):
            est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
    with pytest.warns(MeasurementRejected):
        a.step(torch.tensor(us[10]), torch.tensor([float("nan"), ys[11, 1]]))
    # b predicts only: the same as a step whose update is skipped
    with torch.no_grad():
        xp, Pp = b.predict(b.x, b.P, torch.tensor(us[10]))
    np.testing.assert_allclose(a.x.numpy(), xp.numpy(), atol=1e-15)
    np.testing.assert_allclose(a.P.numpy(), Pp.numpy(), atol=1e-15)
    assert a.skipped == 1 and b.skipped == 0


# -- the differentiable path -----------------------------------------------------------------------
def test_gradients_wrt_noises_and_sigma_point_parameters_match_finite_differences(rng):
    model = ToyPendulum()
    x_true, us, ys = simulate(model, [0.3, -0.2, 0.5, 0.0], 30, rng)
    cfg = EstimatorConfig(**{**CFG.__dict__, "differentiable": True})
    theta0 = np.array([math.log(1e-3), math.log(4e-6), 0.8])  # log q_omega, log r, alpha

    def loss(theta: torch.Tensor) -> torch.Tensor:
        Q = torch.diag(torch.stack([torch.tensor(1e-6, dtype=T64), torch.tensor(1e-6, dtype=T64), theta[0].exp(), theta[0].exp()]))
        R = torch.eye(2, dtype=T64) * theta[1].exp()
        ukf = UKF(model, cfg, Q=Q, R=R, points=MerweScaledSigmaPoints(4, theta[2], 2.0, 0.0))
        ukf.reset(torch.tensor([ys[0, 0], ys[0, 1], 0.0, 0.0]))
        err = torch.zeros((), dtype=T64)
        for k in range(30):
            err = err + ((ukf.step(torch.tensor(us[k]), torch.tensor(ys[k + 1])) - torch.tensor(x_true[k + 1])) ** 2).sum()
        return err

    theta = torch.tensor(theta0, requires_grad=True)
    loss(theta).backward()
    grad = theta.grad.numpy()
    fd = np.empty(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-5
        with torch.no_grad():
            fd[i] = (float(loss(torch.tensor(theta0 + e))) - float(loss(torch.tensor(theta0 - e)))) / 2e-5
    assert np.all(np.isfinite(grad)) and np.all(np.abs(grad) > 1e-8)
    np.testing.assert_allclose(grad, fd, rtol=1e-4)


# -- config and factory ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(Q=(1.0, 1.0, 1.0)), "Q"),
        (dict(R=((1.0, 0.0), (0.0,))), "R"),
        (dict(R=((1.0, 2.0), (2.0, 1.0))), "R"),  # not positive definite
        (dict(P0=((1.0, 0.5, 0, 0), (0.0, 1.0, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1))), "P0"),  # not symmetric
        (dict(Q=(1.0, -1.0, 1.0, 1.0)), "Q"),
        (dict(alpha=0.0), "alpha"),
        (dict(alpha=-1.0), "alpha"),
        (dict(kappa=-4.0), "kappa"),
        (dict(sigma_points="simplex"), "sigma_points"),
        (dict(jacobian="magic"), "jacobian"),
        (dict(adapt="biases,nonsense"), "adapt"),
    ],
)
def test_bad_configs_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=rf"EstimatorConfig\.{field}\b") as err:
        EstimatorConfig(**kwargs)
    assert "\n" not in str(err.value)


def test_factory_rejects_unknown_kinds_and_models_without_step():
    with pytest.raises(ConfigError, match="valid: ukf, ekf, jukf"):
        make_estimator("pf", ToyPendulum(), CFG)
    with pytest.raises(ConfigError, match="batched step"):
        make_estimator("ukf", object(), CFG)
    est = make_estimator("ukf", ToyPendulum(), CFG)
    assert isinstance(est, Estimator) and est.n == 4
    with pytest.raises(ConfigError, match="4 finite numbers"):
        est.reset(torch.zeros(3))


def test_float32_tustin_net_is_used_as_a_float64_copy(rng):
    tn32 = TustinNet()
    est = make_estimator("ukf", tn32, CFG)
    est.reset(torch.zeros(4))
    x = est.step(torch.zeros(2), torch.tensor([0.01, 0.0]))
    assert x.dtype == T64 and next(tn32.parameters()).dtype == torch.float32

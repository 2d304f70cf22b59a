"""The adaptive UKF: equal to filterpy's UKF on the augmented system, adapts psi toward the truth, stays robust."""

import copy
import math
import warnings

import numpy as np
import pytest
import torch
from conftest import CFG, ROBUST_CASES, ToyPendulum, random_tn, simulate
from filterpy.kalman import JulierSigmaPoints as FpJulier
from filterpy.kalman import MerweScaledSigmaPoints as FpMerwe
from filterpy.kalman import UnscentedKalmanFilter

from tnctl.estimation.base import MeasurementRejected
from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.jukf import AdaptiveUKF, adapted_indices
from tnctl.sim.conventions import wrap_angle
from tnctl.sim.errors import ConfigError

T64 = torch.float64


def filterpy_joint(tn, jukf: AdaptiveUKF, cfg: EstimatorConfig, **kw) -> UnscentedKalmanFilter:
    """filterpy's UKF on the augmented state [x, p] with the net evaluated point by point (independent of ours)."""
    psi0, idx = jukf.psi0.numpy(), jukf.index.numpy()

    def fx(s, dt, u):
        psi = psi0.copy()
        psi[idx] = s[4:]
        with torch.no_grad():
            x = tn.step_with_head(torch.tensor(s[:4])[None], torch.tensor(u)[None], torch.tensor(psi)[None])[0].numpy()
        return np.concatenate([x, s[4:]])

    n = jukf.n
    pts = FpMerwe(n, cfg.alpha, cfg.beta, cfg.kappa) if cfg.sigma_points == "merwe" else FpJulier(n, cfg.kappa)
    f = UnscentedKalmanFilter(dim_x=n, dim_z=2, dt=0.01, hx=lambda s: s[:2], fx=fx, points=pts, **kw)
    f.x, f.P, f.Q, f.R = jukf.x.numpy().copy(), jukf.P.numpy().copy(), jukf.Q.numpy().copy(), jukf.R.numpy().copy()
    return f


def run_both(tn, cfg, x0, us, ys, **kw):
    ours = AdaptiveUKF(tn, cfg)
    ours.reset(torch.tensor(x0))
    ref = filterpy_joint(tn, ours, cfg, **kw)
    for k in range(len(us)):
        ours.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
        ref.predict(u=us[k])
        ref.update(ys[k + 1])
    return ours, ref


@pytest.mark.parametrize(
    ("hidden", "adapt", "points", "cycles"),
    [
        (8, "all", dict(alpha=1.0), 100),
        (8, "all", dict(sigma_points="julier", kappa=1.0), 100),
        (8, "biases", dict(alpha=0.5, kappa=1.0), 100),
        (8, "bias:elbow,weight:shoulder:2-5", dict(alpha=0.8), 100),
        (100, "all", dict(alpha=1.0), 8),  # the default net: 206 states, 413 sigma points in filterpy
    ],
)
@pytest.mark.slow
def test_jukf_equals_filterpy_ukf_on_the_augmented_state(hidden, adapt, points, cycles, rng):
    tn = random_tn(4, hidden=hidden)
    cfg = EstimatorConfig(**{**CFG.__dict__, "psi_Q": 1e-8, "psi_P0": 1e-4, "adapt": adapt, **points})
    _x_true, us, ys = simulate(tn, [0.4, -0.3, 0.5, -0.8], cycles, rng)
    ours, ref = run_both(tn, cfg, [ys[0, 0], ys[0, 1], 0.0, 0.0], us, ys)
    np.testing.assert_allclose(ours.x.numpy(), ref.x, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ours.P.numpy(), ref.P, rtol=0, atol=1e-8)
    assert np.abs(ours.P.numpy()[:4, 4:]).max() > 1e-7  # state and psi really are coupled
    assert np.abs(ours.x.numpy()[4:] - ours.psi0.numpy()[ours.index.numpy()]).max() > 1e-6  # psi moved


def test_jukf_with_wrapped_angles_near_pi_equals_filterpy_with_the_tangent_mean(rng):
    def tangent_mean(s, w):
        out = w @ s
        out[:2] = s[0, :2] + w @ ((s[:, :2] - s[0, :2] + np.pi) % (2 * np.pi) - np.pi)
        return out

    def wrap_res(a, b, k=2):
        d = np.asarray(a - b, float).copy()
        d[:k] = (d[:k] + np.pi) % (2 * np.pi) - np.pi
        return d

    tn = random_tn(6, hidden=8)
    cfg = EstimatorConfig(**{**CFG.__dict__, "wrap_angles": True, "P0": (0.05**2, 0.05**2, 0.5, 0.5), "psi_P0": 1e-4, "adapt": "biases"})
    x_true, us, ys = simulate(tn, [math.pi - 0.02, math.pi + 0.03, 0.4, -0.5], 100, rng, u_scale=0.3)
    ys = ((ys + np.pi) % (2 * np.pi)) - np.pi
    assert (ys[:, 0] > 3.0).any() and (ys[:, 0] < -3.0).any()
    ours, ref = run_both(tn, cfg, [ys[0, 0], ys[0, 1], 0.0, 0.0], us, ys, x_mean_fn=tangent_mean, residual_x=wrap_res,
                         z_mean_fn=lambda s, w: tangent_mean(np.c_[s, s], w)[:2], residual_z=wrap_res)  # fmt: skip
    np.testing.assert_allclose(wrap_angle(ours.x[:2] - torch.tensor(ref.x[:2])).numpy(), 0.0, atol=1e-8)
    np.testing.assert_allclose(ours.x.numpy()[2:], ref.x[2:], atol=1e-8)
    np.testing.assert_allclose(ours.P.numpy(), ref.P, atol=1e-8)
    assert np.abs(wrap_angle(ours.x[:2] - torch.tensor(x_true[-1, :2])).numpy()).max() < 0.02


# -- adaptation ----------------------------------------------------------------------------------------
def perturbed(model, bias_shift, weight_std: float, rng: np.random.Generator):
    truth = copy.deepcopy(model)
    with torch.no_grad():
        truth.head.bias.add_(torch.tensor(bias_shift, dtype=T64))
        truth.head.weight.add_(torch.tensor(rng.normal(0.0, weight_std, tuple(truth.head.weight.shape))))
    return truth


def one_step_error(model, truth, psi, x_eval, u_eval) -> float:
    """RMS velocity error of one-step predictions with head `psi` against the true net."""
    with torch.no_grad():
        pred = model.step_with_head(x_eval, u_eval, psi.expand(len(x_eval), -1))
        return float((pred - truth.step(x_eval, u_eval))[:, 2:].pow(2).mean().sqrt())


ADAPT_CFG = dict(Q=(1e-8, 1e-8, 1e-6, 1e-6), psi_Q=1e-10, psi_P0=1e-5)


def adapt_run(adapt: str, weight_std: float, steps: int, rng):
    model = random_tn(5, head_std=0.002)
    truth = perturbed(model, [0.003, -0.004], weight_std, rng)
    x_true, us, ys = simulate(truth, [0.3, -0.2, 0.0, 0.0], steps, rng)
    est = make_estimator("jukf", model, EstimatorConfig(adapt=adapt, **ADAPT_CFG))
    est.reset(torch.tensor([ys[0, 0], ys[0, 1], 0.0, 0.0]))
    dpsi = []
    for k in range(steps):
        est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
        dpsi.append(float((est.psi - est.psi0).abs().max()))
    x_eval = torch.tensor(x_true[::5])
    u_eval = torch.tensor(rng.uniform(-1, 1, (len(x_eval), 2)))
    return model, truth, est, x_true, np.array(dpsi), (x_eval, u_eval)


@pytest.mark.slow
def test_biases_converge_to_the_true_biases(rng):
    model, truth, est, _x_true, _, ev = adapt_run("biases", 0.0, 1500, rng)
    assert est.n == 6
    true_b = truth.head.bias.detach()
    np.testing.assert_allclose(est.psi[-2:].numpy(), true_b.numpy(), atol=2e-4)  # from 4e-3 away
    assert one_step_error(model, truth, est.psi, *ev) < 0.02 * one_step_error(model, truth, est.psi0, *ev)
    np.testing.assert_array_equal(est.psi[:-2].numpy(), est.psi0[:-2].numpy())  # weights untouched


@pytest.mark.slow
def test_full_head_adaptation_reduces_one_step_error_and_psi_stays_bounded_over_6000_steps(rng):
    model, truth, est, x_true, dpsi, ev = adapt_run("all", 0.003, 6000, rng)
    assert est.n == 206 and est.psi.shape == (202,)
    assert np.isfinite(dpsi).all()
    true_gap = float((truth.head_parameters - est.psi0).abs().max())
    assert dpsi.max() < 3.0 * true_gap  # bounded: never far beyond the true head
    before, after = one_step_error(model, truth, est.psi0, *ev), one_step_error(model, truth, est.psi, *ev)
    assert after < 0.1 * before, (before, after)
    assert np.abs(wrap_angle(est.state[:2] - torch.tensor(x_true[-1, :2])).numpy()).max() < 0.01
    # The MPC's use: predicting with the adapted head through step_with_head.
    x = torch.tensor(x_true[-1:]).expand(3, -1)
    assert torch.isfinite(model.step_with_head(x, torch.zeros(3, 2, dtype=T64), est.psi.expand(3, -1))).all()


@pytest.mark.slow
def test_jukf_survives_10000_updates_with_bad_settings_outliers_and_nan(rng):
    model = random_tn(2, head_std=0.005)
    x_true, us, ys = simulate(model, [0.2, -0.1, 0.0, 0.0], 10_000 // len(ROBUST_CASES) + 1, rng)
    ys[100], ys[200], ys[300] = [1e3, -1e3], [1e12, 5.0], [float("nan"), 0.0]
    for name, (over, tracks) in ROBUST_CASES.items():
        est = make_estimator("jukf", model, EstimatorConfig(**{**CFG.__dict__, "wrap_angles": True, "psi_Q": 1e-8, **over}))
        est.reset(torch.tensor([ys[0, 0], ys[0, 1], 0.0, 0.0]))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for k in range(len(us)):
                x = est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
                assert torch.isfinite(x).all() and torch.isfinite(est.P).all(), (name, k)
        assert est.skipped == 1 and any(issubclass(w.category, MeasurementRejected) for w in caught)
        evals = torch.linalg.eigvalsh(est.P)
        assert float(evals.min()) >= -1e-9 * float(evals.abs().max()), name
        if tracks:
            assert np.abs(wrap_angle(est.state[:2] - torch.tensor(x_true[-1, :2])).numpy()).max() < 0.05, name


# -- subsets and bad input --------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("adapt", "expected"),
    [
        ("all", list(range(202))),
        ("biases", [200, 201]),
        ("weights", list(range(200))),
        ("bias:elbow", [201]),
        ("bias:0,bias:1", [200, 201]),
        ("weight:shoulder", list(range(100))),
        ("weight:1:3-5", [103, 104, 105]),
        ("weight:elbow:7,biases", [107, 200, 201]),
    ],
)
def test_adapt_subsets_select_the_named_head_entries(adapt, expected):
    tn = random_tn(0)
    assert adapted_indices(adapt, tn).tolist() == expected
    # psi layout check against the net itself: entry 103 is W[1, 3], entry 201 is b[1]
    w, b = tn.head_from_vector(torch.arange(202))
    assert int(w[1, 3]) == 103 and int(b[1]) == 201


@pytest.mark.parametrize(
    ("adapt", "match"),
    [("bias:knee", "no degree of freedom 'knee'"), ("weight:shoulder:100", "hidden units 100..100 do not exist"),
     ("weight:2", "no degree of freedom '2'"), ("weight:0:5-3", "hidden units 5..3")],
)  # fmt: skip
def test_adapt_names_the_model_lacks_are_config_errors(adapt, match):
    with pytest.raises(ConfigError, match=match):
        make_estimator("jukf", random_tn(0), EstimatorConfig(adapt=adapt))


def test_jukf_needs_a_tustin_net_and_sized_inputs():
    with pytest.raises(ConfigError, match="Tustin-Net"):
        make_estimator("jukf", ToyPendulum(), EstimatorConfig())
    est = make_estimator("jukf", random_tn(0), EstimatorConfig(adapt="biases"))
    est.reset(torch.zeros(4), torch.eye(4, dtype=T64) * 1e-3)  # a state-only P0 is augmented with psi_P0
    assert est.P.shape == (6, 6) and float(est.P[5, 5]) == EstimatorConfig().psi_P0
    with pytest.raises(ConfigError, match="6 finite numbers"):
        est.reset(torch.zeros(5))

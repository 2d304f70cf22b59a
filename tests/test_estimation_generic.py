"""The estimators on n joints and m < n actuators: a 3-link chain with one actuated joint, against independent truth.

Linear model: the UKF and EKF equal a Kalman filter written here in numpy; nonlinear chain: the UKF equals
filterpy's UnscentedKalmanFilter, the EKF filterpy's ExtendedKalmanFilter; the smoother filterpy's RTS
smoother; the jUKF on a 3-joint Tustin-Net filterpy's UKF on the augmented state. Sizes of Q, R, P0 are
checked against the model's joints when a filter is built.
"""

import types

import numpy as np
import pytest
import torch
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter, UnscentedKalmanFilter
from filterpy.kalman import JulierSigmaPoints as FpJulier
from filterpy.kalman import MerweScaledSigmaPoints as FpMerwe

from tnctl.estimation.base import input_dim
from tnctl.estimation.config import EstimatorConfig, per_joint
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.jukf import AdaptiveUKF, adapted_indices
from tnctl.estimation.replay import replay
from tnctl.estimation.smoothing import SmootherConfig, rts_smooth
from tnctl.estimation.ukf import UKF
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.sim.errors import ConfigError

T64 = torch.float64
N, M = 3, 1  # three joints, only the first actuated
DT = 0.01
#: Per-entry noises of a 3-joint chain (distinct entries, so a mix-up of the layout shows).
CFG3 = EstimatorConfig(
    Q=(1e-6, 2e-6, 3e-6, 1e-3, 2e-3, 1.5e-3), R=(4e-6, 9e-6, 6e-6), P0=(1e-2, 2e-2, 1e-2, 0.5, 0.4, 0.6), wrap_angles=False
)


class LinearChain:
    """x' = A x + B u on 3 hinge angles and their velocities, one torque: a damped, coupled oscillator (forward Euler)."""

    n_dof, n_u, dt = N, M, DT

    def __init__(self) -> None:
        stiff = np.array([[-20.0, 5.0, 0.0], [5.0, -12.0, 3.0], [0.0, 3.0, -8.0]])
        damp = -np.diag([0.8, 0.5, 0.3])
        self.A = np.eye(2 * N) + DT * np.block([[np.zeros((N, N)), np.eye(N)], [stiff, damp]])
        self.B = DT * np.vstack([np.zeros((N, M)), np.array([[3.0], [-1.0], [0.5]])])
        self._a, self._b = torch.tensor(self.A), torch.tensor(self.B)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ self._a.T + u @ self._b.T


class PendulumChain:
    """A 3-link chain of damped pendulums coupled by springs between neighbours, torque on joint 0 only (semi-implicit Euler)."""

    n_dof, n_u, dt = N, M, DT
    gains = (9.0, 14.0, 20.0)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        th, w = x[:, :N], x[:, N:]
        g = torch.tensor(self.gains, dtype=x.dtype)
        spring = torch.sin(th[:, 1:] - th[:, :-1])  # (B, N - 1)
        coupling = torch.cat([spring, torch.zeros_like(th[:, :1])], 1) - torch.cat([torch.zeros_like(th[:, :1]), spring], 1)
        acc = -g * torch.sin(th) + 4.0 * coupling - 0.3 * w * w.abs()
        acc = acc + torch.cat([4.0 * u, torch.zeros_like(th[:, 1:])], 1)
        w_next = w + DT * acc
        return torch.cat([th + DT * w_next, w_next], 1)


def simulate(model, x0, steps: int, rng: np.random.Generator, meas_std: float = 0.002):
    """Truth `(T+1, 2n)`, torques `(T, m)` piecewise constant, measured angles `(T+1, n)` of `model` itself."""
    xs = [torch.as_tensor(x0, dtype=T64)]
    us = np.repeat(rng.uniform(-1.0, 1.0, (steps // 20 + 1, input_dim(model))), 20, axis=0)[:steps]
    with torch.no_grad():
        for k in range(steps):
            xs.append(model.step(xs[-1][None], torch.tensor(us[k : k + 1]))[0])
    x = torch.stack(xs).numpy()
    return x, us, x[:, : model.n_dof] + meas_std * rng.standard_normal((steps + 1, model.n_dof))


def run(est, x0, us, ys) -> tuple[np.ndarray, np.ndarray]:
    est.reset(torch.tensor(x0))
    for k in range(len(us)):
        out = est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
        assert out.shape == (2 * N,)
    return est.x.numpy(), est.P.numpy()


def np_fx(model):
    def fx(s, dt, u):
        with torch.no_grad():
            return model.step(torch.tensor(s)[None], torch.tensor(u)[None])[0].numpy()

    return fx


H3 = np.hstack([np.eye(N), np.zeros((N, N))])
X0 = [0.4, -0.3, 0.2, 0.5, -0.8, 0.3]


# -- linear: the Kalman filter ---------------------------------------------------------------------
@pytest.mark.parametrize(("kind", "jacobian"), [("ukf", "auto"), ("ekf", "autograd"), ("ekf", "fd")])
def test_linear_chain_equals_a_numpy_kalman_filter(kind, jacobian, rng):
    model = LinearChain()
    cfg = EstimatorConfig(**{**CFG3.__dict__, "jacobian": jacobian})
    x_true, us, ys = simulate(model, X0, 200, rng)
    ours_x, ours_P = run(make_estimator(kind, model, cfg), np.zeros(2 * N), us, ys)
    # The Kalman filter, written out: predict x = A x + B u, P = A P A' + Q; update with H = [I 0] (Joseph form).
    A, B, Q, R = model.A, model.B, np.array(cfg.Q), np.array(cfg.R)
    x, P = np.zeros(2 * N), np.array(cfg.P0)
    for k in range(200):
        x, P = A @ x + B @ us[k], A @ P @ A.T + Q
        S = H3 @ P @ H3.T + R
        K = np.linalg.solve(S, H3 @ P).T
        x = x + K @ (ys[k + 1] - H3 @ x)
        IKH = np.eye(2 * N) - K @ H3
        P = IKH @ P @ IKH.T + K @ R @ K.T
    tol = 1e-9 if jacobian != "fd" else 1e-7  # central differences of a linear map: exact up to round-off / step
    np.testing.assert_allclose(ours_x, x, rtol=0, atol=tol)
    np.testing.assert_allclose(ours_P, P, rtol=0, atol=tol)
    assert np.abs(ours_x - x_true[-1]).max() < 0.1  # and it tracks


def test_linear_chain_equals_filterpy_kalman_filter_with_the_default_per_joint_noises(rng):
    """The defaults (per angle and per velocity) repeat over the 3 joints; filterpy gets them expanded by hand."""
    model = LinearChain()
    cfg = EstimatorConfig(wrap_angles=False)
    _x, us, ys = simulate(model, X0, 100, rng)
    ours_x, ours_P = run(make_estimator("ukf", model, cfg), X0, us, ys)
    kf = KalmanFilter(dim_x=2 * N, dim_z=N, dim_u=M)
    kf.F, kf.B, kf.H = model.A, model.B, H3
    kf.Q = np.diag([1e-8] * N + [1e-3] * N)
    kf.R = 4e-6 * np.eye(N)
    kf.P = np.diag([1e-4] * N + [1.0] * N)
    kf.x = np.array(X0)
    for k in range(100):
        kf.predict(u=us[k])
        kf.update(ys[k + 1])
    np.testing.assert_allclose(ours_x, kf.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours_P, kf.P, rtol=0, atol=1e-9)


# -- nonlinear: filterpy's UKF and EKF -------------------------------------------------------------------
@pytest.mark.parametrize(
    "points", [dict(sigma_points="merwe", alpha=1.0, beta=2.0, kappa=0.0), dict(sigma_points="merwe", alpha=0.3, kappa=1.0),
               dict(sigma_points="julier", kappa=-3.0)],  # kappa -3: n + kappa = 3 > 0 for the 6 states
)  # fmt: skip
def test_ukf_on_the_pendulum_chain_equals_filterpy(points, rng):
    model = PendulumChain()
    cfg = EstimatorConfig(**{**CFG3.__dict__, **points})
    x_true, us, ys = simulate(model, X0, 100, rng)
    x0 = [*ys[0], 0.0, 0.0, 0.0]
    ours = UKF(model, cfg)
    assert ours.points.num_sigmas() == 4 * N + 1 and ours.n == 2 * N
    ours_x, ours_P = run(ours, x0, us, ys)
    pts = FpMerwe(2 * N, cfg.alpha, cfg.beta, cfg.kappa) if cfg.sigma_points == "merwe" else FpJulier(2 * N, cfg.kappa)
    ref = UnscentedKalmanFilter(dim_x=2 * N, dim_z=N, dt=DT, hx=lambda s: s[:N], fx=np_fx(model), points=pts)
    ref.x, ref.P, ref.Q, ref.R = np.array(x0), np.array(cfg.P0), np.array(cfg.Q), np.array(cfg.R)
    for k in range(100):
        ref.predict(u=us[k])
        ref.update(ys[k + 1])
    np.testing.assert_allclose(ours_x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours_P, ref.P, rtol=0, atol=1e-9)
    assert np.abs(ours_x - x_true[-1]).max() < 0.2  # the comparison has teeth: it tracks, P moved far from P0
    assert np.abs(ours_P - np.array(cfg.P0)).max() > 1e-2


def test_ekf_on_the_pendulum_chain_equals_filterpy_with_torch_functional_jacobians(rng):
    model = PendulumChain()
    x_true, us, ys = simulate(model, X0, 100, rng)
    x0 = [*ys[0], 0.0, 0.0, 0.0]
    ours_x, ours_P = run(make_estimator("ekf", model, CFG3), x0, us, ys)
    ref = ExtendedKalmanFilter(dim_x=2 * N, dim_z=N, dim_u=M)
    ref.x, ref.P, ref.Q, ref.R = np.array(x0), np.array(CFG3.P0), np.array(CFG3.Q), np.array(CFG3.R)
    for k in range(100):
        u = torch.tensor(us[k])[None]
        F = torch.autograd.functional.jacobian(lambda s, u=u: model.step(s[None], u)[0], torch.tensor(ref.x))
        ref.F = F.numpy()
        ref.x = np_fx(model)(ref.x, DT, us[k])
        ref.P = ref.F @ ref.P @ ref.F.T + ref.Q
        ref.update(ys[k + 1], HJacobian=lambda s: H3, Hx=lambda s: s[:N])
    np.testing.assert_allclose(ours_x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours_P, ref.P, rtol=0, atol=1e-9)
    assert np.abs(ours_x - x_true[-1]).max() < 0.2


def test_wrapped_angles_near_pi_on_three_joints_track_through_the_cut(rng):
    """Hanging near theta = +-pi, measurements wrapped into [-pi, pi): the circular mean keeps all 3 angles continuous."""
    model = PendulumChain()
    cfg = EstimatorConfig(**{**CFG3.__dict__, "wrap_angles": True, "P0": per_joint(0.05**2, 0.5)})
    x_true, us, ys = simulate(model, [np.pi - 0.02, np.pi + 0.03, np.pi - 0.01, 0.4, -0.5, 0.3], 200, rng)
    ys = (ys + np.pi) % (2 * np.pi) - np.pi
    assert (ys > 3.0).any() and (ys < -3.0).any()
    est = UKF(model, cfg)
    est.reset(torch.tensor([*ys[0], 0.0, 0.0, 0.0]))
    for k in range(200):
        x = est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1])).numpy()
    d = (x[:N] - x_true[-1, :N] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(d).max() < 0.02 and np.abs(x[N:] - x_true[-1, N:]).max() < 0.5


# -- the smoother ---------------------------------------------------------------------------------------
def test_smoother_on_three_joints_one_torque_equals_filterpy_rts(rng):
    model = LinearChain()
    cfg = SmootherConfig(meas_std=0.01, q_theta_std=1e-4, q_omega_std=0.05, p0_theta_std=0.02, p0_omega_std=2.0)
    e, t = 2, 120
    x = np.zeros((e, t + 1, 2 * N))
    x[:, 0] = rng.normal(size=(e, 2 * N))
    u = rng.uniform(-1.0, 1.0, size=(e, t, M))
    for k in range(t):
        x[:, k + 1] = x[:, k] @ model.A.T + u[:, k] @ model.B.T + rng.normal(scale=[1e-4] * N + [0.05] * N, size=(e, 2 * N))
    y = x[:, :, :N] + 0.01 * rng.normal(size=(e, t + 1, N))
    ours = rts_smooth(model.step, torch.as_tensor(y), torch.as_tensor(u), cfg).numpy()
    assert ours.shape == (e, t + 1, 2 * N)
    q = np.diag([cfg.q_theta_std**2] * N + [cfg.q_omega_std**2] * N)
    for i in range(e):
        kf = KalmanFilter(dim_x=2 * N, dim_z=N, dim_u=M)
        kf.F, kf.B, kf.Q, kf.H, kf.R = model.A, model.B, q, H3, cfg.meas_std**2 * np.eye(N)
        kf.x = np.r_[y[i, 0], np.zeros(N)]
        kf.P = np.diag([cfg.p0_theta_std**2] * N + [cfg.p0_omega_std**2] * N)
        means, covs = [], []
        for k in range(t + 1):
            if k:
                kf.predict(u=u[i, k - 1])
            kf.update(y[i, k])
            means.append(kf.x.copy())
            covs.append(kf.P.copy())
        # filterpy's rts_smoother has no input term; the known torques shift the predictions only, so
        # smooth the input-free residual system: x_k - (the torque's forced response), added back.
        forced = np.zeros((t + 1, 2 * N))
        for k in range(t):
            forced[k + 1] = model.A @ forced[k] + model.B @ u[i, k]
        ref, *_ = kf.rts_smoother(np.array(means) - forced, np.array(covs), Fs=[model.A] * (t + 1), Qs=[q] * (t + 1))
        np.testing.assert_allclose(ours[i], ref + forced, rtol=0, atol=1e-8)


# -- the jUKF on a 3-joint Tustin-Net -----------------------------------------------------------------------
def tn3(seed: int = 0, hidden: int = 6) -> TustinNet:
    torch.manual_seed(seed)
    tn = TustinNet(TustinConfig(n_dof=3, hidden=hidden, torque_scale=(1.0, 1.0, 1.0))).double()
    with torch.no_grad():
        tn.head.weight.normal_(0.0, 0.03)
        tn.head.bias.normal_(0.0, 0.03)
    return tn


@pytest.mark.slow
@pytest.mark.parametrize("adapt", ["all", "biases,weight:2:1-3"])
def test_jukf_on_a_three_joint_tustin_net_equals_filterpy_on_the_augmented_state(adapt, rng):
    tn = tn3()
    cfg = EstimatorConfig(**{**CFG3.__dict__, "psi_Q": 1e-8, "psi_P0": 1e-4, "adapt": adapt})
    _x, us, ys = simulate(tn, X0, 60, rng)
    ours = AdaptiveUKF(tn, cfg)
    ours.reset(torch.tensor([*ys[0], 0.0, 0.0, 0.0]))
    assert ours.n == 2 * N + ours.m and ours.state.shape == (2 * N,)
    psi0, idx = ours.psi0.numpy(), ours.index.numpy()

    def fx(s, dt, u):
        psi = psi0.copy()
        psi[idx] = s[2 * N :]
        with torch.no_grad():
            x = tn.step_with_head(torch.tensor(s[: 2 * N])[None], torch.tensor(u)[None], torch.tensor(psi)[None])[0].numpy()
        return np.concatenate([x, s[2 * N :]])

    pts = FpMerwe(ours.n, cfg.alpha, cfg.beta, cfg.kappa)
    ref = UnscentedKalmanFilter(dim_x=ours.n, dim_z=N, dt=DT, hx=lambda s: s[:N], fx=fx, points=pts)
    ref.x, ref.P, ref.Q, ref.R = ours.x.numpy().copy(), ours.P.numpy().copy(), ours.Q.numpy().copy(), ours.R.numpy().copy()
    for k in range(60):
        ours.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
        ref.predict(u=us[k])
        ref.update(ys[k + 1])
    np.testing.assert_allclose(ours.x.numpy(), ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.P.numpy(), ref.P, rtol=0, atol=1e-9)
    assert np.abs(ours.P.numpy()[: 2 * N, 2 * N :]).max() > 1e-7  # state and psi coupled
    assert ours.psi.shape == tn.head_parameters.shape


def test_jukf_names_joints_by_index_beyond_the_double_pendulum():
    tn = tn3(hidden=4)
    w, b = tn.head_from_vector(torch.arange(tn.head_parameters.numel()))
    assert adapted_indices("bias:2", tn).tolist() == [int(b[2])]
    assert adapted_indices("weight:1:0-1", tn).tolist() == w[1, :2].tolist()
    with pytest.raises(ConfigError, match=r"no degree of freedom 'elbow'; valid: 0, 1, 2$"):
        adapted_indices("bias:elbow", tn)
    named = tn3(hidden=4)
    named.joint_names = ("hip", "knee", "ankle")  # a model that says which mechanism it is names its joints
    assert adapted_indices("bias:knee", named).tolist() == [int(b[1])]


# -- sizes and config -------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["ukf", "ekf", "jukf"])
@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        (dict(Q=(1e-6,) * 4), "EstimatorConfig.Q has 4 entries; the model has 3 joints, so the state has 6"),
        (dict(P0=(1e-2,) * 4), "EstimatorConfig.P0 has 4 entries; the model has 3 joints, so the state has 6"),
        (dict(R=(1e-6, 1e-6)), "EstimatorConfig.R has 2 entries; the model has 3 joints, so it measures 3 angles"),
    ],
)
def test_wrong_covariance_sizes_are_one_line_config_errors_at_build(kind, kwargs, needle):
    cfg = EstimatorConfig(**kwargs)  # valid on its own: the size is the model's business
    model = tn3(hidden=4) if kind == "jukf" else PendulumChain()
    with pytest.raises(ConfigError) as err:
        make_estimator(kind, model, cfg)
    assert str(err.value) == needle and "\n" not in str(err.value)


def test_scalars_and_defaults_expand_to_the_models_size():
    est = make_estimator("ukf", PendulumChain(), EstimatorConfig(Q=1e-4, R=1e-6))
    np.testing.assert_array_equal(est.Q.numpy(), 1e-4 * np.eye(6))
    np.testing.assert_array_equal(est.R.numpy(), 1e-6 * np.eye(3))
    np.testing.assert_array_equal(est.P.diagonal().numpy(), [1e-4] * 3 + [1.0] * 3)
    # The double pendulum still reads the defaults as before (the CLI takes its option defaults from them).
    d = EstimatorConfig()
    assert (d.Q[0][0], d.Q[2][2], d.P0[0][0], d.P0[2][2], len(d.R)) == (1e-8, 1e-3, 1e-4, 1.0, 2)
    with pytest.raises(ConfigError, match=r"^EstimatorConfig\.Q has 3 entries"):
        EstimatorConfig(Q=(1.0, 1.0, 1.0))  # no number of joints has 3 states
    with pytest.raises(ConfigError, match=r"^EstimatorConfig\.Q: the covariances disagree on the number of joints"):
        EstimatorConfig(Q=(1.0,) * 6, R=(1.0, 1.0))


def test_kappa_is_checked_against_the_filters_actual_state_size():
    one = types.SimpleNamespace(n_dof=1, n_u=1, dt=DT, step=lambda x, u: x)
    with pytest.raises(ConfigError, match=r"kappa must satisfy n \+ kappa > 0 \(n = 2\)"):
        make_estimator("ukf", one, EstimatorConfig(sigma_points="julier", kappa=-3.0))  # fine for 4 states, not for 2
    cfg = EstimatorConfig(**{**CFG3.__dict__, "sigma_points": "julier", "kappa": -5.0})  # 6 states: 6 - 5 > 0
    assert make_estimator("ukf", PendulumChain(), cfg).points.num_sigmas() == 13


def test_step_shapes_models_without_n_u_and_bad_actuator_counts(rng):
    est = make_estimator("ukf", PendulumChain(), CFG3)
    est.reset(torch.zeros(6))
    with pytest.raises(ValueError, match=r"needs a torque \(1,\) and angles \(3,\)"):
        est.step(torch.zeros(3), torch.zeros(3))
    with pytest.raises(ConfigError, match="6 finite numbers"):
        est.reset(torch.zeros(4))

    class FullyActuated:  # a model from before `n_u`: every joint actuated
        n_dof, dt = N, DT

        def __init__(self) -> None:
            chain = LinearChain()
            self._a, self._b = chain._a, torch.tensor(np.hstack([chain.B] * N))

        def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return x @ self._a.T + u @ self._b.T

    ekf = make_estimator("ekf", FullyActuated(), CFG3)
    assert ekf.n_u == 3
    ekf.reset(torch.zeros(6))
    assert ekf.step(torch.ones(3), torch.zeros(3)).shape == (6,)
    for n_u in (0, 4):
        bad = types.SimpleNamespace(n_dof=3, n_u=n_u, dt=DT, step=lambda x, u: x)
        with pytest.raises(ConfigError, match="1 <= n_u <= n_dof"):
            make_estimator("ukf", bad, CFG3)


def test_replay_on_three_joints_records_the_state_and_psi(rng):
    tn = tn3(hidden=4)
    _x, us, ys = simulate(tn, X0, 20, rng)
    ep = types.SimpleNamespace(torque=us, measurement=ys)
    trace = replay("jukf", make_estimator("jukf", tn, EstimatorConfig(adapt="biases")), ep, np.array([*ys[0], 0.0, 0.0, 0.0]))
    assert trace.estimate.shape == (21, 6) and trace.cov.shape == (21, 6, 6) and trace.extra.shape == (21, 3)


def test_the_one_update_on_a_batch_is_the_update_of_each_row():
    """`position_update` serves the filters one estimate at a time and the batched filter and smoother a batch."""
    from tnctl.estimation.update import position_update

    gen = torch.Generator().manual_seed(5)
    B, n, m = 7, 6, 3
    A = torch.randn(B, n, n, generator=gen, dtype=torch.float64)
    P = A @ A.mT + 0.1 * torch.eye(n, dtype=torch.float64)
    x, y = torch.randn(B, n, generator=gen, dtype=torch.float64), 4.0 * torch.randn(B, m, generator=gen, dtype=torch.float64)
    R = torch.diag(torch.tensor([1e-3, 2e-3, 5e-4], dtype=torch.float64))
    for wrap in (False, True):
        xb, Pb = position_update(x, P, y, R, wrap, (True, False, True))
        for b in range(B):
            xs, Ps = position_update(x[b], P[b], y[b], R, wrap, (True, False, True))
            torch.testing.assert_close(xb[b], xs, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(Pb[b], Ps, rtol=1e-12, atol=1e-12)
    # and it is the Kalman update: K = P H' S^-1 (H = [I 0]), P+ = (I - K H) P
    K = P[0][:, :m] @ torch.linalg.inv(P[0][:m, :m] + R)
    xk, Pk = position_update(x[0], P[0], y[0], R, False)
    torch.testing.assert_close(xk, x[0] + K @ (y[0] - x[0][:m]), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(
        Pk, (torch.eye(n, dtype=torch.float64) - K @ torch.eye(n, dtype=torch.float64)[:m]) @ P[0], rtol=1e-9, atol=1e-12
    )

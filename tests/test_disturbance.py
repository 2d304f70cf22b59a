"""The disturbance state (`EstimatorConfig.disturbance_q`): the UKF and EKF estimating the model's error beside the state."""

import json

import numpy as np
import pytest
import torch
from conftest import ToyPendulum, one_line_error, run_cli
from filterpy.kalman import KalmanFilter
from test_tune_estimator import Oscillator, _edited, toy_windows

from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.disturbance import DisturbedModel
from tnctl.estimation.factory import make_estimator
from tnctl.learning.tune_estimator import TuneConfig
from tnctl.learning.tune_filter import BatchedFilter, Parameters
from tnctl.sim.errors import ConfigError

T64 = torch.float64


def augmented_kf(model: Oscillator, q: np.ndarray, q_d: float, rho: float, r: float, p0: np.ndarray) -> KalmanFilter:
    """filterpy's Kalman filter on z = [theta, omega, d] of the oscillator: the disturbance written out by hand."""
    dt = model.dt
    kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=1)
    kf.F = np.block([[model.A, np.array([[0.5 * dt], [1.0]])], [np.zeros((1, 2)), np.array([[rho]])]])
    kf.B = np.vstack([model.B, [[0.0]]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.Q = np.diag([*q, q_d])
    kf.R = np.array([[r]])
    kf.P = np.diag([*p0, q_d / (1 - rho**2)])
    return kf


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_a_filter_with_a_disturbance_state_is_the_kalman_filter_of_the_augmented_system(kind):
    """On a linear model both filters are the Kalman filter (the unscented transform is exact there); with the
    disturbance state they must be filterpy's on the system augmented by hand, step for step."""
    model = Oscillator()
    q, q_d, rho, r, p0 = np.array([1e-6, 2e-4]), 3e-5, 0.97, 1e-4, np.array([0.1, 1.0])
    cfg = EstimatorConfig(Q=tuple(q), R=(r,), P0=tuple(p0), disturbance_q=q_d, disturbance_rho=rho)
    est = make_estimator(kind, model, cfg)
    assert est.n == 3 and est.state.shape == (2,)
    kf = augmented_kf(model, q, q_d, rho, r, p0)
    rng = np.random.default_rng(0)
    x0 = np.array([0.2, 0.0])
    est.reset(torch.tensor(x0))
    kf.x = np.array([*x0, 0.0])
    for _ in range(200):
        u, y = rng.normal(0, 1, 1), rng.normal(0.1, 0.05, 1)
        out = est.step(torch.tensor(u), torch.tensor(y))
        kf.predict(u=u)
        kf.update(y)
        np.testing.assert_allclose(est.x.numpy(), kf.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(est.P.numpy(), kf.P, rtol=1e-8, atol=1e-14)
    np.testing.assert_array_equal(out.numpy(), est.x[:2].numpy())  # step returns the mechanism's state


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_the_disturbance_state_removes_a_wrong_model_s_bias(kind):
    """The plant has a constant acceleration the model lacks: without the disturbance state the velocity estimate
    stays biased; with it the bias goes, and the disturbance estimate is the missing increment per step."""
    model = Oscillator()
    accel = 0.5  # rad/s^2 the model does not know
    rng = np.random.default_rng(1)
    x, xs, ys, us = np.array([0.0, 0.0]), [], [], []
    for _ in range(1500):
        u = rng.normal(0, 1, 1)
        x = model.A @ x + model.B @ u + np.array([0.5 * model.dt**2, model.dt]) * accel
        us.append(u)
        xs.append(x)
        ys.append(x[:1] + rng.normal(0, 1e-3, 1))
    errs = {}
    for name, extra in (("plain", {}), ("disturbance", {"disturbance_q": 1e-9, "disturbance_rho": 0.9999})):
        est = make_estimator(kind, model, EstimatorConfig(Q=(1e-10, 1e-8), R=(1e-6,), P0=(1e-4, 1e-2), **extra))
        est.reset(torch.zeros(2))
        e = []
        for u, y, xt in zip(us, ys, xs, strict=True):
            e.append(est.step(torch.tensor(u), torch.tensor(y)).numpy() - xt)
        errs[name] = np.array(e)[500:, 1]  # the velocity, after the transient
        if name == "disturbance":
            assert float(est.x[2]) == pytest.approx(accel * model.dt, rel=0.05)
    assert abs(errs["plain"].mean()) > 10 * abs(errs["disturbance"].mean())
    assert np.sqrt((errs["disturbance"] ** 2).mean()) < 0.2 * np.sqrt((errs["plain"] ** 2).mean())


def test_the_disturbed_jacobian_is_autograd_s():
    """`DisturbedModel.step_jacobian` (the model's, bordered) against autograd through `step`, on the Tustin-Net."""
    from conftest import random_tn

    net = random_tn(2).to(T64)
    dm = DisturbedModel(net, torch.tensor([0.9, 0.5], dtype=T64))
    z = torch.tensor([[0.3, -0.2, 1.5, -2.0, 0.01, -0.02], [2.0, 1.0, -3.0, 0.5, 0.0, 0.05]], dtype=T64)
    u = torch.tensor([[0.2, -0.1], [1.0, 0.3]], dtype=T64)
    out, J = dm.step_jacobian(z, u)
    torch.testing.assert_close(out, dm.step(z, u), rtol=0, atol=0)
    for b in range(2):
        ref = torch.autograd.functional.jacobian(lambda zi, b=b: dm.step(zi[None], u[b : b + 1])[0], z[b])
        torch.testing.assert_close(J[b], ref, rtol=1e-10, atol=1e-12)


@pytest.mark.slow
def test_the_batched_filter_with_a_disturbance_is_the_estimation_filter():
    """The tuning's batched filter with a disturbance state equals `UKF`/`EKF` stepping each window alone."""
    model = ToyPendulum()
    B, T = 3, 40
    u, y = toy_windows(model, np.random.default_rng(5), B, T)
    cfg = EstimatorConfig(R=(1e-4, 2e-4), q_speed=(1e-3, 3e-3), disturbance_q=(1e-4, 3e-5), disturbance_rho=(0.9, 0.6),
                          disturbance_q_speed=(2e-5, 1e-5))  # fmt: skip
    start = torch.cat([y[:, 0], torch.zeros(B, 2, dtype=T64)], 1)
    for kind in ("ukf", "ekf"):
        with torch.no_grad():
            batched = BatchedFilter(kind, model).run(Parameters(cfg, 2, ("q", "disturbance")), u, y, start)
        for b in range(B):
            est = make_estimator(kind, model, cfg)
            est.reset(start[b])
            alone = torch.stack([est.step(u[b, k], y[b, k + 1]) for k in range(T)])
            torch.testing.assert_close(batched[b], alone, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_the_disturbance_s_noise_grows_with_the_speed(kind):
    """`disturbance_q_speed`: a prediction's disturbance variances exceed those without it by exactly `c_d v^2`."""
    model = ToyPendulum()
    x0 = torch.tensor([0.3, -0.2, 2.0, -3.0], dtype=T64)
    u = torch.tensor([0.1, -0.2], dtype=T64)
    base = {"q_speed": (1e-3, 4e-3), "disturbance_q": (1e-6, 2e-6)}
    with_c, plain = (make_estimator(kind, model, EstimatorConfig(**base, disturbance_q_speed=c)) for c in ((1e-4, 5e-4), 0.0))
    for est in (with_c, plain):
        est.reset(x0)
    with torch.no_grad():
        xa, Pa = with_c.predict(with_c.x, with_c.P, u)
        xb, Pb = plain.predict(plain.x, plain.P, u)
    torch.testing.assert_close(xa, xb, rtol=0, atol=0)
    extra = torch.zeros(6, 6, dtype=T64)
    extra[4, 4], extra[5, 5] = 1e-4 * 4.0, 5e-4 * 9.0
    torch.testing.assert_close(Pa - Pb, extra, rtol=1e-9, atol=1e-15)
    with pytest.raises(ConfigError, match="disturbance_q_speed needs a disturbance state"):
        EstimatorConfig(disturbance_q_speed=1e-4)


def test_learned_disturbance_parameters_start_at_the_base_and_stay_admissible():
    base = EstimatorConfig(disturbance_q=(2e-6, 3e-6), disturbance_rho=(0.8, 0.95), disturbance_q_speed=(1e-7, 2e-7))
    p = Parameters(base, 2, ("disturbance",))
    q, rho, c = p.disturbance()
    torch.testing.assert_close(c, torch.tensor([1e-7, 2e-7], dtype=T64), rtol=1e-12, atol=0)
    torch.testing.assert_close(q, torch.tensor([2e-6, 3e-6], dtype=T64), rtol=1e-12, atol=0)
    torch.testing.assert_close(rho, torch.tensor([0.8, 0.95], dtype=T64), rtol=1e-12, atol=0)
    with torch.no_grad():
        p.raw["disturbance_rho"].add_(40.0)  # far out: still in (0, 1)
    assert p.config().disturbance_rho[0] < 1.0
    assert Parameters(EstimatorConfig(), 2, ()).disturbance() is None  # the default has none
    assert Parameters(EstimatorConfig(), 2, ("disturbance",)).disturbance() is not None  # a learned one starts somewhere


def test_bad_disturbance_settings_are_one_line():
    for kw, needle in (
        ({"disturbance_rho": 1.0}, "disturbance_rho must be a number in [0, 1)"),
        ({"disturbance_rho": -0.1}, "disturbance_rho"),
        ({"disturbance_q": -1e-6}, "disturbance_q must be a number >= 0"),
        ({"disturbance_q": "1e-6"}, "disturbance_q"),
    ):
        with pytest.raises(ConfigError, match=needle.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
            EstimatorConfig(**kw)
    with pytest.raises(ConfigError, match="disturbance_q has 3 entries; the model has 2 joints"):
        make_estimator("ukf", ToyPendulum(), EstimatorConfig(disturbance_q=(1e-6, 1e-6, 1e-6)))
    from conftest import random_tn

    # The jUKF adapts the head instead: it ignores a disturbance (one file serves every filter, as sigma points the EKF).
    net = random_tn(1)
    with_d, plain = (make_estimator("jukf", net, EstimatorConfig(disturbance_q=q)) for q in (1e-6, 0.0))
    assert with_d.n == plain.n == 4 + 202
    with pytest.raises(ConfigError, match="jukf adapts the head instead"):
        TuneConfig(estimator="jukf", learn=("q", "disturbance"))
    # So the jukf's default leaves it out, and the others' default has it.
    assert TuneConfig(estimator="jukf").learn == ("q", "q_speed", "r")
    assert TuneConfig(estimator="ekf").learn == ("q", "q_speed", "r", "disturbance")

    class NoPeriod(ToyPendulum):
        dt = None

    with pytest.raises(ConfigError, match="no period dt"):
        make_estimator("ekf", NoPeriod(), EstimatorConfig(disturbance_q=1e-6))


@pytest.mark.slow
def test_a_file_with_a_bad_disturbance_is_one_line_and_writes_nothing(tuned, tmp_path, capsys):
    rec = json.loads(tuned.read_text())
    assert "disturbance" in rec["learned"] and len(rec["values"]["disturbance_rho"]) == 2
    for edit, needle in (
        (lambda r: r["values"].update(disturbance_rho=[0.5, 1.0]), "disturbance_rho must be 2 numbers in [0, 1)"),
        (lambda r: r["values"].update(disturbance_q=[1e-6]), "disturbance_q must be 2 numbers >= 0"),
    ):
        bad = _edited(tuned, tmp_path, edit)
        out = tmp_path / "est.json"
        code, _, err = run_cli(["estimate", "--duration", "1", "--estimator-config", bad, "--json", out], capsys)
        one_line_error(code, err, needle)
        assert not out.exists()
    # Every filter takes it: the jUKF ignores the disturbance (it adapts the head), the UKF and EKF run with it.
    out = tmp_path / "all.json"
    code, _, err = run_cli(["estimate", "--duration", "1", "--estimators", "ukf,ekf,jukf", "--estimator-config", tuned,
                                 "--json", out], capsys)  # fmt: skip
    assert code == 0, err
    m = json.loads(out.read_text())
    assert m["settings"]["estimator_config"]["disturbance_rho"] == rec["values"]["disturbance_rho"]
    assert "psi_change_norm_final" in m["jukf"] and "psi_change_norm_final" not in m["ukf"]


class _Detached(ToyPendulum):
    """The toy pendulum without a graph through its step (as MuJoCo's): the EKF must fall back on differences."""

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return super().step(x, u)


def test_the_ekf_on_a_model_without_a_graph_differences_it_with_a_disturbance_too():
    """The disturbance's own part of the step always carries a graph; the EKF must still see that the model has none
    (or its Jacobian's model block would be zero) and use finite differences, matching autograd on the same model."""
    cfg = EstimatorConfig(disturbance_q=1e-6)
    fd = make_estimator("ekf", _Detached(), cfg)
    ad = make_estimator("ekf", ToyPendulum(), EstimatorConfig(disturbance_q=1e-6, jacobian="autograd"))
    assert fd.jacobian_mode == "fd" and ad.jacobian_mode == "autograd"
    with pytest.raises(ConfigError, match="not differentiable"):
        make_estimator("ekf", _Detached(), EstimatorConfig(disturbance_q=1e-6, jacobian="autograd"))
    rng = np.random.default_rng(2)
    x0 = torch.tensor([0.4, -0.3, 0.0, 0.0], dtype=T64)
    for est in (fd, ad):
        est.reset(x0)
    for _ in range(100):
        u, y = torch.tensor(rng.uniform(-1, 1, 2)), torch.tensor(rng.normal(0.0, 0.3, 2))
        torch.testing.assert_close(fd.step(u, y), ad.step(u, y), rtol=1e-6, atol=1e-8)


def test_a_start_of_the_mechanism_s_state_is_completed_with_the_disturbance_s():
    est = make_estimator("ukf", ToyPendulum(), EstimatorConfig(disturbance_q=(1e-6, 4e-6), disturbance_rho=(0.5, 0.0)))
    P0 = torch.diag(torch.tensor([1e-2, 2e-2, 0.5, 0.7], dtype=T64))
    est.reset(torch.tensor([0.1, 0.2, 0.0, 0.0], dtype=T64), P0)
    assert est.x.tolist() == [0.1, 0.2, 0.0, 0.0, 0.0, 0.0]
    torch.testing.assert_close(est.P, torch.block_diag(P0, torch.diag(torch.tensor([1e-6 / 0.75, 4e-6], dtype=T64))))


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_the_tuning_s_gradient_in_the_disturbance_is_the_finite_difference(kind):
    """d loss / d (log q_d, logit rho, log c_d) through the batched filter equals central differences; for the EKF
    (its model's Jacobian held constant in the backward pass) the disturbance's rows still carry rho. On the linear
    oscillator the model's Jacobian is constant, so nothing else is left out and the two must agree."""
    model = Oscillator()
    rng = np.random.default_rng(3)
    B, T = 4, 60
    u = torch.tensor(rng.normal(0, 1, (B, T, 1)))
    y = torch.tensor(rng.normal(0, 0.05, (B, T + 1, 1)))
    x = torch.tensor(rng.normal(0, 0.1, (B, T + 1, 2)))
    base = EstimatorConfig(Q=(1e-6, 1e-4), R=(1e-4,), P0=(1e-2, 1.0), disturbance_q=1e-5, disturbance_rho=0.8, disturbance_q_speed=1e-3)
    params = Parameters(base, 1, ("disturbance",))
    filt = BatchedFilter(kind, model)
    start = torch.cat([y[:, 0], torch.zeros(B, 1, dtype=T64)], 1)

    def loss() -> torch.Tensor:
        return ((filt.run(params, u, y, start) - x[:, 1:]) ** 2).mean()

    grads = torch.autograd.grad(loss(), [params.raw[k] for k in ("disturbance_q", "disturbance_rho", "disturbance_q_speed")])
    h = 1e-5
    for name, g in zip(("disturbance_q", "disturbance_rho", "disturbance_q_speed"), grads, strict=True):
        raw = params.raw[name]
        with torch.no_grad():
            raw += h
            up = float(loss())
            raw -= 2 * h
            down = float(loss())
            raw += h
        assert float(g) == pytest.approx((up - down) / (2 * h), rel=1e-4), name
    # And the batched EKF (the model's own step_jacobian, bordered) is the EKF stepping each window alone.
    if kind == "ekf":
        with torch.no_grad():
            batched = filt.run(params, u, y, start)
        for b in range(B):
            est = make_estimator("ekf", model, params.config())
            est.reset(start[b])
            alone = torch.stack([est.step(u[b, k], y[b, k + 1]) for k in range(T)])
            torch.testing.assert_close(batched[b], alone, rtol=1e-9, atol=1e-12)

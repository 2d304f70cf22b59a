"""The torch EKF against filterpy's ExtendedKalmanFilter; its Jacobians against finite differences; any model."""

import numpy as np
import pytest
import torch
from conftest import CFG, ToyPendulum, random_tn, run_torch, simulate
from filterpy.kalman import ExtendedKalmanFilter

from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.ekf import EKF
from tnctl.estimation.factory import make_estimator
from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.dynamics import AnalyticDynamics, MujocoDynamics
from tnctl.sim.errors import ConfigError
from tnctl.sim.params import PhysicalParams

H = np.hstack([np.eye(2), np.zeros((2, 2))])


class FilterpyEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the model's nonlinear prediction; F from torch.func.jacrev (independent of ours)."""

    def __init__(self, model, cfg: EstimatorConfig, x0) -> None:
        super().__init__(dim_x=4, dim_z=2)
        self.model = model
        self.x, self.P = np.array(x0, float), np.array(cfg.P0)
        self.Q, self.R = np.array(cfg.Q), np.array(cfg.R)

    def _f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.model.step(x[None], u[None])[0]

    def predict(self, u):
        x, ut = torch.tensor(self.x), torch.tensor(u)
        self.F = torch.func.jacrev(self._f)(x, ut).detach().numpy()
        super().predict(u=u)

    def predict_x(self, u=0):
        with torch.no_grad():
            self.x = self._f(torch.tensor(self.x), torch.tensor(u)).numpy()


@pytest.mark.parametrize(
    ("model_name", "jacobian"), [("toy", "autograd"), ("toy", "fd"), ("tn", "autograd"), ("tn", "fd"), ("tn", "analytic")]
)
@pytest.mark.slow
def test_ekf_equals_filterpy_after_100_cycles(model_name, jacobian, rng):
    model = ToyPendulum() if model_name == "toy" else random_tn(1)
    cfg = EstimatorConfig(**{**CFG.__dict__, "jacobian": jacobian})
    x_true, us, ys = simulate(model, [0.4, -0.3, 0.5, -0.8], 100, rng)
    x0 = [ys[0, 0], ys[0, 1], 0.0, 0.0]
    ours_x, ours_P = run_torch(EKF(model, cfg), x0, us, ys)
    ref = FilterpyEKF(model, cfg, x0)
    for k in range(100):
        ref.predict(us[k])
        ref.update(ys[k + 1], HJacobian=lambda x: H, Hx=lambda x: x[:2])
    tol = 1e-6 if jacobian == "fd" else 1e-8  # central differences carry ~1e-10 relative error per step
    np.testing.assert_allclose(ours_x, ref.x, rtol=0, atol=tol)
    np.testing.assert_allclose(ours_P, ref.P, rtol=0, atol=tol)
    assert np.abs(ours_x - x_true[-1]).max() < 0.2
    assert np.abs(ours_P - np.array(cfg.P0)).max() > 1e-2


@pytest.mark.parametrize("mode", ["autograd", "fd"])
def test_jacobian_matches_central_differences_on_the_analytic_model(mode, nominal, rng):
    model = AnalyticDynamics(LagrangianModel(PhysicalParams.from_model(nominal.model)), substeps=2)
    ekf = EKF(model, EstimatorConfig(jacobian=mode))
    for _ in range(5):
        x = torch.tensor(rng.uniform(-2, 2, 4))
        u = torch.tensor(rng.uniform(-1, 1, 2))
        with torch.no_grad():
            fx, J = ekf.jacobian(x, u)
            cols = []
            for i in range(4):
                e = torch.zeros(4, dtype=torch.float64)
                e[i] = 1e-5
                cols.append((model.step((x + e)[None], u[None]) - model.step((x - e)[None], u[None]))[0] / 2e-5)
            ref = torch.stack(cols, 1)
            np.testing.assert_allclose(fx.numpy(), model.step(x[None], u[None])[0].numpy(), atol=1e-14)
        np.testing.assert_allclose(J.numpy(), ref.numpy(), rtol=1e-6, atol=1e-8)
        assert np.abs(J.numpy() - np.eye(4)).max() > 1e-3  # a real, non-trivial Jacobian


def test_the_tustin_nets_own_jacobian_equals_autograd_and_is_what_auto_picks(rng):
    from tnctl.models.adapted import AdaptedTN
    from tnctl.models.baselines import MLPConfig, NextStateMLP
    from tnctl.models.tustin import TustinConfig, TustinNet

    tn = random_tn(2)
    adapted = AdaptedTN(tn, tn.head_parameters + 0.01 * torch.tensor(rng.normal(size=tn.head_parameters.shape)))
    slide = TustinNet(TustinConfig(hidden=7, angular=(False, True), length_scale=0.5)).double()  # a cart and a pole
    slide_adapted = AdaptedTN(slide, slide.head_parameters + 0.01)
    nets = [tn, TustinNet(TustinConfig(hidden=7, hidden_layers=3)).double(), NextStateMLP(MLPConfig(hidden=9)).double(), adapted]
    nets += [slide, slide_adapted]
    for net in nets:
        x, u = torch.tensor(rng.uniform(-2, 2, (6, 4))), torch.tensor(rng.uniform(-1.5, 1.5, (6, 2)))
        fx, J = net.step_jacobian(x, u)
        ref = torch.stack(
            [torch.func.jacrev(lambda xx, uu=uu, net=net: net.step(xx[None], uu[None])[0])(xx) for xx, uu in zip(x, u, strict=True)]
        )
        np.testing.assert_allclose(fx.detach().numpy(), net.step(x, u).detach().numpy(), rtol=0, atol=1e-15)
        np.testing.assert_allclose(J.detach().numpy(), ref.detach().numpy(), rtol=0, atol=1e-12)
        assert np.abs(J.detach().numpy() - np.eye(4)).max() > 1e-4  # a real Jacobian
    assert EKF(random_tn(2), EstimatorConfig()).jacobian_mode == "analytic" and EKF(adapted).jacobian_mode == "analytic"
    with pytest.raises(ConfigError, match="has no step_jacobian"):
        EKF(ToyPendulum(), EstimatorConfig(jacobian="analytic"))


@pytest.mark.slow
def test_ekf_runs_on_mujoco_with_difference_jacobians_and_tracks(nominal, rng):
    model = MujocoDynamics(nominal)
    ekf = make_estimator("ekf", model, EstimatorConfig())
    assert ekf.jacobian_mode == "fd"
    with pytest.raises(ConfigError, match="not differentiable"):
        EKF(model, EstimatorConfig(jacobian="autograd"))
    x_true, us, ys = simulate(model, [0.3, -0.2, 0.0, 0.0], 150, rng, u_scale=0.2)
    x, _ = run_torch(ekf, [ys[0, 0], ys[0, 1], 0.0, 0.0], us, ys)
    assert np.abs(x[:2] - x_true[-1, :2]).max() < 0.01
    assert np.abs(x[2:] - x_true[-1, 2:]).max() < 0.3


def test_ekf_gradients_wrt_noises_match_finite_differences(rng):
    model = ToyPendulum()
    x_true, us, ys = simulate(model, [0.3, -0.2, 0.5, 0.0], 25, rng)
    cfg = EstimatorConfig(**{**CFG.__dict__, "differentiable": True})
    theta0 = np.array([np.log(1e-3), np.log(4e-6)])

    def loss(theta: torch.Tensor) -> torch.Tensor:
        q = torch.cat([torch.full((2,), 1e-6, dtype=torch.float64), theta[0].exp().expand(2)])
        ekf = EKF(model, cfg, Q=torch.diag(q), R=torch.eye(2, dtype=torch.float64) * theta[1].exp())
        ekf.reset(torch.tensor([ys[0, 0], ys[0, 1], 0.0, 0.0]))
        err = torch.zeros((), dtype=torch.float64)
        for k in range(25):
            err = err + ((ekf.step(torch.tensor(us[k]), torch.tensor(ys[k + 1])) - torch.tensor(x_true[k + 1])) ** 2).sum()
        return err

    theta = torch.tensor(theta0, requires_grad=True)
    loss(theta).backward()
    fd = []
    for i in range(2):
        e = np.zeros(2)
        e[i] = 1e-5
        with torch.no_grad():
            fd.append((float(loss(torch.tensor(theta0 + e))) - float(loss(torch.tensor(theta0 - e)))) / 2e-5)
    assert np.all(np.abs(theta.grad.numpy()) > 1e-8)
    np.testing.assert_allclose(theta.grad.numpy(), fd, rtol=1e-4)

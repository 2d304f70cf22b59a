"""The Tustin-Net against hand-written equations, the analytic plant, finite differences and the paper's initial-state rule."""

import math

import numpy as np
import pytest
import torch

from tnctl.models.tustin import TustinConfig, TustinNet, initial_state
from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.errors import ConfigError
from tnctl.sim.params import PhysicalParams


def randomised(cfg: TustinConfig, seed: int = 0) -> TustinNet:
    """A TN with O(1) random weights everywhere (the default head is tiny, which would hide mistakes)."""
    torch.manual_seed(seed)
    net = TustinNet(cfg).double()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.5)
    return net


def numpy_step(
    weights: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray, u: np.ndarray, n: int, dt: float, tau: np.ndarray
) -> np.ndarray:
    """The Tustin-Net's equations (docs/learning.md) in normalised units, written independently of the module.

    theta_n = theta / pi, omega_n = omega / (2 pi), u_n = u / tau, Kv = 2:
        omega_n(k+1) = omega_n(k) + f(sin theta, cos theta, omega_n, u_n)
        theta_n(k+1) = theta_n(k) + Ts Kv (omega_n(k+1) + omega_n(k)) / 2
    """
    theta, omega = x[:, :n], x[:, n:]
    th_n, om_n = theta / math.pi, omega / (2 * math.pi)
    h = np.concatenate([np.sin(theta), np.cos(theta), om_n, u / tau], axis=1)
    for w, b in weights[:-1]:
        h = np.tanh(h @ w.T + b)
    w, b = weights[-1]
    f = h @ w.T + b
    om_next = om_n + f
    th_next = th_n + dt * 2.0 * (om_next + om_n) / 2.0
    return np.concatenate([th_next * math.pi, om_next * 2 * math.pi], axis=1)


def layer_weights(net: TustinNet) -> list[tuple[np.ndarray, np.ndarray]]:
    lin = [m for m in net.body if isinstance(m, torch.nn.Linear)] + [net.head]
    return [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in lin]


@pytest.mark.parametrize(("n_dof", "hidden", "layers", "n_u"), [(2, 100, 2, 2), (1, 7, 1, 1), (3, 9, 3, 3), (3, 9, 2, 1), (2, 6, 2, 1)])
def test_step_equals_hand_written_equations(n_dof, hidden, layers, n_u):
    tau = tuple(1.0 + 0.5 * i for i in range(n_u))
    cfg = TustinConfig(n_dof=n_dof, hidden=hidden, hidden_layers=layers, dt=0.01, torque_scale=tau, n_u=n_u)
    net = randomised(cfg)
    assert net.n_u == n_u and cfg.n_inputs == 3 * n_dof + n_u and net.body[0].in_features == 3 * n_dof + n_u
    assert net.head.out_features == n_dof  # one velocity increment per joint, actuated or not
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-4, 4, (64, n_dof)), rng.uniform(-10, 10, (64, n_dof))], axis=1)
    u = rng.uniform(-2, 2, (64, n_u))
    expected = numpy_step(layer_weights(net), x, u, n_dof, cfg.dt, np.array(cfg.torque_scale))
    got = net.step(torch.as_tensor(x), torch.as_tensor(u)).detach().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    # leading batch shapes other than (B,) work the same
    got3 = net.step(torch.as_tensor(x).reshape(8, 8, -1), torch.as_tensor(u).reshape(8, 8, -1)).detach().numpy()
    np.testing.assert_allclose(got3.reshape(64, -1), expected, rtol=1e-12, atol=1e-12)


def test_step_with_head_uses_the_given_last_layer():
    cfg = TustinConfig(hidden=11)
    net = randomised(cfg, seed=3)
    rng = np.random.default_rng(2)
    x = torch.as_tensor(rng.uniform(-3, 3, (5, 4)))
    u = torch.as_tensor(rng.uniform(-1.5, 1.5, (5, 2)))
    psi0 = net.head_parameters
    assert psi0.shape == (2 * (11 + 1),)
    torch.testing.assert_close(net.step_with_head(x, u, psi0.expand(5, -1)), net.step(x, u), rtol=0, atol=1e-13)
    # a different head per row: equals the hand-written step with that row's head
    psi = torch.as_tensor(rng.normal(size=(5, psi0.numel())))
    got = net.step_with_head(x, u, psi).detach().numpy()
    weights = layer_weights(net)
    for i in range(5):
        w = psi[i, :22].reshape(2, 11).numpy()  # row-major n x hidden, then the bias
        b = psi[i, 22:].numpy()
        exp = numpy_step([*weights[:-1], (w, b)], x[i : i + 1].numpy(), u[i : i + 1].numpy(), 2, cfg.dt, np.array(cfg.torque_scale))
        np.testing.assert_allclose(got[i : i + 1], exp, rtol=1e-12, atol=1e-12)


def test_under_actuated_net_three_joints_one_actuator():
    """n = 3 joints, m = 1 actuator: step and rollout shapes, the head's vector form, the config's checks and its dict."""
    cfg = TustinConfig(n_dof=3, n_u=1, hidden=5, torque_scale=(2.0,))
    net = randomised(cfg, seed=6)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(7, 6, generator=g, dtype=torch.float64)
    u = torch.randn(7, 1, generator=g, dtype=torch.float64)
    assert net.step(x, u).shape == (7, 6) and net.rollout(x, torch.randn(7, 4, 1, dtype=torch.float64)).shape == (7, 5, 6)
    psi = net.head_parameters
    assert psi.shape == (3 * (5 + 1),)
    w, b = net.head_from_vector(psi)
    assert torch.equal(w, net.head.weight) and torch.equal(b, net.head.bias)
    w2, b2 = net.head_from_vector(psi.expand(4, 2, -1))  # leading batch shapes
    assert w2.shape == (4, 2, 3, 5) and b2.shape == (4, 2, 3)
    torch.testing.assert_close(net.step_with_head(x, u, psi.expand(7, -1)), net.step(x, u), rtol=0, atol=1e-13)
    assert TustinConfig.from_dict(cfg.to_dict()) == cfg and cfg.to_dict()["n_u"] == 1
    with pytest.raises(ConfigError, match="torque_scale needs 1 values"):
        TustinConfig(n_dof=3, n_u=1, torque_scale=(1.0, 1.0, 1.0))
    for bad in (0, 4):
        with pytest.raises(ConfigError, match=r"n_u must be in \[1, n_dof = 3\]"):
            TustinConfig(n_dof=3, n_u=bad, torque_scale=(1.0,) * max(bad, 1))


def test_a_config_without_n_u_is_one_actuator_per_joint():
    """Configs saved before `n_u` existed (no key) build the same net as one that says n_u = n_dof."""
    old = {"n_dof": 2, "hidden": 4, "hidden_layers": 2, "dt": 0.01, "theta_scale": math.pi, "omega_scale": 2 * math.pi}
    old["torque_scale"] = [1.5, 1.2]
    cfg = TustinConfig.from_dict(old)
    assert cfg.n_u == 2 and cfg == TustinConfig.from_dict({**old, "n_u": 2}) and cfg.n_inputs == 8
    assert TustinConfig(n_dof=3, torque_scale=(1.0, 1.0, 1.0)).n_u == 3


def central_jacobian(f, x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """`(B, k, 2n)` central differences of a batched `f(x (B, 2n)) -> (B, k)`, one state entry at a time."""
    cols = []
    for j in range(x.shape[1]):
        dx = torch.zeros_like(x)
        dx[:, j] = eps
        cols.append((f(x + dx) - f(x - dx)) / (2 * eps))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize(
    ("n_dof", "n_u", "layers", "angular"),
    [(2, 2, 2, None), (3, 1, 2, None), (3, 1, 3, None), (2, 1, 1, None), (3, 1, 2, (False, True, True)), (2, 2, 2, (True, False))],
)
def test_written_out_jacobians_equal_finite_differences(n_dof, n_u, layers, angular):
    """`increment_jacobian`'s first-layer columns are sin, cos, omega (n each), then the m torques, which do not depend on x;
    with slides (`angular`), sin and cos of the hinges, then each slide's scaled length."""
    from tnctl.models.adapted import AdaptedTN
    from tnctl.models.baselines import MLPConfig, NextStateMLP

    common = {"n_dof": n_dof, "n_u": n_u, "hidden": 6, "hidden_layers": layers, "torque_scale": tuple(1.0 + 0.3 * i for i in range(n_u))}
    common |= {"angular": angular, "length_scale": 0.7}
    tn = randomised(TustinConfig(**common), seed=7)
    torch.manual_seed(8)
    mlp = NextStateMLP(MLPConfig(**common)).double()
    with torch.no_grad():
        for p in mlp.parameters():
            p.normal_(0.0, 0.5)
    g = torch.Generator().manual_seed(9)
    theta = torch.rand(5, n_dof, generator=g, dtype=torch.float64) * 6 - 3
    x = torch.cat([theta, torch.randn(5, n_dof, generator=g, dtype=torch.float64) * 3], 1)
    u = torch.randn(5, n_u, generator=g, dtype=torch.float64)
    with torch.no_grad():
        for net in (tn, mlp):
            f, df = net.increment_jacobian(x, u)
            torch.testing.assert_close(f, net.increment(x, u), rtol=0, atol=1e-14)
            torch.testing.assert_close(df, central_jacobian(lambda xx, net=net: net.increment(xx, u), x), rtol=1e-6, atol=1e-8)
            fx, jx = net.step_jacobian(x, u)
            torch.testing.assert_close(fx, net.step(x, u), rtol=0, atol=1e-14)
            torch.testing.assert_close(jx, central_jacobian(lambda xx, net=net: net.step(xx, u), x), rtol=1e-6, atol=1e-8)
        adapted = AdaptedTN(tn, tn.head_parameters + 0.1)
        fa, ja = adapted.step_jacobian(x, u)
        torch.testing.assert_close(fa, adapted.step(x, u), rtol=0, atol=1e-13)
        torch.testing.assert_close(ja, central_jacobian(lambda xx: adapted.step(xx, u), x), rtol=1e-6, atol=1e-8)
        torch.testing.assert_close(adapted.step(x, u), tn.step_with_head(x, u, adapted.psi.expand(5, -1)), rtol=0, atol=1e-12)
    assert adapted.n_u == n_u


def test_rollout_is_repeated_step():
    net = randomised(TustinConfig(hidden=13), seed=4)
    x0 = torch.tensor([[0.3, -0.2, 1.0, -0.5]], dtype=torch.float64)
    u = torch.linspace(-1, 1, 20, dtype=torch.float64).reshape(1, 10, 2)
    traj = net.rollout(x0, u)
    x = x0
    for k in range(10):
        x = net.step(x, u[:, k])
        torch.testing.assert_close(traj[:, k + 1], x, rtol=0, atol=0)


class AnalyticTN(TustinNet):
    """A TN whose f is the exact acceleration increment of the Lagrangian model: dt * qdd / omega_scale."""

    def __init__(self, model: LagrangianModel, dt: float) -> None:
        super().__init__(TustinConfig(dt=dt, hidden=1, hidden_layers=1))
        self.model = model

    def increment(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        a1, a2 = self.model.accel_components(x[:, 0], x[:, 1], x[:, 2], x[:, 3], u[:, 0], u[:, 1], torch.sin, torch.cos)
        return torch.stack([a1, a2], dim=1) * (self.dt / self.config.omega_scale)


def test_tn_with_exact_acceleration_increment_converges_to_the_plant(nominal):
    """Euler velocity + Tustin angle is a first-order method: the error over a fixed 1 s horizon halves with dt.

    Torques are held constant so every dt sees the same input signal; the reference is scipy's RK45 at rtol 1e-10.
    """
    lm = LagrangianModel(PhysicalParams.from_model(nominal.model))
    x0 = np.array([2.0, -0.5, 0.0, 0.0])
    u_const = np.array([0.3, -0.2])
    truth = lm.simulate_rk45(x0, np.tile(u_const, (100, 1)), dt=0.01)[-1]
    errors = []
    for dt in (0.01, 0.005, 0.0025, 0.00125):
        net = AnalyticTN(lm, dt)
        steps = round(1.0 / dt)
        traj = net.rollout(torch.as_tensor(x0)[None], torch.as_tensor(np.tile(u_const, (1, steps, 1))))
        errors.append(np.abs(traj[0, -1, :2].numpy() - truth[:2]).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 1.8) & (ratios < 2.2)), (errors, ratios)
    # at the control period the model-structure error stays small against the 1 s fall (tens of degrees)
    assert errors[0] < 0.05, errors


def test_gradients_are_finite_through_long_rollouts_and_match_finite_differences():
    torch.manual_seed(0)
    net = TustinNet(TustinConfig(hidden=16)).double()
    with torch.no_grad():
        net.head.weight.normal_(0.0, 0.05)
    gen = torch.Generator().manual_seed(5)
    x0 = torch.cat([torch.rand(8, 2, generator=gen, dtype=torch.float64) * 6 - 3, torch.zeros(8, 2, dtype=torch.float64)], dim=1)
    u = torch.rand(8, 1000, 2, generator=gen, dtype=torch.float64) * 3 - 1.5

    def loss_fn(steps: int) -> torch.Tensor:
        theta = net.rollout(x0, u[:, :steps])[:, 1:, :2]
        return (4 * torch.sin(0.5 * (theta - 3.0)) ** 2).mean()

    loss_fn(1000).backward()  # 10 s of prediction
    grads = [p.grad.clone() for p in net.parameters()]
    assert all(torch.isfinite(g).all() for g in grads)
    assert all(g.abs().sum() > 0 for g in grads)
    # on 1 s, where central differences are still accurate, a few weights of each layer agree with backprop
    net.zero_grad()
    loss_fn(100).backward()
    grads = [p.grad for p in net.parameters()]
    for p, g in zip(net.parameters(), grads, strict=True):
        flat, gflat = p.data.view(-1), g.view(-1)
        for i in (0, flat.numel() // 2, flat.numel() - 1):
            old = flat[i].item()
            with torch.no_grad():
                flat[i] = old + 1e-6
                lp = loss_fn(100).item()
                flat[i] = old - 1e-6
                lm = loss_fn(100).item()
                flat[i] = old
            fd = (lp - lm) / 2e-6
            assert abs(fd - gflat[i].item()) <= 1e-6 * max(1.0, abs(fd)), (fd, gflat[i].item())


def test_initial_state_rule_first_angle_and_forward_euler_velocity():
    dt = 0.01
    t = np.arange(6)[:, None] * dt
    a, b, c = np.array([0.3, -1.0]), np.array([2.0, 0.5]), np.array([-4.0, 7.0])
    theta = a + b * t + c * t * t  # (6, 2)
    x0 = initial_state(torch.as_tensor(theta), dt).numpy()
    np.testing.assert_allclose(x0[:2], a, atol=1e-15)
    np.testing.assert_allclose(x0[2:], b + c * dt, atol=1e-12)  # forward Euler of the first two, not the exact b
    # batch dimensions in front
    batched = initial_state(torch.as_tensor(np.stack([theta, 2 * theta])), dt).numpy()
    np.testing.assert_allclose(batched[1], 2 * x0, atol=1e-12)
    with pytest.raises(ValueError, match="at least two measurements"):
        initial_state(torch.zeros(1, 2), dt)

"""The residual family (`--structure residual`): the identified rigid-body model plus a Tustin-Net on what it misses.

Truth is independent of the code under test: the rigid-body model's own step (which `tests/test_rigid_model.py`
checks against MuJoCo), autograd for the Jacobians, and filterpy's UKF for the adaptive UKF.
"""

import json

import numpy as np
import pytest
import torch
from conftest import CFG, run_cli
from test_jukf import run_both

from tnctl.estimation.config import EstimatorConfig
from tnctl.models.adapted import AdaptedTN
from tnctl.models.checkpoint import load_model, read_config, save_model
from tnctl.models.residual import ResidualConfig, ResidualTN
from tnctl.models.rigid import RigidConfig, RigidModel
from tnctl.models.rigid_terms import file_parameters
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantSpec, build

T64 = torch.float64


def residual(mechanism: str = "acrobot", hidden: int = 8, head_std: float = 0.0, seed: int = 0) -> tuple[ResidualTN, RigidModel]:
    plant = build(PlantSpec(mechanism=mechanism))
    rigid = RigidModel(RigidConfig.for_model(plant.model, plant.mechanism), file_parameters(plant.model))
    m = plant.mechanism
    torque = tuple(float(v) for v in np.maximum(np.abs(m.torque_min), np.abs(m.torque_max)))
    cfg = ResidualConfig(n_dof=m.n, n_u=m.m, hidden=hidden, torque_scale=torque, prior=rigid.config.to_dict())
    torch.manual_seed(seed)
    net = ResidualTN(cfg, rigid).double()
    with torch.no_grad():
        net.head.weight.normal_(0.0, head_std)
        net.head.bias.normal_(0.0, head_std)
    return net, rigid


def states(n: int, count: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.tensor(np.concatenate([rng.uniform(-np.pi, np.pi, (count, 2)), rng.uniform(-3, 3, (count, 2))], 1))
    return x, torch.tensor(rng.uniform(-2, 2, (count, n)))


def test_with_a_zero_head_it_is_the_rigid_body_model():
    net, rigid = residual()
    x, u = states(1, 64, np.random.default_rng(0))
    with torch.no_grad():
        ref = rigid.step(x, u)
        np.testing.assert_allclose(net.step(x, u).numpy(), ref.numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(AdaptedTN(net).step(x, u).numpy(), ref.numpy(), rtol=0, atol=1e-12)


def test_the_net_adds_to_the_rigid_body_step_and_its_jacobian_is_autograds():
    net, rigid = residual(head_std=0.05)
    x, u = states(1, 16, np.random.default_rng(1))
    with torch.no_grad():
        inc = (net.step(x, u) - rigid.step(x, u))[:, 2:] / net.config.omega_scale
        np.testing.assert_allclose(inc.numpy(), net.head(net.features(x, u)).numpy(), rtol=0, atol=1e-12)
        assert float(inc.abs().max()) > 1e-3
        _, jac = net.step_jacobian(x, u)
        _, fast = AdaptedTN(net).step_jacobian(x, u)
    auto = torch.stack([torch.autograd.functional.jacobian(lambda r, k=k: net.step(r[None], u[k : k + 1])[0], x[k]) for k in range(16)])
    np.testing.assert_allclose(jac.numpy(), auto.numpy(), rtol=0, atol=2e-6)
    np.testing.assert_allclose(fast.numpy(), auto.numpy(), rtol=0, atol=2e-6)


@pytest.mark.slow
def test_the_jukf_adapts_its_head_as_filterpys_ukf_on_the_augmented_state(rng):
    """The adaptive UKF's structured prediction adds the rigid-body increment: equal to filterpy point by point."""
    net, _ = residual(mechanism="double_pendulum", hidden=6, head_std=0.01)
    cfg = EstimatorConfig(**{**CFG.__dict__, "psi_Q": 1e-8, "psi_P0": 1e-4, "adapt": "all"})
    x = torch.tensor([[0.4, -0.3, 0.5, -0.8]], dtype=T64)
    us = rng.uniform(-0.5, 0.5, (60, 2))
    ys = [x[0, :2].numpy()]
    with torch.no_grad():
        for u in us:
            x = net.step(x, torch.tensor(u)[None])
            ys.append(x[0, :2].numpy() + rng.normal(0, 0.002, 2))
    ours, ref = run_both(net, cfg, [ys[0][0], ys[0][1], 0.0, 0.0], us, np.array(ys))
    np.testing.assert_allclose(ours.x.numpy(), ref.x, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ours.P.numpy(), ref.P, rtol=0, atol=1e-8)


def test_a_residual_folder_round_trips(tmp_path):
    net, _ = residual(head_std=0.02)
    save_model(net.float(), tmp_path / "m", {"structure": "residual"})
    assert read_config(tmp_path / "m")["arch"] == "residual"
    back = load_model(tmp_path / "m", n_dof=2)
    assert isinstance(back, ResidualTN)
    x, u = states(1, 8, np.random.default_rng(2))
    with torch.no_grad():
        np.testing.assert_allclose(back.step(x, u).numpy(), net.double().step(x, u).numpy(), rtol=0, atol=1e-5)
    with pytest.raises(ConfigError, match="needs its rigid-body model"):
        ResidualConfig(n_dof=2, n_u=1, torque_scale=(6.0,))


def prediction_rmse(model, ds, steps: int = 20) -> float:
    """The median over windows of the angle RMSE of `steps`-step predictions from the true state, started every 5
    steps over the validation split of every episode (a prediction that blows up counts as infinite)."""
    errs = []
    with torch.no_grad():
        for k in range(ds.train_steps, ds.torque.shape[1] - steps, 5):
            x = torch.tensor(ds.true_state[:, k])
            pred = model.rollout(x, torch.tensor(ds.torque[:, k : k + steps]))[:, 1:, :2].numpy()
            e = np.sqrt(np.mean(np.square(pred - ds.true_state[:, k + 1 : k + steps + 1, :2]), axis=(1, 2)))
            errs.extend(np.where(np.isfinite(e), e, np.inf))
    return float(np.median(errs))


@pytest.fixture(scope="module")
def sprung_dataset(tmp_path_factory):
    """The double pendulum with a spring on the elbow its file does not have (0.3 N m/rad towards 0): what the
    rigid-body model, whose kinematics and springs come from the file, cannot represent."""
    from tnctl.learning.collect_config import CollectConfig
    from tnctl.learning.collection import collect

    plant = build(PlantSpec(sets=("joint/elbow/stiffness=0.3",)))
    cfg = CollectConfig(n_open_loop=6, n_lqr=4, n_lqr_target=2, duration=3.0, train_seconds=2.0, release=(0.2, 0.8))
    ds = collect(plant, cfg, seed=5)
    path = tmp_path_factory.mktemp("data") / "sprung"
    ds.save(path)
    return ds, path


@pytest.mark.slow
def test_train_residual_learns_what_the_rigid_body_model_misses(sprung_dataset, tmp_path, capsys):
    """Against the plant's own states: the residual model's 20-step predictions on the validation split are far
    closer than its rigid-body model's alone (the net learned the spring)."""
    ds, path = sprung_dataset
    rigid_dir, res_dir = tmp_path / "rigid", tmp_path / "res"
    assert run_cli(["train", "--data", path, "--out", rigid_dir, "--structure", "rigid"], capsys)[0] == 0
    argv = ["--structure", "residual", "--stages", "5:300", "--batch", "128", "--lr", "0.02", "--hidden", "16", "--val-window", "20"]
    code, _, err = run_cli(["train", "--data", path, "--out", res_dir, *argv], capsys)
    assert code == 0, err
    config = json.loads((res_dir / "config.json").read_text())
    assert config["arch"] == "residual" and config["structure"] == "residual" and "identify" in config["training"]["rigid"]
    rmse = {name: prediction_rmse(load_model(folder, n_dof=2), ds) for name, folder in (("rigid", rigid_dir), ("residual", res_dir))}
    assert rmse["residual"] < 0.75 * rmse["rigid"], rmse  # measured 0.0076 against 0.0112 rad


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--arch", "lstm"], "--structure residual corrects the rigid-body model with a Tustin-Net (--arch tn), not --arch lstm"),
        (["--structure", "residual2"], "unknown --structure 'residual2'; valid: blackbox, rigid, residual"),
    ],
)
def test_bad_residual_options(tiny_dataset, tmp_path, capsys, argv, needle):
    _, path = tiny_dataset
    code, _, err = run_cli(["train", "--data", path, "--out", tmp_path / "m", "--structure", "residual", *argv], capsys)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "m").exists()

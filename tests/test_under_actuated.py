"""Training and evaluation with fewer actuators than joints (m < n), on a synthetic dataset in `Dataset`'s array format."""

import numpy as np
import pytest
import torch

from tnctl.learning.data import EPISODE_KINDS, Dataset
from tnctl.learning.evaluation import EvalConfig, evaluate
from tnctl.learning.train_config import TrainConfig
from tnctl.learning.training import TrainResult, model_metadata, train
from tnctl.learning.windows import (
    SplitTensors,
    dataset_sizes,
    gather,
    new_model,
    paper_loss,
    predict,
    sample_windows,
    start_states,
    torque_limits,
)
from tnctl.models.checkpoint import check_mechanism, load_any, mechanism_record, save_model
from tnctl.sim.errors import ConfigError

N, M, DT, LIMIT = 3, 1, 0.01, 2.0


class ChainDataset(Dataset):
    """A dataset whose plant has one torque limit per actuator (the double pendulum's `meta["plant"]` has one per link)."""

    def torque_scale(self) -> tuple[float, ...]:
        return (LIMIT,)


def chain_dataset(episodes: int = 8, steps: int = 120, train_steps: int = 60, seed: int = 0) -> ChainDataset:
    """Three damped pendula coupled by springs, the middle one driven: `measurement (E, T+1, 3)`, `torque (E, T, 1)`.

    Semi-implicit Euler at dt (a Tustin-Net can represent it closely); half the episodes piecewise-constant
    torques (`open_loop`), half white torques (`lqr`), measurement noise 0.002 rad.
    """
    rng = np.random.default_rng(seed)
    e = episodes
    kind = np.array([EPISODE_KINDS.index("open_loop"), EPISODE_KINDS.index("lqr")] * (e // 2))
    held = np.repeat(rng.uniform(-LIMIT, LIMIT, (e, steps // 10, M)), 10, axis=1)
    white = rng.uniform(-LIMIT, LIMIT, (e, steps, M))
    torque = np.where((kind == 0)[:, None, None], held, white)
    x = np.concatenate([rng.uniform(-1.0, 1.0, (e, N)), np.zeros((e, N))], axis=1)
    states = [x]
    for k in range(steps):
        th, om = x[:, :N], x[:, N:]
        padded = np.pad(th, ((0, 0), (1, 1)), mode="edge")
        acc = -9.81 * np.sin(th) - 0.5 * om + 4.0 * (padded[:, :-2] - 2 * th + padded[:, 2:])
        acc[:, 1] += 3.0 * torque[:, k, 0]
        om = om + DT * acc
        x = np.concatenate([th + DT * om, om], axis=1)
        states.append(x)
    true_state = np.stack(states, axis=1)
    meta = {
        "n_dof": N, "dt": DT, "meas_noise": 0.002, "arrays_sha256": "synthetic",
        "split": {"train_seconds": train_steps * DT, "train_steps": train_steps, "val_steps": steps - train_steps},
    }  # fmt: skip
    return ChainDataset(
        measurement=true_state[..., :N] + 0.002 * rng.standard_normal(true_state[..., :N].shape),
        torque=torque,
        true_state=true_state,
        kind=kind,
        target=np.where((kind == 1)[:, None], 0.0, np.nan) * np.ones((e, N)),
        release_time=np.where(kind == 0, 1.0, np.nan),
        meta=meta,
    )


TINY = {"stages": ((3, 40), (8, 40)), "batch": 32, "eval_every": 10, "hidden": 12, "val_windows": 16, "val_window": 10}


@pytest.fixture(scope="module")
def chain():
    return chain_dataset()


def test_the_model_is_sized_from_the_dataset_arrays(chain):
    assert dataset_sizes(chain) == (3, 1) and torque_limits(chain) == (LIMIT,)
    plain = Dataset(chain.measurement, chain.torque, chain.true_state, chain.kind, chain.target, chain.release_time, chain.meta)
    plain.meta = {**chain.meta, "plant": {f"link{i + 1}": {"torque_min": -1.0, "torque_max": 1.0} for i in range(3)}}
    with pytest.raises(ConfigError, match=r"^dataset has 1 torque columns but its plant gives 3 torque limits"):
        torque_limits(plain)


def test_a_tustin_net_learns_an_under_actuated_chain(chain, tmp_path):
    result = train(chain, TrainConfig(seed=0, lr=1e-2, **TINY))
    model = result.model
    assert model.n_dof == 3 and model.n_u == 1 and model.config.torque_scale == (LIMIT,)
    assert model.body[0].in_features == 3 * 3 + 1
    assert all(np.isfinite([h["val_loss"] for h in result.history]))
    # the loss on fixed training windows drops far below the untrained net's ("velocities stay constant")
    cfg = TrainConfig(seed=0, **TINY)
    tr = SplitTensors.from_dataset(chain, "train", cfg, torch.float32)
    ep, st = sample_windows(tr, 128, 8, 0, (1, 1, 1), torch.Generator().manual_seed(3), cfg.init_fit)
    batch = gather(tr, ep, st, 8, 0, cfg.init_fit, cfg.init_half)

    def loss(net) -> float:
        with torch.no_grad():
            b = start_states(net, batch, cfg)
            return float(paper_loss(predict(net, b), b["target"]))

    assert loss(model) < loss(new_model(cfg, chain)) / 4, (loss(model), loss(new_model(cfg, chain)))
    # evaluation sizes its torques from the arrays too (the long free fall pads the recorded torques with zeros)
    cfg = EvalConfig(closed_loop=20, free_fall=20, long_seconds=1.0, settle_seconds=0.2, stride=5)
    r = evaluate(model, chain, cfg, truth_reference=False)
    assert r["n_windows"]["closed_loop"] > 0 and np.isfinite(r["closed_loop_rmse_50"]) and np.isfinite(r["free_fall_final_error"])
    # the folder records the mechanism, and the model is refused on another one
    acro3 = mechanism_record("chain3", "<mujoco/>", ["a", "b", "c"], ["b"])
    meta = model_metadata(TrainConfig(**TINY), result, chain, tmp_path / "data", mechanism=acro3)
    save_model(model, tmp_path / "m", meta)
    _, config = load_any(tmp_path / "m", n_dof=3, n_u=1)
    assert config["mechanism"] == acro3
    check_mechanism(config, acro3, "model m")
    with pytest.raises(ConfigError, match=r"^model m was trained on mechanism 'chain3'"):
        check_mechanism(config, mechanism_record("double_pendulum", "", ["shoulder", "elbow"], ["shoulder", "elbow"]), "model m")
    with pytest.raises(ConfigError, match="2 joints and 2 actuators, the dataset 3 angles and 1 torques"):
        model_metadata(TrainConfig(**TINY), result, chain, tmp_path / "data", mechanism=mechanism_record("dp", "", ["s", "e"], ["s", "e"]))
    assert "mechanism" not in model_metadata(TrainConfig(**TINY), TrainResult(model=model), chain, tmp_path / "data")


@pytest.mark.parametrize("arch", ["mlp", "lstm", "esn"])
def test_the_baselines_train_on_an_under_actuated_chain(chain, arch):
    result = train(chain, TrainConfig(arch=arch, seed=1, warmup=3, **{**TINY, "stages": ((3, 10),), "hidden": 8}))
    assert result.model.n_u == 1 and np.isfinite(result.summary["best_val_loss"])
    r = evaluate(result.model, chain, EvalConfig(closed_loop=20, free_fall=20, long_seconds=1.0, settle_seconds=0.2), truth_reference=False)
    assert r["closed_loop_rmse_5"] is not None


def test_a_model_with_another_actuator_count_is_refused_by_evaluate(chain):
    from tnctl.models.tustin import TustinConfig, TustinNet

    with pytest.raises(ConfigError, match="model has 3 actuators, dataset has 1 torque columns"):
        evaluate(TustinNet(TustinConfig(n_dof=3, hidden=4, torque_scale=(1.0, 1.0, 1.0))), chain)

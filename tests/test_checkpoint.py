"""Model folders: round trip for every architecture, and refusal of tampered, truncated or incompatible folders."""

import json

import pytest
import torch

from sim.errors import ConfigError
from tnctl.models.baselines import ESNConfig, ESNModel, LSTMConfig, LSTMModel, MLPConfig, NextStateMLP
from tnctl.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, load_any, load_model, save_model
from tnctl.models.tustin import TustinConfig, TustinNet


def small_models():
    torch.manual_seed(0)
    return {
        "tn": TustinNet(TustinConfig(hidden=8, torque_scale=(1.5, 1.2))),
        "mlp": NextStateMLP(MLPConfig(hidden=8)),
        "lstm": LSTMModel(LSTMConfig(hidden=6, warmup=3)),
        "esn": ESNModel(ESNConfig(hidden=12, warmup=3, seed=4)),
    }


def outputs(model, arch):
    g = torch.Generator().manual_seed(1)
    x = torch.rand(4, 4, generator=g, dtype=torch.float64) * 2 - 1
    u = torch.rand(4, 6, 2, generator=g, dtype=torch.float64) * 3 - 1.5
    if arch in ("tn", "mlp"):
        return model.rollout(x, u)
    past = torch.rand(4, 4, 2, generator=g, dtype=torch.float64)
    return model.predict(past, u[:, :3], u)


@pytest.mark.parametrize("arch", ["tn", "mlp", "lstm", "esn"])
def test_round_trip_gives_the_same_predictions_in_float64(tmp_path, arch):
    model = small_models()[arch]
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))  # not the initial values
    save_model(model, tmp_path / "m", {"note": "x", "metrics": {"a": 1.0}})
    loaded, config = load_any(tmp_path / "m")
    assert type(loaded) is type(model) and config["arch"] == arch and config["note"] == "x"
    assert all(p.dtype == torch.float64 and not p.requires_grad for p in loaded.parameters())
    assert not loaded.training
    with torch.no_grad():
        expected = outputs(model.double(), arch)
        torch.testing.assert_close(outputs(loaded, arch), expected, rtol=0, atol=0)


def test_load_model_returns_a_frozen_float64_tustin_net(tmp_path):
    tn = small_models()["tn"]
    save_model(tn, tmp_path / "tn", {})
    loaded = load_model(tmp_path / "tn")
    assert type(loaded) is TustinNet and loaded.config == tn.config
    assert loaded.head.weight.dtype == torch.float64 and not loaded.head.weight.requires_grad
    assert loaded.inv_torque_scale.dtype == torch.float64
    torch.testing.assert_close(loaded.inv_torque_scale, torch.tensor([1 / 1.5, 1 / 1.2], dtype=torch.float64), rtol=0, atol=0)
    save_model(small_models()["mlp"], tmp_path / "mlp", {})
    with pytest.raises(ConfigError, match="expected a Tustin-Net"):
        load_model(tmp_path / "mlp")


def saved(tmp_path):
    path = tmp_path / "m"
    save_model(small_models()["tn"], path, {})
    return path


def test_tampered_weights_are_refused(tmp_path):
    path = saved(tmp_path)
    data = bytearray((path / WEIGHTS_FILE).read_bytes())
    data[-5] ^= 0x01  # one bit inside a weight
    (path / WEIGHTS_FILE).write_bytes(bytes(data))
    with pytest.raises(ConfigError, match="sha256 differs"):
        load_model(path)


def test_truncated_weights_are_refused(tmp_path):
    path = saved(tmp_path)
    data = (path / WEIGHTS_FILE).read_bytes()
    (path / WEIGHTS_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(ConfigError, match="tampered with or truncated"):
        load_model(path)


def test_weights_that_do_not_fit_the_architecture_are_refused(tmp_path):
    path = saved(tmp_path)
    cfg = json.loads((path / CONFIG_FILE).read_text())
    cfg["model_config"]["hidden"] = 9  # weights are 8 wide
    (path / CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match="does not fit the tn architecture"):
        load_model(path)


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda c: c.update(version=99), "version 99"),
        (lambda c: c.update(format="other"), "not a tnctl model"),
        (lambda c: c.update(arch="gru"), "unknown arch 'gru'"),
        (lambda c: c.pop("weights_sha256"), "missing field 'weights_sha256'"),
    ],
)
def test_incompatible_config_is_refused(tmp_path, edit, needle):
    path = saved(tmp_path)
    cfg = json.loads((path / CONFIG_FILE).read_text())
    edit(cfg)
    (path / CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match=needle):
        load_model(path)


def test_wrong_dof_and_missing_folders_are_refused(tmp_path):
    path = tmp_path / "three"
    save_model(TustinNet(TustinConfig(n_dof=3, hidden=4, torque_scale=(1.0, 1.0, 1.0))), path, {})
    with pytest.raises(ConfigError, match="has 3 DOF, expected 2"):
        load_model(path)
    assert load_model(path, n_dof=3).n_dof == 3
    with pytest.raises(ConfigError, match="does not exist"):
        load_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"has no config\.json"):
        load_model(tmp_path / "empty")
    (tmp_path / "m2").mkdir()
    (tmp_path / "m2" / CONFIG_FILE).write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_model(tmp_path / "m2")


def test_save_replaces_a_model_only_when_asked_and_never_an_unrelated_folder(tmp_path):
    path = saved(tmp_path)
    first = (path / WEIGHTS_FILE).read_bytes()
    with pytest.raises(ConfigError, match="already exists; pass --force"):
        save_model(small_models()["mlp"], path, {})
    assert (path / WEIGHTS_FILE).read_bytes() == first
    save_model(small_models()["mlp"], path, {}, overwrite=True)
    assert (path / WEIGHTS_FILE).read_bytes() != first and json.loads((path / CONFIG_FILE).read_text())["arch"] == "mlp"
    other = tmp_path / "photos"
    other.mkdir()
    (other / "cat.jpg").write_bytes(b"meow")
    with pytest.raises(ConfigError, match="refusing to replace"):
        save_model(small_models()["tn"], other, {}, overwrite=True)
    assert (other / "cat.jpg").read_bytes() == b"meow" and not (other / CONFIG_FILE).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folders left behind

"""Model folders: round trip for every architecture, and refusal of tampered, truncated or incompatible folders."""

import json

import pytest
import torch

from tnctl.models.baselines import ESNConfig, ESNModel, LSTMConfig, LSTMModel, MLPConfig, NextStateMLP
from tnctl.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, load_any, load_model, save_model
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.sim.errors import ConfigError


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


@pytest.mark.slow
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
    with pytest.raises(ConfigError, match="the estimators and the MPC take a Tustin-Net"):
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
    with pytest.raises(ConfigError, match="already exists; replace it with overwrite=True"):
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


def test_under_actuated_models_round_trip_for_every_architecture(tmp_path):
    """n = 3 joints, m = 1 actuator: every architecture saves its n_u and loads it back with the same predictions."""
    torch.manual_seed(2)
    common = {"n_dof": 3, "n_u": 1, "torque_scale": (2.0,)}
    models = {
        "tn": TustinNet(TustinConfig(hidden=5, **common)),
        "mlp": NextStateMLP(MLPConfig(hidden=5, **common)),
        "lstm": LSTMModel(LSTMConfig(hidden=4, warmup=2, **common)),
        "esn": ESNModel(ESNConfig(hidden=9, warmup=2, **common)),
    }
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 6, generator=g, dtype=torch.float64)
    u = torch.randn(2, 5, 1, generator=g, dtype=torch.float64)
    past = torch.randn(2, 3, 3, generator=g, dtype=torch.float64)
    for arch, model in models.items():
        save_model(model, tmp_path / arch, {})
        loaded, config = load_any(tmp_path / arch, n_dof=3, n_u=1)
        assert config["n_u"] == 1 and config["model_config"]["n_u"] == 1 and loaded.n_u == 1
        with torch.no_grad():
            if arch in ("tn", "mlp"):
                torch.testing.assert_close(loaded.rollout(x, u), model.double().rollout(x, u), rtol=0, atol=0)
            else:
                torch.testing.assert_close(loaded.predict(past, u[:, :2], u), model.double().predict(past, u[:, :2], u), rtol=0, atol=0)
        with pytest.raises(ConfigError, match="has 1 actuators, expected 3"):
            load_any(tmp_path / arch, n_u=3)


def test_the_shipped_model_without_n_u_loads_as_one_actuator_per_joint():
    """assets/models/tn_nominal predates `n_u`: it loads with n_u = 2 and predicts as the same weights in an explicit n_u = 2 net."""
    from safetensors.torch import load_file

    from tnctl.models.checkpoint import DEFAULT_MODEL_DIR

    config = json.loads((DEFAULT_MODEL_DIR / CONFIG_FILE).read_text())
    assert "n_u" not in config and "n_u" not in config["model_config"] and "mechanism" not in config  # still the old format
    old = load_model()
    assert old.n_u == 2 and old.config.n_u == 2 and old.config.n_inputs == 8
    fields = {**config["model_config"], "torque_scale": tuple(config["model_config"]["torque_scale"]), "n_u": 2}
    explicit = TustinNet(TustinConfig(**fields))
    explicit.load_state_dict(load_file(str(DEFAULT_MODEL_DIR / WEIGHTS_FILE)), strict=True)
    # Frozen, as load_model returns a net: with parameters that require grad, torch may take another matmul kernel
    # and the Jacobian differs in the last bit (seen on one of the machines this suite runs on): not what is tested here.
    explicit = explicit.double().eval().requires_grad_(False)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(16, 4, generator=g, dtype=torch.float64)
    u = torch.randn(16, 30, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(old.rollout(x, u), explicit.rollout(x, u), rtol=0, atol=0)
        torch.testing.assert_close(old.step_jacobian(x, u[:, 0])[1], explicit.step_jacobian(x, u[:, 0])[1], rtol=0, atol=0)


def test_check_mechanism_refuses_another_mechanism_in_one_line():
    from tnctl.models.checkpoint import DEFAULT_MECHANISM, check_mechanism, mechanism_of, mechanism_record

    acrobot = mechanism_record("acrobot", "<mujoco model='acrobot'/>", ["shoulder", "elbow"], ["elbow"])
    pendulum = mechanism_record("double_pendulum", "<mujoco/>", ["shoulder", "elbow"], ["shoulder", "elbow"])
    assert len(acrobot["xml_sha256"]) == 64 and acrobot["actuators"] == ["elbow"]
    with pytest.raises(ConfigError) as err:
        check_mechanism({"mechanism": acrobot}, pendulum, "model runs/acro")
    msg = str(err.value)
    assert "\n" not in msg
    assert msg == (
        "model runs/acro was trained on mechanism 'acrobot' (joints shoulder, elbow; actuators elbow); "
        "this run's mechanism is 'double_pendulum' (joints shoulder, elbow; actuators shoulder, elbow)"
    )
    # metadata without the record (older models) is the double pendulum: accepted on it, refused on the acrobot
    check_mechanism({}, pendulum, "model old")
    with pytest.raises(ConfigError, match=r"^model old was trained on mechanism 'double_pendulum' .*this run's mechanism is 'acrobot'"):
        check_mechanism({"arch": "tn"}, acrobot, "model old")
    assert mechanism_of({}) == DEFAULT_MECHANISM
    # the names decide, not the XML hash (parameter sets change the XML) nor the mechanism's name
    check_mechanism({"mechanism": {**acrobot, "xml_sha256": "0" * 64}}, acrobot, "model m")
    check_mechanism({"mechanism": {**acrobot, "name": "acrobot_v2"}}, acrobot, "model m")
    # another joint count, another joint order
    three = mechanism_record("triple", "", ["a", "b", "c"], ["a", "b", "c"])
    for rec in (three, {**pendulum, "joints": ["elbow", "shoulder"]}):
        with pytest.raises(ConfigError, match="was trained on mechanism"):
            check_mechanism({"mechanism": rec}, pendulum, "model m")
    with pytest.raises(ConfigError, match="mechanism entry is malformed"):
        check_mechanism({"mechanism": {"name": "x", "joints": "shoulder"}}, pendulum, "model m")


def test_a_saved_mechanism_record_is_read_back(tmp_path):
    from tnctl.models.checkpoint import check_mechanism, mechanism_of, mechanism_record

    acrobot = mechanism_record("acrobot", "<mujoco/>", ["shoulder", "elbow"], ["elbow"])
    model = TustinNet(TustinConfig(hidden=4, n_u=1, torque_scale=(3.0,)))
    save_model(model, tmp_path / "m", {"mechanism": acrobot})
    _, config = load_any(tmp_path / "m")
    assert mechanism_of(config) == acrobot
    check_mechanism(config, acrobot, "model m")

"""The rigid-body model family (`--structure rigid`): its equations against MuJoCo, its identification against
the parameters the data came from, and its path through the files and commands.

Truth is independent of the code under test: MuJoCo's forward and inverse dynamics of the same MJCF, finite
differences for the gradients, and the simulated plant's own parameters for what identification recovers.
"""

import json

import mujoco
import numpy as np
import pytest
import torch
from conftest import one_line_error, run_cli
from test_mechanisms import chain_xml

from tnctl.learning.collect_config import CollectConfig
from tnctl.learning.collection import collect
from tnctl.learning.consistency import inconsistency
from tnctl.learning.data import Dataset
from tnctl.learning.identify import IdentifyConfig, identify, parameter_names
from tnctl.models.checkpoint import load_model, save_model
from tnctl.models.rigid import RigidConfig, RigidModel
from tnctl.models.rigid_terms import NUMPY, TORCH, Terms, Tree, file_parameters
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantSpec, build

#: A hinge about z carrying a hinge about x (a Furuta-like arm): a tree the planar files never exercise.
FURUTA = """<mujoco model="furuta"><compiler angle="radian" inertiafromgeom="false"/><option timestep="0.001" integrator="RK4"/>
<worldbody><body name="arm" pos="0.01 0 0.1" quat="0.9659 0 0.2588 0"><joint name="base" type="hinge" axis="0 0 1" damping="0.02"/>
<inertial pos="0.05 0.01 0" mass="0.3" fullinertia="0.002 0.003 0.004 0.0001 -0.0002 0.0003"/>
<body name="pole" pos="0.15 0 0"><joint name="pivot" type="hinge" axis="1 0 0" pos="0 0.01 0" damping="0.01" armature="0.001"/>
<inertial pos="0 0 0.12" mass="0.1" diaginertia="0.0005 0.0006 0.0001"/>
<body name="weight" pos="0 0.02 0.2"><inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/></body></body></body></worldbody>
<actuator><motor name="base" joint="base" ctrlrange="-1 1"/></actuator></mujoco>"""


def mechanisms() -> dict[str, mujoco.MjModel]:
    out = {name: build(PlantSpec(mechanism=name)).model for name in ("double_pendulum", "acrobot", "pendubot", "cart_double_pendulum")}
    out["chain4"] = mujoco.MjModel.from_xml_string(chain_xml(4, [0, 1, 2, 3], seed=4))
    out["slides3"] = mujoco.MjModel.from_xml_string(chain_xml(3, [0, 2], seed=5, joint_type="slide"))
    out["furuta"] = mujoco.MjModel.from_xml_string(FURUTA)
    return out


def random_states(model: mujoco.MjModel, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions inside the joints' ranges (MuJoCo adds limit forces outside), velocities and controls."""
    q = rng.uniform(-np.pi, np.pi, (count, model.nq))
    q = np.where(model.jnt_limited, np.clip(q, model.jnt_range[:, 0] + 1e-3, model.jnt_range[:, 1] - 1e-3), q)
    v = rng.uniform(-4.0, 4.0, (count, model.nv))
    u = rng.uniform(model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1], (count, model.nu))
    return q, v, u


@pytest.mark.parametrize("name", ["double_pendulum", "acrobot", "pendubot", "cart_double_pendulum", "chain4", "slides3", "furuta"])
def test_equations_equal_mujocos_forward_and_inverse_dynamics(name):
    model = mechanisms()[name]
    tree, phi = Tree.from_model(model), file_parameters(model)
    terms = Terms(tree, NUMPY)
    data = mujoco.MjData(model)
    q, v, u = random_states(model, np.random.default_rng(7), 32)
    qdd = np.random.default_rng(8).uniform(-20, 20, q.shape)
    acc = terms.acceleration(q, v, u * model.actuator_gear[:, 0], phi)
    Y = terms.regressor(q, v, qdd)
    for i in range(len(q)):
        data.qpos[:], data.qvel[:], data.ctrl[:] = q[i], v[i], u[i]
        mujoco.mj_forward(model, data)
        scale = max(1.0, float(np.abs(data.qacc).max()))
        assert np.abs(acc[i] - data.qacc).max() / scale < 1e-10
        data.qacc[:] = qdd[i]
        mujoco.mj_inverse(model, data)  # M qdd + bias - passive: the torque that gives qdd
        np.testing.assert_allclose(Y[i] @ phi, data.qfrc_inverse, rtol=1e-10, atol=1e-10)


def test_numpy_and_torch_agree_and_the_step_differentiates():
    model = mechanisms()["furuta"]
    cfg = RigidConfig.for_model(model, Tree_mechanism(model))
    rigid = RigidModel(cfg, file_parameters(model))
    x = torch.tensor(np.random.default_rng(3).uniform(-1, 1, (5, 4)), dtype=torch.float64)
    u = torch.full((5, 1), 0.3, dtype=torch.float64)
    with torch.no_grad():
        plain = rigid.step(x, u)  # the numpy path
    xg = x.clone().requires_grad_(True)
    graph = rigid.step(xg, u)  # the torch path
    torch.testing.assert_close(graph.detach(), plain, rtol=1e-12, atol=1e-12)
    (jac,) = torch.autograd.grad(graph[:, 1].sum(), xg)
    eps = 1e-6
    for j in range(4):
        d = torch.zeros_like(x)
        d[:, j] = eps
        with torch.no_grad():
            fd = (rigid.step(x + d, u)[:, 1] - rigid.step(x - d, u)[:, 1]) / (2 * eps)
        torch.testing.assert_close(jac[:, j], fd, rtol=1e-6, atol=1e-7)


def Tree_mechanism(model):
    from tnctl.sim.mechanism import Mechanism

    return Mechanism.from_model(model, "test")


def test_the_step_converges_to_the_plant_at_its_order():
    """One control period from random states against MuJoCo's own 1 ms RK4 step: halving the substep halves the paper's
    Euler/Tustin pair's error over the period (first order in the velocity) and quarters Heun's trapezoid's (second
    order); the trapezoid is the closer of the two."""
    from tnctl.sim.dynamics import MujocoDynamics

    plant = build(PlantSpec(mechanism="acrobot"))
    truth = MujocoDynamics(plant)
    rng = np.random.default_rng(0)
    x = torch.tensor(np.concatenate([rng.uniform(-np.pi, np.pi, (200, 2)), rng.uniform(-3, 3, (200, 2))], 1))
    u = torch.tensor(rng.uniform(-6, 6, (200, 1)))
    ref = truth.step(x, u)
    err = {}
    for scheme in ("tustin", "trapezoid"):
        for sub in (2, 4):
            rigid = RigidModel(
                RigidConfig.for_model(plant.model, plant.mechanism, scheme=scheme, substeps=sub), file_parameters(plant.model)
            )
            err[scheme, sub] = float((rigid.step(x, u) - ref)[:, 2:].abs().max())
    assert 1.6 < err["tustin", 2] / err["tustin", 4] < 2.5, err
    assert 3.2 < err["trapezoid", 2] / err["trapezoid", 4] < 5, err
    assert err["trapezoid", 2] < err["tustin", 2] / 5, err


@pytest.fixture(scope="module")
def clean_acrobot():
    """Noise-free acrobot data (measured positions exact): what identification recovers is then its own accuracy."""
    plant = build(PlantSpec(mechanism="acrobot"))
    cfg = CollectConfig(n_open_loop=24, n_lqr=12, n_lqr_target=0, duration=4.0, train_seconds=3.0, meas_noise=0.0,
                        open_loop_angle=0.3, release=(0.5, 2.0), lqr_torque_noise=1.0, lqr_init_angle=0.02,
                        lqr_init_speed=0.05, fall_angle=0.5)  # fmt: skip
    return plant, collect(plant, cfg, seed=11)


def accel_error(plant, phi, count=300) -> float:
    """Largest acceleration error at random states, relative to the largest true acceleration."""
    tree = Tree.from_model(plant.model)
    terms = Terms(tree, NUMPY)
    q, v, u = random_states(plant.model, np.random.default_rng(1), count)
    truth = terms.acceleration(q, v, u, file_parameters(plant.model))
    return float(np.abs(terms.acceleration(q, v, u, phi) - truth).max() / np.abs(truth).max())


@pytest.mark.slow
def test_identification_recovers_the_dynamics_without_the_files_masses(clean_acrobot):
    """Kinematics from the file, masses from the data: a prior with every mass doubled and every centre of mass and
    inertia wrong still gives the plant's accelerations; the directions no data see keep the prior (they change nothing)."""
    plant, ds = clean_acrobot
    sets = ("body/link1/mass=1.05", "body/link2/mass=1.25", "body/link1/com=0.1", "body/link2/com=0.2", "body/link1/inertia=0.03",
            "body/link2/inertia=0.002")  # fmt: skip
    wrong = build(PlantSpec(mechanism="acrobot", sets=sets))
    tree = Tree.from_model(wrong.model)
    assert accel_error(plant, file_parameters(wrong.model)) > 0.2  # the prior alone is far off
    result = identify(ds, tree, file_parameters(wrong.model), plant.mechanism.joint_names, IdentifyConfig())
    assert accel_error(plant, result.phi) < 5e-3
    assert inconsistency(result.phi, tree, parameter_names(tree, plant.mechanism.joint_names)) is None
    report = result.report["parameters"]
    assert report["body/link1/mass"]["identified"] == "no"  # hinged to the world: its mass never enters
    # A planar chain's second mass lumps into link 1's first moment and inertia (m1 c1 + m2 l1, I1 + m2 l1^2): only the
    # combinations are identified, and they are the plant's.
    assert report["body/link2/mass"]["identified"] == "combined"
    assert report["body/link2/hz"]["identified"] == "alone"
    assert abs(report["body/link2/hz"]["value"] - 0.6255677234174437 * 0.25569305436052964) < 2e-3
    l1 = 0.2
    lumped = report["body/link1/hz"]["value"] + l1 * report["body/link2/mass"]["value"]
    assert abs(lumped - (0.5234602302310271 * 0.2 + 0.6255677234174437 * l1)) < 2e-3


@pytest.mark.slow
def test_identification_refuses_data_that_do_not_identify_the_plant(clean_acrobot):
    plant, ds = clean_acrobot
    tree, prior = Tree.from_model(plant.model), file_parameters(plant.model)
    names = plant.mechanism.joint_names
    still = Dataset(ds.measurement[:, :1].repeat(ds.measurement.shape[1], axis=1), np.zeros_like(ds.torque), ds.true_state, ds.kind,
                    ds.target, ds.release_time, ds.meta)  # fmt: skip
    with pytest.raises(ConfigError, match=r"the dataset does not identify (body|joint)/\w+/\w+"):
        identify(still, tree, prior, names)
    # Torques of the wrong sign: no rigid body pushes back like that.
    flipped = Dataset(ds.measurement, -ds.torque, ds.true_state, ds.kind, ds.target, ds.release_time, ds.meta)
    with pytest.raises(ConfigError, match="does not describe this mechanism"):
        identify(flipped, tree, prior, names)


def test_a_model_folder_round_trips_and_loads_as_a_state_model(clean_acrobot, tmp_path):
    plant, _ = clean_acrobot
    rigid = RigidModel(RigidConfig.for_model(plant.model, plant.mechanism), file_parameters(plant.model))
    save_model(rigid, tmp_path / "m", {"mechanism": plant.mechanism.record()})
    loaded = load_model(tmp_path / "m", n_dof=2, n_u=1)
    assert isinstance(loaded, RigidModel)
    x = torch.tensor([[0.1, -0.2, 0.3, 0.4]], dtype=torch.float64)
    u = torch.tensor([[1.0]], dtype=torch.float64)
    assert torch.equal(loaded.step(x, u), rigid.step(x, u))
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    assert config["arch"] == "rigid" and config["model_config"]["tree"]["body_names"] == ["link1", "link2"]


@pytest.mark.slow
def test_train_rigid_and_control_the_acrobot_with_it(clean_acrobot, tmp_path, capsys):
    """The command line end to end: identify from a dataset folder, then balance the acrobot from measured positions."""
    _, ds = clean_acrobot
    data = tmp_path / "data"
    ds.save(data)
    code, out, err = run_cli(["train", "--data", data, "--out", tmp_path / "rigid", "--structure", "rigid"], capsys)
    assert code == 0, err
    assert "parameters identified" in out
    code, out, err = run_cli(
        ["control", "--mechanism", "acrobot", "--model", tmp_path / "rigid", "--duration", "4", "--json", tmp_path / "c.json"], capsys
    )
    assert code == 0, out + err
    metrics = json.loads((tmp_path / "c.json").read_text())
    assert metrics["success"] if "success" in metrics else metrics["metrics"]["success"]


def test_train_refuses_options_of_the_other_structure(tiny_dataset, tmp_path, capsys):
    _, data = tiny_dataset
    code, _, err = run_cli(["train", "--data", data, "--out", tmp_path / "m", "--structure", "rigid", "--lr", "0.1"], capsys)
    one_line_error(code, err, "--lr applies to --structure blackbox")
    code, _, err = run_cli(["train", "--data", data, "--out", tmp_path / "m", "--max-speed", "3"], capsys)
    one_line_error(code, err, "--max-speed applies to --structure rigid")
    code, _, err = run_cli(["train", "--data", data, "--out", tmp_path / "m", "--structure", "grey"], capsys)
    one_line_error(code, err, "unknown --structure 'grey'", "blackbox, rigid")
    assert not (tmp_path / "m").exists()


def test_the_regressor_runs_in_torch_too():
    model = mechanisms()["chain4"]
    tree, phi = Tree.from_model(model), file_parameters(model)
    q, v, _ = random_states(model, np.random.default_rng(2), 6)
    a = np.random.default_rng(3).uniform(-5, 5, q.shape)
    ya = Terms(tree, NUMPY).regressor(q, v, a)
    yt = Terms(tree, TORCH).regressor(*(torch.tensor(t) for t in (q, v, a)))
    np.testing.assert_allclose(yt.numpy(), ya, rtol=1e-12, atol=1e-12)
    assert ya.shape == (6, 4, 10 * tree.nb + 3 * tree.n) and np.isfinite(ya @ phi).all()


@pytest.mark.parametrize("name", ["double_pendulum", "acrobot", "cart_double_pendulum", "chain4", "slides3"])
def test_the_planar_form_equals_the_general_equations(name):
    from tnctl.models.rigid_planar import PlanarTerms

    model = mechanisms()[name]
    tree, phi = Tree.from_model(model), file_parameters(model)
    q, v, u = random_states(model, np.random.default_rng(9), 40)
    general = Terms(tree, NUMPY).acceleration(q, v, u, phi)
    planar = PlanarTerms(tree).acceleration(q, v, u, phi)
    assert np.abs(planar - general).max() / np.abs(general).max() < 1e-12
    # per-row parameters (an adapting filter's sigma points) too
    rows = phi * np.random.default_rng(4).uniform(0.9, 1.1, (40, phi.size))
    expected = Terms(tree, NUMPY).acceleration(q, v, u, rows)
    np.testing.assert_allclose(PlanarTerms(tree).acceleration(q, v, u, rows), expected, rtol=1e-10, atol=1e-10)


def test_a_tree_with_crossed_hinges_is_not_planar():
    from tnctl.models.rigid_planar import PlanarTerms, planar_frame

    tree = Tree.from_model(mechanisms()["furuta"])
    assert planar_frame(tree) is None
    with pytest.raises(ConfigError, match="not planar"):
        PlanarTerms(tree)

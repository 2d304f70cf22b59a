"""Slide joints through the pipeline: the shipped cart double pendulum and a generated cart-pole.

A slide's position is a length (m): it never wraps, enters the Tustin-Net scaled instead of as a sine
and a cosine, and is judged by its own tolerance. The all-hinge mechanisms' arithmetic is unchanged
(their numbers are compared bit for bit elsewhere: every other test file).
"""

import json
import math

import numpy as np
import pytest
import torch
from conftest import run_cli

from tnctl.cli.argv import control_argv
from tnctl.estimation import EstimatorConfig
from tnctl.estimation.ukf import UKF
from tnctl.estimation.unscented import AngleSpace
from tnctl.estimation.update import position_update
from tnctl.learning.windows import paper_loss, position_error_terms
from tnctl.models.checkpoint import DEFAULT_MODEL_DIR, load_any, load_model, read_config, save_model
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.sim.conventions import state_error, wrap_positions
from tnctl.sim.design import design_model
from tnctl.sim.dynamics import MujocoDynamics
from tnctl.sim.kinematics import Skeleton
from tnctl.sim.lqr import LQRController
from tnctl.sim.mechanism import DEFAULT_START
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.rigid_body import cross_check

CART = "cart_double_pendulum"


def cart_pole_xml(limited: bool = False) -> str:
    """A cart on an (unlimited) slide along x carrying one pole on a hinge about y; explicit inertias."""
    rng = ' range="-2 2"' if limited else ""
    return (
        '<mujoco model="my_cart_pole"><compiler angle="radian" inertiafromgeom="false"/>'
        '<option timestep="0.001" integrator="RK4"/><worldbody>'
        f'<body name="cart"><joint name="track" type="slide" axis="1 0 0" damping="0.1"{rng}/>'
        '<inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>'
        '<geom type="box" size="0.1 0.05 0.05" contype="0" conaffinity="0" mass="0"/>'
        '<body name="pole" pos="0 0 0.05"><joint name="pole" type="hinge" axis="0 1 0" damping="0.01"/>'
        '<inertial pos="0 0 0.25" mass="0.2" diaginertia="0.004 0.004 1e-6"/>'
        '<geom type="capsule" size="0.01" fromto="0 0 0 0 0 0.5" contype="0" conaffinity="0" mass="0"/>'
        '<site name="tip" pos="0 0 0.5"/></body></body></worldbody>'
        '<actuator><motor name="push" joint="track" ctrlrange="-20 20"/></actuator></mujoco>'
    )


@pytest.fixture(scope="module")
def cart_pole(tmp_path_factory):
    path = tmp_path_factory.mktemp("slide") / "my_cart_pole.xml"
    path.write_text(cart_pole_xml())
    return path


def test_the_cart_double_pendulum_is_read_with_its_slide():
    mech = build(PlantSpec(mechanism=CART)).mechanism
    assert mech.joint_names == ("cart", "hinge1", "hinge2") and mech.actuator_names == ("cart",)
    assert [j.kind for j in mech.joints] == ["slide", "hinge", "hinge"]
    assert mech.angular == (False, True, True) and not mech.all_angular
    assert mech.state_units == ("m", "rad", "rad", "m/s", "rad/s", "rad/s") and mech.effort_units == ("N",)
    assert mech.ranges[0] == (-1.0, 1.0) and mech.torque_max.tolist() == [500.0]
    assert mech.start == (0.0, 0.02, 0.0, 0.0, 0.0, 0.0)  # its keyframe
    assert mech.record()["angular"] == [False, True, True]
    assert "angular" not in build().mechanism.record()  # a hinge mechanism's record is as it always was


def test_without_a_keyframe_a_slide_starts_at_zero_and_the_hinges_get_the_papers_start(cart_pole):
    mech = build(PlantSpec(mechanism=str(cart_pole))).mechanism
    assert mech.start == (0.0, DEFAULT_START[0], 0.0, 0.0)


def test_the_shipped_asset_matches_pinocchio(capsys):
    c = cross_check(build(PlantSpec(mechanism=CART)), samples=200)
    assert c.worst_relative < 1e-9 and c.samples == 200
    code, out, err = run_cli(["params", "check", "--mechanism", CART, "--samples", "100"], capsys)
    assert code == 0 and out.startswith("ok:"), (out, err)
    assert float(out.split("worst relative error ")[1].split()[0]) < 1e-9


def test_a_generated_file_with_an_unlimited_slide_matches_pinocchio(cart_pole, capsys):
    code, out, err = run_cli(["params", "check", "--mechanism", cart_pole, "--samples", "200"], capsys)
    assert code == 0 and out.startswith("ok:"), (out, err)
    assert float(out.split("worst relative error ")[1].split()[0]) < 1e-9
    code, out, _ = run_cli(["params", "show", "--mechanism", cart_pole], capsys)
    assert code == 0 and "m; N s/m" in out and "-20..20       N" in out


def test_the_changed_parameter_set_applies():
    nominal, changed = build(PlantSpec(mechanism=CART)), build(PlantSpec(mechanism=CART, params="changed"))
    assert changed.model.body_mass[3] == pytest.approx(5.25) and nominal.model.body_mass[3] == pytest.approx(4.1987386)
    assert changed.model.dof_damping[0] == pytest.approx(0.5)
    # the geom's mass scales its inertia with it (MuJoCo derives it from the geom)
    assert changed.model.body_inertia[3, 0] / nominal.model.body_inertia[3, 0] == pytest.approx(5.25 / 4.1987386, rel=1e-6)


def test_lqr_balances_the_cart_double_pendulum_from_its_keyframe(tmp_path, capsys):
    js = tmp_path / "sim.json"
    code, out, err = run_cli(["simulate", "--mechanism", CART, "--controller", "lqr", "--duration", "10", "--json", js], capsys)
    assert code == 0, err
    assert "final cart=" in out and " m hinge1=" in out and "N" in out.split("max |u|=")[1]
    final = json.loads(js.read_text())["final_state"]
    assert abs(final["hinge1"]) < 2e-3 and abs(final["hinge2"]) < 2e-3 and abs(final["cart"]) < 0.05
    assert max(abs(v) for k, v in final.items() if k.endswith(".vel")) < 0.05


def test_init_sets_the_cart_by_name(tmp_path, capsys):
    npz = tmp_path / "run.npz"
    code, _, err = run_cli(["simulate", "--mechanism", CART, "--init", "cart=0.3", "--duration", "0.02", "--out", npz], capsys)
    assert code == 0, err
    x0 = np.load(npz)["true_state"][0]
    assert x0.tolist() == [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]
    code, _, err = run_cli(["simulate", "--mechanism", CART, "--init", "cart=1.5", "--duration", "0.02"], capsys)
    assert code == 2 and "outside the joint's range [-1, 1]" in err


def test_nothing_wraps_a_slide_position():
    e = np.array([4.0, 4.0, 0.0, 0.0])
    np.testing.assert_allclose(wrap_positions(e[:2], (False, True)), [4.0, 4.0 - 2 * math.pi])
    np.testing.assert_array_equal(wrap_positions(e[:2]), wrap_positions(e[:2], (True, True)))  # the default: all hinges
    np.testing.assert_allclose(state_error(e, np.zeros(4), (False, True)), [4.0, 4.0 - 2 * math.pi, 0.0, 0.0])
    t = torch.tensor([[4.0, 4.0, 1.0, 1.0]], dtype=torch.float64)
    space = AngleSpace((False, True))
    np.testing.assert_allclose(space.residual(t, torch.zeros(1, 4, dtype=torch.float64)).numpy(), [[4.0, 4.0 - 2 * math.pi, 1.0, 1.0]])
    sig = torch.tensor([[3.0, 3.0, 0.0, 0.0], [3.5, 3.5, 0.0, 0.0], [2.5, 2.5, 0.0, 0.0]], dtype=torch.float64)
    mean = space.mean(sig, torch.tensor([0.0, 0.5, 0.5], dtype=torch.float64))
    assert mean[0] == pytest.approx(3.0)  # the slide's plain mean
    assert mean[1] == pytest.approx(3.0 + math.atan2(math.sin(0.5) - math.sin(0.5), math.cos(0.5) + math.cos(0.5)))
    # The innovation of a measured length far from the prior is not wrapped into [-pi, pi).
    x, P, R = torch.zeros(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64), 1e-6 * torch.eye(2, dtype=torch.float64)
    post, _ = position_update(x, P, torch.tensor([5.0, 5.0], dtype=torch.float64), R, True, (False, True))
    assert post[0] == pytest.approx(5.0, abs=1e-5) and post[1] == pytest.approx(5.0 - 2 * math.pi, abs=1e-5)


def test_a_ukf_tracks_a_cart_beyond_pi_metres(cart_pole):
    dyn = MujocoDynamics(build(PlantSpec(mechanism=str(cart_pole))))
    assert dyn.angular == (False, True)
    ukf = UKF(dyn, EstimatorConfig())
    assert ukf.angular == (False, True)
    rng = np.random.default_rng(0)
    x = torch.tensor([[0.0, 0.1, 3.0, 0.0]], dtype=torch.float64)  # coasting at 3 m/s: past pi metres in about 1.2 s
    ukf.reset(torch.tensor([0.0, 0.1, 3.0, 0.0], dtype=torch.float64))
    u = torch.zeros(1, 1, dtype=torch.float64)
    worst = 0.0
    for k in range(200):
        x = dyn.step(x, u)
        y = x[0, :2] + torch.from_numpy(0.002 * rng.standard_normal(2))
        est = ukf.step(u[0], y)
        if k > 20:
            worst = max(worst, float((est[:2] - x[0, :2]).abs().max()))
    assert x[0, 0] > 4.0 and est[0] > 4.0  # the estimate followed the cart, no jump by 2 pi
    assert worst < 0.01


def test_the_tustin_nets_jacobian_with_a_slide_equals_autograd():
    torch.manual_seed(0)
    net = TustinNet(TustinConfig(n_dof=3, n_u=1, hidden=8, torque_scale=(500.0,), angular=(False, True, True), length_scale=0.5)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.5)
    assert net.config.n_inputs == 2 * 2 + 1 + 3 + 1  # sin, cos of two hinges, one scaled length, 3 velocities, 1 force
    x = torch.randn(6, 6, dtype=torch.float64) * 3
    u = torch.randn(6, 1, dtype=torch.float64) * 100
    f, jac = net.increment_jacobian(x, u)
    ref = torch.stack([torch.func.jacrev(lambda xx, uu=uu: net.increment(xx[None], uu[None])[0])(xx) for xx, uu in zip(x, u, strict=True)])
    torch.testing.assert_close(f, net.increment(x, u), rtol=0, atol=1e-14)
    torch.testing.assert_close(jac, ref, rtol=0, atol=1e-12)
    # The slide's input is not periodic: 2 pi metres further is another input; a hinge 2 pi further is the same.
    shift = torch.zeros(6, dtype=torch.float64)
    shift[0] = 2 * math.pi
    assert (net.increment(x + shift, u) - net.increment(x, u)).abs().max() > 1e-3
    shift = torch.zeros(6, dtype=torch.float64)
    shift[1] = 2 * math.pi
    torch.testing.assert_close(net.increment(x + shift, u), net.increment(x, u), rtol=0, atol=1e-12)


def test_a_config_with_angular_round_trips_and_an_old_one_loads_as_all_hinges(tmp_path):
    cfg = TustinConfig(n_dof=3, n_u=1, hidden=5, torque_scale=(500.0,), angular=(False, True, True), length_scale=0.8)
    d = cfg.to_dict()
    assert d["angular"] == [False, True, True] and d["length_scale"] == 0.8
    assert TustinConfig.from_dict(json.loads(json.dumps(d))) == cfg
    save_model(TustinNet(cfg), tmp_path / "m", {})
    model, _ = load_any(tmp_path / "m")
    assert model.config.angular == (False, True, True) and model.angular == (False, True, True)
    assert UKF(model, EstimatorConfig()).angular == (False, True, True)
    # A config saved before `angular` existed (the shipped model's) is every joint a hinge, saved without the key.
    assert "angular" not in read_config(DEFAULT_MODEL_DIR)["model_config"]
    shipped = load_model(DEFAULT_MODEL_DIR)
    assert shipped.config.angular is None and shipped.angular == (True, True)
    assert "angular" not in TustinConfig().to_dict() and TustinConfig(angular=(True, True)).angular is None
    with pytest.raises(Exception, match="angular needs 3 entries"):
        TustinConfig(n_dof=3, torque_scale=(1.0, 1.0, 1.0), angular=(True, False))


def test_the_loss_on_a_slide_is_a_squared_length():
    d = torch.tensor([[[3.0, 2 * math.pi]]], dtype=torch.float64)
    terms = position_error_terms(d, torch.zeros_like(d), (False, True), length_scale=2.0)
    assert float(terms[0, 0, 0]) == pytest.approx((3.0 / 2.0) ** 2)  # a length: no period
    assert float(terms[0, 0, 1]) == pytest.approx(0.0, abs=1e-20)  # an angle 2 pi off is no error
    small = torch.tensor([[[1e-3, 1e-3]]], dtype=torch.float64)
    t = position_error_terms(small, torch.zeros_like(small), (False, True))
    assert float(t[0, 0, 0]) == pytest.approx(float(t[0, 0, 1]), rel=1e-6)  # 1 mm weighs as 1 mrad at length_scale 1 m
    assert float(paper_loss(small, torch.zeros_like(small))) == pytest.approx(4 * math.sin(5e-4) ** 2)


def test_the_skeleton_draws_the_cart_sliding():
    pm = build(PlantSpec(mechanism=CART))
    sk = Skeleton(pm.model, pm.mechanism)
    at0, at3 = sk.points(np.array([0.0, 0.0, 0.0])), sk.points(np.array([0.3, 0.0, 0.0]))
    np.testing.assert_allclose(at3 - at0, np.tile([0.3, 0.0, 0.0], (len(at0), 1)), atol=1e-12)  # everything carried along x
    tilted = sk.points(np.array([0.3, 0.5, 0.0]))
    assert tilted[0, 0] == pytest.approx(0.3) and tilted[-1, 0] == pytest.approx(0.3 + 1.2 * math.sin(0.5))


def test_the_success_rule_gives_a_slide_its_tolerance_in_metres():
    from tnctl.experiments.metrics import MetricsConfig

    cfg = MetricsConfig()
    np.testing.assert_array_equal(cfg.position_tols((False, True, True)), [cfg.length_tol, cfg.angle_tol, cfg.angle_tol])
    assert "|slide error| <= 0.05 m" in cfg.band((False, True, True))
    assert cfg.band((True, True)) == cfg.band() == "|angle error| <= 0.05 rad and |velocity| <= 0.1 rad/s"


def test_the_design_lqr_does_not_wrap_the_cart():
    lqr = LQRController(design_model(build(PlantSpec(mechanism=CART))))
    assert lqr.angular == (False, True, True)
    x = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # a cart 4 m off (outside the track, but the law must not fold it)
    assert lqr.error(x)[0] == 4.0


def test_a_model_trained_on_the_cart_records_its_joint_kinds_and_loads_on_it(tmp_path):
    from tnctl.learning.collect_config import CollectConfig
    from tnctl.learning.collection import collect
    from tnctl.learning.data import Dataset
    from tnctl.learning.train_config import TrainConfig
    from tnctl.learning.training import model_metadata, train
    from tnctl.models.checkpoint import check_mechanism, mechanism_of

    plant = build(PlantSpec(mechanism="cart_double_pendulum"))
    cfg = CollectConfig(n_open_loop=2, n_lqr=2, n_lqr_target=1, duration=1.0, train_seconds=0.5, release=(0.2, 0.4), lqr_r=1e-4)
    collect(plant, cfg, seed=3).save(tmp_path / "data")
    ds = Dataset.load(tmp_path / "data")
    tcfg = TrainConfig(arch="tn", stages=((5, 2),), batch=4, eval_every=2, val_window=5)
    result = train(ds, tcfg)
    metadata = model_metadata(tcfg, result, ds, str(tmp_path / "data"), None, mechanism=mechanism_of(ds.meta))
    save_model(result.model, tmp_path / "m", metadata)
    config = read_config(tmp_path / "m")
    assert config["mechanism"]["angular"] == [False, True, True]
    check_mechanism(config, plant.mechanism.record(), "model")  # raises on a mismatch of joint kinds
    assert load_model(tmp_path / "m", n_dof=3, n_u=1).config.angular == (False, True, True)
    # `save_model` as the docs call it, with no metadata, records the mechanism the model was trained on; so does
    # saving a loaded model again
    save_model(result.model, tmp_path / "plain")
    assert read_config(tmp_path / "plain")["mechanism"]["joints"] == plant.mechanism.record()["joints"]
    check_mechanism(read_config(tmp_path / "plain"), plant.mechanism.record(), "model")
    save_model(load_model(tmp_path / "plain", n_dof=3, n_u=1), tmp_path / "again")
    assert read_config(tmp_path / "again")["mechanism"] == read_config(tmp_path / "plain")["mechanism"]


def test_the_files_sensor_noise_is_the_default_measurement_noise(tmp_path, capsys):
    assert build(PlantSpec(mechanism="cart_double_pendulum")).mechanism.sensor_noise == 0.0005
    assert build(PlantSpec()).mechanism.sensor_noise is None  # jointpos sensors without noise: the paper's 0.002
    base = ["control", "--mechanism", "cart_double_pendulum", "--controller", "lqr", "--r", "1e-4", "--duration", "0.1"]
    for extra, want in (([], 0.0005), (["--meas-noise", "0.001"], 0.001)):
        out = tmp_path / "c.json"
        code, _, err = run_cli([*base, *extra, "--json", out], capsys)
        assert code in (0, 1), err
        assert json.loads(out.read_text())["settings"]["meas_noise"] == want


def test_the_closed_loops_estimator_starts_a_slide_at_its_first_measurement():
    """From a cart 0.8 m off centre at rest, the estimate starts there: no phantom cart velocity from the first update
    (from zero, the update's position-velocity correlation would turn the 0.8 m innovation into about 0.8 m/s)."""
    from tnctl.control.mpc_config import MPCConfig
    from tnctl.experiments.closed_loop import run_control
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.sim.dynamics import MujocoDynamics

    pm = build(PlantSpec(mechanism="cart_double_pendulum"))
    settings = ControlSettings(
        controller="mpc", estimator="ukf", init=(0.8, 0.0, 0.0, 0.0, 0.0, 0.0), target=(0.0, 0.0, 0.0), duration=0.05,
        plant=PlantSpec(mechanism="cart_double_pendulum", meas_noise=0.0005), mpc=MPCConfig.for_mechanism(3, 1, r=(1e-4,)),
    )  # fmt: skip
    est = run_control(settings, tn=MujocoDynamics(pm)).trace.arrays()["estimate"]
    assert abs(est[0, 0] - 0.8) < 0.005 and abs(est[0, 3]) < 0.1


def test_the_command_line_keeps_a_noise_that_differs_from_the_mechanisms_declared_one():
    from tnctl.cli import build_parser
    from tnctl.cli.control import settings_from_args
    from tnctl.experiments.control_settings import ControlSettings

    for noise in (0.002, 0.0005):
        cart = PlantSpec(mechanism="cart_double_pendulum", meas_noise=noise)
        s = ControlSettings(plant=cart, init=(0.0, 0.02, 0.0, 0.0, 0.0, 0.0), target=(0.0,) * 3)
        again = settings_from_args(build_parser("control").parse_args(["control", *control_argv(s)]))
        assert again.plant.resolved_meas_noise() == noise  # the declared one round-trips as the default (None), the other as given

"""Any mechanism its MJCF describes: a user's own file through the whole pipeline, the shipped acrobot, and
files outside the scope refused with one line.

The user files are generated here (n-link chains with random lengths, masses, centres of mass, inertias
and damping), so nothing about them is in the repository: what works on them works on a file the code
never saw.
"""

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import one_line_error, run_cli

from tnctl.models.checkpoint import DEFAULT_MODEL_DIR
from tnctl.sim.design import RigidBodyModel, design_model
from tnctl.sim.errors import ConfigError
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.overrides import ASSETS


def chain_xml(n: int, actuated: list[int], seed: int, limit: float = 20.0, extra: str = "", joint_type: str = "hinge") -> str:
    """An n-link planar chain standing up from the world (links along +z, hinges about +y), random parameters."""
    rng = np.random.default_rng(seed)
    lengths = rng.uniform(0.2, 0.5, n)
    body = ""
    for i, length in enumerate(lengths):
        mass = rng.uniform(0.1, 0.5)
        com = rng.uniform(0.3, 0.7) * length
        inertia = mass * length**2 / 12 * rng.uniform(0.8, 1.2)
        pos = 0.0 if i == 0 else lengths[i - 1]
        damping = rng.uniform(0.01, 0.05)
        body += (
            f'<body name="b{i}" pos="0 0 {pos:.6f}"><joint name="j{i}" type="{joint_type}" axis="0 1 0" damping="{damping:.4f}"/>'
            f'<inertial pos="0 0 {com:.6f}" mass="{mass:.6f}" diaginertia="{inertia:.6g} {inertia:.6g} 1e-6"/>'
            f'<geom type="capsule" size="0.01" fromto="0 0 0 0 0 {length:.6f}" contype="0" conaffinity="0" mass="0"/>'
        )
    body += f'<site name="tip" pos="0 0 {lengths[-1]:.6f}"/>' + "</body>" * n
    motors = "".join(f'<motor name="m{j}" joint="j{j}" ctrlrange="-{limit} {limit}"/>' for j in actuated)
    return (
        f'<mujoco model="chain{n}"><compiler angle="radian" inertiafromgeom="false"/>'
        f'<option timestep="0.001" integrator="RK4"/><worldbody>{body}</worldbody>'
        f"<actuator>{motors}</actuator>{extra}</mujoco>"
    )


@pytest.fixture(scope="module")
def user_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("user")
    full = folder / "my_arm.xml"
    full.write_text(chain_xml(3, [0, 1, 2], seed=3))
    under = folder / "my_crane.xml"
    under.write_text(chain_xml(3, [1, 2], seed=4, limit=30.0))
    return full, under


def test_a_user_file_is_read_as_its_joints_and_actuators(user_files):
    mech = build(PlantSpec(mechanism=str(user_files[1]))).mechanism
    assert (mech.n, mech.m, mech.name) == (3, 2, "my_crane")  # a file is named by its stem
    assert mech.state_fields == ("j0", "j1", "j2", "j0.vel", "j1.vel", "j2.vel")
    assert mech.actuated.tolist() == [1, 2] and mech.torque_max.tolist() == [30.0, 30.0]
    np.testing.assert_array_equal(mech.actuation, [[0, 0], [1, 0], [0, 1]])
    assert mech.aliases["theta3"] == 2 and mech.aliases["omega1"] == 3


@pytest.mark.parametrize("which", [0, 1])
def test_params_check_on_a_user_file_is_below_1e9(user_files, capsys, which):
    code, out, err = run_cli(["params", "check", "--mechanism", user_files[which], "--samples", "200"], capsys)
    assert code == 0, err
    assert out.startswith("ok:") and float(out.split("worst relative error ")[1].split()[0]) < 1e-9


def test_holding_torque_is_the_inverse_dynamics_and_an_unholdable_target_is_refused(user_files):
    """Fully actuated: any position is held, by the torques that cancel gravity (checked against MuJoCo's forward
    dynamics: zero acceleration). Under-actuated: gravity on the free joint must vanish, else one line."""
    full, under = user_files
    pm = build(PlantSpec(mechanism=str(full)))
    model = RigidBodyModel(pm)
    theta = np.array([0.3, -0.5, 0.2])
    u = model.holding_torque(theta)
    data = mujoco.MjData(pm.model)
    data.qpos[:] = theta
    data.ctrl[:] = u
    mujoco.mj_forward(pm.model, data)
    assert np.max(np.abs(data.qacc)) < 1e-9
    crane = RigidBodyModel(build(PlantSpec(mechanism=str(under))))
    with pytest.raises(ConfigError, match=r"cannot be held at rest: it needs torque on unactuated joints \(j0"):
        crane.holding_torque(theta)
    held = crane.project_holdable(theta)  # the free joint moved until gravity on it vanishes
    assert held is not None and held[1:].tolist() == theta[1:].tolist()
    assert np.max(np.abs(crane.joint_torque_at_rest(held)[0])) < 1e-9
    np.testing.assert_allclose(crane.holding_torque(held), crane.joint_torque_at_rest(held)[1:])


def test_the_linearisation_of_a_user_file_matches_finite_differences_of_mujoco(user_files):
    """The design model's (Ad, Bd) against a one-sided difference of MuJoCo's own step, computed here."""
    pm = build(PlantSpec(mechanism=str(user_files[1])))
    model = RigidBodyModel(pm)
    x = np.array([0.05, -0.02, 0.01, 0.1, 0.0, -0.1])
    u = np.array([0.3, -0.2])
    ad, bd = model.linearize(x, u)

    def step(x, u):
        data = mujoco.MjData(pm.model)
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[:3], x[3:], u
        mujoco.mj_step(pm.model, data, 10)
        return np.concatenate([data.qpos, data.qvel])

    h = 1e-5
    fd = np.stack([(step(x + h * e, u) - step(x - h * e, u)) / (2 * h) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(ad, fd, atol=1e-6)
    fdu = np.stack([(step(x, u + h * e) - step(x, u - h * e)) / (2 * h) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(bd, fdu, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("which", [0, 1])
def test_lqr_and_the_design_model_mpc_balance_a_user_file(user_files, capsys, tmp_path, which):
    """No learning: the full-state LQR and the MPC on MuJoCo's equations hold the chain upright from a small offset."""
    path = user_files[which]
    for controller in ("lqr", "mpc-analytic"):
        js = tmp_path / f"{controller}.json"
        argv = ["control", "--mechanism", path, "--controller", controller, "--init", "j0=0.01,j2=-0.01", "--duration", "3", "--json", js]
        code, out, err = run_cli(argv, capsys)
        assert code == 0, out + err
        m = json.loads(js.read_text())
        assert m["success"] and max(abs(v) for v in m["final_error"].values()) < 1e-3
        assert set(m["final_error"]) == {"j0", "j1", "j2"} and len(m["max_abs_torque"]) == (3 if which == 0 else 2)


@pytest.mark.slow
def test_a_user_file_through_collect_train_evaluate_and_control(user_files, capsys, tmp_path):
    """The learning pipeline on the under-actuated chain, tiny: every command runs on it without code, the
    dataset and model record its mechanism, and a model used on another mechanism is refused."""
    path = user_files[1]
    data, model = tmp_path / "data", tmp_path / "model"
    argv = ["collect", "--mechanism", path, "--out", data, "--open-loop", "6", "--lqr", "4", "--lqr-target", "2",
            "--duration", "3", "--split", "1", "--release", "0.5,1", "--lqr-init-angle", "0.01", "--lqr-init-speed", "0.01",
            "--lqr-torque-noise", "0.05"]  # fmt: skip
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    meta = json.loads((data / "meta.json").read_text())
    assert meta["n_dof"] == 3 and meta["n_u"] == 2 and meta["mechanism"]["actuators"] == ["m1", "m2"]
    code, _, err = run_cli(["train", "--data", data, "--out", model, "--stages", "5:300", "--hidden", "32"], capsys)
    assert code == 0, err
    config = json.loads((model / "config.json").read_text())
    assert config["mechanism"]["joints"] == ["j0", "j1", "j2"] and config["model_config"]["n_u"] == 2
    js = tmp_path / "eval.json"
    code, _, err = run_cli(["evaluate", "--model", model, "--data", data, "--json", js], capsys)
    assert code == 0, err
    assert np.isfinite(json.loads(js.read_text())["closed_loop_rmse_5"])
    js = tmp_path / "control.json"
    argv = ["control", "--mechanism", path, "--model", model, "--init", "j0=0.01", "--duration", "0.5", "--json", js]
    code, _, err = run_cli(argv, capsys)
    assert code in (0, 1), err  # a 300-iteration model need not balance it; the loop must run and report
    m = json.loads(js.read_text())
    assert m["torques_within_limits"] and m["settings"]["mechanism"] == str(path)
    code, _, err = run_cli(["control", "--model", model, "--duration", "0.5"], capsys)  # on the double pendulum
    one_line_error(code, err, "was trained on mechanism 'my_crane'")


def test_the_shipped_acrobot_is_in_scope_and_under_actuated():
    pm = build(PlantSpec(mechanism="acrobot"))
    mech = pm.mechanism
    assert (mech.n, mech.m, mech.actuator_names, mech.torque_max.tolist()) == (2, 1, ("elbow",), [6.0])
    assert mech.start == (0.02, 0.0, 0.0, 0.0)  # its keyframe
    assert isinstance(design_model(pm), RigidBodyModel)  # not the double pendulum's layout: MuJoCo's equations
    changed = build(PlantSpec(params="changed", mechanism="acrobot"))
    assert changed.model.body_mass[2] == pytest.approx(0.7755677) and changed.model.dof_damping[0] == pytest.approx(0.01)


@pytest.mark.parametrize(
    ("extra", "joint_type", "needle"),
    [
        ("", "ball", "joint 'j0' is a ball joint; tnctl handles hinge and slide joints only"),
        ('<tendon><fixed name="t"><joint joint="j0" coef="1"/></fixed></tendon>', "hinge", "tendon 't': tendons are out of scope"),
        ('<equality><joint name="eq" joint1="j0" joint2="j1"/></equality>', "hinge", "equality 'eq'"),
        ('<contact><pair name="p" geom1="g" geom2="g2"/></contact>', "hinge", "contact pair"),
    ],
)
def test_files_outside_the_scope_are_refused_with_one_line(tmp_path, capsys, extra, joint_type, needle):
    xml = chain_xml(2, [1], seed=0, extra=extra, joint_type=joint_type)
    if "pair" in extra:
        xml = xml.replace('<geom type="capsule"', '<geom name="g" type="capsule"', 1).replace(
            '<geom type="capsule"', '<geom name="g2" type="capsule"', 1
        )
    path = tmp_path / "bad.xml"
    path.write_text(xml)
    code, _, err = run_cli(["simulate", "--mechanism", path, "--duration", "0.1"], capsys)
    one_line_error(code, err, needle)


def test_colliding_bodies_and_non_motor_actuators_are_refused(tmp_path, capsys):
    collide = chain_xml(3, [1], seed=0).replace('contype="0" conaffinity="0" ', "")  # links 1 and 3 can touch
    position = chain_xml(2, [1], seed=0).replace('<motor name="m1" joint="j1"', '<position name="m1" joint="j1" kp="10"')
    free = chain_xml(2, [1], seed=0).replace("</actuator>", '<motor name="m0" joint="j1" ctrlrange="-1 1"/></actuator>')
    nolimit = chain_xml(2, [1], seed=0).replace(' ctrlrange="-20.0 20.0"', "")
    for xml, needle in (
        (collide, "can collide; contacts are out of scope"),
        (position, "actuator 'm1' is not a <motor> on a joint"),
        (free, "drives a joint another actuator drives"),
        (nolimit, "actuator 'm1' has no torque limits"),
    ):
        path = tmp_path / "bad.xml"
        path.write_text(xml)
        code, _, err = run_cli(["simulate", "--mechanism", path, "--duration", "0.1"], capsys)
        one_line_error(code, err, needle)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "--mechanism", "scara"], "unknown mechanism 'scara'; shipped: acrobot, cart_double_pendulum, double_pendulum"),
        (["simulate", "--mechanism", "nowhere/arm.xml"], "no such file"),
        (["simulate", "--mechanism", "acrobot", "--init", "wrist=0.1"], "unknown field 'wrist'; valid fields: shoulder, elbow"),
        (["simulate", "--mechanism", "acrobot", "--target", "shoulder=0.3"], "cannot be held at rest"),
        (["simulate", "--mechanism", "acrobot", "--params", "heavy"], "unknown parameter set 'heavy' for mechanism 'acrobot'"),
        (["simulate", "--mechanism", "acrobot", "--set", "actuator/shoulder/gear=2"], "no actuator named 'shoulder'"),
        (
            ["control", "--mechanism", "acrobot", "--model", str(DEFAULT_MODEL_DIR), "--duration", "1"],
            "trained on mechanism 'double_pendulum'",
        ),
        (["control", "--mechanism", "acrobot", "--controller", "lqr", "--r", "1,1"], "expected 1 comma-separated numbers"),
    ],
)
def test_bad_mechanism_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "out.json"
    code, _, err = run_cli([*argv, "--json", out], capsys)
    one_line_error(code, err, needle)
    assert not out.exists()


def test_a_file_that_does_not_compile_is_one_line(tmp_path, capsys):
    path = tmp_path / "broken.xml"
    path.write_text(chain_xml(2, [1], seed=0).replace('joint="j1"', 'joint="nope"'))
    code, _, err = run_cli(["params", "show", "--mechanism", path], capsys)
    one_line_error(code, err, "nope")
    path.write_text("<mujoco><worldbody>")
    code, _, err = run_cli(["params", "show", "--mechanism", path], capsys)
    one_line_error(code, err, "malformed XML")


def test_params_show_lists_the_mechanism(capsys):
    code, out, _ = run_cli(["params", "show", "--mechanism", "acrobot", "--json"], capsys)
    d = json.loads(out)
    assert code == 0 and d["mechanism"] == "acrobot" and [j["name"] for j in d["joints"]] == ["shoulder", "elbow"]
    assert d["actuators"] == [{"name": "elbow", "joint": "elbow", "gear": 1.0, "torque_min": -6.0, "torque_max": 6.0, "unit": "N m"}]
    assert [j["unit"] for j in d["joints"]] == ["rad", "rad"]
    assert [b["name"] for b in d["bodies"]] == ["link1", "link2"] and d["bodies"][1]["mass"] == pytest.approx(0.6255677)
    assert "link1" not in d  # the per-link analytic parameters are the double pendulum's alone


def test_the_double_pendulum_keeps_its_names_as_aliases(capsys, tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert run_cli(["simulate", "--init", "theta1=0.1,omega2=0.2", "--duration", "0.2", "--out", a], capsys)[0] == 0
    assert run_cli(["simulate", "--init", "shoulder=0.1,elbow.vel=0.2", "--duration", "0.2", "--out", b], capsys)[0] == 0
    assert np.array_equal(np.load(a)["true_state"], np.load(b)["true_state"])
    code, _, err = run_cli(["simulate", "--init", "theta1=0.1,shoulder=0.2"], capsys)
    assert code == 2 and "given twice (as 'theta1')" in err


def test_mechanism_record_of_a_file(user_files):
    mech = Mechanism.from_model(build(PlantSpec(mechanism=str(user_files[0]))).model, "my_arm")
    rec = mech.record("abc", str(user_files[0]))
    assert rec == {"name": "my_arm", "xml_sha256": "abc", "joints": ["j0", "j1", "j2"], "actuators": ["m0", "m1", "m2"],
                   "source": str(user_files[0])}  # fmt: skip
    assert Path(rec["source"]).is_file()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [(["--open-loop-angle", "4"], "--open-loop-angle must be in (0, pi], got 4.0"), (["--lqr-r", "0"], "--lqr-r must be > 0")],
)
def test_collect_refuses_bad_excitation_settings(tmp_path, capsys, argv, needle):
    code, _, err = run_cli(["collect", "--out", tmp_path / "d", *argv], capsys)
    one_line_error(code, err, needle)
    assert not (tmp_path / "d").exists()


def test_params_check_on_geom_derived_inertia_compares_real_accelerations(tmp_path, capsys):
    """Without <inertial> elements MuJoCo derives the inertias from the geoms; Pinocchio's parser would read
    massless bodies (its accelerations NaN, a check that passed by saying 0). It gets MuJoCo's inertias."""
    path = tmp_path / "geoms.xml"
    path.write_text(
        '<mujoco model="g"><option timestep="0.001" integrator="RK4"/><worldbody>'
        '<body name="a"><joint name="j0" axis="0 1 0" damping="0.05"/>'
        '<geom type="capsule" size="0.02" fromto="0 0 0 0 0 0.4" density="1000" contype="0" conaffinity="0"/>'
        '<body name="b" pos="0 0 0.4"><joint name="j1" axis="0 1 0"/>'
        '<geom type="box" size="0.02 0.03 0.15" pos="0 0 0.15" density="800" contype="0" conaffinity="0"/></body></body>'
        '</worldbody><actuator><motor name="m1" joint="j1" ctrlrange="-5 5"/></actuator></mujoco>'
    )
    code, out, err = run_cli(["params", "check", "--mechanism", path, "--samples", "100"], capsys)
    assert code == 0, err
    worst = float(out.split("worst relative error ")[1].split()[0])
    assert 0 < worst < 1e-9  # a real comparison: two implementations agree to round-off, not to the bit


def test_the_3d_view_draws_a_chain_as_one_strip_and_a_tree_as_segments(tmp_path):
    """Body positions from MuJoCo's kinematics, checked against the geometry written in the file."""
    from tnctl.sim.kinematics import Skeleton

    chain = build(PlantSpec(mechanism="acrobot"))
    sk = Skeleton(chain.model, chain.mechanism)
    pts = sk.points(np.array([[0.0, 0.0], [np.pi / 2, 0.0]]))
    assert sk.is_chain and pts.shape == (2, 3, 3)  # base, elbow, tip
    np.testing.assert_allclose(pts[0, :, 2], [0.0, 0.2, 0.5], atol=1e-12)  # upright: straight up, 0.2 + 0.3 m
    np.testing.assert_allclose(pts[1, 2], [0.5, 0.0, 0.0], atol=1e-12)  # shoulder at pi/2: along +x
    tree = tmp_path / "tree.xml"
    tree.write_text(
        '<mujoco model="y"><worldbody><body name="root"><joint name="r" axis="0 1 0"/>'
        '<inertial pos="0 0 0.1" mass="1" diaginertia="0.01 0.01 0.01"/>'
        '<body name="left" pos="0 0 0.2"><joint name="l" axis="0 1 0"/><inertial pos="0 0 0.1" mass="1" diaginertia="0.01 0.01 0.01"/>'
        '<site name="lt" pos="0 0 0.3"/></body>'
        '<body name="right" pos="0 0 0.2"><joint name="rr" axis="0 1 0"/><inertial pos="0 0 0.1" mass="1" diaginertia="0.01 0.01 0.01"/>'
        '</body></body></worldbody><actuator><motor name="m" joint="r" ctrlrange="-1 1"/></actuator></mujoco>'
    )
    pm = build(PlantSpec(mechanism=str(tree)))
    sk = Skeleton(pm.model, pm.mechanism)
    strips = sk.strips(np.zeros((1, 3)))
    assert not sk.is_chain and strips.shape == (1, 4, 2, 3)  # world-root (its mount), root-left, root-right, left-site
    np.testing.assert_allclose(strips[0, 3], [[0, 0, 0.2], [0, 0, 0.5]], atol=1e-12)


@pytest.mark.slow
def test_a_user_file_of_three_joints_records_and_estimates(user_files, capsys, tmp_path):
    """The recording of a closed loop and the estimators on a mechanism of more than two joints."""
    path = user_files[0]
    rrd = tmp_path / "c.rrd"
    code, _, err = run_cli(
        ["control", "--mechanism", path, "--controller", "lqr", "--init", "j0=0.01", "--duration", "1", "--rrd", rrd], capsys
    )
    assert code == 0 and rrd.stat().st_size > 0, err
    js = tmp_path / "e.json"
    argv = ["estimate", "--mechanism", path, "--dynamics", "mujoco", "--init", "j1=0.01", "--duration", "1", "--json", js]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    r = json.loads(js.read_text())["ukf"]
    assert set(r["rmse"]) == {"j0", "j1", "j2", "j0.vel", "j1.vel", "j2.vel"} and r["rmse_theta"] < 0.002


def test_joint_ranges_are_respected_by_the_check_and_the_start(tmp_path, capsys):
    path = tmp_path / "ranged.xml"
    path.write_text(chain_xml(2, [0, 1], seed=1).replace('name="j1" type="hinge"', 'name="j1" type="hinge" range="-2 2" limited="true"'))
    code, out, err = run_cli(["params", "check", "--mechanism", path, "--samples", "200"], capsys)
    assert code == 0 and float(out.split("worst relative error ")[1].split()[0]) < 1e-9, out + err  # samples inside the range
    code, _, err = run_cli(["simulate", "--mechanism", path, "--init", "j1=3"], capsys)
    one_line_error(code, err, "--init: j1=3 is outside the joint's range [-2, 2]")


def test_unnamed_elements_no_actuators_and_an_unstabilisable_lqr_are_one_line(tmp_path, capsys):
    unnamed = chain_xml(2, [1], seed=0).replace(' name="j0"', "")
    noact = chain_xml(2, [], seed=0)
    # the second joint about x, unactuated: gravity tips it out of the plane no actuator drives
    sideways = chain_xml(2, [0], seed=0).replace('name="j1" type="hinge" axis="0 1 0"', 'name="j1" type="hinge" axis="1 0 0"')
    for xml, argv, needle in (
        (unnamed, ["simulate"], "joint #0 has no name"),
        (noact, ["simulate"], "the model has no actuators"),
        (sideways, ["control", "--controller", "lqr"], "the actuators cannot stabilise the linearisation"),
    ):
        path = tmp_path / "m.xml"
        path.write_text(xml)
        code, _, err = run_cli([*argv, "--mechanism", path, "--duration", "0.2"], capsys)
        one_line_error(code, err, needle)


def test_an_unholdable_target_names_the_nearest_holdable_one_and_hanging_is_held(capsys):
    code, _, err = run_cli(["simulate", "--mechanism", "acrobot", "--target", "shoulder=0.3,elbow=-0.5"], capsys)
    line = one_line_error(code, err, "needs torque on unactuated joints (shoulder -0.3545 N m)")
    near = dict(kv.split("=") for kv in line.split("the nearest it holds with these actuated angles: ")[1].split(","))
    model = RigidBodyModel(build(PlantSpec(mechanism="acrobot")))
    theta = np.array([float(near["shoulder"]), float(near["elbow"])])
    assert theta[1] == -0.5 and abs(model.joint_torque_at_rest(theta)[0]) < 1e-4  # it does hold (to the printed digits)
    np.testing.assert_allclose(model.holding_torque(np.array([3.14159, 0.0])), [0.0], atol=1e-4)  # typed to 6 digits


def test_the_analytic_model_serves_only_the_double_pendulum_layout_and_files_get_no_shipped_assets(tmp_path, capsys):
    """The Lagrangian model takes torques (shoulder, elbow) on joints (shoulder, elbow): a copy of the double
    pendulum with its motors listed the other way round is another mechanism, designed on MuJoCo's equations.
    And a file named like a shipped mechanism gets none of its parameter sets."""
    from tnctl.sim.analytic import LagrangianModel

    xml = (ASSETS / "double_pendulum.xml").read_text()
    motors = xml[xml.index("<actuator>") : xml.index("</actuator>")]
    lines = [ln for ln in motors.splitlines() if "<motor" in ln]
    swapped = xml.replace(motors, "<actuator>\n" + "\n".join(reversed(lines)) + "\n  ")
    path = tmp_path / "acrobot.xml"  # a user's file that happens to share a shipped name
    path.write_text(swapped)
    pm = build(PlantSpec(mechanism=str(path)))
    assert pm.mechanism.actuator_names == ("elbow", "shoulder") and isinstance(design_model(pm), RigidBodyModel)
    assert isinstance(design_model(build()), LagrangianModel)
    js = tmp_path / "c.json"
    code, _, err = run_cli(["control", "--mechanism", path, "--controller", "lqr", "--duration", "2", "--json", js], capsys)
    assert code == 0 and json.loads(js.read_text())["success"], err
    code, _, err = run_cli(["simulate", "--mechanism", path, "--params", "changed"], capsys)
    one_line_error(code, err, "a mechanism from a file has only nominal")

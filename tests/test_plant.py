"""The MuJoCo plant, the LQR on the analytic model, the batched dynamics and the dm_env wrapper."""

import mujoco
import numpy as np
import pytest
import torch

from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.controllers import FullStateLQR, RandomTorque, ZeroController
from tnctl.sim.dynamics import AnalyticDynamics, Dynamics, MujocoDynamics
from tnctl.sim.env import make_env
from tnctl.sim.episode import Switch, run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRController
from tnctl.sim.model import PlantSpec, build, shipped_mechanisms
from tnctl.sim.params import PhysicalParams
from tnctl.sim.plant import DIVERGED, Plant, PlantConfig
from tnctl.sim.stages import SKIPPABLE, unused_stages

START = np.array([0.1, -0.1, 0.0, 0.0])


def lqr_for(plant, target=(0.0, 0.0)):
    return FullStateLQR(LQRController(LagrangianModel(plant.params), np.array(target)))


def test_lqr_stabilises_from_paper_start_within_3s():
    plant = Plant.from_spec(rng=np.random.default_rng(0))
    ep = run_episode(plant, lqr_for(plant), START, 5.0)
    assert ep.status == "ok"
    after = ep.true_state[ep.time >= 3.0]
    assert np.abs(after[:, :2]).max() < 0.01 and np.abs(after[:, 2:]).max() < 0.05
    assert np.all(ep.torque >= -1.5) and np.all(ep.torque <= 1.5)
    assert np.array_equal(ep.torque, ep.commanded)  # it never needed to saturate


def test_lqr_holds_a_non_equilibrium_target():
    plant = Plant.from_spec(rng=np.random.default_rng(0))
    ep = run_episode(plant, lqr_for(plant, (0.7, -1.4)), START, 6.0)
    np.testing.assert_allclose(ep.true_state[-1, :2], [0.7, -1.4], atol=1e-3)


def test_unreachable_target_is_refused_with_the_torque_it_needs(nominal):
    lm = LagrangianModel(PhysicalParams.from_model(nominal.model))
    with pytest.raises(ValueError, match=r"unreachable.*needs torques"):
        LQRController(lm, np.array([1.5, 0.0]))


def test_measurements_are_seeded_and_noisy():
    def measurements(seed):
        plant = Plant.from_spec(config=PlantConfig(meas_noise_std=0.01), rng=np.random.default_rng(seed))
        ep = run_episode(plant, ZeroController(), np.zeros(4), 10.0)  # upright at rest stays (numerically) put
        return ep.measurement, ep.true_state

    y1, x1 = measurements(7)
    y2, _ = measurements(7)
    y3, _ = measurements(8)
    assert np.array_equal(y1, y2) and not np.array_equal(y1, y3)
    noise = (y1 - x1[:, :2]).ravel()
    assert abs(noise.std() - 0.01) < 0.0007 and abs(noise.mean()) < 0.001  # 4 sigma for 2002 samples


def test_torques_are_saturated():
    plant = Plant.from_spec(PlantSpec("nominal", ("actuator/elbow/ctrlrange=-1 0.5",)))
    plant.reset(np.zeros(4))
    assert np.allclose(plant.step(np.array([10.0, 10.0])), [1.5, 0.5])
    assert np.allclose(plant.step(np.array([-10.0, -10.0])), [-1.5, -1.0])


def test_zero_order_hold_matches_analytic_rk45():
    plant = Plant.from_spec(config=PlantConfig(meas_noise_std=0.0))
    rng = np.random.default_rng(3)
    ctrl = RandomTorque(plant.params.torque_min, plant.params.torque_max, rng)
    ep = run_episode(plant, ctrl, np.array([1.0, 0.5, 0.0, 0.0]), 1.0)
    ref = LagrangianModel(plant.params).simulate_rk45(ep.true_state[0], ep.torque)
    assert np.abs(ep.true_state - ref).max() < 1e-5
    assert len(np.unique(ep.torque[:, 0])) > 1  # torques really were piecewise constant, not constant


def test_switch_changes_the_running_plant():
    rng = np.random.default_rng(0)
    plant = Plant.from_spec(rng=rng)
    ep = run_episode(plant, ZeroController(), np.array([1.0, 0.0, 0.0, 0.0]), 2.0, switches=[Switch(1.0, PlantSpec("changed"))])
    assert plant.params == PhysicalParams.from_model(build(PlantSpec("changed")).model)
    assert ep.events and "changed" in ep.events[0][1]
    # after the switch, the trajectory is the changed plant's from the state at t = 1 s
    ref = LagrangianModel(plant.params).simulate_rk45(ep.true_state[100], ep.torque[100:])
    assert np.abs(ep.true_state[100:] - ref).max() < 1e-5
    before = LagrangianModel(PhysicalParams.from_model(build().model)).simulate_rk45(ep.true_state[100], ep.torque[100:])
    assert np.abs(ep.true_state[100:] - before).max() > 1e-3  # and it is not the nominal plant's


def test_a_switch_reproduces_the_compiled_model_or_is_refused():
    """After a switch the running model's dynamics fields equal those of the model compiled from the
    new spec; an override a switch cannot carry (joint stiffness, the timestep) is refused before
    anything changes, instead of being dropped."""
    fine = ("body/link2/pos=0 0 0.6", "joint/elbow/armature=0.001", "actuator/elbow/gear=2", "geom/link1_geom/size=0.03")
    for spec in (PlantSpec("changed"), PlantSpec("heavy"), PlantSpec(sets=fine)):
        plant = Plant.from_spec()
        plant.reset(START)
        plant.switch(spec)
        new = build(spec).model
        for name in dir(new):
            if name.startswith(("body_", "jnt_", "dof_", "actuator_")) and isinstance(getattr(new, name), np.ndarray):
                np.testing.assert_array_equal(getattr(plant.model, name), getattr(new, name), err_msg=name)
        np.testing.assert_array_equal(plant.state, START)  # the state is kept
    plant = Plant.from_spec()
    before = plant.model.jnt_stiffness.copy(), plant.model.opt.timestep
    refused = (
        (("joint/shoulder/stiffness=5",), "jnt_stiffness"),
        (("joint/elbow/springref=0.5",), "qpos_spring"),
        (("option/timestep=0.002",), "option timestep"),
        (("option/actuatorgroupdisable=0",), "option disableactuator"),
        (("option/tolerance=1e-3",), "option tolerance"),
    )
    for sets, field in refused:
        with pytest.raises(ConfigError, match=f"{field} cannot change in a running simulation"):
            plant.switch(PlantSpec(sets=sets))
    assert np.array_equal(plant.model.jnt_stiffness, before[0]) and plant.model.opt.timestep == before[1]


def test_divergence_ends_the_episode_with_a_status():
    plant = Plant.from_spec(config=PlantConfig(max_speed=2.0))
    ep = run_episode(plant, ZeroController(), np.array([0.5, 0.0, 0.0, 0.0]), 10.0)
    assert ep.status == DIVERGED and ep.time[-1] < 10.0
    assert np.all(np.isfinite(ep.true_state)) and "diverged" in ep.events[-1][1]
    with pytest.raises(RuntimeError):
        plant.step(np.zeros(2))


def test_nan_torque_never_reaches_mujoco():
    plant = Plant.from_spec()
    plant.reset(START)
    applied = plant.step(np.array([np.nan, 1.0]))
    assert np.all(np.isfinite(applied)) and np.all(np.isfinite(plant.state))


@pytest.mark.parametrize(("substeps", "tol"), [(10, 1e-12), (5, 1e-6), (2, 5e-5), (1, 1e-3)])
def test_batched_dynamics_agree(nominal, substeps, tol):
    rng = np.random.default_rng(1)
    x = torch.tensor(np.concatenate([rng.uniform(-np.pi, np.pi, (64, 2)), rng.uniform(-3, 3, (64, 2))], 1))
    u = torch.tensor(rng.uniform(-1.5, 1.5, (64, 2)))
    mj = MujocoDynamics(nominal)
    an = AnalyticDynamics(LagrangianModel(PhysicalParams.from_model(nominal.model)), substeps=substeps)
    assert isinstance(mj, Dynamics) and isinstance(an, Dynamics)
    assert (an.step(x, u) - mj.step(x, u)).abs().max().item() < tol


def test_mujoco_dynamics_equals_the_plant(nominal):
    plant = Plant(nominal, PlantConfig(meas_noise_std=0.0))
    x0 = np.array([0.3, -0.2, 0.5, -1.0])
    plant.reset(x0)
    plant.step(np.array([0.4, -0.2]))
    batched = MujocoDynamics(nominal).step(torch.tensor(x0)[None], torch.tensor([[0.4, -0.2]]))
    np.testing.assert_allclose(batched[0].numpy(), plant.state, atol=1e-14)


@pytest.mark.parametrize("mechanism", shipped_mechanisms())
def test_skipped_stages_change_no_number(mechanism):
    """The plant and the design model run without collision detection (no geoms can touch) and, but on the cart
    (its track's limit), without the constraint stage (`tnctl.sim.stages`); every step equals MuJoCo's whole
    pipeline to the bit, from random states and from the cart running into its end stop."""
    contact, constraint = mujoco.mjtDisableBit.mjDSBL_CONTACT, mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    pm = build(PlantSpec(mechanism=mechanism))
    assert not int(pm.model.opt.disableflags) & SKIPPABLE  # the file's own model runs every stage
    fast = MujocoDynamics(pm)
    limited = bool(pm.model.jnt_limited.any())
    assert int(fast.model.opt.disableflags) & SKIPPABLE == (contact if limited else contact | constraint)
    full = MujocoDynamics(pm)
    full.model.opt.disableflags &= ~SKIPPABLE
    mech, rng = pm.mechanism, np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1.0, 1.0, (16, mech.n)), rng.uniform(-3.0, 3.0, (16, mech.n))], axis=1)
    u = rng.uniform(mech.torque_min, mech.torque_max, (16, mech.m))
    if limited:  # rows running into the end stops within the period: the limit's constraint acts
        j = int(np.flatnonzero(pm.model.jnt_limited)[0])
        lo, hi = pm.model.jnt_range[j]
        x[:4, j], x[:4, mech.n + j] = hi - 0.005, 2.0
        x[4:8, j], x[4:8, mech.n + j] = lo + 0.005, -2.0
    xt, ut = torch.tensor(x), torch.tensor(u)
    assert torch.equal(fast.step(xt, ut), full.step(xt, ut))
    if limited:  # and without the constraint stage the cart would pass its stop: the test sees a wrong skip
        full.model.opt.disableflags |= constraint
        assert not torch.equal(fast.step(xt, ut), full.step(xt, ut))
    quick, whole = Plant(build(PlantSpec(mechanism=mechanism)), PlantConfig(meas_noise_std=0.0)), Plant(pm, PlantConfig(meas_noise_std=0.0))
    whole.model.opt.disableflags &= ~SKIPPABLE
    assert int(quick.model.opt.disableflags) & SKIPPABLE == int(fast.model.opt.disableflags) & SKIPPABLE
    for row, torque in zip(x[:8], u[:8], strict=True):
        quick.reset(row)
        whole.reset(row)
        quick.step(torque)
        whole.step(torque)
        assert np.array_equal(quick.state, whole.state)


def test_which_stages_a_model_skips():
    contact, constraint = mujoco.mjtDisableBit.mjDSBL_CONTACT, mujoco.mjtDisableBit.mjDSBL_CONSTRAINT

    def stages(body: str, option: str = "") -> int:
        return unused_stages(mujoco.MjModel.from_xml_string(f"<mujoco>{option}<worldbody>{body}</worldbody></mujoco>"))

    one = '<body><joint type="hinge"/><geom size="0.1"/></body>'
    two = '<body><joint type="hinge"/><geom size="0.1"/><body pos="0 0 1"><joint type="hinge"/><geom size="0.1"/></body></body>'
    off = '<option><flag contact="disable"/></option>'
    assert stages(one) == contact | constraint  # a geom never touches itself
    assert stages(two) == 0  # two default geoms pass the type filter (a body and its parent too: conservative)
    assert stages(two, off) == contact | constraint  # the file turned contacts off itself
    assert stages(two.replace('type="hinge"/>', 'type="hinge" range="-1 1" limited="true"/>', 1), off) == contact
    assert stages(two.replace('type="hinge"/>', 'type="hinge" frictionloss="0.1"/>', 1), off) == contact


def test_a_switch_that_adds_friction_loss_runs_the_constraint_stage_again():
    plant = Plant.from_spec()
    assert plant.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    plant.reset(START)
    plant.switch(PlantSpec(sets=("joint/elbow/frictionloss=0.05",)))
    assert not plant.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT  # friction loss is a constraint
    assert plant.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    plant.switch(PlantSpec())
    assert plant.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT


def test_dm_env_environment_matches_the_plant():
    x0 = np.array([0.2, -0.1, 0.0, 0.0])
    env = make_env(x0=x0, duration=0.5, meas_noise_std=0.0)
    ts = env.reset()
    assert set(ts.observation) == {"position", "true_state"}
    np.testing.assert_allclose(ts.observation["position"], x0[:2])
    spec = env.action_spec()
    np.testing.assert_allclose(spec.minimum, [-1.5, -1.5])
    plant = Plant.from_spec(config=PlantConfig(meas_noise_std=0.0))
    plant.reset(x0)
    steps = 0
    while not ts.last():
        ts = env.step(np.array([0.3, 5.0]))  # the 5 N m is clipped to the limit by the task
        plant.step(np.array([0.3, 5.0]))
        steps += 1
    assert steps == 50
    np.testing.assert_allclose(ts.observation["true_state"], plant.state, atol=1e-12)


def test_actuation_delay_shifts_the_torque_by_whole_physics_steps():
    """A 30 ms delay equals applying each torque three control periods later; 5 ms splits a period."""
    rng = np.random.default_rng(4)
    torques = rng.uniform(-1, 1, (40, 2))
    x0 = np.array([0.3, -0.2, 0.0, 0.0])

    def run(delay, us):
        plant = Plant.from_spec(config=PlantConfig(meas_noise_std=0.0, delay=delay))
        plant.reset(x0)
        for u in us:
            plant.step(u)
        return plant.state

    shifted = np.concatenate([np.zeros((3, 2)), torques[:-3]])
    np.testing.assert_allclose(run(0.03, torques), run(0.0, shifted), atol=1e-12)
    half = run(0.005, torques)  # half a period: differs from both neighbours
    assert np.abs(half - run(0.0, torques)).max() > 1e-6 and np.abs(half - run(0.01, torques)).max() > 1e-6
    with pytest.raises(ValueError, match="whole number"):
        Plant.from_spec(config=PlantConfig(delay=0.0005))

"""The analytic Lagrangian model against MuJoCo (independent truth both ways)."""

import mujoco
import numpy as np
import pytest

from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.params import PhysicalParams

SPECS = [
    PlantSpec("nominal"),
    PlantSpec("changed"),
    # an asymmetric plant touching every parameter the analytic model reads
    PlantSpec(
        "nominal",
        (
            "body/link1/com=0.2",
            "body/link2/mass=0.35",
            "body/link2/inertia=0.007",
            "body/link2/pos=0 0 0.6",
            "joint/elbow/damping=0.05",
            "joint/shoulder/armature=0.002",
            "joint/elbow/armature=0.001",
        ),
    ),
]


def random_inputs(rng, n):
    x = np.concatenate([rng.uniform(-np.pi, np.pi, (n, 2)), rng.uniform(-15, 15, (n, 2))], axis=1)
    u = rng.uniform(-1.5, 1.5, (n, 2))
    return x, u


@pytest.mark.parametrize("spec", SPECS, ids=["nominal", "changed", "asymmetric"])
def test_accelerations_match_mujoco(spec, rng):
    plant = build(spec)
    model, data = plant.model, mujoco.MjData(plant.model)
    lm = LagrangianModel(PhysicalParams.from_model(model))
    x, u = random_inputs(rng, 1000)
    qacc = np.empty((1000, 2))
    for i in range(1000):
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[i, :2], x[i, 2:], u[i]
        mujoco.mj_forward(model, data)
        qacc[i] = data.qacc
    ours = lm.accelerations(x, u)
    rel = np.abs(ours - qacc) / np.maximum(np.abs(qacc), 1e-3)
    assert rel.max() < 1e-9


@pytest.mark.parametrize("spec", SPECS, ids=["nominal", "changed", "asymmetric"])
def test_the_analytic_period_follows_mujocos_step_over_a_free_fall(spec, rng):
    """The analytic model's control period (10 RK4 substeps, torch) against MuJoCo's own (its RK4 at 1 ms) over 1 s
    of falls from 8 random states under random constant torques: the same trajectory to 1e-9 rad."""
    import torch

    from tnctl.sim.dynamics import AnalyticDynamics, MujocoDynamics

    plant = build(spec)
    ours, theirs = AnalyticDynamics(LagrangianModel(PhysicalParams.from_model(plant.model))), MujocoDynamics(plant)
    x, u = (torch.as_tensor(a) for a in random_inputs(rng, 8))
    x[:, 2:] /= 5  # a fall, not a spin: within the speeds the plant sees
    a, b = x.clone(), x.clone()
    for _ in range(100):
        a, b = ours.step(a, u), theirs.step(b, u)
    assert torch.isfinite(b).all() and (a - b).abs().max() < 1e-9


def test_energy_conserved_without_damping_and_torque(rng):
    plant = build(PlantSpec("nominal", ("joint/shoulder/damping=0", "joint/elbow/damping=0")))
    model, data = plant.model, mujoco.MjData(plant.model)
    lm = LagrangianModel(PhysicalParams.from_model(model))
    data.qpos[:] = rng.uniform(-np.pi, np.pi, 2)
    data.qvel[:] = rng.uniform(-2, 2, 2)
    e0 = lm.energy(np.concatenate([data.qpos, data.qvel]))
    energies, speeds = [], []
    for _ in range(10_000):  # 10 s at 1 ms
        mujoco.mj_step(model, data)
        energies.append(lm.energy(np.concatenate([data.qpos, data.qvel])))
        speeds.append(np.abs(data.qvel).max())
    drift = np.max(np.abs(np.array(energies) - e0)) / abs(e0)
    assert drift < 1e-6
    assert max(speeds) > 3.0  # the motion was not trivial: energy moved between kinetic and potential


def test_damping_dissipates(rng):
    plant = build()
    model, data = plant.model, mujoco.MjData(plant.model)
    lm = LagrangianModel(PhysicalParams.from_model(model))
    data.qpos[:] = [2.0, -1.0]
    e0 = lm.energy(np.concatenate([data.qpos, data.qvel]))
    for _ in range(3000):
        mujoco.mj_step(model, data)
    assert lm.energy(np.concatenate([data.qpos, data.qvel])) < 0.9 * e0


@pytest.mark.parametrize("spec", SPECS[:2], ids=["nominal", "changed"])
def test_rk45_trajectory_matches_mujoco(spec, rng):
    plant = build(spec)
    model, data = plant.model, mujoco.MjData(plant.model)
    lm = LagrangianModel(PhysicalParams.from_model(model))
    for _ in range(3):
        x0 = np.concatenate([rng.uniform(-np.pi, np.pi, 2), rng.uniform(-1, 1, 2)])
        u = rng.uniform(-1.5, 1.5, (100, 2))  # 1 s of zero-order-hold torques
        ref = lm.simulate_rk45(x0, u)
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:] = x0[:2], x0[2:]
        traj = [x0]
        for uk in u:
            data.ctrl[:] = uk
            for _ in range(10):
                mujoco.mj_step(model, data)
            traj.append(np.concatenate([data.qpos, data.qvel]))
        assert np.abs(np.array(traj)[:, :2] - ref[:, :2]).max() < 1e-5


def test_linearisation_matches_finite_differences(nominal, rng):
    lm = LagrangianModel(PhysicalParams.from_model(nominal.model))
    x, u = random_inputs(rng, 1)
    x, u = x[0], u[0]
    a, b = lm.linearize(x, u)
    h = 1e-6
    a_fd = np.stack([(lm.xdot(x + h * e, u) - lm.xdot(x - h * e, u)) / (2 * h) for e in np.eye(4)], axis=1)
    b_fd = np.stack([(lm.xdot(x, u + h * e) - lm.xdot(x, u - h * e)) / (2 * h) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(a, a_fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b, b_fd, rtol=1e-6, atol=1e-6)


def test_holding_torque_is_an_equilibrium(nominal):
    lm = LagrangianModel(PhysicalParams.from_model(nominal.model))
    theta = np.array([0.7, -1.4])
    u = lm.holding_torque(theta)
    np.testing.assert_allclose(lm.accelerations(np.array([0.7, -1.4, 0, 0]), u), 0, atol=1e-12)
    # gravity pulls link 1 further towards +theta1, so holding it needs a negative shoulder torque
    assert u[0] < 0

"""The shipped acrobot and pendubot are DFKI's double pendulum, design C.1, model 1.0, to the last digits.

The truth here is DFKI's own equations of motion (the underactuated-lab double pendulum's "standard"
form, with inertias about the joints and angles from hanging down), written out below with the numbers
their `model_parameters.yml` publishes, independent of the MJCF files and of MuJoCo. The files write the
inertias about the centres of mass (`I - m r^2`); a rounded conversion (the acrobot's first file had
link 1's inertia 1.5e-3 relative off) moves the accelerations by up to 7e-4 relative, far above the
1e-9 asked here.
"""

import mujoco
import numpy as np
import pytest

from tnctl.sim.model import PlantSpec, build

# DFKI underactuated-lab double pendulum, design C.1, model 1.0 (model_parameters.yml), as published.
M1, M2 = 0.5234602302310271, 0.6255677234174437  # kg
L1 = 0.2  # m (link 1's length: where link 2 hangs)
R1, R2 = 0.2, 0.25569305436052964  # m, centres of mass from the joints
I1, I2 = 0.031887199591513114, 0.05086984812807257  # kg m^2, about the joints
B1, B2 = 0.001, 0.001  # N m s/rad, viscous damping
G = 9.81
# Coulomb friction (cf1 0.16, cf2 0.12 N m) and motor inertia (Ir 6.3e-5) are left out, as the files say.


def dfki_acceleration(q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """DFKI's forward dynamics `M(q) qdd = tau - C(q, qd) qd + G(q) - b qd`, angles from hanging down."""
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    h = M2 * L1 * R2
    mass = np.array([[I1 + I2 + M2 * L1**2 + 2 * h * c2, I2 + h * c2], [I2 + h * c2, I2]])
    coriolis = np.array([[-2 * h * s2 * qd[1], -h * s2 * qd[1]], [h * s2 * qd[0], 0.0]])
    gravity = np.array(
        [-M1 * G * R1 * np.sin(q[0]) - M2 * G * (L1 * np.sin(q[0]) + R2 * np.sin(q[0] + q[1])), -M2 * G * R2 * np.sin(q[0] + q[1])]
    )
    friction = np.array([B1 * qd[0], B2 * qd[1]])
    return np.linalg.solve(mass, tau - coriolis @ qd + gravity - friction)


@pytest.mark.parametrize(("mechanism", "actuated"), [("acrobot", 1), ("pendubot", 0)])
def test_mujoco_accelerations_equal_dfki_equations_of_motion(mechanism, actuated):
    plant = build(PlantSpec(mechanism=mechanism))
    model = plant.model
    data = mujoco.MjData(model)
    assert plant.mechanism.actuators[0].joint_index == actuated and plant.mechanism.m == 1
    assert plant.mechanism.actuators[0].torque_max == 6.0  # DFKI's leaderboards' limit on the one motor
    rng = np.random.default_rng(2912)
    worst = 0.0
    for _ in range(500):
        theta = rng.uniform(-np.pi, np.pi, 2)
        omega = rng.uniform(-8.0, 8.0, 2)
        u = rng.uniform(-6.0, 6.0)
        data.qpos[:], data.qvel[:], data.ctrl[:] = theta, omega, u
        mujoco.mj_forward(model, data)
        tau = np.zeros(2)
        tau[actuated] = u
        # tnctl's angles are from upright about +y; DFKI's from hanging down. q_dfki = theta + (pi, 0) with the
        # same velocities and torques: DFKI's equations are odd in (q, qd, tau), so the mirror image of the
        # plane (which of the two senses of rotation is positive) does not matter.
        expected = dfki_acceleration(theta + np.array([np.pi, 0.0]), omega, tau)
        err = np.max(np.abs(data.qacc - expected)) / np.max(np.abs(expected))
        worst = max(worst, err)
    assert worst < 1e-9, worst


def test_the_inertias_about_the_centres_of_mass_are_dfkis_converted():
    """The file's numbers themselves: `I_com = I_joint - m r^2` of the published values, and the masses and
    centres of mass as published (MuJoCo's compiled fields, so also what `params show` reports)."""
    for mechanism in ("acrobot", "pendubot"):
        model = build(PlantSpec(mechanism=mechanism)).model
        link1, link2 = model.body("link1").id, model.body("link2").id
        np.testing.assert_allclose(model.body_mass[[link1, link2]], [M1, M2], rtol=1e-15)
        np.testing.assert_allclose(model.body_ipos[[link1, link2], 2], [R1, R2], rtol=1e-15)
        np.testing.assert_allclose(model.body_inertia[[link1, link2], 1], [I1 - M1 * R1**2, I2 - M2 * R2**2], rtol=1e-14)

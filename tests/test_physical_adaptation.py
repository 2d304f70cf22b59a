"""Adapting a rigid-body model's physical parameters online (the jUKF on a `RigidModel`) and scaling them on the plant.

Truth is independent of the code under test: MuJoCo's compiled parameters of a plant whose file was changed by the
same factor, filterpy's UKF on the augmented system, and the simulated plant's own mass for what adaptation finds.
"""

import numpy as np
import pytest
import torch
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from tnctl.estimation.config import EstimatorConfig, per_joint
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.physical import PhysicalAdaptiveUKF, PhysicalParameters
from tnctl.models.rigid import RigidConfig, RigidModel
from tnctl.models.rigid_terms import file_parameters
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.plant import Plant, PlantConfig
from tnctl.sim.scaling import nominal, quantities, scaled_set


def file_model(mechanism: str = "acrobot", sets: tuple[str, ...] = ()) -> RigidModel:
    """The rigid-body model with a plant's own parameters (MuJoCo's compiled ones)."""
    plant = build(PlantSpec(mechanism=mechanism, sets=sets))
    return RigidModel(RigidConfig.for_model(plant.model, plant.mechanism), file_parameters(plant.model))


@pytest.mark.parametrize(
    ("token", "key", "factor"),
    [
        ("mass:link2", "body/link2/mass", 1.3),
        ("com:link1", "body/link1/com", 0.8),
        ("inertia:link2", "body/link2/inertia", 1.25),
        ("damping:shoulder", "joint/shoulder/damping", 7.0),
    ],
)
def test_a_factor_on_a_quantity_is_the_plant_with_that_quantity_scaled(token, key, factor):
    """The parameters at log-factor p equal MuJoCo's for the file with that quantity times exp(p) (`tnctl.sim.scaling`)."""
    model = file_model()
    params = PhysicalParameters(model, token)
    ours = params.phi(torch.tensor([[np.log(factor)]], dtype=torch.float64))[0].numpy()
    plant = build(PlantSpec(mechanism="acrobot"))
    truth = file_parameters(build(PlantSpec(mechanism="acrobot", sets=(scaled_set(plant, key, factor),))).model)
    np.testing.assert_allclose(ours, truth, rtol=1e-12, atol=1e-15)
    assert not np.allclose(ours, model.phi.numpy())  # the factor did change something
    np.testing.assert_allclose(params.phi(torch.zeros(1, 1, dtype=torch.float64))[0].numpy(), model.phi.numpy(), rtol=1e-13)


def test_scaled_sets_and_the_quantities_of_a_file():
    plant = build(PlantSpec(mechanism="acrobot"))
    assert scaled_set(plant, "body/link2/mass", 2.0) == f"body/link2/mass={2 * plant.model.body_mass[2]:.17g}"
    np.testing.assert_array_equal(nominal(plant, "body/link1/com"), plant.model.body_ipos[1])
    found = dict(quantities(plant))
    # The acrobot's file: both joints damped, no armature, no friction loss.
    assert [k for k, v in found.items() if not v] == [f"joint/{j}/{a}" for j in ("shoulder", "elbow") for a in ("armature", "frictionloss")]
    assert len(found) == 12
    for bad, words in (("body/link3/mass", "no body 'link3'"), ("joint/elbow/stiffness", "no scalable"), ("geom/x/size", "no scalable")):
        with pytest.raises(ConfigError, match=words):
            nominal(plant, bad)


def test_adapt_tokens_refuse_what_the_model_lacks():
    model = file_model()
    for adapt, words in (
        ("mass:link9", "no body 'link9'; its bodies: link1, link2"),
        ("damping:knee", "no joint 'knee'"),
        ("armature:elbow", "is 0"),
        ("bias:elbow", "not a physical quantity"),
    ):
        with pytest.raises(ConfigError, match=words):
            PhysicalParameters(model, adapt)
    assert PhysicalParameters(model, "all").names == (
        "mass:link1", "com:link1", "inertia:link1", "mass:link2", "com:link2", "inertia:link2", "damping:shoulder", "damping:elbow",
    )  # fmt: skip
    assert PhysicalParameters(model, "mass").names == ("mass:link1", "mass:link2")
    with pytest.raises(ConfigError, match="cannot parse"):
        EstimatorConfig(adapt="mass:link2,spring:elbow")


def random_run(model: RigidModel, steps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Torques and noisy angles of the model itself from near hanging (where the acrobot is stable)."""
    x = torch.tensor([[np.pi - 0.3, np.pi + 0.2, 0.0, 0.0]], dtype=torch.float64)
    us = rng.uniform(-2, 2, (steps, 1))
    ys = []
    for k in range(steps):
        x = model.step(x, torch.tensor(us[k : k + 1]))
        ys.append(x[0, :2].numpy() + rng.normal(0, 1e-3, 2))
    return us, np.array(ys)


def test_the_physical_jukf_equals_filterpy_on_the_augmented_state():
    model = file_model()
    cfg = EstimatorConfig(wrap_angles=False, adapt="mass:link2,damping:shoulder", phys_Q=1e-6, phys_P0=0.04, R=per_joint(1e-6))
    ours = make_estimator("jukf", model, cfg)
    assert isinstance(ours, PhysicalAdaptiveUKF) and ours.n == 6
    ours.reset(torch.tensor([np.pi - 0.3, np.pi + 0.2, 0.0, 0.0]))
    params = ours.params

    def fx(z, dt, u):
        phi = params.phi(torch.tensor(z[4:])[None])
        x = model.step_with_params(torch.tensor(z[:4])[None], torch.tensor(u)[None], phi)[0].numpy()
        return np.concatenate([x, z[4:]])

    ref = UnscentedKalmanFilter(dim_x=6, dim_z=2, dt=0.01, hx=lambda z: z[:2], fx=fx, points=MerweScaledSigmaPoints(6, 1.0, 2.0, 0.0))
    ref.x, ref.P, ref.Q, ref.R = ours.x.numpy().copy(), ours.P.numpy().copy(), ours.Q.numpy().copy(), ours.R.numpy().copy()
    us, ys = random_run(file_model(sets=("body/link2/mass=0.75",)), 60, np.random.default_rng(3))
    for u, y in zip(us, ys, strict=True):
        ours.step(torch.tensor(u), torch.tensor(y))
        ref.predict(u=u)
        ref.update(y)
    np.testing.assert_allclose(ours.x.numpy(), ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.P.numpy(), ref.P, rtol=0, atol=1e-9)
    assert abs(float(ours.x[4])) > 1e-3  # the mass moved


def test_adaptation_finds_a_changed_mass_from_the_plants_measurements():
    """MuJoCo's acrobot with link 2 20 % heavier, driven by random torques near hanging: the jUKF on the nominal
    model's physics finds the new mass to 2 %."""
    nominal_model = file_model()
    true_mass = 1.2 * float(nominal_model.phi[10])
    plant = Plant.from_spec(
        PlantSpec(mechanism="acrobot", sets=(f"body/link2/mass={true_mass!r}",)),
        PlantConfig(meas_noise_std=1e-4, torque_noise_std=0.0, delay=0.0),
        np.random.default_rng(0),
    )
    est = make_estimator("jukf", nominal_model, EstimatorConfig(adapt="mass:link2", R=per_joint(1e-8), phys_Q=0.0))
    x0 = np.array([np.pi - 0.3, np.pi + 0.2, 0.0, 0.0])
    plant.reset(x0)
    est.reset(torch.tensor(x0))
    rng = np.random.default_rng(1)
    for _ in range(400):
        u = rng.uniform(-2, 2, 1)
        applied = plant.step(u)
        est.step(torch.tensor(applied), torch.tensor(plant.measure()))
    found = est.physical()["mass:link2"]
    assert abs(found / true_mass - 1) < 0.02, (found, true_mass)
    assert abs(float(nominal_model.phi[10]) / true_mass - 1) > 0.15  # it started 1/6 off

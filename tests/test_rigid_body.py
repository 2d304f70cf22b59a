"""MuJoCo against an independent rigid-body model (Pinocchio) of the same MJCF: `tnctl params check`."""

import mujoco
import numpy as np
import pinocchio
import pytest
from conftest import one_line_error, run_cli

from tnctl.sim.model import PlantSpec, build
from tnctl.sim.rigid_body import cross_check, pinocchio_model


@pytest.mark.parametrize(
    "spec",
    [
        PlantSpec(),
        PlantSpec(params="changed"),
        PlantSpec(params="heavy"),
        PlantSpec(sets=("joint/elbow/armature=0.01", "joint/shoulder/stiffness=2", "option/gravity=0 0 -3", "actuator/elbow/gear=2")),
    ],
)
def test_mujoco_and_pinocchio_agree_to_round_off(spec):
    c = cross_check(build(spec), samples=300, seed=1)
    assert c.worst_relative < 1e-9 and c.samples == 300, c


def test_the_comparison_sees_a_different_plant():
    # Pinocchio's model of the heavy plant against MuJoCo's nominal one: the check must not pass.
    nominal, heavy = build(), build(PlantSpec(params="heavy"))
    m, d = nominal.model, mujoco.MjData(nominal.model)
    pm = pinocchio_model(heavy)
    d.qpos[:], d.qvel[:] = [0.3, -0.2], [1.0, -0.5]
    mujoco.mj_forward(m, d)
    qdd = pinocchio.aba(pm, pm.createData(), d.qpos.copy(), d.qvel.copy(), d.qfrc_actuator - m.dof_damping * d.qvel)
    assert np.max(np.abs(qdd - d.qacc)) > 0.1


def test_params_check_prints_the_worst_error_and_refuses_what_it_cannot_model(capsys):
    code, out, _ = run_cli(["params", "check", "--params", "changed", "--samples", 100], capsys)
    assert code == 0 and out.startswith("ok: ") and "worst relative error" in out
    one_line_error(*run_cli(["params", "check", "--set", "joint/elbow/frictionloss=0.1"], capsys)[::2], "friction loss")
    one_line_error(*run_cli(["params", "check", "--samples", "0"], capsys)[::2], "--samples must be from 1")

"""Parameter sets and --set: each changes exactly what it names; export round-trips; bad input is one line."""

import json

import mujoco
import numpy as np
import pytest
from conftest import run_cli

from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.params import PhysicalParams

FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_pos", "dof_damping", "dof_armature", "actuator_ctrlrange", "site_pos")


def diff_fields(a: mujoco.MjModel, b: mujoco.MjModel) -> set[tuple[str, int]]:
    """(field, row) pairs where two compiled models differ."""
    out = set()
    for f in FIELDS:
        fa, fb = np.atleast_2d(getattr(a, f).T).T, np.atleast_2d(getattr(b, f).T).T
        for row in np.nonzero(np.any(~np.isclose(fa, fb, rtol=0, atol=0), axis=tuple(range(1, fa.ndim))))[0]:
            out.add((f, int(row)))
    return out


def ids(model, kind, *names):
    return [mujoco.mj_name2id(model, kind, n) for n in names]


def test_nominal_set_equals_base():
    assert diff_fields(build(PlantSpec("")).model, build(PlantSpec("nominal")).model) == set()


def test_changed_set_changes_exactly_what_it_names(nominal):
    changed = build(PlantSpec("changed")).model
    (link2,) = ids(changed, mujoco.mjtObj.mjOBJ_BODY, "link2")
    (shoulder,) = ids(changed, mujoco.mjtObj.mjOBJ_JOINT, "shoulder")
    assert diff_fields(nominal.model, changed) == {("body_mass", link2), ("body_inertia", link2), ("dof_damping", shoulder)}
    p = PhysicalParams.from_model(changed)
    assert p.link1.damping == pytest.approx(0.01)
    assert p.link2.mass == pytest.approx(0.3)
    assert p.link2.inertia == pytest.approx(0.0041667 * 1.5, rel=1e-4)  # scaled with the mass


@pytest.mark.parametrize(
    ("setting", "field", "element", "kind"),
    [
        ("joint/shoulder/damping=0.01", "dof_damping", "shoulder", mujoco.mjtObj.mjOBJ_JOINT),
        ("joint/elbow/armature=0.001", "dof_armature", "elbow", mujoco.mjtObj.mjOBJ_JOINT),
        ("body/link2/mass=0.3", "body_mass", "link2", mujoco.mjtObj.mjOBJ_BODY),
        ("body/link1/com=0.2", "body_ipos", "link1", mujoco.mjtObj.mjOBJ_BODY),
        ("body/link1/inertia=0.005", "body_inertia", "link1", mujoco.mjtObj.mjOBJ_BODY),
        ("body/link2/pos=0 0 0.55", "body_pos", "link2", mujoco.mjtObj.mjOBJ_BODY),
        ("actuator/elbow/ctrlrange=-1 1", "actuator_ctrlrange", "elbow", mujoco.mjtObj.mjOBJ_ACTUATOR),
    ],
)
def test_single_set_changes_one_attribute(nominal, setting, field, element, kind):
    new = build(PlantSpec("nominal", (setting,))).model
    (idx,) = ids(new, kind, element)
    assert diff_fields(nominal.model, new) == {(field, idx)}


def test_overrides_compose_in_order():
    p = PhysicalParams.from_model(build(PlantSpec("changed", ("joint/shoulder/damping=0.05", "joint/shoulder/damping=0.07"))).model)
    assert p.link1.damping == pytest.approx(0.07)  # the last --set wins over the earlier one and the file
    assert p.link2.mass == pytest.approx(0.3)  # the file still applies


def test_a_plant_is_compiled_once_per_file_version_and_each_build_owns_its_model(tmp_path, monkeypatch):
    """`build` keeps each plant's compile: a repeat gets its own copy of the model (changing it changes no other
    build), and an edited file, the mechanism's or the parameter set's, is compiled again."""
    import os
    from pathlib import Path

    from tnctl.sim.overrides import ASSETS

    a, b = build(PlantSpec("changed")), build(PlantSpec("changed", meas_noise=0.01))
    assert a.model is not b.model and b.spec.meas_noise == 0.01 and a.root is b.root
    a.model.body_mass[2] = 9.0
    assert build(PlantSpec("changed")).model.body_mass[2] == pytest.approx(0.3)
    monkeypatch.chdir(tmp_path)
    arm, params = Path("arm.xml"), Path("p.xml")
    arm.write_text((ASSETS / "double_pendulum.xml").read_text())
    params.write_text('<params name="p"><body name="link2" mass="0.25"/></params>')
    spec = PlantSpec("p.xml", mechanism="arm.xml")
    assert build(spec).model.body_mass[2] == pytest.approx(0.25)
    stamp = params.stat().st_mtime_ns
    params.write_text('<params name="p"><body name="link2" mass="0.35"/></params>')
    os.utime(params, ns=(stamp, stamp))  # the same size and modification time (a coarse clock, `cp -p`): still seen
    assert build(spec).model.body_mass[2] == pytest.approx(0.35)  # the parameter set edited
    arm.write_text(arm.read_text().replace('mass="0.2"', 'mass="0.4"', 1))  # link 1's
    assert build(spec).model.body_mass[1] == pytest.approx(0.4)  # the mechanism's file edited
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "arm.xml").write_text(arm.read_text().replace('mass="0.4"', 'mass="0.7"', 1))
    (tmp_path / "other" / "p.xml").write_text(params.read_text())
    monkeypatch.chdir(tmp_path / "other")
    assert build(spec).model.body_mass[1] == pytest.approx(0.7)  # the same names in another folder: other files


def test_a_build_reports_a_bad_set_before_an_unknown_mechanism():
    with pytest.raises(ConfigError, match=r"PlantSpec.sets 'bogus'"):
        build(PlantSpec(sets=("bogus",), mechanism="nosuch"))


def test_params_show_json_reports_overrides(capsys):
    code, out, _ = run_cli(["params", "show", "--params", "changed", "--set", "actuator/elbow/ctrlrange=-1 1", "--json"], capsys)
    d = json.loads(out)
    assert code == 0
    assert d["link1"]["damping"] == pytest.approx(0.01) and d["link2"]["mass"] == pytest.approx(0.3)
    assert d["link2"]["torque_min"] == -1.0 and d["link2"]["torque_max"] == 1.0
    assert d["link1"]["torque_max"] == 1.5 and d["link1"]["mass"] == pytest.approx(0.2)


def test_params_show_table(capsys):
    code, out, _ = run_cli(["params", "show"], capsys)
    assert code == 0 and "mass [kg]" in out and "damping [N m s/rad]" in out and "0.0041667" in out


def test_export_round_trips(tmp_path, capsys):
    path = tmp_path / "merged.xml"
    code, _, _ = run_cli(["params", "export", "--params", "changed", "--set", "body/link1/com=0.2", "-o", path], capsys)
    assert code == 0
    plain = mujoco.MjModel.from_xml_path(str(path))  # loads without dm_control
    merged = build(PlantSpec("changed", ("body/link1/com=0.2",))).model
    assert diff_fields(plain, merged) == set()
    again = build(PlantSpec("", (), mechanism=str(path))).model  # and is itself a valid base model
    assert diff_fields(again, merged) == set()


# -- bad input: one line, exit 2, nothing written ---------------------------------------------------


def expect_one_line_error(capsys, argv, *needles):
    code, out, err = run_cli(argv, capsys)
    assert code == 2, (out, err)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("tnctl: error:"), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def test_malformed_params_file_names_file_and_line(tmp_path, capsys):
    bad = tmp_path / "bad.xml"
    bad.write_text('<params name="x">\n  <joint name="shoulder" damping="0.01">\n</params>\n')
    expect_one_line_error(capsys, ["params", "show", "--params", bad], "bad.xml:3", "malformed XML")


def test_unknown_element_lists_valid_names(tmp_path, capsys):
    bad = tmp_path / "p.xml"
    bad.write_text('<params>\n  <joint name="wrist" damping="0.01"/>\n</params>\n')
    expect_one_line_error(capsys, ["params", "show", "--params", bad], "p.xml:2", "'wrist'", "shoulder, elbow")
    expect_one_line_error(capsys, ["params", "show", "--set", "body/link3/mass=1"], "link3", "link1, link2")
    expect_one_line_error(capsys, ["params", "show", "--set", "tendon/t/stiffness=1"], "valid kinds")


def test_unknown_attribute_lists_valid_attributes(tmp_path, capsys):
    bad = tmp_path / "p.xml"
    bad.write_text('<params>\n  <joint name="shoulder" dampin="0.01"/>\n</params>\n')
    expect_one_line_error(capsys, ["params", "show", "--params", bad], "'dampin'", "damping")
    expect_one_line_error(capsys, ["params", "show", "--set", "body/link2/weight=1"], "'weight'", "mass", "inertia")


@pytest.mark.parametrize(
    ("setting", "needle"),
    [
        ("body/link2/mass=0", "mass must be > 0"),
        ("body/link2/mass=-0.3", "mass must be > 0"),
        ("joint/shoulder/damping=-0.1", "damping must be >= 0"),
        ("body/link1/inertia=-1", "inertia must be >= 0"),
        ("actuator/elbow/ctrlrange=1 -1", "lo < hi"),
        ("joint/shoulder/damping=abc", "not a valid value"),
        ("actuator/elbow/ctrlrange='-1 1'", "); drop the quotes around the value"),  # quoted inside double quotes
        ("body/link2/mass=0.1 0.2", "one number"),
        ("joint/shoulder", "KIND/NAME/ATTR=VALUE"),
        ("joint/shoulder/damping=", "KIND/NAME/ATTR=VALUE"),
    ],
)
def test_non_physical_or_malformed_set_is_refused(capsys, setting, needle):
    expect_one_line_error(capsys, ["params", "show", "--set", setting], needle)


def test_unknown_parameter_set_lists_shipped_ones(capsys):
    expect_one_line_error(capsys, ["params", "show", "--params", "feather"], "'feather'", "changed, heavy, nominal")


def test_export_to_unwritable_path_writes_nothing(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("a file where a folder should be")  # root ignores permissions; this it cannot pass
    expect_one_line_error(capsys, ["params", "export", "-o", blocker / "x.xml"], "cannot create folder")
    assert blocker.read_text() == "a file where a folder should be"
    expect_one_line_error(capsys, ["params", "export", "-o", tmp_path], "is a directory")


def test_failed_export_keeps_existing_file(tmp_path, capsys):
    out = tmp_path / "m.xml"
    out.write_text("keep me")
    expect_one_line_error(capsys, ["params", "export", "--set", "body/link2/mass=-1", "-o", out], "mass")
    assert out.read_text() == "keep me"


def test_config_error_is_a_value_error():
    with pytest.raises(ConfigError):
        build(PlantSpec("nominal", ("joint/elbow/damping=-1",)))

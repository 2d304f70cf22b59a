"""`tnctl params show|export|check`: the effective physical parameters, the merged model as MJCF, and MuJoCo
checked against an independent rigid-body model."""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np

from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import add_plant_args, add_seed_arg, model_spec
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import check_writable, to_jsonable
from tnctl.sim.model import PlantModel, build, export
from tnctl.sim.params import planar_params


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help=COMMANDS["params"])
    psub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = psub.add_parser("show", help="print joints, actuators (torque limits), bodies (mass, CoM, inertia), gravity, timestep")
    add_plant_args(show, noise=False)
    show.add_argument("--json", action="store_true", help="print JSON instead of a table")
    show.set_defaults(func=run_show)
    exp = psub.add_parser("export", help="write the merged model as a standalone MJCF file")
    add_plant_args(exp, noise=False)
    exp.add_argument("-o", "--out", required=True, metavar="FILE.xml", help="output MJCF file")
    exp.set_defaults(func=run_export)
    chk = psub.add_parser("check", help="MuJoCo's accelerations against Pinocchio's at random states; exit 1 above 1e-9 relative")
    add_plant_args(chk, noise=False)
    chk.add_argument("--samples", type=int, default=1000, help="random states, velocities and torques (default 1000)")
    add_seed_arg(chk)
    chk.set_defaults(func=run_check)


#: The largest relative disagreement `params check` accepts (round-off of two float64 implementations).
CHECK_TOLERANCE = 1e-9


def params_dict(plant: PlantModel) -> dict:
    """The JSON form of `params show`: what was asked for and the values MuJoCo compiled.

    Joints, actuators and bodies of any mechanism; on the double pendulum also its per-link
    parameters (`link1`, `link2`: what the analytic model uses).
    """
    m, mech = plant.model, plant.mechanism
    bodies = []
    for b in range(1, m.nbody):
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, m.body_iquat[b])
        r = rot.reshape(3, 3)
        bodies.append(
            {
                "name": mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"#{b}",
                "mass": float(m.body_mass[b]),
                "com": m.body_ipos[b].tolist(),
                "inertia": (r @ np.diag(m.body_inertia[b]) @ r.T).diagonal().tolist(),
            }
        )
    out = {
        "mechanism": mech.name,
        "params": plant.spec.params,
        "sets": list(plant.spec.sets),
        "joints": [
            {
                "name": j.name,
                "type": j.type,
                "unit": j.unit,
                "range": list(j.range) if j.limited else None,
                "damping": j.damping,
                "armature": j.armature,
                "frictionloss": j.frictionloss,
            }
            for j in mech.joints
        ],
        "actuators": [
            {"name": a.name, "joint": a.joint, "gear": a.gear, "torque_min": a.torque_min, "torque_max": a.torque_max, "unit": unit}
            for a, unit in zip(mech.actuators, mech.effort_units, strict=True)
        ],
        "bodies": bodies,
        "gravity_vector": m.opt.gravity.tolist(),
        "timestep": float(m.opt.timestep),
        "integrator": mujoco.mjtIntegrator(m.opt.integrator).name.removeprefix("mjINT_"),
        "control_period": CONTROL_PERIOD,
    }
    planar = planar_params(m)
    if planar is not None:
        out.update(planar.as_dict())
    return out


ROWS = (
    ("mass", "kg"),
    ("length", "m"),
    ("com", "m"),
    ("inertia", "kg m^2"),
    ("damping", "N m s/rad"),
    ("armature", "kg m^2"),
    ("torque_min", "N m"),
    ("torque_max", "N m"),
)


def _vec(v: list[float]) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def format_table(d: dict) -> str:
    head = f"{d['mechanism']}: {d['params'] or '(base model)'}" + (f"  --set {' --set '.join(d['sets'])}" if d["sets"] else "")
    slides = any(j["type"] == "slide" for j in d["joints"])
    # A mechanism of hinges prints the table it always did; with a slide, each row says its own units.
    lines = [
        head,
        f"{'joint':14}{'type':>7}{'range [rad]' if not slides else 'range [rad | m]':>20}{'damping':>11}{'armature':>11}{'friction':>11}"
        + ("  units" if slides else ""),
    ]
    for j in d["joints"]:
        rng = "-" if j["range"] is None else f"{j['range'][0]:.4g}..{j['range'][1]:.4g}"
        units = ("  m; N s/m, kg, N" if j["type"] == "slide" else "  rad; N m s/rad, kg m^2, N m") if slides else ""
        lines.append(f"{j['name']:14}{j['type']:>7}{rng:>20}{j['damping']:>11.5g}{j['armature']:>11.5g}{j['frictionloss']:>11.5g}{units}")
    lines.append(f"{'actuator':14}{'joint':>14}{'gear':>8}{'torque [N m]' if not slides else 'limits [N m | N]':>20}")
    for a in d["actuators"]:
        unit = f" {a['unit']}" if slides else ""
        lines.append(f"{a['name']:14}{a['joint']:>14}{a['gear']:>8.4g}{a['torque_min']:>10.4g}..{a['torque_max']:<8.4g}{unit}")
    lines.append(f"{'body':14}{'mass [kg]':>11}  {'com [m]':<28}{'inertia [kg m^2]'}")
    for b in d["bodies"]:
        lines.append(f"{b['name']:14}{b['mass']:>11.7g}  {_vec(b['com']):<28}{_vec(b['inertia'])}")
    if "link1" in d:  # the double pendulum: what the analytic model uses
        lines.append(f"{'analytic model':24}{'link1':>12}{'link2':>12}")
        for key, unit in ROWS:
            lines.append(f"{key + ' [' + unit + ']':24}{d['link1'][key]:>12.7g}{d['link2'][key]:>12.7g}")
    physics = f"physics timestep {d['timestep']:g} s ({d['integrator']})"
    lines.append(f"gravity {_vec(d['gravity_vector'])} m/s^2, {physics}, control period {d['control_period']:g} s")
    return "\n".join(lines)


def run_show(args: argparse.Namespace) -> int:
    d = params_dict(build(model_spec(args)))
    print(json.dumps(to_jsonable(d), indent=2) if args.json else format_table(d))
    return 0


def run_export(args: argparse.Namespace) -> int:
    check_writable(args.out, "--out", ".xml")
    plant = build(model_spec(args))
    export(plant, args.out)
    print(f"wrote {args.out}")
    return 0


def run_check(args: argparse.Namespace) -> int:
    from tnctl.sim.rigid_body import cross_check

    if not 1 <= args.samples <= 1_000_000:
        raise ConfigError(f"--samples must be from 1 to 1000000, got {args.samples}")
    plant = build(model_spec(args))
    c = cross_check(plant, samples=args.samples, seed=args.seed)
    ok = c.worst_relative <= CHECK_TOLERANCE
    acc = "rad/s^2" if plant.mechanism.all_angular else "rad/s^2 or m/s^2"
    print(
        f"{'ok' if ok else 'MISMATCH'}: MuJoCo's accelerations vs Pinocchio's at {c.samples} random states, velocities and "
        f"torques: worst relative error {c.worst_relative:.3g} (absolute {c.worst_absolute:.3g} {acc}; limit {CHECK_TOLERANCE:g})"
    )
    return 0 if ok else 1

"""`tnctl params show|export`: the effective physical parameters, and the merged model as MJCF."""

from __future__ import annotations

import argparse
import json

import mujoco

from sim.io import check_writable, to_jsonable
from sim.model import PlantModel, build, export
from sim.params import PhysicalParams
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import add_plant_args, model_spec


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help=COMMANDS["params"])
    psub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = psub.add_parser("show", help="print per-link mass, length, CoM, inertia, damping, torque limit")
    add_plant_args(show, noise=False)
    show.add_argument("--json", action="store_true", help="print JSON instead of a table")
    show.set_defaults(func=run_show)
    exp = psub.add_parser("export", help="write the merged model as a standalone MJCF file")
    add_plant_args(exp, noise=False)
    exp.add_argument("-o", "--out", required=True, metavar="FILE.xml", help="output MJCF file")
    exp.set_defaults(func=run_export)


def params_dict(plant: PlantModel) -> dict:
    """The JSON form of `params show`: what was asked for and the values MuJoCo compiled."""
    p = PhysicalParams.from_model(plant.model)
    return {
        "params": plant.spec.params,
        "sets": list(plant.spec.sets),
        **p.as_dict(),
        "integrator": mujoco.mjtIntegrator(plant.model.opt.integrator).name.removeprefix("mjINT_"),
        "control_period": 0.01,
    }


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


def format_table(d: dict) -> str:
    head = f"plant: {d['params'] or '(base model)'}" + (f"  --set {' --set '.join(d['sets'])}" if d["sets"] else "")
    lines = [head, f"{'':24}{'link1':>12}{'link2':>12}"]
    for key, unit in ROWS:
        lines.append(f"{key + ' [' + unit + ']':24}{d['link1'][key]:>12.7g}{d['link2'][key]:>12.7g}")
    physics = f"physics timestep {d['timestep']:g} s ({d['integrator']})"
    lines.append(f"gravity {d['gravity']:g} m/s^2, {physics}, control period {d['control_period']:g} s")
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

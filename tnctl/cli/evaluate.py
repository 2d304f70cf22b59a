"""`tnctl evaluate --model MODELDIR --data DIR --json FILE [--rrd FILE] [--plots DIR]`: the paper's prediction tests."""

from __future__ import annotations

import argparse
from pathlib import Path

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_duration
from tnctl.cli.options import add_model_option, model_option, name_fields
from tnctl.experiments.prediction import PredictionSettings, run_prediction, write_outputs
from tnctl.learning.evaluation import SHIPPED_MODEL_BOUNDS as BOUNDS
from tnctl.learning.evaluation import EvalConfig
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.io import check_writable
from tnctl.viz.prediction import PLOTS

#: What one step of the long free-fall prediction costs per open-loop episode, bytes (generous).
BYTES_PER_STEP = 64 * 200


#: The evaluation's options, one per `PredictionSettings` field (`tnctl.cli.binding`); `--model` comes first in the help.
MODEL = model_option("model folder (any architecture)", "the shipped model of the dataset's mechanism")
OPTIONS = (
    Option("stride", "--stride", "steps between window starts (default {default})", "int"),
    Option("long_seconds", "--long-seconds", "long free-fall prediction, s (default {default})"),
    Option("split", "--split", "validate on what follows the first S seconds instead of the dataset's split", metavar="S"),
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help=COMMANDS["evaluate"])
    defaults = PredictionSettings(data="")
    add_model_option(p, MODEL)
    p.add_argument(
        "--data", required=True, metavar="DIR", help="dataset folder from `tnctl collect` (use a seed the model was not trained on)"
    )
    p.add_argument("--json", required=True, metavar="FILE", help="the metrics as JSON")
    p.add_argument("--rrd", metavar="FILE.rrd", help="recording of measured vs predicted angles")
    p.add_argument("--plots", metavar="DIR", help=f"figures, PNG and PDF: {', '.join(PLOTS)}")
    add_options(p, OPTIONS, defaults)
    p.add_argument(
        "--check", action="store_true", help="exit with 1 if a figure misses its bound (the shipped model's bounds, column 'bound')"
    )
    name_fields(p, field_flags((MODEL, *OPTIONS), PredictionSettings, EvalConfig))
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> PredictionSettings:
    return PredictionSettings(data=args.data, **field_values(args, (MODEL, *OPTIONS)))


def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    settings.eval_config()  # option errors before the size check and any loading
    check_duration(settings.long_seconds, CONTROL_PERIOD, BYTES_PER_STEP, "--long-seconds")
    check_writable(args.json, "--json", ".json")
    if args.rrd:
        check_writable(args.rrd, "--rrd", ".rrd")
    if args.plots:
        from tnctl.viz.figures import figure_paths

        for name in PLOTS:
            for path in figure_paths(Path(args.plots) / name):
                check_writable(path, "--plots")
    run_ = run_prediction(settings)
    write_outputs(run_, json=args.json, rrd=args.rrd, plots=args.plots)
    result = run_.metrics
    print(f"{'metric':26}{'true state':>12}{'measured':>12}{'meas. fit':>12}{'bound':>10}")
    misses = []
    for key in (
        "closed_loop_rmse_5",
        "closed_loop_rmse_50",
        "free_fall_rmse_100",
        "free_fall_final_error",
        "target_rmse_5",
        "target_rmse_50",
    ):
        bound, mark = "", ""
        if key in BOUNDS:
            bound = f"{BOUNDS[key]:.3g}"
            if result[key] is None or result[key] > BOUNDS[key]:
                misses.append(key)
                mark = "  MISS"
        row = f"{_fmt(result[key]):>12}{_fmt(result['measured'][key]):>12}{_fmt(result['measured_fit'][key]):>12}"
        print(f"{key:26}{row}{bound:>10}{mark}")
    print(f"windows: {result['n_windows']}")
    if result["trained_on_this_data"]:
        print("note: the model was trained on this dataset; use a dataset collected with another --seed")
    for path in (args.json, args.rrd):
        if path:
            print(f"wrote {path}")
    if args.plots:
        print(f"wrote {args.plots}/{{{','.join(PLOTS)}}} and a PDF beside each")
    if misses:
        print(f"{len(misses)} of {len(BOUNDS)} bounds missed (true-state column): {', '.join(misses)}")
    return 1 if args.check and misses else 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.4g}"

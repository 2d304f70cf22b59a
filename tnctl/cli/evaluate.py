"""`tnctl evaluate --model MODELDIR --data DIR --json FILE [--rrd FILE] [--plots DIR]`: the paper's prediction tests."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sim.conventions import CONTROL_PERIOD
from sim.io import atomic_write_json, check_writable
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import check_duration, name_fields
from tnctl.learning.data import Dataset
from tnctl.learning.evaluation import EvalConfig, Trace, evaluate, traces
from tnctl.models.checkpoint import DEFAULT_MODEL_DIR, load_any

#: The issue's bounds for the shipped model (rad), printed beside the measured figures.
BOUNDS = {"closed_loop_rmse_5": 0.001, "closed_loop_rmse_50": 0.01, "free_fall_rmse_100": 0.06, "free_fall_final_error": 0.05}
#: The figures of `--plots DIR` (PNG; a PDF beside each, `tnctl.viz.figures.FORMATS`).
PLOTS = ("free_fall.png", "closed_loop.png", "rmse_by_step.png")
#: What one step of the long free-fall prediction costs per open-loop episode, bytes (generous).
BYTES_PER_STEP = 64 * 200


def register(sub: argparse._SubParsersAction) -> None:
    d = EvalConfig()
    p = sub.add_parser("evaluate", help=COMMANDS["evaluate"])
    p.add_argument("--model", default=str(DEFAULT_MODEL_DIR), metavar="MODELDIR", help="model folder (default: the shipped tn_nominal)")
    p.add_argument(
        "--data", required=True, metavar="DIR", help="dataset folder from `tnctl collect` (use a seed the model was not trained on)"
    )
    p.add_argument("--json", required=True, metavar="FILE", help="the metrics as JSON")
    p.add_argument("--rrd", metavar="FILE.rrd", help="recording of measured vs predicted angles")
    p.add_argument("--plots", metavar="DIR", help=f"figures, PNG and PDF: {', '.join(PLOTS)}")
    p.add_argument("--stride", type=int, default=d.stride, help=f"steps between window starts (default {d.stride})")
    p.add_argument("--long-seconds", type=float, default=d.long_seconds, help=f"long free-fall prediction, s (default {d.long_seconds:g})")
    p.add_argument("--split", type=float, metavar="S", help="validate on what follows the first S seconds instead of the dataset's split")
    p.add_argument(
        "--check", action="store_true", help="exit with 1 if a figure misses its bound (the shipped model's bounds, column 'bound')"
    )
    name_fields(p, {"EvalConfig.stride": "--stride", "EvalConfig.long_seconds": "--long-seconds"})
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = EvalConfig(stride=args.stride, long_seconds=args.long_seconds)
    check_duration(cfg.long_seconds, CONTROL_PERIOD, BYTES_PER_STEP, "--long-seconds")
    check_writable(args.json, "--json")
    if args.rrd:
        check_writable(args.rrd, "--rrd", ".rrd")
    if args.plots:
        from tnctl.viz.figures import figure_paths

        for name in PLOTS:
            for path in figure_paths(Path(args.plots) / name):
                check_writable(path, "--plots")
    model, config = load_any(args.model)
    ds = Dataset.load(args.data, n_dof=config["n_dof"])
    if args.split is not None:
        ds = ds.with_split(args.split, "--split")
    result = evaluate(model, ds, cfg)
    trained_on = config.get("data", {}).get("arrays_sha256")
    result = {
        **result,
        "model": {"path": args.model, "arch": config["arch"], "config": config["model_config"], "weights_sha256": config["weights_sha256"]},
        "data": {"path": args.data, "arrays_sha256": ds.hash(), "seed": ds.meta.get("seed"), "split": ds.meta["split"]},
        "config": config["model_config"],
        "trained_on_this_data": trained_on == ds.hash(),
        "bounds": BOUNDS,
    }
    tr = traces(model, ds, cfg)
    atomic_write_json(args.json, result)
    if args.plots:
        write_plots(Path(args.plots), tr, result, dt=ds.dt)
    if args.rrd:
        write_recording(args.rrd, tr, properties=_properties(result, args))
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


#: The equilibrium each trace's angles are wrapped around (and marked at): a free fall comes to rest hanging
#: (theta1 = pi, theta2 = 0), so its theta1 is shown on [0, 2 pi) and does not wrap at every swing through pi.
WRAP_CENTRES = {"free_fall": (np.pi, 0.0), "closed_loop": (0.0, 0.0)}
REST_LABELS = {"free_fall": "hanging (rest)", "closed_loop": "upright"}


def write_plots(folder: Path, tr: list[Trace], result: dict, *, dt: float | None = None) -> list[Path]:
    """Measured, true and predicted angles of each trace (wrapped), and the RMSE against the prediction horizon in s.

    Args:
        dt: the step of the data, s (default: from the traces' times).
    Returns:
        The files written (PNG and PDF of each of `PLOTS`).
    """
    from tnctl.viz.figures import angle_ticks, pyplot, save_figure, wrapped_line

    plt = pyplot()
    out: list[Path] = []
    source = _source_text(result)
    for t in tr:
        centres = WRAP_CENTRES.get(t.name, (0.0,) * t.true.shape[1])
        fig, axes = plt.subplots(t.true.shape[1], 1, figsize=(9, 5.5), sharex=True)
        for j, ax in enumerate(np.atleast_1d(axes)):
            c = centres[j] if j < len(centres) else 0.0
            ax.plot(*wrapped_line(t.time, t.measured[:, j], c), color="0.6", lw=0.8, label="measured")
            ax.plot(*wrapped_line(t.time, t.true[:, j], c), color="C0", lw=1.2, label="true")
            for a, b in t.segments:
                first = a == t.segments[0][0]
                ax.plot(
                    *wrapped_line(t.time[a:b], t.predicted[a:b, j], c), color="C2", lw=1.2, ls="--", label="predicted" if first else None
                )
            ax.axhline(c, color="0.3", ls=":", lw=0.8, label=REST_LABELS.get(t.name) if j == 0 else None, zorder=1)
            if t.name == "free_fall":
                ax.set_ylim(c - np.pi, c + np.pi)
                angle_ticks(ax, c)
            ax.set_ylabel(f"theta{j + 1} (rad, wrapped)")
            ax.grid(alpha=0.3)
        np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=8)
        np.atleast_1d(axes)[-1].set_xlabel("time in episode (s)")
        title = "free fall: one long prediction from the true state" if t.name == "free_fall" else "closed loop (LQR): 50-step predictions"
        fig.suptitle(f"{title} (episode {t.episode})\n{source}", fontsize=10)
        fig.tight_layout()
        out += save_figure(fig, folder / f"{t.name}.png")
    step = dt if dt is not None else next((float(t.time[1] - t.time[0]) for t in tr if len(t.time) > 1), 0.01)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, label in (("closed_loop", "closed loop (LQR)"), ("free_fall", "free fall")):
        vals = [np.nan if v is None else v for v in result["rmse_by_step"][name]]
        if vals:
            ax.semilogy(np.arange(1, len(vals) + 1) * step, vals, label=label)
    for steps, what in ((5, "MPC horizon"), (50, "paper's 0.5 s"), (100, "free-fall 1 s")):
        ax.axvline(steps * step, color="0.5", ls=":", lw=0.8)
        ax.text(steps * step, 1.0, f" {steps} steps: {what}", transform=ax.get_xaxis_transform(), fontsize=7, va="top", rotation=90)
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("angle RMSE (rad)")
    ax.set_title(f"angle RMSE against the prediction horizon\n{source}", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    out += save_figure(fig, folder / "rmse_by_step.png")
    return out


def _source_text(result: dict) -> str:
    """ "model tn_nominal (tn) on data dataset (seed 10000)" for the titles."""
    model, data = result.get("model", {}), result.get("data", {})
    seed = data.get("seed")
    return f"model {Path(str(model.get('path', '?'))).name} ({model.get('arch', '?')}) on data {Path(str(data.get('path', '?'))).name}" + (
        "" if seed is None else f" (seed {seed})"
    )


def _properties(result: dict, args: argparse.Namespace) -> dict:
    """The recording properties of an evaluation: its options, model (path, weights hash), data (path, arrays hash), headline metrics."""
    from tnctl.viz.recording import run_properties

    settings = {"stride": args.stride, "long_seconds": args.long_seconds, "split": args.split}
    outcome = {k: result[k] for k in BOUNDS if k in result}
    model = {k: result["model"][k] for k in ("path", "arch", "weights_sha256")}
    return run_properties("evaluate", settings, model=model, data=result["data"], outcome=outcome)


def write_recording(path: str, tr: list[Trace], *, properties: dict | None = None) -> None:
    """Measured, true and predicted angles per trace under `/eval/<trace>/...`, one plot per trace."""
    import rerun.blueprint as rrb

    from tnctl.viz.recording import COLORS, Recording

    views = []
    for t in tr:
        views.append(rrb.TimeSeriesView(name=f"{t.name} (rad)", origin=f"/eval/{t.name}"))
    with Recording(path, rrb.Blueprint(rrb.Vertical(*views)), properties=properties) as rec:
        for t in tr:
            for j in range(t.true.shape[1]):
                for label, arr, color in (("true", t.true, COLORS["true"]), ("measured", t.measured, COLORS["measured"])):
                    entity = f"/eval/{t.name}/{label}/theta{j + 1}"
                    rec.series_style(entity, f"theta{j + 1} {label}", color)
                    rec.scalars(entity, t.time, arr[:, j])
                entity = f"/eval/{t.name}/predicted/theta{j + 1}"
                rec.series_style(entity, f"theta{j + 1} predicted", COLORS["prediction"])
                ok = np.isfinite(t.predicted[:, j])
                rec.scalars(entity, t.time[ok], t.predicted[ok, j])

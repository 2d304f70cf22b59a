"""`tnctl estimate`: UKF vs EKF (and jUKF) on one MuJoCo episode, against the true state
(`tnctl.experiments.estimation`)."""

from __future__ import annotations

import argparse
import math

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_duration
from tnctl.cli.live import close_live, open_live
from tnctl.cli.options import (
    DURATION,
    ESTIMATOR_FILE,
    SEED,
    TypedName,
    add_episode_args,
    add_estimator_config_arg,
    add_live_args,
    add_model_arg,
    add_output_args,
    add_plant_args,
    add_seed_arg,
    check_outputs,
    name_fields,
    parse_init,
    plant_config,
    plant_of,
    plant_spec,
)
from tnctl.cli.progress import Progress
from tnctl.cli.signals import takes_sigterm
from tnctl.estimation.config import FILTER_KINDS
from tnctl.experiments.estimation import EstimationSettings, run_estimation, write_outputs
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.io import check_writable

#: What one step of the episode costs per estimator replaying it (estimate, covariance, timing, copies), bytes, generously.
BYTES_PER_STEP = 2048


#: The options that set one `EstimationSettings` field each (`tnctl.cli.binding`), in the order of `--help`: the run,
#: the estimators' model, the filters' tuning, the metrics.
RUN_OPTIONS = (Option("scenario", "--scenario", "lqr (full-state LQR near upright, default) or free-fall (no torque)", "str"),)
MODEL_OPTIONS = (
    Option("estimators", "--estimators", f"comma-separated, of {', '.join(FILTER_KINDS)} (default {{default}})", "words", "K1,K2"),
    Option("dynamics", "--dynamics", "the estimators' model: tn (the Tustin-Net of --model, default), analytic (the design model: "
           "the Lagrangian one with RK4 on the double pendulum, MuJoCo's equations on other mechanisms) or mujoco (MuJoCo's own "
           "step); analytic and mujoco use --model-params", "str"),
)  # fmt: skip
PARAMS_OPTIONS = (
    Option("model_params", "--model-params", "parameter set of --dynamics analytic|mujoco (default {default})", "str", "NAME|PATH",
           action=TypedName),
    Option("init_estimate", "--init-estimate", "the estimators' initial angles: measured (the first measurement, default) or zero; "
           "velocities start at zero", "str"),
)  # fmt: skip
FILTER_OPTIONS = (
    Option("sigma_points", "--sigma-points", "merwe or julier (default {default})", "str"),
    Option("alpha", "--alpha", "Merwe's spread alpha > 0 (default {default})"),
    Option("beta", "--beta", "Merwe's beta (default {default})"),
    Option("kappa", "--kappa", "kappa (Merwe's secondary scaling, Julier's kappa; default {default})"),
    Option("q_theta", "--q-theta", "process noise variance per step of the angles (default {default})", metavar="VAR"),
    Option("q_omega", "--q-omega", "process noise variance per step of the velocities (default {default})", metavar="VAR"),
    Option("p0_theta", "--p0-theta", "initial variance of the angles (default {default})", metavar="VAR"),
    Option("p0_omega", "--p0-omega", "initial variance of the velocities (default {default})", metavar="VAR"),
    Option("adapt", "--adapt", "jUKF: head parameters to adapt (default {default}; e.g. biases, weight:elbow)", "str"),
    Option("psi_q", "--psi-q", "jUKF: random-walk variance of psi per step (default {default})", metavar="VAR"),
    Option("psi_p0", "--psi-p0", "jUKF: initial variance of psi (default {default})", metavar="VAR"),
)  # fmt: skip
METRIC_OPTIONS = (
    Option("skip", "--skip", "RMSEs are over the episode after this time (default {default} s)", metavar="S"),
    Option("conv_tol", "--conv-tol", "convergence: the first time after which the velocity error's 2-norm (moving RMS over 0.1 s) "
           "stays below this (default {default} rad/s)", metavar="RAD_S"),
)  # fmt: skip
OPTIONS = (*RUN_OPTIONS, *MODEL_OPTIONS, *PARAMS_OPTIONS, *FILTER_OPTIONS, *METRIC_OPTIONS)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("estimate", help=COMMANDS["estimate"])
    d = EstimationSettings()
    add_options(p, RUN_OPTIONS, d)
    add_episode_args(p)
    add_options(p, MODEL_OPTIONS, d)
    add_model_arg(p)
    add_options(p, PARAMS_OPTIONS, d)
    add_plant_args(p)
    add_seed_arg(p)
    e = p.add_argument_group("estimators")
    add_options(e, FILTER_OPTIONS, d)
    add_estimator_config_arg(e)
    add_options(p.add_argument_group("metrics"), METRIC_OPTIONS, d)
    add_output_args(
        p, rrd="rerun recording: truth, measurements, estimates with +-2 sigma bands",
        json="metrics per estimator (keys ukf, ekf, ...) and settings as JSON",
        plots="figures, PNG and PDF: estimation error per state and its 2-norm over time",
    )  # fmt: skip
    add_live_args(p)
    name_fields(p, field_flags(OPTIONS, EstimationSettings))
    name_fields(
        p,
        {
            "EstimationSettings.init": "--init", "EstimationSettings.duration": "--duration", "EstimationSettings.model": "--model",
            "EstimationSettings.seed": "--seed", "EstimationSettings.estimator_config_file": "--estimator-config",
            "EstimatorConfig.sigma_points": "--sigma-points", "EstimatorConfig.alpha": "--alpha", "EstimatorConfig.beta": "--beta",
            "EstimatorConfig.kappa": "--kappa", "EstimatorConfig.psi_Q": "--psi-q", "EstimatorConfig.psi_P0": "--psi-p0",
            "EstimatorConfig.adapt": "--adapt", "MerweScaledSigmaPoints.alpha": "--alpha", "MerweScaledSigmaPoints.kappa": "--kappa",
            "JulierSigmaPoints.kappa": "--kappa",
        },
    )  # fmt: skip
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> EstimationSettings:
    spec = plant_spec(args)  # before plant_config fills a --meas-noise left out: None stays the file's sensors
    plant = plant_of(args)
    mech = plant.mechanism
    plant_config(args, plant)  # the noise and delay options, checked before any work
    return EstimationSettings(
        init=tuple(parse_init(args.init, mech)), plant=spec, model=args.model,
        **field_values(args, (*OPTIONS, DURATION, SEED, ESTIMATOR_FILE)),
    )  # fmt: skip


@takes_sigterm
def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    steps = check_duration(settings.duration, CONTROL_PERIOD, BYTES_PER_STEP * (1 + len(settings.estimators)))
    check_outputs(args)
    if args.plots:
        from pathlib import Path

        from tnctl.viz.estimation import PLOT_FILES
        from tnctl.viz.figures import figure_paths

        for name in PLOT_FILES:
            for path in figure_paths(Path(args.plots) / name):
                check_writable(path, "--plots")
    live = open_live(args, "estimate")
    with Progress(steps * (1 + len(settings.estimators)), "estimate") as bar:
        result = run_estimation(settings, progress=bar.update, live=live)  # on one torch thread (tnctl.threads)
    ep, m, kinds = result.episode, result.metrics, settings.estimators
    if not all(k in m for k in kinds):
        print(f"{settings.scenario} episode diverged at {ep.time[-1]:.2f} s, before --skip {settings.skip:g} s: {ep.events[-1][1]}")
        close_live(live)
        return 1
    written = write_outputs(result, json=args.json, rrd=args.rrd, plots=args.plots, live=live)
    print(f"{settings.scenario} episode, {ep.time[-1]:.2f} s ({ep.status}), estimators on the {result.model_info['dynamics']} model:")
    head = f"  {'':6} {'rmse_theta':>11} {'rmse_omega':>11} {'conv. time':>11} {'update ms':>10}"
    units = "rad, rad/s" if result.plant.mechanism.all_angular else "pooled: rad and m, rad/s and m/s"
    print(f"{head}   ({units} after {settings.skip:g} s; median)")
    for k in kinds:
        r = m[k]
        conv = "never" if r["convergence_time_s"] is None else f"{r['convergence_time_s']:.2f} s"
        print(f"  {k:6} {r['rmse_theta']:11.5f} {r['rmse_omega']:11.5f} {conv:>11} {r['update_ms_median']:10.3f}")
    if "rmse_omega_ukf_over_ekf" in m:
        gap = m["ut_vs_linearization"]
        print(
            f"  rmse_omega UKF / EKF = {m['rmse_omega_ukf_over_ekf']:.3f}; unscented vs linearised prediction along the UKF: "
            f"covariance {gap['cov_rel_median']:.1e} relative (median), mean {gap['mean_sigmas_median']:.1e} sigma"
        )
    for path in [args.json, args.rrd, *map(str, written)]:
        if path:
            print(f"wrote {path}")
    if args.rrd:
        print(f"view with: rerun {args.rrd}")
    for t, event in ep.events:
        if event.startswith("diverged"):
            print(f"  the episode diverged at {t:.2f} s: {event}")
    close_live(live)  # last: with --serve it waits for Ctrl-C, the report out before it
    return 0 if ep.status == "ok" and all(math.isfinite(m[k]["rmse_omega"]) for k in kinds) else 1

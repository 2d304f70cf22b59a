"""`tnctl tune-estimator`: learn the UKF's (or EKF's) noises and sigma points on a dataset into an estimator-config file
(`tnctl.learning.tune_estimator`, docs/estimation.md#learning-the-estimator)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_threads
from tnctl.cli.options import add_model_arg, name_fields
from tnctl.cli.progress import Progress
from tnctl.estimation.config import EstimatorConfig, per_joint
from tnctl.estimation.config_file import LEARNABLE, load_estimator_file
from tnctl.learning.data import Dataset
from tnctl.learning.tune_estimator import DEFAULT_LEARN, LOSSES, TUNED, TuneConfig, default_learn, file_record, tune
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_write_json, check_writable

_D = TuneConfig()

#: The options that set one `TuneConfig` field each (`tnctl.cli.binding`), in the order of `--help`.
ESTIMATOR = Option("estimator", "--estimator", f"{', '.join(TUNED)} (default {{default}}; jukf: its state part, tuned as the UKF)", "str")
METHOD_OPTIONS = (
    Option("loss", "--loss", f"{', '.join(LOSSES)}: errors after --skip, over the whole window (the transient, integral RMSE), or "
           "both (default {default})", "str"),
    Option("covariance", "--covariance", "full (log-Cholesky: correlations too) or diagonal (log-variances) (default {default})", "str"),
    Option("weighting", "--weighting", "window (each window relative to the untuned filter on it, averaged) or pooled (the plain "
           "mean squares) (default {default})", "str"),
)  # fmt: skip
SCHEDULE_OPTIONS = (
    Option("window", "--window", "steps per window (default {default})", "int"),
    Option("skip", "--skip", "steps of a window's transient the steady loss leaves out (default {default})", "int"),
    Option("batch", "--batch", "windows per iteration (default {default})", "int"),
    Option("val_windows", "--val-windows", "validation windows (default {default})", "int"),
    Option("iterations", "--iterations", "most Adam steps (default {default})", "int"),
    Option("lr", "--lr", "Adam's step size (default {default})"),
    Option("eval_every", "--eval-every", "iterations between validation scores and checkpoints (default {default})", "int"),
    Option("patience", "--patience", "scores without improvement that stop it (default {default})", "int"),
    Option("threads", "--threads", "torch threads (default {default})", "int"),
)  # fmt: skip
SEED = Option("seed", "--seed", "seed of the windows' draws (default {default})", "int")
OPTIONS = (ESTIMATOR, *METHOD_OPTIONS, *SCHEDULE_OPTIONS, SEED)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune-estimator", help=COMMANDS["tune-estimator"])
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder from `tnctl collect` (windows of its training split; "
                   "its validation split stops early)")  # fmt: skip
    add_model_arg(p, "the Tustin-Net the estimator runs on")
    p.add_argument("--out", required=True, metavar="FILE.json", help="the estimator-config file (for --estimator-config)")
    add_options(p, (ESTIMATOR,), _D)
    p.add_argument("--learn", default=None, metavar="ITEMS",
                   help=f"comma-separated, of {', '.join(LEARNABLE)} (sigma: alpha, beta, kappa; disturbance: the "
                   f"disturbance state, not for the jukf) (default {','.join(DEFAULT_LEARN)}; for the jukf "
                   f"{','.join(default_learn('jukf'))})")  # fmt: skip
    add_options(p, METHOD_OPTIONS, _D)
    p.add_argument("--kinds", default="", metavar="K1,K2", help="episode kinds the windows come from, of open_loop, lqr, "
                   "lqr_target (default: all)")  # fmt: skip
    p.add_argument("--kind-weights", default=",".join(f"{k}={w}" for k, w in _D.kind_weights), metavar="KIND=N,...",
                   help="how many times as often a kind's episodes are drawn, whole numbers >= 1; kinds not named: 1 "
                   f"(default {','.join(f'{k}={w}' for k, w in _D.kind_weights)}; 'none': all alike)")  # fmt: skip
    add_options(p.add_argument_group("schedule"), SCHEDULE_OPTIONS, _D)
    add_options(p, (SEED,), _D)
    p.add_argument("--checkpoint", default=None, metavar="FILE.json", help="resumable checkpoint (default: FILE.json's name + .ckpt.json)")
    p.add_argument("--resume", action="store_true", help="continue from --checkpoint")
    name_fields(p, field_flags(OPTIONS, TuneConfig) | {"TuneConfig.learn": "--learn", "TuneConfig.kinds": "--kinds",
                                                      "TuneConfig.kind_weights": "--kind-weights", "resume=True": "--resume"})  # fmt: skip
    p.set_defaults(func=run)


def kind_weights_of(text: str) -> tuple[tuple[str, int], ...]:
    """`--kind-weights open_loop=2,lqr=1` -> `(("open_loop", 2), ("lqr", 1))`; "none" -> `()`."""
    if text.strip() == "none":
        return ()
    out = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        kind, eq, w = item.partition("=")
        if not eq or not w.strip().isdigit():
            raise ConfigError(f"--kind-weights: {item!r} is not KIND=N (N a whole number >= 1), e.g. open_loop=2; or none")
        out.append((kind.strip(), int(w)))
    return tuple(out)


def config_from_args(args: argparse.Namespace) -> TuneConfig:
    check_threads(args.threads)
    learn = default_learn(args.estimator) if args.learn is None else tuple(x.strip() for x in args.learn.split(","))
    bad = [x for x in learn if x not in LEARNABLE]
    if bad or not learn:
        raise ConfigError(f"--learn: unknown {', '.join(map(repr, bad)) or 'empty list'}; valid: {', '.join(LEARNABLE)}")
    return TuneConfig(
        learn=learn, kinds=tuple(k.strip() for k in args.kinds.split(",") if k.strip()), kind_weights=kind_weights_of(args.kind_weights),
        **field_values(args, OPTIONS),
    )  # fmt: skip


def _refuse_unread_weights(args: argparse.Namespace, cfg: TuneConfig, ds: Dataset) -> None:
    """A `--kind-weights` weight (other than 1) of a kind no window is drawn from: not among `--kinds`, or without episodes
    in the dataset. (The default weights are not the user's: a default weight of a kind left out is no mistake.)"""
    if args.kind_weights == ",".join(f"{k}={w}" for k, w in _D.kind_weights):
        return
    for kind, weight in cfg.kind_weights:
        if weight != 1 and cfg.kinds and kind not in cfg.kinds:
            raise ConfigError(f"--kind-weights {kind}={weight}: no window is drawn from {kind} episodes (--kinds {','.join(cfg.kinds)})")
        if weight != 1 and not len(ds.episodes(kind)):
            raise ConfigError(f"--kind-weights {kind}={weight}: the dataset has no {kind} episodes")


def run(args: argparse.Namespace) -> int:
    from tnctl.models.checkpoint import CONFIG_FILE, check_mechanism, load_model, no_shipped_model, read_config, shipped_model
    from tnctl.sim.model import shipped_name

    cfg = config_from_args(args)
    check_writable(args.out, "--out", ".json")
    ckpt = Path(args.checkpoint) if args.checkpoint else Path(str(args.out) + ".ckpt.json")
    check_writable(ckpt, "--checkpoint", ".json")
    ds = Dataset.load(args.data)
    _refuse_unread_weights(args, cfg, ds)
    name = ds.mechanism["name"]
    source = ds.mechanism.get("source", name)  # a file's stem may be a shipped name: its shipped model is not the file's
    if args.model is None and (shipped_name(source) is None or not (shipped_model(name) / CONFIG_FILE).is_file()):
        raise no_shipped_model(source, name, None, "the dataset's mechanism")
    model_dir = Path(args.model) if args.model else shipped_model(name)
    meta = read_config(model_dir)
    check_mechanism(meta, ds.mechanism, f"model {model_dir}")
    net = load_model(model_dir, n_dof=ds.n_dof, n_u=ds.n_u)
    noise = float(ds.meta.get("meas_noise", 0.002))
    base = EstimatorConfig(R=per_joint(max(noise, 1e-6) ** 2))
    with Progress(cfg.iterations, f"tune-estimator ({cfg.estimator}: {','.join(cfg.learn)})", "iteration") as bar:

        def progress(n: int, shown: dict) -> None:
            if "resumed" in shown:
                bar.start_at(shown["resumed"])
                return
            bar.set_postfix(shown)
            bar.update(n)

        result = tune(net, ds, cfg, base, checkpoint=ckpt, resume=args.resume, progress=progress)
    record = file_record(
        result, cfg, mechanism=ds.mechanism, base=base,
        model={"path": str(model_dir), "weights_sha256": meta["weights_sha256"]},
        dataset={"path": str(args.data), "arrays_sha256": ds.hash(), "seed": ds.meta.get("seed")},
    )  # fmt: skip
    atomic_write_json(args.out, record)
    load_estimator_file(args.out)  # what --estimator-config will read, checked now
    v = result.record["validation"]
    print(
        f"{cfg.estimator} ({','.join(cfg.learn)}): validation rmse_omega {v['rmse_omega_base']:.5f} -> {v['rmse_omega_tuned']:.5f} rad/s, "
        f"rmse_theta {v['rmse_theta_base']:.6f} -> {v['rmse_theta_tuned']:.6f} rad (after {cfg.skip} steps; loss "
        f"{v['loss_base']:.3f} -> {v['loss_tuned']:.3f}); {result.record['iterations']} iterations "
        f"({result.record['stopped']}, best at {result.record['best_iteration']}), {result.record['seconds']:.0f} s"
    )
    print(f"wrote {args.out} (checkpoint {ckpt})")
    return 0

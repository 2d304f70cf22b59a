"""`tnctl train --data DIR --out MODELDIR [--structure blackbox|rigid] [--arch tn|lstm|esn|mlp]`: fit a model, save
safetensors + config.json. `--structure rigid` identifies the MJCF's rigid-body parameters instead (docs/learning.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_threads
from tnctl.cli.options import add_force_arg, add_seed_arg, name_fields
from tnctl.cli.progress import Progress
from tnctl.learning.data import EPISODE_KINDS, Dataset
from tnctl.learning.identify import IdentifyConfig
from tnctl.learning.train_config import PRESETS, TrainConfig
from tnctl.learning.training import base_model, model_metadata, train
from tnctl.models.checkpoint import CONFIG_FILE, arch_of, mechanism_of, save_model
from tnctl.models.rigid import SCHEMES
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import check_replaceable, check_writable
from tnctl.viz.training import log_curve


def parse_stages(text: str) -> tuple[tuple[int, int], ...]:
    """`5:1500,20:2500,50:3000` -> ((5, 1500), (20, 2500), (50, 3000))."""
    out = []
    for part in text.split(","):
        w, sep, n = part.partition(":")
        try:
            if not sep:
                raise ValueError
            out.append((int(w), int(n)))
        except ValueError:
            raise ConfigError(f"--stages {text!r}: expected WINDOW:ITERATIONS pairs, e.g. 5:1500,20:2500,50:3000") from None
    return tuple(out)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help=COMMANDS["train"])
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder from `tnctl collect`")
    p.add_argument("--out", required=True, metavar="MODELDIR", help="model folder: weights.safetensors + config.json")
    p.add_argument(
        "--structure", default="blackbox",
        help="blackbox: a net learns the whole step (--arch); rigid: the MJCF's rigid-body model with its masses, centres of "
        "mass, inertias, damping, armature and friction identified from the data; residual: that rigid-body model plus a "
        "Tustin-Net trained on what it misses (default blackbox)",
    )  # fmt: skip
    p.add_argument(
        "--arch", default=None, help="with --structure blackbox: tn (Tustin-Net), lstm, esn or mlp (next-state MLP) (default tn)"
    )
    p.add_argument("--preset", default="default", help=f"schedule preset: {', '.join(PRESETS)} (default: default)")
    g = p.add_argument_group("schedule (overrides the preset)")
    g.add_argument("--stages", metavar="W:N,...", help="window-length curriculum, e.g. 5:1500,20:2500,50:3000")
    add_options(g, SCHEDULE_OPTIONS, None, TrainConfig())
    g.add_argument(
        "--fit-grad", dest="fit_grad", action="store_const", const=True, default=None,
        help="with --init fit, roll the burn-in with the gradient instead of treating the start state as data",
    )  # fmt: skip
    add_options(g, SAMPLING_OPTIONS, None, TrainConfig())
    g.add_argument("--split", type=float, metavar="S", help="train on the first S seconds of each episode instead of the dataset's split")
    add_options(g, RUN_OPTIONS, None, TrainConfig())
    r = p.add_argument_group("--structure rigid (and residual)")
    r.add_argument(
        "--mechanism", metavar="NAME|PATH",
        help="the MJCF whose kinematics the model takes (default: the one the dataset was collected on); its masses and "
        "inertias are not used",
    )  # fmt: skip
    r.add_argument(
        "--smoothing-window", type=int,
        help="Savitzky-Golay window of the derivatives, samples (default: from the data's noise, 21 at 0.002 rad, 9 at 1e-4)",
    )  # fmt: skip
    r.add_argument(
        "--max-speed", type=float, help=f"samples faster than this are left out, rad/s or m/s (default {IdentifyConfig().max_speed:g})"
    )
    r.add_argument("--scheme", help=f"the model's step: {' or '.join(SCHEMES)} (default tustin)")
    r.add_argument("--substeps", type=int, help="integration substeps per control period (default 1)")
    add_seed_arg(p)
    p.add_argument(
        "--from", dest="init_from", metavar="MODELDIR", help="start from this trained model (fine-tuning) instead of a fresh one"
    )
    o = p.add_argument_group("outputs")
    o.add_argument("--checkpoint", metavar="DIR", help="resumable training state (default: MODELDIR.ckpt beside the model)")
    o.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    o.add_argument("--rrd", metavar="FILE.rrd", help="training curve as a rerun recording")
    add_force_arg(p, "model folder (and a checkpoint of an earlier run)")
    name_fields(
        p,
        field_flags(OPTIONS, TrainConfig)
        | {"TrainConfig.stages": "--stages", "TrainConfig.arch": "--arch", "IdentifyConfig.window": "--smoothing-window",
           "IdentifyConfig.max_speed": "--max-speed", "RigidConfig.scheme": "--scheme", "RigidConfig.substeps": "--substeps",
           "resume=True": "--resume"},
    )  # fmt: skip
    p.set_defaults(func=run)


#: The schedule's options that set one `TrainConfig` field each (`tnctl.cli.binding`; None: the preset's value), in the
#: order of `--help` around `--fit-grad` and `--split`.
SCHEDULE_OPTIONS = (
    Option("batch", "--batch", "windows per iteration (default {default})", "int"),
    Option("lr", "--lr", "initial Adam learning rate (default {default})"),
    Option("hidden", "--hidden", "hidden width (default: 100; ESN reservoir 400)", "int"),
    Option("eval_every", "--eval-every", "iterations between validation scores and checkpoints (default {default})", "int"),
    Option("patience", "--patience", "evaluations without improvement that end a stage (default {default})", "int"),
    Option("val_window", "--val-window", "steps of each validation window (default {default})", "int"),
    Option("init", "--init", "window start state of state models: smooth, fit, ls (local least squares), profile or paper "
           "(default {default})", "str"),
    Option("smooth_every", "--smooth-every", "with --init smooth, iterations between re-smoothings (default {default})", "int"),
    Option("smooth_q_omega", "--smooth-q-omega", "with --init smooth, velocity model-error std, rad/s (default {default})"),
    Option("init_fit", "--init-fit", "burn-in samples the fitted start state uses (default {default})", "int"),
    Option("bootstrap_stages", "--bootstrap-stages", "first stages that start windows from the centred fit (default {default})", "int"),
)  # fmt: skip
SAMPLING_OPTIONS = (
    Option("combine", "--combine", "per-kind losses combined by their mean over windows or geometrically (default {default})", "str"),
    Option("kind_weights", "--kind-weights", "sampling weights of open_loop, lqr, lqr_target episodes (default {default})", "floats",
           "A,B,C", 3),
)  # fmt: skip
RUN_OPTIONS = (
    Option("max_minutes", "--max-minutes", "stop after this wall time (not reproducible; for benchmarks)"),
    Option("threads", "--threads", "torch CPU threads (default {default})", "int"),
)
OPTIONS = (*SCHEDULE_OPTIONS, *SAMPLING_OPTIONS, *RUN_OPTIONS)
#: TrainConfig fields with an option of the same name (`batch` <- `--batch`, `eval_every` <- `--eval-every`, ...).
_OPTION_FIELDS = tuple(opt.field for opt in OPTIONS)


#: What `--structure` chooses.
STRUCTURES = ("blackbox", "rigid", "residual")
#: Options that only a net's training reads: refused with `--structure rigid`, whose identification has no such knob
#: (`residual` takes both kinds: it identifies, then trains).
_BLACKBOX_ONLY = ("arch", "preset", "stages", "init_from", "checkpoint", "resume", "rrd", *_OPTION_FIELDS, "fit_grad", "split")
#: And the reverse.
_RIGID_ONLY = ("mechanism", "smoothing_window", "max_speed", "scheme", "substeps")
#: Options that only some start-state rules read (`TrainConfig.init`, after the preset), and which.
_INIT_ONLY = {
    "smooth_every": ("smooth",), "smooth_q_omega": ("smooth",), "fit_grad": ("fit",), "init_fit": ("fit", "profile"),
    "bootstrap_stages": ("fit", "profile", "smooth"),
}  # fmt: skip
#: Options of the start states that a state model (tn, mlp, residual) fits and smooths: the LSTM and the ESN warm up on
#: measured samples instead.
_STATE_MODEL_ONLY = ("smooth_every", "smooth_q_omega", "fit_grad")
#: Options of the iterative training that the ESN, whose readout is solved in closed form, does not read.
_NOT_ESN = (
    "stages", "batch", "eval_every", "lr", "patience", "combine", "kind_weights", "max_minutes", "bootstrap_stages", *_STATE_MODEL_ONLY,
    "checkpoint", "resume",
)  # fmt: skip


def _refuse_foreign(args: argparse.Namespace) -> None:
    """One line for an option the chosen structure would ignore."""
    rigid = args.structure == "rigid"
    if args.structure == "residual":
        # Its rigid-body model is identified here, or comes with the model `--from` names (then identification's options
        # have nothing to act on).
        foreign: tuple[str, ...] = _RIGID_ONLY if args.init_from else ()
        for name in foreign:
            if getattr(args, name, None) is not None:
                raise ConfigError(f"--{name.replace('_', '-')}: with --from the rigid-body model is the one in that model's folder")
        if args.arch not in (None, "tn"):
            raise ConfigError(f"--structure residual corrects the rigid-body model with a Tustin-Net (--arch tn), not --arch {args.arch}")
        return
    for name in _BLACKBOX_ONLY if rigid else _RIGID_ONLY:
        value = getattr(args, name, None)
        # `is not`: a value of 0 (`--bootstrap-stages 0`, `--max-minutes 0`) is given, though it equals False
        if value is not None and value is not False and not (name == "preset" and value == "default"):
            flag = "--from" if name == "init_from" else f"--{name.replace('_', '-')}"
            other = "blackbox" if rigid else "rigid"
            raise ConfigError(f"{flag} applies to --structure {other}; this run is --structure {args.structure}")
    if rigid and args.seed != 0:
        raise ConfigError("--seed: the rigid-body identification draws nothing at random (a least-squares fit of the data)")


def _refuse_unread(args: argparse.Namespace, cfg: TrainConfig) -> None:
    """One line for an option of a net's training that this architecture or start-state rule would ignore."""
    given = [name for name in (*_INIT_ONLY, *_NOT_ESN) if getattr(args, name, None) is not None and getattr(args, name) is not False]
    flag = lambda name: f"--{name.replace('_', '-')}"  # noqa: E731
    closed_form = "the ESN's readout is solved in closed form (a ridge regression)"
    if cfg.arch == "esn":
        for name in (n for n in _NOT_ESN if n in given):
            raise ConfigError(f"{flag(name)}: {closed_form}, not trained by iterations")
        if args.preset != "default":
            raise ConfigError(f"--preset {args.preset}: {closed_form}, it has no schedule")
    if cfg.arch in ("lstm", "esn"):
        for name in (n for n in _STATE_MODEL_ONLY if n in given):
            raise ConfigError(f"{flag(name)}: the start states are a state model's (--arch tn or mlp); --arch {cfg.arch} warms up on "
                              "measured samples instead")  # fmt: skip
    for name, inits in _INIT_ONLY.items():
        if name in given and cfg.init not in inits:
            raise ConfigError(f"{flag(name)} applies to --init {' or '.join(inits)}; this run is --init {cfg.init}")
    if cfg.bootstrap_stages >= len(cfg.stages):  # the bootstrap covers the whole training: no start state is fitted or smoothed
        for name in (n for n in _STATE_MODEL_ONLY if n in given):
            raise ConfigError(
                f"{flag(name)}: every stage of the {len(cfg.stages)} is a bootstrap stage (--bootstrap-stages {cfg.bootstrap_stages}), "
                "whose windows start from the centred fit"
            )
    preset = PRESETS[args.preset]
    options = {"stages": args.stages, **{name: getattr(args, name) for name in _OPTION_FIELDS}}
    if preset and all(options.get(key) is not None for key in preset):
        given_flags = ", ".join(flag(key) for key in preset)
        raise ConfigError(f"--preset {args.preset}: every value it sets is given by an option ({given_flags})")


def _refuse_unread_weights(args: argparse.Namespace, cfg: TrainConfig, ds: Dataset) -> None:
    """`--kind-weights` that sample the dataset's episodes as the default does: the weights of kinds it has none of are not
    read (and weights all 0 over the kinds it has are the default's)."""
    if not args.kind_weights:
        return
    present = [i for i, kind in enumerate(EPISODE_KINDS) if len(ds.episodes(kind))]
    absent = [kind for kind in EPISODE_KINDS if not len(ds.episodes(kind))]
    weights = [cfg.kind_weights[i] for i in present]
    if absent and (sum(weights) <= 0 or weights == [TrainConfig().kind_weights[i] for i in present]):
        raise ConfigError(
            f"--kind-weights {args.kind_weights}: the dataset has no {' or '.join(absent)} episodes; its episodes are sampled as by default"
        )


def train_config(args: argparse.Namespace) -> TrainConfig:
    if args.preset not in PRESETS:
        raise ConfigError(f"unknown --preset {args.preset!r}; valid: {', '.join(PRESETS)}")
    kw = dict(PRESETS[args.preset])
    if args.stages:
        kw["stages"] = parse_stages(args.stages)
    given = {name: value for name, value in field_values(args, OPTIONS).items() if value is not None}  # over the preset
    if given.get("hidden", 1) < 1:
        raise ConfigError(f"--hidden must be >= 1, got {args.hidden}")
    if "threads" in given:
        check_threads(args.threads)
    kw |= given
    if args.fit_grad:
        kw["fit_grad"] = True
    return TrainConfig(arch=args.arch or "tn", seed=args.seed, **kw)


def run(args: argparse.Namespace) -> int:
    if args.structure not in STRUCTURES:
        raise ConfigError(f"unknown --structure {args.structure!r}; valid: {', '.join(STRUCTURES)}")
    _refuse_foreign(args)
    if args.structure == "rigid":
        return run_rigid(args)
    cfg = train_config(args)
    _refuse_unread(args, cfg)
    if cfg.arch != "esn" and cfg.total_iters < 1 and not args.init_from:
        raise ConfigError(f"--stages {args.stages or args.preset}: no iteration at all would leave the model untrained")
    ds = Dataset.load(args.data)
    if args.split is not None:
        ds = ds.with_split(args.split, "--split")
    _refuse_unread_weights(args, cfg, ds)
    out = Path(args.out)
    check_replaceable(out, CONFIG_FILE, "model folder", args.force)
    if args.rrd:
        check_writable(args.rrd, "--rrd", ".rrd")
    base, base_info = None, None
    if args.init_from:
        if cfg.arch == "esn":
            raise ConfigError("--from: the ESN's readout is solved in closed form; there is nothing to fine-tune")
        base, base_info = base_model(args.init_from, ds.n_dof)
    ckpt = Path(args.checkpoint) if args.checkpoint else out.with_name(out.name + ".ckpt")
    if not args.resume and (ckpt / "state.json").exists():
        if not args.force:
            raise ConfigError(
                f"--checkpoint {str(ckpt)!r} holds an earlier training run; pass --resume to continue it or --force to start afresh"
            )
        print(f"note: starting afresh; replacing the checkpoint in {ckpt}", file=sys.stderr)

    prior, rigid_info = _residual_prior(args, ds, base)
    # An iteration's cost grows with its stage's window (its rollouts): the time left is estimated in window steps.
    cost = [w + cfg.init_fit + cfg.warmup for w, n in cfg.stages for _ in range(n)] if cfg.arch != "esn" else None
    with Progress(cfg.total_iters if cfg.arch != "esn" else len(cfg.esn_ridge), f"train {cfg.arch}", "iteration", cost) as bar:

        def progress(n: int, info: dict) -> None:
            if "resumed" in info:
                bar.start_at(info["resumed"])
                return
            bar.update(n)
            if "smoothing" in info:
                bar.note(f"smoothing the start states with the model being trained (iteration {info['smoothing']})")
            elif info:
                keys = ("window", "train_loss", "val_loss", "val_rmse", "ridge", "smoothed", "diverged")
                bar.set_postfix({k: f"{info[k]:.3g}" for k in keys if k in info})

        result = train(ds, cfg, ckpt_dir=ckpt, resume=args.resume, progress=progress, init_from=base, prior=prior)
    metadata = model_metadata(cfg, result, ds, args.data, base_info, mechanism=mechanism_of(ds.meta))
    if args.structure == "residual":
        metadata["structure"] = metadata["training"]["structure"] = "residual"
        metadata["training"] |= {"rigid": rigid_info} if rigid_info is not None else {}
    save_model(result.model, out, metadata, overwrite=args.force)
    if args.rrd:
        from tnctl.models.checkpoint import read_config
        from tnctl.viz.recording import run_properties

        model = {"path": str(out), "arch": cfg.arch, "weights_sha256": read_config(out)["weights_sha256"]}
        props = run_properties("train", cfg.to_dict(), model=model, data=metadata["data"], outcome=result.summary)
        log_curve(args.rrd, result, properties=props)
    s = result.summary
    head = f"{cfg.arch}: {s['iterations']} iterations in {s['seconds']:.1f} s"
    skipped = f" ({s['skipped_steps']} batches skipped: non-finite loss)" if s.get("skipped_steps") else ""
    print(f"{head}, best validation loss {s['best_val_loss']:.3g}, stopped by {s['stopped_by']}{skipped}")
    print(f"wrote {out}")
    if args.rrd:
        print(f"wrote {args.rrd}; view with: rerun {args.rrd}")
    return 0


def _residual_prior(args: argparse.Namespace, ds: Dataset, base: Any) -> tuple[Any, dict | None]:
    """`--structure residual`'s rigid-body model: identified now, or (None) the one inside the model `--from` names."""
    if args.structure != "residual":
        return None, None
    if base is None:
        return identify_rigid(args, ds)
    if not hasattr(base, "prior"):
        raise ConfigError(f"--from {args.init_from!r}: --structure residual continues a residual model, not a {arch_of(base)!r} one")
    return None, None


def identify_rigid(args: argparse.Namespace, ds: Dataset) -> tuple[Any, dict]:
    """The rigid-body model identified from `ds` (`tnctl.learning.identify.identify_model`, its kinematics from
    `--mechanism` or the dataset's file), with a progress bar and a summary line."""
    from tnctl.learning.identify import identify_model, samples
    from tnctl.models.rigid_terms import Tree
    from tnctl.sim.model import PlantSpec, build

    recorded = mechanism_of(ds.meta)
    source = args.mechanism or ds.meta.get("mechanism", {}).get("source") or recorded["name"]
    options = {"window": args.smoothing_window, "max_speed": args.max_speed}
    cfg = IdentifyConfig(**{k: v for k, v in options.items() if v is not None})
    tree = Tree.from_model(build(PlantSpec(params="", mechanism=source)).model)
    train_samples = samples(ds, tree, cfg, "train")
    with Progress(len(train_samples), "train rigid", "sample") as bar:
        model, info = identify_model(ds, source, cfg, scheme=args.scheme, substeps=args.substeps, train=train_samples, progress=bar.update)
    report = info["identify"]
    err = report["equation_error"]
    val = "" if err["validation"] is None else f", validation {err['validation']:.3g}"
    print(
        f"rigid: {tree.n_params} parameters identified from {report['samples']} samples in {info['seconds']:.1f} s; "
        f"equation error (RMS over RMS torque) train {err['train']:.3g}{val}"
    )
    return model, info


def run_rigid(args: argparse.Namespace) -> int:
    """`--structure rigid`: identify the rigid-body parameters, save the model."""
    ds = Dataset.load(args.data)
    out = Path(args.out)
    check_replaceable(out, CONFIG_FILE, "model folder", args.force)
    model, info = identify_rigid(args, ds)
    metadata = {
        "mechanism": dict(mechanism_of(ds.meta)),
        "structure": "rigid",
        "training": {"structure": "rigid", **info},
        "data": {"path": str(Path(args.data)), "arrays_sha256": ds.hash(), "seed": ds.meta.get("seed"), "counts": ds.meta.get("counts"),
                 "params": ds.meta.get("params"), "sets": ds.meta.get("sets"), "meas_noise": ds.meta.get("meas_noise")},
    }  # fmt: skip
    save_model(model, out, metadata, overwrite=args.force)
    print(f"wrote {out}")
    return 0

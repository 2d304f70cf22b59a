"""`tnctl train --data DIR --out MODELDIR --arch tn|lstm|esn|mlp`: fit a model, save safetensors + config.json."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.errors import ConfigError
from sim.io import check_replaceable, check_writable
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_threads
from tnctl.cli.options import add_force_arg, add_seed_arg, name_fields, parse_floats
from tnctl.cli.progress import Progress
from tnctl.learning.data import Dataset
from tnctl.learning.training import PRESETS, TrainConfig, base_model, model_metadata, train
from tnctl.models.checkpoint import CONFIG_FILE, mechanism_of, save_model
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
    d = TrainConfig()
    p = sub.add_parser("train", help=COMMANDS["train"])
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder from `tnctl collect`")
    p.add_argument("--out", required=True, metavar="MODELDIR", help="model folder: weights.safetensors + config.json")
    p.add_argument("--arch", default="tn", help="tn (Tustin-Net), lstm, esn or mlp (next-state MLP) (default tn)")
    p.add_argument("--preset", default="default", help=f"schedule preset: {', '.join(PRESETS)} (default: default)")
    g = p.add_argument_group("schedule (overrides the preset)")
    g.add_argument("--stages", metavar="W:N,...", help="window-length curriculum, e.g. 5:1500,20:2500,50:3000")
    g.add_argument("--batch", type=int, help=f"windows per iteration (default {d.batch})")
    g.add_argument("--lr", type=float, help=f"initial Adam learning rate (default {d.lr})")
    g.add_argument("--hidden", type=int, help="hidden width (default: 100; ESN reservoir 400)")
    g.add_argument("--eval-every", type=int, help=f"iterations between validation scores and checkpoints (default {d.eval_every})")
    g.add_argument("--patience", type=int, help=f"evaluations without improvement that end a stage (default {d.patience})")
    g.add_argument("--val-window", type=int, help=f"steps of each validation window (default {d.val_window})")
    g.add_argument(
        "--init", help=f"window start state of state models: smooth, fit, ls (local least squares), profile or paper (default {d.init})"
    )
    g.add_argument("--smooth-every", type=int, help=f"with --init smooth, iterations between re-smoothings (default {d.smooth_every})")
    g.add_argument("--smooth-q-omega", type=float, help=f"with --init smooth, velocity model-error std, rad/s (default {d.smooth_q_omega})")
    g.add_argument("--init-fit", type=int, help=f"burn-in samples the fitted start state uses (default {d.init_fit})")
    g.add_argument(
        "--bootstrap-stages", type=int, help=f"first stages that start windows from the centred fit (default {d.bootstrap_stages})"
    )
    g.add_argument(
        "--fit-grad", dest="fit_grad", action="store_const", const=True, default=None,
        help="with --init fit, roll the burn-in with the gradient instead of treating the start state as data",
    )  # fmt: skip
    g.add_argument("--combine", help=f"per-kind losses combined by their mean over windows or geometrically (default {d.combine})")
    g.add_argument("--kind-weights", metavar="A,B,C", help="sampling weights of open_loop, lqr, lqr_target episodes (default 1,1,1)")
    g.add_argument("--split", type=float, metavar="S", help="train on the first S seconds of each episode instead of the dataset's split")
    g.add_argument("--max-minutes", type=float, help="stop after this wall time (not reproducible; for benchmarks)")
    g.add_argument("--threads", type=int, help="torch CPU threads (default 1)")
    add_seed_arg(p)
    p.add_argument(
        "--from", dest="init_from", metavar="MODELDIR", help="start from this trained model (fine-tuning) instead of a fresh one"
    )
    o = p.add_argument_group("outputs")
    o.add_argument("--checkpoint", metavar="DIR", help="resumable training state (default: MODELDIR.ckpt beside the model)")
    o.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    o.add_argument("--rrd", metavar="FILE.rrd", help="training curve as a rerun recording")
    add_force_arg(p, "model folder (and a checkpoint of an earlier run)")
    name_fields(p, {f"TrainConfig.{f}": f"--{f.replace('_', '-')}" for f in _OPTION_FIELDS} | {"TrainConfig.stages": "--stages"})
    p.set_defaults(func=run)


#: TrainConfig fields with an option of the same name (`batch` <- `--batch`, `eval_every` <- `--eval-every`, ...).
_OPTION_FIELDS = (
    "batch", "lr", "hidden", "eval_every", "patience", "val_window", "init", "init_fit", "smooth_every", "smooth_q_omega",
    "bootstrap_stages", "combine", "kind_weights", "max_minutes", "threads",
)  # fmt: skip


def train_config(args: argparse.Namespace) -> TrainConfig:
    if args.preset not in PRESETS:
        raise ConfigError(f"unknown --preset {args.preset!r}; valid: {', '.join(PRESETS)}")
    kw = dict(PRESETS[args.preset])
    if args.stages:
        kw["stages"] = parse_stages(args.stages)
    if args.kind_weights:
        kw["kind_weights"] = parse_floats(args.kind_weights, "--kind-weights", 3)
    if args.hidden is not None and args.hidden < 1:
        raise ConfigError(f"--hidden must be >= 1, got {args.hidden}")
    if args.threads is not None:
        check_threads(args.threads)
    for name in _OPTION_FIELDS:
        if name != "kind_weights" and getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    return TrainConfig(arch=args.arch, seed=args.seed, **kw)


def run(args: argparse.Namespace) -> int:
    cfg = train_config(args)
    if cfg.arch != "esn" and cfg.total_iters < 1 and not args.init_from:
        raise ConfigError(f"--stages {args.stages or args.preset}: no iteration at all would leave the model untrained")
    ds = Dataset.load(args.data)
    if args.split is not None:
        ds = ds.with_split(args.split, "--split")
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

    with Progress(cfg.total_iters if cfg.arch != "esn" else len(cfg.esn_ridge), f"train {cfg.arch}", "iteration") as bar:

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

        result = train(ds, cfg, ckpt_dir=ckpt, resume=args.resume, progress=progress, init_from=base)
    metadata = model_metadata(cfg, result, ds, args.data, base_info, mechanism=mechanism_of(ds.meta))
    save_model(result.model, out, metadata, overwrite=args.force)
    if args.rrd:
        from tnctl.models.checkpoint import read_config
        from tnctl.viz.recording import run_properties

        model = {"path": str(out), "arch": cfg.arch, "weights_sha256": read_config(out)["weights_sha256"]}
        props = run_properties("train", cfg.to_dict(), model=model, data=metadata["data"], outcome=result.summary)
        log_curve(args.rrd, result, properties=props)
    s = result.summary
    head = f"{cfg.arch}: {s['iterations']} iterations in {s['seconds']:.1f} s"
    print(f"{head}, best validation loss {s['best_val_loss']:.3g}, stopped by {s['stopped_by']}")
    print(f"wrote {out}")
    if args.rrd:
        print(f"wrote {args.rrd}; view with: rerun {args.rrd}")
    return 0

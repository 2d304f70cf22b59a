"""Tustin-Net vs LSTM vs ESN vs next-state MLP: the evaluate metrics on unseen data, same training data and budget.

    .venv/bin/python tools/bench_models.py --data runs/data/nominal_seed1 --test runs/data/test_seed2 \\
        [--tn assets/models/tn_nominal] [--preset default|quick] [--refine] [--archs tn,lstm,esn,mlp] [--out runs/bench_models]

Every model is trained on `--data` with the same schedule (`--preset`: the same curriculum of
window lengths and iterations, batch and learning rate; the ESN's readout is a ridge fit instead)
and evaluated with `tnctl.learning.evaluation.evaluate` on `--test`, a dataset collected with a seed none
of them was trained on. `--tn DIR` loads a Tustin-Net already trained on `--data` with the same
preset (e.g. the shipped model) instead of training it again, `--load DIR` the baselines an
earlier run saved; training times are then read from their config.json. Recurrent baselines
start from a zero hidden state warmed up on the 10 samples before each window (true angles, or
measured ones under `measured`); under `measured_fit` the state models get the same 10 measured
samples (start state fitted by the model). `--refine` gives every gradient-trained baseline the
shipped model's second step too (the `refine` preset `--from` its first-step model: 3000 more
iterations; the state models' windows then start from RTS-smoothed states), so that the budget stays
the same as the shipped TN's; training times are then the sum of both steps. Prints a table and one
JSON line. Training times are single runs on a machine shared with other work.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tnctl.learning.data import Dataset  # noqa: E402
from tnctl.learning.evaluation import evaluate  # noqa: E402
from tnctl.learning.train_config import PRESETS, TrainConfig  # noqa: E402
from tnctl.learning.training import train  # noqa: E402
from tnctl.models.checkpoint import load_any, save_model  # noqa: E402

METRICS = ("closed_loop_rmse_5", "closed_loop_rmse_50", "target_rmse_5", "target_rmse_50", "free_fall_rmse_100", "free_fall_final_error")
NAMES = {"tn": "Tustin-Net", "lstm": "LSTM", "esn": "ESN", "mlp": "next-state MLP"}


def obtain(
    folder: str | Path | None, out: Path, arch: str, preset: str, ds: Dataset, seed: int, init_from: torch.nn.Module | None = None
) -> tuple[torch.nn.Module, float | None, str]:
    """The model in `folder` if it holds one, else one trained with `preset` (`--from init_from`) and saved to `out`.

    Returns the model, its training seconds (both steps of a fine-tuned one) and how it was obtained.
    """
    if folder is not None and (Path(folder) / "config.json").exists():
        model, config = load_any(folder)
        same_data = config.get("data", {}).get("arrays_sha256") == ds.hash()
        return model, train_seconds(config), f"loaded {folder}" + ("" if same_data else " (trained on other data!)")
    cfg = TrainConfig(arch=arch, seed=seed, **PRESETS[preset])
    t0 = time.perf_counter()
    result = train(ds, cfg, init_from=init_from)
    seconds = time.perf_counter() - t0
    meta = {"training": {**cfg.to_dict(), **result.summary}, "data": {"arrays_sha256": ds.hash()}}
    save_model(result.model, out, meta)
    return result.model, seconds, "refined" if init_from is not None else f"trained, preset {preset}"


def train_seconds(config: dict) -> float | None:
    """Training seconds of a loaded model, both steps if it was fine-tuned `--from` another."""
    tr = config.get("training", {})
    if tr.get("seconds") is None:
        return None
    base = tr.get("from", {}).get("training", {}).get("seconds")
    return tr["seconds"] + (base or 0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="training dataset folder")
    ap.add_argument("--test", required=True, help="evaluation dataset folder (another seed)")
    ap.add_argument("--tn", help="load this Tustin-Net instead of training one")
    ap.add_argument("--load", help="load each model from LOAD/ARCH if it exists (e.g. the --out of an earlier run)")
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    ap.add_argument("--refine", action="store_true", help="also fine-tune each baseline with the refine preset (the shipped TN's 2nd step)")
    ap.add_argument("--archs", default="tn,lstm,esn,mlp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/bench_models", help="where the trained baselines are saved")
    ap.add_argument("--json", help="also write the JSON line to this file")
    args = ap.parse_args()
    torch.set_num_threads(1)

    ds = Dataset.load(args.data)
    test = Dataset.load(args.test)
    if test.hash() == ds.hash():
        sys.exit("bench_models: --test is the training dataset; collect one with another --seed")
    rows: dict[str, dict] = {}
    for arch in args.archs.split(","):
        folder = args.tn if arch == "tn" and args.tn else (Path(args.load) / arch if args.load else None)
        model, seconds, source = obtain(folder, Path(args.out) / arch, arch, args.preset, ds, args.seed)
        if args.refine and arch in ("lstm", "mlp"):
            name = f"{arch}-refined"
            folder = Path(args.load) / name if args.load else None
            model, more, how = obtain(folder, Path(args.out) / name, arch, "refine", ds, args.seed, init_from=model)
            seconds = None if seconds is None or more is None else seconds + more
            source = f"{source} + {how}"
        r = evaluate(model, test)
        rows[arch] = {
            **{m: r[m] for m in METRICS},
            "measured": {m: r["measured"][m] for m in METRICS},
            "measured_fit": {m: r["measured_fit"][m] for m in METRICS},
            "train_seconds": seconds,
            "n_parameters": sum(p.numel() for p in model.parameters()),
            "source": source,
        }
        print(f"{arch}: done ({source})", file=sys.stderr)

    fmt = lambda v: "n/a" if v is None else f"{v:.4g}"  # noqa: E731
    head = f"{'model':16}" + "".join(f"{m:>22}" for m in METRICS) + f"{'train s':>10}{'params':>9}"
    print("predictions from the true state (model error), test data seed", test.meta.get("seed"))
    print(head)
    for arch, row in rows.items():
        secs = "n/a" if row["train_seconds"] is None else f"{row['train_seconds']:.0f}"
        print(f"{NAMES.get(arch, arch):16}" + "".join(f"{fmt(row[m]):>22}" for m in METRICS) + f"{secs:>10}{row['n_parameters']:>9}")
    print("from the paper's initial-state rule on the measurements (`measured`; recurrent nets: 10-sample warm-up)")
    for arch, row in rows.items():
        print(f"{NAMES.get(arch, arch):16}" + "".join(f"{fmt(row['measured'][m]):>22}" for m in METRICS))
    print("state models fitted to the same 10 measured samples the recurrent nets warm up on (`measured_fit`)")
    for arch, row in rows.items():
        print(f"{NAMES.get(arch, arch):16}" + "".join(f"{fmt(row['measured_fit'][m]):>22}" for m in METRICS))
    summary = {"bench": "models", "train_data": ds.hash()[:12], "test_data": test.hash()[:12], "preset": args.preset, "refine": args.refine}
    line = json.dumps({**summary, "models": rows})
    print(line)
    if args.json:
        Path(args.json).write_text(line + "\n")


if __name__ == "__main__":
    main()

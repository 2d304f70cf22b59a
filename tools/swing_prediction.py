"""How well models predict where a swing-up goes: open-loop predictions along swing-ups run on the plant.

    .venv/bin/python tools/swing_prediction.py [--mechanism double_pendulum] [--plan-model runs/models/rigid_dp]
        [--swing-time 3] [--seeds 5] [--first-seed 100] [--models tn=assets/models/tn_nominal,rigid=runs/models/rigid_dp]

1. Swing-ups on the MuJoCo plant: `tnctl control --task swingup --model PLAN_MODEL` (UKF from the file's sensors)
   for `--seeds` seeds of the plant's noise, from hanging at rest; the episodes' true states and applied torques.
2. For each model of `--models` (NAME=DIR, any model `tnctl train` writes), predictions from the true state at
   every 5th step of the swing (from 0 to the first time in the balance band, or the plan's length if it never
   gets there), 5 and 50 steps ahead on the recorded torques: the RMS of the angle error (wrapped) at those
   horizons, the median of the per-window maxima, and the share of windows whose 50-step error stays under 0.1 rad.

The plant's noise and the plan are the same for every model. Prints a table and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json

import numpy as np
import torch

HORIZONS = (5, 50)
STRIDE = 5


def swing_episodes(args: argparse.Namespace) -> list[dict]:
    from tnctl.cli.app import build_parser
    from tnctl.cli.control import settings_from_args
    from tnctl.experiments.closed_loop import run_control

    out = []
    for k in range(args.seeds):
        seed = args.first_seed + k
        argv = ["control", "--task", "swingup", "--mechanism", args.mechanism, "--model", args.plan_model, "--duration", "6",
                "--seed", str(seed)] + (["--swing-time", str(args.swing_time)] if args.swing_time else [])  # fmt: skip
        result = run_control(settings_from_args(build_parser("control").parse_args(argv)))
        sw = result.metrics["swingup"]
        arrays = result.episode.arrays()
        end_s = sw["swingup_time_s"] if sw["swingup_time_s"] is not None else sw["plan_s"]
        out.append({"seed": seed, "x": arrays["true_state"], "u": arrays["torque"], "end": round(end_s / 0.01),
                    "success": result.metrics["success"], "swingup_time_s": sw["swingup_time_s"]})  # fmt: skip
        print(f"seed {seed}: success {result.metrics['success']}, swing-up time {sw['swingup_time_s']} s", flush=True)
    return out


@torch.no_grad()
def errors(model, episodes: list[dict], n: int) -> dict:
    """Angle errors `(windows, 50)` of open-loop predictions along the swings."""
    h = max(HORIZONS)
    x0, us, truth = [], [], []
    for ep in episodes:
        for s in range(0, max(1, ep["end"] - h), STRIDE):
            if s + h >= len(ep["u"]):
                break
            x0.append(ep["x"][s])
            us.append(ep["u"][s : s + h])
            truth.append(ep["x"][s + 1 : s + h + 1, :n])
    x = torch.as_tensor(np.array(x0), dtype=torch.float64)
    u = torch.as_tensor(np.array(us), dtype=torch.float64)
    pred = []
    for k in range(h):
        x = model.step(x, u[:, k])
        pred.append(x[:, :n].numpy())
    err = np.stack(pred, axis=1) - np.array(truth)
    err = (err + np.pi) % (2 * np.pi) - np.pi
    norm = np.linalg.norm(err, axis=2)  # (W, h)
    out: dict = {"windows": len(norm)}
    for k in HORIZONS:
        out[f"rmse_{k}"] = float(np.sqrt(np.mean(err[:, :k] ** 2)))
    out["median_max_50"] = float(np.median(norm.max(axis=1)))
    out["within_0.1_rad"] = float(np.mean(norm.max(axis=1) < 0.1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mechanism", default="double_pendulum")
    ap.add_argument("--plan-model", default="runs/models/rigid_dp")
    ap.add_argument("--swing-time", type=float, default=3.0)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--models", default="tn=assets/models/tn_nominal,rigid=runs/models/rigid_dp")
    args = ap.parse_args()
    from tnctl.models.checkpoint import load_any

    episodes = swing_episodes(args)
    n = episodes[0]["x"].shape[1] // 2
    rows = {}
    for item in args.models.split(","):
        name, _, path = item.partition("=")
        model, _ = load_any(path)
        rows[name] = errors(model.to(torch.float64).eval(), episodes, n)
    print(f"\n{'model':<12} {'windows':>8} {'rmse 5':>9} {'rmse 50':>9} {'median max 50':>14} {'50 within 0.1 rad':>18}")
    for name, r in rows.items():
        cells = f"{r['windows']:>8} {r['rmse_5']:>9.4f} {r['rmse_50']:>9.4f} {r['median_max_50']:>14.4f}"
        print(f"{name:<12} {cells} {r['within_0.1_rad']:>18.2f}")
    print(json.dumps({"mechanism": args.mechanism, "plan_model": args.plan_model, "seeds": args.seeds, "models": rows,
                      "swingups": [{k: e[k] for k in ("seed", "success", "swingup_time_s")} for e in episodes]}))  # fmt: skip


if __name__ == "__main__":
    main()

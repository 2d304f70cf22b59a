"""Per-update latency of the torch UKF, EKF and jUKF on the Tustin-Net against filterpy on the same model.

filterpy's filters get the model through a numpy wrapper: `fx(x)` runs the net on one state (the
UKF calls it once per sigma point), the EKF's `F` comes from the same Jacobian the torch EKF
uses (the Tustin-Net's own `step_jacobian`), so the EKF ratio measures the filters, not the
differentiation. One update is
a predict + update cycle on a measured trajectory of the model itself. Each filter runs
`--updates` cycles per run, filters interleaved, `--runs` runs; the table shows the median over
runs of the per-run median, and the ratios filterpy / torch of those medians.

    .venv/bin/python tools/bench_estimation.py --runs 9
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.ekf import EKF
from tnctl.estimation.factory import make_estimator
from tnctl.models.tustin import TustinNet

UKF_TARGET_MS = 0.5  # the UKF update's budget (docs/benchmarks.md)
JUKF_TARGET_MS = 2.0  # the estimator's share of a 3 ms jUKF + MPC step (docs/benchmarks.md)
H = np.hstack([np.eye(2), np.zeros((2, 2))])


def load_model(path: str | None) -> tuple[TustinNet, str]:
    try:
        from tnctl.models.checkpoint import DEFAULT_MODEL_DIR
        from tnctl.models.checkpoint import load_model as load
    except ImportError:  # a checkout without the model loader: benchmark a random net
        DEFAULT_MODEL_DIR, load = Path("/nonexistent"), None
    if load is not None and (path or DEFAULT_MODEL_DIR.exists()):
        p = path or DEFAULT_MODEL_DIR
        return load(p), str(p)
    torch.manual_seed(0)
    tn = TustinNet().double()
    with torch.no_grad():
        tn.head.weight.normal_(0.0, 0.002)
    return tn, "random-weight TustinNet (no shipped model yet)"


def trajectory(model: TustinNet, steps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Torques `(T, 2)` and noisy angle measurements `(T+1, 2)` of the model itself under random torques."""
    us = np.repeat(rng.uniform(-0.5, 0.5, (steps // 20 + 1, 2)), 20, axis=0)[:steps]
    x = torch.tensor([[0.1, -0.1, 0.0, 0.0]], dtype=torch.float64)
    ys = [x[0, :2].numpy().copy()]
    with torch.no_grad():
        for k in range(steps):
            x = model.step(x, torch.tensor(us[k : k + 1]))
            ys.append(x[0, :2].numpy().copy())
    return us, np.asarray(ys) + 0.002 * rng.standard_normal((steps + 1, 2))


def torch_runner(kind: str, model: TustinNet, cfg: EstimatorConfig) -> tuple[Callable, Callable]:
    est = make_estimator(kind, model, cfg)

    def reset(y0: np.ndarray) -> None:
        est.reset(torch.tensor([y0[0], y0[1], 0.0, 0.0]))

    def step(u: torch.Tensor, y: torch.Tensor) -> None:
        est.step(u, y)

    return reset, step


def filterpy_ukf_runner(model: TustinNet, cfg: EstimatorConfig) -> tuple[Callable, Callable]:
    def fx(s: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return model.step(torch.from_numpy(s)[None], torch.from_numpy(u)[None])[0].numpy()

    f = UnscentedKalmanFilter(4, 2, 0.01, hx=lambda s: s[:2], fx=fx, points=MerweScaledSigmaPoints(4, cfg.alpha, cfg.beta, cfg.kappa))
    f.Q, f.R = np.array(cfg.Q), np.array(cfg.R)

    def reset(y0: np.ndarray) -> None:
        f.x, f.P = np.array([y0[0], y0[1], 0.0, 0.0]), np.array(cfg.P0)

    def step(u: np.ndarray, y: np.ndarray) -> None:
        f.predict(u=u)
        f.update(y)

    return reset, step


def filterpy_ekf_runner(model: TustinNet, cfg: EstimatorConfig) -> tuple[Callable, Callable]:
    jac = EKF(model, cfg).jacobian  # the same Jacobian as the torch EKF (the TN's own step_jacobian)

    class Wrapped(ExtendedKalmanFilter):
        def predict_x(self, u: np.ndarray = 0) -> None:
            self.x = self._fx

    f = Wrapped(4, 2)
    f.Q, f.R = np.array(cfg.Q), np.array(cfg.R)

    def reset(y0: np.ndarray) -> None:
        f.x, f.P = np.array([y0[0], y0[1], 0.0, 0.0]), np.array(cfg.P0)

    def step(u: np.ndarray, y: np.ndarray) -> None:
        fx, F = jac(torch.from_numpy(f.x), torch.from_numpy(u))
        f._fx, f.F = fx.numpy(), F.numpy()
        f.predict(u=u)
        f.update(y, HJacobian=lambda x: H, Hx=lambda x: x[:2])

    return reset, step


def filterpy_jukf_runner(model: TustinNet, cfg: EstimatorConfig) -> tuple[Callable, Callable]:
    """filterpy's UKF on the augmented state [x, psi] (all head parameters): 413 net calls per update."""
    psi0 = model.head_parameters.numpy().astype(float)
    n = 4 + psi0.size

    def fx(s: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = model.step_with_head(torch.from_numpy(s[:4])[None], torch.from_numpy(u)[None], torch.from_numpy(s[4:])[None])[0]
        return np.concatenate([x.numpy(), s[4:]])

    f = UnscentedKalmanFilter(n, 2, 0.01, hx=lambda s: s[:2], fx=fx, points=MerweScaledSigmaPoints(n, cfg.alpha, cfg.beta, cfg.kappa))
    f.Q = np.diag(np.r_[np.diag(np.array(cfg.Q)), np.full(psi0.size, cfg.psi_Q)])
    f.R = np.array(cfg.R)

    def reset(y0: np.ndarray) -> None:
        f.x = np.r_[y0[0], y0[1], 0.0, 0.0, psi0]
        f.P = np.diag(np.r_[np.diag(np.array(cfg.P0)), np.full(psi0.size, cfg.psi_P0)])

    def step(u: np.ndarray, y: np.ndarray) -> None:
        f.predict(u=u)
        f.update(y)

    return reset, step


def time_run(reset: Callable, step: Callable, us: np.ndarray, ys: np.ndarray, n: int, as_torch: bool) -> float:
    """Median wall time of one update over `n` updates, ms."""
    reset(ys[0])
    uu = torch.from_numpy(us) if as_torch else us
    yy = torch.from_numpy(ys) if as_torch else ys
    times = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter()
        step(uu[k], yy[k + 1])
        times[k] = time.perf_counter() - t0
    return float(np.median(times)) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=1000, help="updates per filter and run (default 1000)")
    ap.add_argument("--runs", type=int, default=5, help="runs; medians are taken over them (default 5)")
    ap.add_argument("--filterpy-jukf-updates", type=int, default=30, help="updates of filterpy's 206-state UKF per run (slow; default 30)")
    ap.add_argument("--model", help="Tustin-Net folder (default: the shipped one, else a random-weight net)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model, model_name = load_model(args.model)
    cfg = EstimatorConfig()
    us, ys = trajectory(model, args.updates + 1, np.random.default_rng(args.seed))
    runners = {
        "torch UKF": (torch_runner("ukf", model, cfg), True, args.updates),
        "torch EKF": (torch_runner("ekf", model, cfg), True, args.updates),
        "torch jUKF (all 202 head params)": (torch_runner("jukf", model, cfg), True, args.updates),
        "torch jUKF (biases only)": (torch_runner("jukf", model, EstimatorConfig(adapt="biases")), True, args.updates),
        "filterpy UKF": (filterpy_ukf_runner(model, cfg), False, args.updates),
        "filterpy EKF": (filterpy_ekf_runner(model, cfg), False, args.updates),
        "filterpy UKF on [x, psi] (206 states)": (filterpy_jukf_runner(model, cfg), False, args.filterpy_jukf_updates),
    }
    per_run: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(args.runs):
        for name, ((reset, step), as_torch, n) in runners.items():
            if n > 0:
                per_run[name].append(time_run(reset, step, us, ys, n, as_torch))
    med = {k: statistics.median(v) for k, v in per_run.items() if v}

    def ratio(base: str, ours: str) -> float | None:
        return med[base] / med[ours] if base in med and ours in med else None

    ratios = {
        "torch UKF": ratio("filterpy UKF", "torch UKF"),
        "torch EKF": ratio("filterpy EKF", "torch EKF"),
        "torch jUKF (all 202 head params)": ratio("filterpy UKF on [x, psi] (206 states)", "torch jUKF (all 202 head params)"),
    }
    print(f"model: {model_name}; {args.runs} runs x {args.updates} updates, 1 torch thread, shared 2-core machine (pid {os.getpid()})")
    print(f"{'filter':42} {'median ms/update':>17} {'filterpy / torch':>17}")
    for name, v in med.items():
        r = ratios.get(name)
        print(f"{name:42} {v:17.3f} {'' if r is None else f'{r:16.1f}x':>17}")
    ukf_ok = med["torch UKF"] <= UKF_TARGET_MS and med["torch UKF"] < med["filterpy UKF"]
    print(f"UKF target <= {UKF_TARGET_MS} ms and faster than filterpy: {'met' if ukf_ok else 'NOT met'}")
    print(
        json.dumps(
            {
                "bench": "estimation",
                "model": model_name,
                "runs": args.runs,
                "updates": args.updates,
                "median_ms": med,
                "speedup_vs_filterpy": ratios,
                "ukf_target_ms": UKF_TARGET_MS,
                "ukf_meets_target": ukf_ok,
                "jukf_target_ms": JUKF_TARGET_MS,
                "jukf_meets_target": med["torch jUKF (all 202 head params)"] <= JUKF_TARGET_MS,
                "jukf_biases_over_full": med["torch jUKF (biases only)"] / med["torch jUKF (all 202 head params)"],
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

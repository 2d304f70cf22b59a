"""One-step Jacobians of the shipped Tustin-Net, every way tnctl could compute them, side by side in one run.

    .venv/bin/python tools/bench_jacobian.py [--runs 5] [--calls 300]

Ways: the net's written-out forward mode (`step_jacobian`, the EKF's and the smoother-free tuner's), central
differences in one batched call and autograd with the identity (`tnctl.sim.jacobian`), and `torch.func`'s
`vmap(jacfwd)` and `vmap(jacrev)`, at batch 1 (the EKF) and 9 (a UKF's sigma points). One torch thread. Prints per
way and batch the median over runs of the median call time, its ratio to the written-out forward mode's of the same
run, the largest difference from it, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch

from tnctl.models.checkpoint import load_model, shipped_model
from tnctl.sim.jacobian import autograd_jacobian, central_differences


def median_us(fn: Callable[[], object], calls: int) -> float:
    for _ in range(20):
        fn()
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--calls", type=int, default=300)
    args = p.parse_args()
    torch.set_num_threads(1)
    net = load_model(shipped_model("nominal"))

    def one(xi: torch.Tensor, ui: torch.Tensor) -> torch.Tensor:
        return net.step(xi[None], ui[None])[0]

    jf, jr = torch.func.vmap(torch.func.jacfwd(one)), torch.func.vmap(torch.func.jacrev(one))
    results: dict[str, dict[str, float]] = {}
    for b in (1, 9):
        g = torch.Generator().manual_seed(0)
        x, u = 0.3 * torch.randn(b, 4, generator=g, dtype=torch.float64), 0.3 * torch.randn(b, 2, generator=g, dtype=torch.float64)
        with torch.no_grad():
            _, ref = net.step_jacobian(x, u)
        ways: dict[str, Callable[[], torch.Tensor]] = {
            "forward mode, written out": lambda x=x, u=u: net.step_jacobian(x, u)[1],
            "central differences": lambda x=x, u=u: central_differences(net.step, x, u, 1e-6, center=True)[1],
            "autograd, identity": lambda x=x, u=u: autograd_jacobian(net.step, x, u)[1],
            "vmap(jacfwd)": lambda x=x, u=u: jf(x, u),
            "vmap(jacrev)": lambda x=x, u=u: jr(x, u),
        }
        runs: dict[str, list[float]] = {k: [] for k in ways}
        for _ in range(args.runs):  # the ways alternate within each run: a loaded machine loads them alike
            for name, fn in ways.items():
                with torch.no_grad() if name in ("forward mode, written out", "central differences") else torch.enable_grad():
                    runs[name].append(median_us(fn, args.calls))
        base = statistics.median(runs["forward mode, written out"])
        print(f"batch {b}:")
        for name, fn in ways.items():
            us = statistics.median(runs[name])
            err = float((fn().detach() - ref).abs().max())
            results[f"{name} b{b}"] = {"us": round(us, 1), "ratio": round(us / base, 2), "max_abs_diff": err}
            print(f"  {name:28} {us:8.1f} us  {us / base:5.2f}x  max |diff| {err:.1e}")
    print(json.dumps({"bench": "jacobian", "runs": args.runs, "calls": args.calls, "results": results}))


if __name__ == "__main__":
    main()

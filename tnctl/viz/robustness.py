"""Figures of the robustness score: success against the swept value, one line per controller."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol


class Criterion(Protocol):
    """What a plot reads of a criterion (`tnctl.experiments.robustness.Criterion`, a frozen dataclass, is one)."""

    @property
    def name(self) -> str: ...

    @property
    def label(self) -> str: ...

    @property
    def scored(self) -> bool: ...


def plot(result: dict[str, Any], criterion: Criterion, path: str | Path) -> list[Path]:
    """Success vs the swept value, one line per controller: `path` (PNG) and a PDF beside it; returns both."""
    from tnctl.viz.figures import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for name, r in result["controllers"].items():
        c = r["criteria"][criterion.name]
        ax.plot(c["values"], c["success"], marker="o", label=f"{name} ({c['fraction']:.2f})")
    target = list(result["config"]["target"])
    at = ", ".join(f"θ{i + 1} = {v:g}" for i, v in enumerate(target))
    where = "upright" if not any(target) else f"set point {at} rad"
    scored = "" if criterion.scored else " (not in the score)"
    cfg = result["config"]
    ax.set_title(
        f"robustness: {criterion.name}{scored}, {where}\n{cfg['seeds']} seed(s) per point, {cfg['duration']:g} s episodes", fontsize=10
    )
    ax.set_xlabel(criterion.label)
    ax.set_ylabel("success fraction")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_model(result: dict[str, Any], path: str | Path) -> list[Path]:
    """The Model [%] set: success per parameter (rows) and factor (columns), one panel per controller; PNG and PDF."""
    import numpy as np

    from tnctl.viz.figures import pyplot, save_figure

    plt = pyplot()
    ctrls = result["controllers"]
    names = [c for c in next(iter(ctrls.values()))["criteria"] if c.startswith("model:")]
    factors = ctrls[next(iter(ctrls))]["criteria"][names[0]]["values"]
    fig, axes = plt.subplots(1, len(ctrls), figsize=(2.2 + 2.6 * len(ctrls), 0.9 + 0.32 * len(names)), squeeze=False, sharey=True)
    for ax, (ctrl, r) in zip(axes[0], ctrls.items(), strict=True):
        grid = np.array([r["criteria"][n]["success"] for n in names])
        ax.imshow(grid, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto", extent=(factors[0], factors[-1], len(names) - 0.5, -0.5))
        ax.set_title(f"{ctrl}\nModel [%] {r.get('model_percent', float('nan')):.1f}", fontsize=9)
        ax.set_xlabel("factor on the parameter")
        ax.set_yticks(range(len(names)))
        ax.set_yticklabels([n[len("model:") :] for n in names], fontsize=7)
    fig.suptitle("Model [%]: success (green) with one physical parameter scaled, the controllers' model nominal", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)

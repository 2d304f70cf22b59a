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

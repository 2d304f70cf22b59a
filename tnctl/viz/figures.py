"""Figures for a paper: each saved as PNG and as PDF beside it, with wrapped angles and the markers a reader needs.

- `save_figure(fig, "x.png")` writes `x.png` and `x.pdf` (`FORMATS`), each to a temp file beside
  it, renamed only once both are drawn: a failure leaves neither half-written.
- Angles are wrapped into one turn (`wrap`: `[centre - pi, centre + pi)`, centre 0 by default) and
  `wrapped_line` breaks the line where it wraps, so no vertical jump crosses the plot.
- `target_lines`, `limit_lines` and `event_markers` draw the set point (dashed), the torque limits
  and vertical markers at switches, releases, divergence and the settle time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tnctl.sim.io import atomic_path
from tnctl.sim.model import DEFAULT_MECHANISM
from tnctl.viz.events import episode_events, event_kind, outcome_events

#: The file formats of every figure: a PNG to look at and a PDF (vector) for the paper, same stem.
FORMATS = ("png", "pdf")
#: Marker style per event kind: colour, line style, legend label.
MARKERS = {
    "switch": ("tab:purple", "-.", "plant switch"),
    "release": ("black", "-.", "release"),
    "diverged": ("tab:red", "-", "diverged"),
    "settled": ("tab:green", ":", "settled"),
}


def pyplot() -> Any:
    """matplotlib's pyplot on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_paths(path: str | Path) -> tuple[Path, ...]:
    """The files `save_figure(fig, path)` writes: `path` with each suffix of `FORMATS`."""
    path = Path(path)
    return tuple(path.with_suffix(f".{fmt}") for fmt in FORMATS)


def save_figure(fig: Any, path: str | Path, dpi: int = 110) -> list[Path]:
    """Save `fig` as PNG and PDF (`figure_paths(path)`), close it; returns the paths written.

    Both go to temp files first and are renamed together, so a failed save (disk full, a drawing
    error) leaves no new file of the pair. The PDF carries no creation date: same figure, same bytes.
    """
    plt = pyplot()
    import matplotlib
    from matplotlib.layout_engine import PlaceHolderLayoutEngine

    paths = figure_paths(path)
    # `fig.tight_layout()` leaves a placeholder layout engine behind, and with any engine set `savefig` draws the
    # whole figure once without rendering before it draws it for real; the layout is done, so drop the engine.
    # (`None` reads the rc settings: with autolayout or constrained layout on there, it would install a real engine.)
    if isinstance(fig.get_layout_engine(), PlaceHolderLayoutEngine):
        with matplotlib.rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
            fig.set_layout_engine(None)
    try:
        with contextlib.ExitStack() as stack:
            for p in paths:
                tmp = stack.enter_context(atomic_path(p))
                fmt = p.suffix[1:]
                fig.savefig(tmp, dpi=dpi, format=fmt, metadata={"CreationDate": None} if fmt == "pdf" else None)
    finally:
        plt.close(fig)
    return list(paths)


# -- angles -----------------------------------------------------------------------------------------
def wrap(angle: np.ndarray | float, centre: float = 0.0) -> np.ndarray:
    """`angle` into `[centre - pi, centre + pi)`."""
    return (np.asarray(angle, dtype=float) - centre + np.pi) % (2 * np.pi) - np.pi + centre


def wrapped_line(t: np.ndarray, angle: np.ndarray, centre: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """`(t, wrapped angle)` with a NaN gap inserted wherever the wrapped angle jumps by more than pi.

    Without it, a line through a wrap would draw a full-height vertical stroke at every crossing.
    """
    t = np.asarray(t, dtype=float)
    w = wrap(angle, centre)
    jumps = np.flatnonzero(np.abs(np.diff(w)) > np.pi) + 1
    return np.insert(t, jumps, 0.5 * (t[jumps - 1] + t[jumps])), np.insert(w, jumps, np.nan)


def position_line(t: np.ndarray, q: np.ndarray, angular: bool = True, centre: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """`wrapped_line` for a hinge's angle; a slide's length as it is (`(t, q)`: it never wraps)."""
    if angular:
        return wrapped_line(t, q, centre)
    return np.asarray(t, dtype=float), np.asarray(q, dtype=float)


def angle_ticks(ax: Any, centre: float = 0.0, axis: str = "y") -> None:
    """Ticks at multiples of pi/2 over the wrapped range, labelled in pi."""
    ticks = centre + np.pi * np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    labels = [_pi_label(v) for v in ticks]
    (ax.set_yticks if axis == "y" else ax.set_xticks)(ticks, labels)


def _pi_label(v: float) -> str:
    k = round(2 * v / np.pi)
    return {0: "0", 1: "π/2", -1: "-π/2", 2: "π", -2: "-π", 3: "3π/2", 4: "2π"}.get(k, f"{k / 2:g}π")


# -- markers ----------------------------------------------------------------------------------------
def target_lines(ax: Any, values: Iterable[float], colors: Iterable[Any], labels: Iterable[str], centre: float = 0.0) -> None:
    """Dashed horizontal lines at the set point (wrapped like the angles), one per angle."""
    for v, c, lab in zip(values, colors, labels, strict=True):
        ax.axhline(float(wrap(v, centre)), color=c, ls="--", lw=1.0, alpha=0.8, label=lab, zorder=1)


def limit_lines(ax: Any, lo: Iterable[float], hi: Iterable[float], label: str = "torque limit") -> None:
    """Dotted horizontal lines at the torque limits (each distinct value once), one legend entry."""
    for i, v in enumerate(sorted({float(x) for x in (*lo, *hi)})):
        ax.axhline(v, color="tab:red", ls=(0, (2, 2)), lw=0.9, alpha=0.7, label=label if i == 0 else None, zorder=1)


def control_events(metrics: Mapping[str, Any]) -> list[tuple[float, str]]:
    """`(time, kind)` markers of a `tnctl control --json` metrics dict: its events (switches, divergence),
    the settings' switches (also when the events list lacks them) and the settle time."""
    out = {(round(t, 9), event_kind(text)) for t, text, _ in episode_events(metrics.get("events", []))}
    for sw in metrics.get("settings", {}).get("switches", []) or []:
        out.add((round(float(sw[0]), 9), "switch"))
    for t, text, _ in outcome_events(metrics, float(metrics.get("duration_s", 0.0))):
        if text.startswith("settled"):
            out.add((round(t, 9), "settled"))
    return sorted(out)


def event_markers(axes: Iterable[Any], events: Iterable[tuple[float, str]], settle_color: Any = None, legend: bool = True) -> None:
    """Vertical lines at `(time, kind)` events on every axis, labelled once on the first axis for its legend.

    Args:
        settle_color: colour of the "settled" marker (e.g. the run's own colour when several runs share the axes).
    """
    events = [(t, kind) for t, kind in events if kind in MARKERS]
    for i, ax in enumerate(axes):
        seen: set[str] = set()
        for t, kind in events:
            color, ls, label = MARKERS[kind]
            if kind == "settled" and settle_color is not None:
                color = settle_color
            show = legend and i == 0 and kind not in seen
            seen.add(kind)
            ax.axvline(t, color=color, ls=ls, lw=1.0, alpha=0.8, label=label if show else None, zorder=1)


def outcome_text(metrics: Mapping[str, Any], reason: bool = True) -> str:
    """ "success, settled 1.23 s" or "FAILED: <reason>" from a metrics dict (as reported, not recomputed).

    Args:
        reason: add the failure reason (`failure_reason`, or a diverged status); False for a legend entry.
    """
    if metrics.get("success"):
        settle = metrics.get("settle_time_s")
        return "success" + ("" if settle is None else f", settled {settle:.2f} s")
    why = metrics.get("failure_reason") or (f"episode {metrics['status']}" if metrics.get("status", "ok") != "ok" else "")
    return "FAILED" + (f": {why}" if why and reason else "")


def title_lines(*lines: str, width: int = 100) -> str:
    """Title lines, each wrapped at `width` characters so that a long scenario or reason stays inside the figure."""
    import textwrap

    return "\n".join(textwrap.fill(line, width) for line in lines if line)


def scenario_text(settings: Mapping[str, Any]) -> str:
    """ "changed plant (+ overrides), target shoulder = 0.7, elbow = -1.4 rad, switch at 5 s to changed" from settings."""
    mech = settings.get("mechanism", DEFAULT_MECHANISM)
    parts = [f"{settings.get('params', 'nominal')} {'plant' if mech == DEFAULT_MECHANISM else Path(str(mech)).stem}"]
    extra = [*settings.get("sets", []), *settings.get("plant_sets", [])]
    if extra:
        parts[0] += f" ({', '.join(extra)})"
    target = settings.get("target")
    if isinstance(target, Mapping):
        at = ", ".join(f"{name} = {v:g}" for name, v in target.items())
        parts.append("target upright" if not any(target.values()) else f"target {at} rad")
    for sw in settings.get("switches", []) or []:
        parts.append(f"switch at {sw[0]:g} s to {sw[1] or 'base'}{' ' + ' '.join(sw[2]) if sw[2] else ''}")
    return ", ".join(parts)


def torque_limits(settings: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The plant's torque limits at the start of a control run, from its settings (None if they do not say)."""
    if "params" not in settings:
        return None
    from tnctl.sim.model import PlantSpec, build

    sets = (*settings.get("sets", []), *settings.get("plant_sets", []))
    spec = PlantSpec(params=settings["params"], sets=tuple(sets), mechanism=settings.get("mechanism", DEFAULT_MECHANISM))
    mech = build(spec).mechanism
    return mech.torque_min, mech.torque_max

"""Figures and recordings of the prediction tests (`tnctl evaluate`): measured, true and predicted angles of
one free fall and one closed-loop episode, and the RMSE against the prediction horizon."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tnctl.learning.evaluation import Trace as PredictionTrace

#: The figures of `tnctl evaluate --plots DIR` (PNG; a PDF beside each, `tnctl.viz.figures.FORMATS`).
PLOTS = ("free_fall.png", "closed_loop.png", "rmse_by_step.png")


#: The equilibrium each trace's angles are wrapped around (and marked at): a free fall comes to rest hanging
#: (theta1 = pi, theta2 = 0), so its theta1 is shown on [0, 2 pi) and does not wrap at every swing through pi.
WRAP_CENTRES = {"free_fall": (np.pi, 0.0), "closed_loop": (0.0, 0.0)}
REST_LABELS = {"free_fall": "hanging (rest)", "closed_loop": "upright"}


def write_plots(
    folder: Path,
    tr: list[PredictionTrace],
    result: dict,
    *,
    dt: float | None = None,
    joints: Sequence[str] | None = None,
    angular: Sequence[bool] | None = None,
) -> list[Path]:
    """Measured, true and predicted angles of each trace (wrapped), and the RMSE against the prediction horizon in s.

    Args:
        dt: the step of the data, s (default: from the traces' times).
        angular: per joint, whether its position is an angle (None: every one); a slide's length is drawn
            unwrapped, around 0, in m.
    Returns:
        The files written (PNG and PDF of each of `PLOTS`).
    """
    from tnctl.viz.figures import angle_ticks, position_line, pyplot, save_figure

    plt = pyplot()
    out: list[Path] = []
    source = _source_text(result)
    for t in tr:
        centres = WRAP_CENTRES.get(t.name, (0.0,) * t.true.shape[1])
        fig, axes = plt.subplots(t.true.shape[1], 1, figsize=(9, 5.5), sharex=True)
        for j, ax in enumerate(np.atleast_1d(axes)):
            ang = angular is None or bool(angular[j])
            c = (centres[j] if j < len(centres) else 0.0) if ang else 0.0  # a slide rests where it stops, not hanging
            ax.plot(*position_line(t.time, t.measured[:, j], ang, c), color="0.6", lw=0.8, label="measured")
            ax.plot(*position_line(t.time, t.true[:, j], ang, c), color="C0", lw=1.2, label="true")
            for a, b in t.segments:
                first = a == t.segments[0][0]
                ax.plot(
                    *position_line(t.time[a:b], t.predicted[a:b, j], ang, c),
                    color="C2",
                    lw=1.2,
                    ls="--",
                    label="predicted" if first else None,
                )
            ax.axhline(c, color="0.3", ls=":", lw=0.8, label=REST_LABELS.get(t.name) if j == 0 else None, zorder=1)
            if t.name == "free_fall" and ang:
                ax.set_ylim(c - np.pi, c + np.pi)
                angle_ticks(ax, c)
            ax.set_ylabel(f"{joints[j] if joints is not None else f'theta{j + 1}'} ({'rad, wrapped' if ang else 'm'})")
            ax.grid(alpha=0.3)
        np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=8)
        np.atleast_1d(axes)[-1].set_xlabel("time in episode (s)")
        title = "free fall: one long prediction from the true state" if t.name == "free_fall" else "closed loop (LQR): 50-step predictions"
        fig.suptitle(f"{title} (episode {t.episode})\n{source}", fontsize=10)
        fig.tight_layout()
        out += save_figure(fig, folder / f"{t.name}.png")
    step = dt if dt is not None else next((float(t.time[1] - t.time[0]) for t in tr if len(t.time) > 1), 0.01)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, label in (("closed_loop", "closed loop (LQR)"), ("free_fall", "free fall")):
        vals = [np.nan if v is None else v for v in result["rmse_by_step"][name]]
        if vals:
            ax.semilogy(np.arange(1, len(vals) + 1) * step, vals, label=label)
    for steps, what in ((5, "MPC horizon"), (50, "paper's 0.5 s"), (100, "free-fall 1 s")):
        ax.axvline(steps * step, color="0.5", ls=":", lw=0.8)
        ax.text(steps * step, 1.0, f" {steps} steps: {what}", transform=ax.get_xaxis_transform(), fontsize=7, va="top", rotation=90)
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("angle RMSE (rad)" if angular is None or all(angular) else "position RMSE (rad; m on a slide)")
    ax.set_title(f"angle RMSE against the prediction horizon\n{source}", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    out += save_figure(fig, folder / "rmse_by_step.png")
    return out


def _source_text(result: dict) -> str:
    """ "model tn_nominal (tn) on data dataset (seed 10000)" for the titles."""
    model, data = result.get("model", {}), result.get("data", {})
    seed = data.get("seed")
    return f"model {Path(str(model.get('path', '?'))).name} ({model.get('arch', '?')}) on data {Path(str(data.get('path', '?'))).name}" + (
        "" if seed is None else f" (seed {seed})"
    )


def write_recording(
    path: str | Path, tr: list[PredictionTrace], *, joints: Sequence[str] | None = None, properties: dict | None = None
) -> None:
    """Measured, true and predicted positions per trace under `/eval/<trace>/<true|measured|predicted>/<joint>`,
    one plot per trace (`joints`: the mechanism's joint names; default `theta1, theta2, ...`)."""
    import rerun.blueprint as rrb

    from tnctl.viz.recording import COLORS, Recording

    views = []
    for t in tr:
        views.append(rrb.TimeSeriesView(name=f"{t.name} (rad)", origin=f"/eval/{t.name}"))
    with Recording(path, rrb.Blueprint(rrb.Vertical(*views)), properties=properties) as rec:
        for t in tr:
            names = list(joints) if joints is not None else [f"theta{j + 1}" for j in range(t.true.shape[1])]
            for j, name in enumerate(names):
                for label, arr, color in (("true", t.true, COLORS["true"]), ("measured", t.measured, COLORS["measured"])):
                    entity = f"/eval/{t.name}/{label}/{name}"
                    rec.series_style(entity, f"{name} {label}", color)
                    rec.scalars(entity, t.time, arr[:, j])
                entity = f"/eval/{t.name}/predicted/{name}"
                rec.series_style(entity, f"{name} predicted", COLORS["prediction"])
                ok = np.isfinite(t.predicted[:, j])
                rec.scalars(entity, t.time[ok], t.predicted[ok, j])

"""Recordings and figures of estimation runs: truth and measurements plus, per estimator, the estimate with
its +-2 sigma band, the error norm and the jUKF's head change (docs/recordings.md, "estimate")."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun.blueprint as rrb

from tnctl.estimation.replay import EstimationTrace
from tnctl.sim.conventions import STATE_FIELDS, state_error
from tnctl.sim.episode import Episode
from tnctl.sim.mechanism import Mechanism, state_units

if TYPE_CHECKING:
    from tnctl.viz.recording import Drawn, LiveSink

COLORS = {"ukf": (230, 120, 30), "ekf": (150, 60, 200), "jukf": (40, 170, 90)}


def _band_paths(kind: str, name: str) -> tuple[str, str, str]:
    base = f"/estimate/{kind}/{name}"
    return base, base + "_upper", base + "_lower"


def estimate_blueprint(
    mechanism: Mechanism, kinds: list[str], psi_kinds: tuple[str, ...] | list[str] = (), target: bool = False
) -> rrb.Blueprint:
    """One plot per state (truth, measurement, each estimator with its +-2 sigma band), the error 2-norms,
    the torques with their limits, the jUKF's head change, beside the 3D view and the events."""
    import rerun.blueprint as rrb

    from tnctl.viz.recording import torque_view

    views = []
    n = mechanism.n
    units = mechanism.state_units
    for i, name in enumerate(mechanism.state_fields):
        contents = [f"+ /state/{name}"]
        if i < n:  # positions: also measured, and the set point
            contents += [f"+ /measurement/{name}"] + ([f"+ /target/{name}"] if target else [])
        for kind in kinds:
            contents += [f"+ {p}" for p in _band_paths(kind, name)]
        views.append(rrb.TimeSeriesView(name=f"{name} ({units[i]})", origin="/", contents=contents))
    # One rule per estimator: a `*` inside a path is no wildcard in rerun's queries.
    norms = [f"+ /estimate/{k}/error_norm" for k in kinds]
    views += [rrb.TimeSeriesView(name="estimation error 2-norm", origin="/estimate", contents=norms), torque_view()]
    if psi_kinds:
        psi = [f"+ /estimate/{k}/psi_change_norm" for k in psi_kinds]
        views.append(rrb.TimeSeriesView(name="|psi - psi0|", origin="/estimate", contents=psi))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(name=mechanism.name, origin="/world"), rrb.TextLogView(name="events", origin="/events")),
            rrb.Grid(*views),
            column_shares=[1, 3],
        ),
        collapse_panels=True,
    )


def write_rrd(
    path: str | Path | None,
    ep: Episode,
    plant: Drawn,
    traces: list[EstimationTrace],
    *,
    target: tuple[float, ...] | None = None,
    properties: dict | None = None,
    live: LiveSink | None = None,
) -> None:
    """Truth and measurements (tnctl/recording.py paths) plus `/estimate/<kind>/...` per estimator.

    Args:
        path: the `.rrd` (None: none, the recording goes to `live` alone).
        target: the LQR's set point, drawn beside the angles (None: no set point, e.g. a free fall).
        properties: recording properties (`tnctl.viz.recording.run_properties`).
        live: a live stream the episode went to as it ran (`tnctl.viz.live`): it gets the rows it lacks.
    """
    from tnctl.viz.recording import Recording, log_episode

    mech = plant.mechanism
    blueprint = estimate_blueprint(mech, [tr.kind for tr in traces], [tr.kind for tr in traces if tr.kind == "jukf"], target is not None)
    name = getattr(live, "name", None) if path is None else None
    with Recording(path, blueprint, properties=properties, name=name, live=live) as rec:
        log_episode(rec, ep, plant, target=target)
        for tr in traces:
            color = COLORS[tr.kind]
            r, g, b = (int(0.5 * c + 0.5 * 255) for c in color)
            faint = (r, g, b)
            for i, name in enumerate(mech.state_fields):
                mean, upper, lower = _band_paths(tr.kind, name)
                rec.series_style(mean, f"{name} {tr.kind}", color)
                rec.scalars(mean, ep.time, tr.estimate[:, i])
                rec.series_style(upper, f"{name} {tr.kind} +2 sigma", faint, width=0.8)
                rec.scalars(upper, ep.time, tr.estimate[:, i] + 2.0 * tr.std[:, i])
                rec.series_style(lower, f"{name} {tr.kind} -2 sigma", faint, width=0.8)
                rec.scalars(lower, ep.time, tr.estimate[:, i] - 2.0 * tr.std[:, i])
            norm_path = f"/estimate/{tr.kind}/error_norm"
            rec.series_style(norm_path, f"{tr.kind} |x_hat - x|", color)
            rec.scalars(norm_path, ep.time, np.linalg.norm(state_error(tr.estimate, ep.true_state, mech.angular), axis=1))
            if tr.kind == "jukf" and tr.extra.size:
                psi_path = f"/estimate/{tr.kind}/psi_change_norm"
                rec.series_style(psi_path, f"{tr.kind} |psi - psi0|", color)
                rec.scalars(psi_path, ep.time, np.linalg.norm(tr.extra - tr.extra[0], axis=1))


#: The figures of `--plots DIR` (PNG; a PDF beside each, `tnctl.viz.figures.FORMATS`).
PLOT_FILES = ("estimation_error.png", "estimation_error_norm.png")


def write_plots(
    folder: str | Path,
    ep: Episode,
    traces: list[EstimationTrace],
    *,
    skip: float = 0.0,
    scenario: str = "",
    fields: tuple[str, ...] = STATE_FIELDS,
    angular: tuple[bool, ...] | None = None,
) -> list[Path]:
    """The paper's figure: the estimation error per state and its 2-norm over time, one line per estimator.

    The y-limits fit what follows `skip` (what the RMSEs measure), so the start transient does not
    flatten the rest; the skipped part is shaded and, where it goes off scale, says how far.

    Args:
        skip: s at the start left out of the metrics (`--skip`).
        scenario: the episode, for the titles (e.g. "lqr scenario, nominal plant, tn model").
        fields: the state's names (the mechanism's `state_fields`).
        angular: per joint, whether its position is an angle (`Mechanism.angular`; None: every one): a slide's
            error is not wrapped and is labelled in m.
    Returns:
        The files written (PNG and PDF of each of `PLOT_FILES`).
    """
    from tnctl.viz.figures import pyplot, save_figure

    plt = pyplot()
    out: list[Path] = []
    late = ep.time >= skip - 1e-9
    n = len(fields) // 2
    angular = (True,) * n if angular is None else angular
    units = state_units(angular)
    errors = [state_error(tr.estimate, ep.true_state, angular) for tr in traces]
    suffix = f"\n{scenario}" if scenario else ""
    fig, axes = plt.subplots(2 * n, 1, figsize=(8, 2.1 * n + 4.3), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, fields, strict=True)):
        for z, (tr, err) in enumerate(zip(traces, errors, strict=True)):
            ax.plot(ep.time, err[:, i], label=tr.kind.upper(), **_style(z, tr.kind))
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_ylabel(f"{name} error\n({units[i]})")
        ax.grid(alpha=0.3)
        if skip > 0:
            peak = max(float(np.abs(e[late, i]).max()) for e in errors)
            _fit_after_skip(ax, skip, max(1.25 * peak, 1e-6), max(float(np.abs(e[:, i]).max()) for e in errors), symmetric=True)
    axes[0].legend(loc="upper right")
    axes[0].set_title("estimation error" + suffix, fontsize=10)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    out += save_figure(fig, Path(folder) / PLOT_FILES[0])
    fig, ax = plt.subplots(figsize=(8, 3.8))
    norms = [np.linalg.norm(e, axis=1) for e in errors]
    for z, (tr, norm) in enumerate(zip(traces, norms, strict=True)):
        ax.semilogy(ep.time, norm, label=tr.kind.upper(), **_style(z, tr.kind))
    if skip > 0:
        tail = np.concatenate([n[late] for n in norms])
        tail = tail[tail > 0]
        if len(tail):
            ax.set_ylim(0.5 * tail.min(), 2.0 * tail.max())
        _fit_after_skip(ax, skip, None, max(float(n.max()) for n in norms), symmetric=False)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|x_hat - x|_2")
    ax.set_title("estimation error 2-norm" + suffix, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    out += save_figure(fig, Path(folder) / PLOT_FILES[1])
    return out


def _fit_after_skip(ax: Any, skip: float, limit: float | None, peak: float, symmetric: bool) -> None:
    """Shade `[0, skip]`; with `limit`, y-limits +-limit; say how far the skipped start goes off scale."""
    ax.axvspan(0.0, skip, color="0.85", alpha=0.5, lw=0, zorder=0, label=f"first {skip:g} s: not in the RMSE")
    if limit is not None and symmetric:
        ax.set_ylim(-limit, limit)
    top = ax.get_ylim()[1]
    if peak > top:
        ax.text(skip, top, f" start off scale (|peak| {peak:.3g})", fontsize=7, va="top", ha="left", color="0.3")


def _style(z: int, kind: str) -> dict:
    """Solid (wide), dashed, dotted in the order named, each drawn over the previous: coinciding curves stay visible."""
    return {"color": tuple(c / 255 for c in COLORS[kind]), "lw": 1.8 if z == 0 else 1.0, "ls": ("-", "--", ":")[z % 3], "zorder": 2 + z}

"""Recordings and figures of closed-loop runs: the episode plus estimates, MPC predictions, cost parts, solver
statistics, adaptation and timing (docs/recordings.md, "control"), and the viewer's layout for them."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import rerun.blueprint as rrb

from tnctl.control.controllers import TIMING_PARTS, ControlTrace
from tnctl.control.ilqr import Plan
from tnctl.control.mpc_config import COST_PARTS, state_violation
from tnctl.sim.energy import mechanical_energy
from tnctl.sim.episode import Episode
from tnctl.sim.kinematics import Skeleton
from tnctl.sim.mechanism import Mechanism, state_units
from tnctl.viz.events import outcome_events
from tnctl.viz.recording import COLORS, Drawn, Recording, log_episode, run_properties, skeleton, torque_view, unit_label


class ControlRun(Protocol):
    """What a closed-loop run hands to its recording (`tnctl.experiments.closed_loop.ControlResult` is one)."""

    episode: Episode
    trace: ControlTrace
    metrics: dict

    @property
    def plant(self) -> Drawn: ...

    settings: Any


def log_control(rec: Recording, result: ControlRun) -> None:
    """The episode (`log_episode`, with the set point and the outcome events) plus estimates, MPC
    predictions, solver statistics, cost parts, adaptation and timing (docs/recordings.md)."""
    ep, plant = result.episode, result.plant
    mech = plant.mechanism
    n = mech.n
    log_episode(rec, ep, plant, target=result.settings.target, extra_events=outcome_events(result.metrics, float(ep.time[-1])))
    arr = result.trace.arrays()
    t = arr["time"]
    if len(t) == 0:
        return
    est = arr["estimate"][:, : 2 * n]
    for i, name in enumerate(mech.state_fields):
        rec.series_style(f"/estimate/{name}", f"{name} estimate", COLORS["estimate"])
        rec.scalars(f"/estimate/{name}", t, est[:, i])
    bodies = skeleton(plant)
    rec.strips("/world/estimate", t, bodies.strips(est[:, :n]), COLORS["estimate"], radius=0.006)
    for i, part in enumerate(TIMING_PARTS):
        rec.scalars(f"/timing/{part}_ms", t, arr["timing"][:, i] * 1e3)
    plan = getattr(result, "plan", None)
    if plan is not None:
        _log_swingup(rec, result, plan, bodies)
    if arr["estimate"].shape[1] > 2 * n:  # joint estimator: how far the adapted head has moved, and its biases
        psi = arr["estimate"][:, 2 * n :]
        rec.scalars("/adaptation/psi_change_norm", t, np.linalg.norm(psi - psi[0], axis=1))
    if "predicted" not in arr:
        return
    pred = arr["predicted"]  # (T, N + 1, 2n)
    horizon = pred.shape[1] - 1
    dt = float(ep.time[1] - ep.time[0]) if len(ep.time) > 1 else 0.01
    for i, name in enumerate(mech.joint_names):
        # Where the MPC expected the position to be at the end of its horizon, drawn at that time.
        rec.series_style(f"/prediction/{name}", f"{name} predicted {horizon} steps ahead", COLORS["prediction"])
        rec.scalars(f"/prediction/{name}", t + horizon * dt, pred[:, -1, i])
    pts = bodies.points(pred[:, :, :n])  # (T, N + 1, P, 3)
    strips = pts[:, 1:] if bodies.is_chain else pts[:, 1:].reshape(len(t), -1, 2, 3)
    rec.strips("/world/prediction/mechanism", t, strips, COLORS["prediction"], radius=0.004)
    rec.strips("/world/prediction/tip", t, pts[:, :, -1, :], COLORS["prediction"], radius=0.003)
    for i, part in enumerate((*COST_PARTS, "total")):
        rec.scalars(f"/mpc/cost/{part}", t, arr["cost"][:, i])
    rec.scalars("/mpc/iterations", t, arr["iterations"])
    rec.scalars("/mpc/qp_iterations", t, arr["qp_iterations"])
    rec.scalars("/mpc/fallback", t, arr["fallback"].astype(float))
    # the state bounds: how far the plan's prediction and the plant's true positions go beyond them, rad
    rec.scalars("/mpc/predicted_violation", t, arr["predicted_violation"])
    rec.scalars("/mpc/violation", t, state_violation(ep.true_state[result.trace.steps(dt), :n], result.settings.mpc))
    rec.scalars("/mpc/constraint_active", t, arr["constraint_active"].astype(float))


def _log_swingup(rec: Recording, result: ControlRun, plan: Plan, bodies: Skeleton) -> None:
    """A swing-up's plan beside what the plant did: `/plan/<state>` series, a `/world/plan` ghost of the mechanism
    along it, and `/energy/plant` against `/energy/target` (the upright at rest), J."""
    ep, mech = result.episode, result.plant.mechanism
    n = mech.n
    dt = float(ep.time[1] - ep.time[0]) if len(ep.time) > 1 else 0.01
    t_plan = np.arange(plan.x.shape[0]) * dt
    for i, name in enumerate(mech.state_fields):
        rec.series_style(f"/plan/{name}", f"{name} planned", COLORS["plan"])
        rec.scalars(f"/plan/{name}", t_plan, plan.x[:, i])
    rec.strips("/world/plan", t_plan, bodies.strips(plan.x[:, :n]), COLORS["plan"], radius=0.005)
    model = result.plant.model
    target = np.concatenate([np.asarray(result.settings.target, dtype=float), np.zeros(n)])
    rec.series_style("/energy/plant", "energy (true state)", COLORS["true"])
    rec.scalars("/energy/plant", ep.time, mechanical_energy(model, mech, ep.true_state))
    rec.constant(
        "/energy/target", ep.time, float(mechanical_energy(model, mech, target[None])[0]), "energy at the target", COLORS["target"]
    )


def control_properties(result: ControlRun, command: str = "control") -> dict[str, Mapping[str, Any]]:
    """The recording properties of a closed-loop run: the command, its settings, the model and the outcome."""
    m = result.metrics
    outcome = {k: m[k] for k in ("success", "status", "settle_time_s", "failure_reason", "cost", "steady_offset") if k in m}
    settings = m["settings"] if "settings" in m else result.settings.to_dict(result.plant.mechanism)
    return run_properties(command, settings, model=m.get("model"), outcome=outcome)


def control_blueprint(mechanism: Mechanism, adaptation: bool = True, swingup: bool = False) -> rrb.Blueprint:
    """3D view (true, estimated and predicted mechanisms) and events beside position (with the set point), velocity
    and torque (with the limits) plots, and tabs for the MPC's cost and solver statistics, the time per step and,
    with `adaptation`, the jUKF's head change; with `swingup`, the plan beside the positions and velocities, and a
    tab of the energy against its target."""
    n = mechanism.n
    positions, speeds = mechanism.state_fields[:n], mechanism.state_fields[n:]
    angles = [f"+ /state/{f}" for f in positions] + ["+ /measurement/**"] + [f"+ /estimate/{f}" for f in positions]
    angles += ["+ /prediction/**", "+ /target/**"] + [f"+ /plan/{f}" for f in positions if swingup]
    velocities = [f"+ /state/{f}" for f in speeds] + [f"+ /estimate/{f}" for f in speeds] + [f"+ /plan/{f}" for f in speeds if swingup]
    tabs = [rrb.TimeSeriesView(name="energy (J)", origin="/energy")] * swingup + [
        rrb.TimeSeriesView(name="MPC cost", origin="/mpc/cost"),
        rrb.TimeSeriesView(name="MPC iterations, QP iterations, fallback", origin="/mpc", contents=["+ $origin/**", "- /mpc/cost/**"]),
        rrb.TimeSeriesView(name="time per step (ms)", origin="/timing"),
    ]
    if adaptation:
        tabs.append(rrb.TimeSeriesView(name="adaptation |psi - psi0|", origin="/adaptation"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name=mechanism.name, origin="/world"),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name=f"positions ({unit_label(mechanism.position_units)})", origin="/", contents=angles),
                rrb.TimeSeriesView(name=f"velocities ({unit_label(mechanism.velocity_units)})", origin="/", contents=velocities),
                torque_view(mechanism=mechanism),
                rrb.Tabs(*tabs),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


# -- figures ------------------------------------------------------------------------------------------------
def _names(settings: Mapping[str, Any], n: int, m: int) -> tuple[list[str], list[str]]:
    """Joint and actuator names of a run from its settings (the target's keys; the limits' order), else by index."""
    target = settings.get("target")
    joints = list(target) if isinstance(target, Mapping) and len(target) == n else [f"θ{i + 1}" for i in range(n)]
    acts = settings.get("actuators")
    actuators = list(acts) if isinstance(acts, list) and len(acts) == m else (joints if m == n else [f"u{i + 1}" for i in range(m)])
    return joints, actuators


def _load_run(npz: Path) -> dict[str, np.ndarray]:
    with np.load(npz) as d:
        return {k: d[k] for k in d.files}


def plot_control(
    npz: Path,
    path: Path,
    title: str,
    *,
    metrics: dict[str, Any] | None = None,
    name: str = "",
    angular: tuple[bool, ...] | None = None,
) -> list[Path]:
    """The paper's control figure, PNG and PDF: angles (wrapped, estimates dotted, set point dashed), velocities,
    torques with their limits, and markers at switches and at the settle time.

    Args:
        metrics: the run's `tnctl control --json` metrics (settings, events, outcome); None: no markers.
        name: the experiment's name, first in the title.
        angular: per joint, whether its position is an angle (`Mechanism.angular`; None: every one): a slide's
            length is drawn as it is, not wrapped.
    Returns:
        The files written (`tnctl.viz.figures.figure_paths(path)`).
    """
    from tnctl.viz.figures import (
        angle_ticks,
        control_events,
        event_markers,
        limit_lines,
        outcome_text,
        position_line,
        pyplot,
        save_figure,
        scenario_text,
        target_lines,
        title_lines,
        torque_limits,
    )

    plt = pyplot()
    d = _load_run(npz)
    t, x, xh, u = d["time"], d["true_state"], d["estimate"], d["torque"]
    settings = (metrics or {}).get("settings", {})
    n, m = x.shape[1] // 2, u.shape[1]
    joints, actuators = _names(settings, n, m)
    ang = (True,) * n if angular is None else angular
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 7.5), sharex=True)
    for i, label in enumerate(joints):
        axes[0].plot(*position_line(t, x[:, i], ang[i]), color=f"C{i}", lw=1.4, label=label)
        axes[0].plot(*position_line(t[: len(xh)], xh[:, i], ang[i]), color=f"C{i}", lw=1.0, ls=":", label=f"{label} estimate")
    if isinstance(settings.get("target"), Mapping):
        target_lines(axes[0], list(settings["target"].values()), [f"C{i}" for i in range(n)], [f"{a} target" for a in joints])
    for i, label in enumerate(joints):
        axes[1].plot(t, x[:, n + i], color=f"C{i}", lw=1.4, label=f"{label} velocity")
        axes[1].plot(t[: len(xh)], xh[:, n + i], color=f"C{i}", lw=1.0, ls=":", label=f"{label} velocity estimate")
    axes[1].axhline(0.0, color="0.5", ls="--", lw=0.8, zorder=1)  # targets are held at rest
    for i, label in enumerate(actuators):
        axes[2].step(t[:-1], u[:, i], where="post", color=f"C{i}", lw=1.2, label=label)
    limits = torque_limits(settings)
    if limits is not None:
        limit_lines(axes[2], *limits)
    if metrics is not None:
        event_markers(axes, control_events(metrics))
    if all(ang):
        ylabels = ("angle, rad (wrapped)", "velocity, rad/s", "torque, N m")
    else:  # a slide's length and force beside the angles: units by kind, angles still wrapped
        ylabels = (
            "position, m" + (" / rad (wrapped)" if any(ang) else ""),
            "velocity, m/s" + (" / rad/s" if any(ang) else ""),
            "force, N / torque, N m",
        )
    for ax, lab in zip(axes, ylabels, strict=True):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="best")
    wrapped = np.concatenate([position_line(t, x[:, i], True)[1] for i in range(n) if ang[i]] or [np.zeros(1)])
    # A run that swings far round: label the wrapped axis in pi (not when a slide's metres share it).
    if all(ang) and np.nanmax(wrapped) - np.nanmin(wrapped) > np.pi:
        angle_ticks(axes[0])
    head = f"{name}: {title}" if name else title
    scenario = scenario_text(settings) + (f"; {outcome_text(metrics)}" if metrics else "") if settings else ""
    axes[0].set_title(title_lines(head, scenario), fontsize=9)
    axes[2].set_xlabel("time, s")
    fig.tight_layout()
    return save_figure(fig, path)


def _run_label(name: str, m: dict[str, Any], units: str = "rad") -> str:
    """ "fixed (UKF), offset +0.080 / -0.120 rad, cost 12.3, success, settled 2.10 s": what the legend compares."""
    from tnctl.viz.figures import outcome_text

    s = m.get("settings", {})
    est = s.get("estimator", "")
    head = f"{name} ({est.upper() if s.get('controller') == 'mpc' else s.get('controller', '')})".replace(" ()", "")
    off = m.get("steady_offset", {})
    parts = [head]
    if off:
        parts.append(f"offset {' / '.join(f'{v:+.3f}' for v in off.values())} {units}")
    if "cost" in m:
        parts.append(f"cost {m['cost']:.3g}")
    parts.append(outcome_text(m, reason=False))
    return ", ".join(parts)


def plot_comparison(
    runs: list[tuple[str, Path, dict[str, Any]]], path: Path, title: str, angular: tuple[bool, ...] | None = None
) -> list[Path]:
    """Runs overlaid on shared axes, PNG and PDF: each angle (wrapped) against the set point, each torque against
    its limits, switch markers, each run's settle time in its colour.

    Args:
        runs: `(experiment name, its .npz, its metrics)` per run, drawn in order (fixed first).
        title: what is compared; the scenario (plant, target, switches) of the first run follows it.
        angular: per joint, whether its position is an angle (None: every one); a slide's is not wrapped.
    """
    from tnctl.viz.figures import (
        control_events,
        event_markers,
        limit_lines,
        position_line,
        pyplot,
        save_figure,
        scenario_text,
        target_lines,
        title_lines,
        torque_limits,
    )

    plt = pyplot()
    first = runs[0][2].get("settings", {})
    d0 = _load_run(runs[0][1])
    n, n_u = d0["true_state"].shape[1] // 2, d0["torque"].shape[1]
    joints, actuators = _names(first, n, n_u)
    ang = (True,) * n if angular is None else angular
    units = state_units(ang)
    offset_units = units[0] if len(set(units[:n])) == 1 else "rad / m"
    fig, axes = plt.subplots(n + n_u, 1, figsize=(7.5, 2.1 * (n + n_u) + 0.1), sharex=True)
    styles = ({"color": "tab:blue", "lw": 1.6}, {"color": "tab:orange", "lw": 1.3, "ls": "--"}, {"color": "tab:green", "lw": 1.0})
    for k, (name, npz, m) in enumerate(runs):
        d = _load_run(npz)
        t, x, u = d["time"], d["true_state"], d["torque"]
        style = styles[k % len(styles)]
        for i in range(n):
            axes[i].plot(*position_line(t, x[:, i], ang[i]), label=_run_label(name, m, offset_units), **style)
        for i in range(n_u):
            axes[n + i].step(t[:-1], u[:, i], where="post", label=name, **style)
        settle = [(ts, kind) for ts, kind in control_events(m) if kind == "settled"]
        event_markers(axes, settle, settle_color=style["color"], legend=False)
    if isinstance(first.get("target"), Mapping):
        for i, value in enumerate(first["target"].values()):
            target_lines(axes[i], [value], ["black"], ["target"])
    limits = torque_limits(first)
    if limits is not None:
        for i in range(n_u):
            limit_lines(axes[n + i], [limits[0][i]], [limits[1][i]])
    event_markers(axes, [(ts, kind) for ts, kind in control_events(runs[0][2]) if kind != "settled"])
    # Effort by the unit of the joint each actuator drives is not in the npz: a slide mechanism's figure says both.
    effort = "torque, N m" if all(ang) else "force, N / torque, N m"
    labels = [f"{j}, {units[i]}" for i, j in enumerate(joints)] + [f"{a} {effort}" for a in actuators]
    for ax, lab in zip(axes, labels, strict=True):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    for i in (0, n):
        axes[i].legend(fontsize=7, loc="best")
    axes[0].set_title(title_lines(title, f"{scenario_text(first)}; dotted: settle time"), fontsize=9)
    axes[-1].set_xlabel("time, s")
    fig.tight_layout()
    return save_figure(fig, path)

"""Recordings of closed-loop runs: the episode plus estimates, MPC predictions, cost parts, solver
statistics, adaptation and timing (docs/recordings.md, "control"), and the viewer's layout for them."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import rerun.blueprint as rrb

from sim.conventions import STATE_FIELDS
from sim.episode import Episode
from sim.plant import Plant
from tnctl.control.controllers import TIMING_PARTS, ControlTrace
from tnctl.control.mpc import COST_PARTS
from tnctl.viz.events import outcome_events
from tnctl.viz.recording import COLORS, Recording, log_episode, pendulum_points, run_properties, torque_view


class ControlRun(Protocol):
    """What a closed-loop run hands to its recording (`tnctl.experiments.closed_loop.ControlResult` is one)."""

    episode: Episode
    trace: ControlTrace
    metrics: dict
    plant: Plant
    settings: Any


def log_control(rec: Recording, result: ControlRun) -> None:
    """The episode (`log_episode`, with the set point and the outcome events) plus estimates, MPC
    predictions, solver statistics, cost parts, adaptation and timing (README paths)."""
    ep, params = result.episode, result.plant.params
    log_episode(rec, ep, params, target=result.settings.target, extra_events=outcome_events(result.metrics, float(ep.time[-1])))
    arr = result.trace.arrays()
    t = arr["time"]
    if len(t) == 0:
        return
    est = arr["estimate"][:, :4]
    for i, name in enumerate(STATE_FIELDS):
        rec.series_style(f"/estimate/{name}", f"{name} estimate", COLORS["estimate"])
        rec.scalars(f"/estimate/{name}", t, est[:, i])
    rec.strips("/world/estimate", t, pendulum_points(est[:, :2], params), COLORS["estimate"], radius=0.006)
    for i, part in enumerate(TIMING_PARTS):
        rec.scalars(f"/timing/{part}_ms", t, arr["timing"][:, i] * 1e3)
    if arr["estimate"].shape[1] > 4:  # joint estimator: how far the adapted head has moved, and its biases
        psi = arr["estimate"][:, 4:]
        rec.scalars("/adaptation/psi_change_norm", t, np.linalg.norm(psi - psi[0], axis=1))
    if "predicted" not in arr:
        return
    pred = arr["predicted"]  # (T, N + 1, 4)
    horizon = pred.shape[1] - 1
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.01
    for i, name in enumerate(STATE_FIELDS[:2]):
        # Where the MPC expected the angle to be at the end of its horizon, drawn at that time.
        rec.series_style(f"/prediction/{name}", f"{name} predicted {horizon} steps ahead", COLORS["prediction"])
        rec.scalars(f"/prediction/{name}", t + horizon * dt, pred[:, -1, i])
    pts = pendulum_points(pred[:, 1:, :2], params)  # (T, N, 3, 3)
    rec.strips("/world/prediction/pendulum", t, pts, COLORS["prediction"], radius=0.004)
    rec.strips("/world/prediction/tip", t, pendulum_points(pred[:, :, :2], params)[:, :, 2, :], COLORS["prediction"], radius=0.003)
    for i, part in enumerate((*COST_PARTS, "total")):
        rec.scalars(f"/mpc/cost/{part}", t, arr["cost"][:, i])
    rec.scalars("/mpc/iterations", t, arr["iterations"])
    rec.scalars("/mpc/qp_iterations", t, arr["qp_iterations"])
    rec.scalars("/mpc/fallback", t, arr["fallback"].astype(float))


def control_properties(result: ControlRun, command: str = "control") -> dict[str, dict]:
    """The recording properties of a closed-loop run: the command, its settings, the model and the outcome."""
    m = result.metrics
    outcome = {k: m[k] for k in ("success", "status", "settle_time_s", "failure_reason", "cost", "steady_offset") if k in m}
    return run_properties(command, m.get("settings", result.settings.to_dict()), model=m.get("model"), outcome=outcome)


def control_blueprint(adaptation: bool = True) -> rrb.Blueprint:
    """3D view (true, estimated and predicted pendulums) and events beside angle (with the set point), velocity and
    torque (with the limits) plots, and tabs for the MPC's cost and solver statistics, the time per step and, with
    `adaptation`, the jUKF's head change."""
    angles = ["+ /state/theta1", "+ /state/theta2", "+ /measurement/**", "+ /estimate/theta1", "+ /estimate/theta2", "+ /prediction/**"]
    angles.append("+ /target/**")
    velocities = ["+ /state/omega1", "+ /state/omega2", "+ /estimate/omega1", "+ /estimate/omega2"]
    tabs = [
        rrb.TimeSeriesView(name="MPC cost", origin="/mpc/cost"),
        rrb.TimeSeriesView(name="MPC iterations, QP iterations, fallback", origin="/mpc", contents=["+ $origin/**", "- /mpc/cost/**"]),
        rrb.TimeSeriesView(name="time per step (ms)", origin="/timing"),
    ]
    if adaptation:
        tabs.append(rrb.TimeSeriesView(name="adaptation |psi - psi0|", origin="/adaptation"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="pendulum", origin="/world"),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="angles (rad)", origin="/", contents=angles),
                rrb.TimeSeriesView(name="velocities (rad/s)", origin="/", contents=velocities),
                torque_view(),
                rrb.Tabs(*tabs),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )

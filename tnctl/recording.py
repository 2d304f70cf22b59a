"""Rerun recordings (`.rrd`): whole episodes sent as columns on the timeline `sim_time`.

Entity paths (README "Rerun entity paths"), for an episode logged under prefix `P` ("" by default):

    P/state/{theta1,theta2,omega1,omega2}   true state                    one sample per control step
    P/measurement/{theta1,theta2}            noisy measured angles
    P/torque/{shoulder,elbow}                applied (saturated) torque, N m
    world/P/pendulum                         the links as a 3D line strip (base -> elbow -> tip)
    P/events                                 text log: parameter switches, release, divergence

Later components add their own paths under the same prefix (estimates, MPC predictions, ...).
The file is written to a temp path and renamed when the recording closes, so a crash never
leaves a half-written `.rrd` under the requested name.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from sim.episode import STATE_FIELDS, Episode
from sim.io import check_writable
from sim.params import ACTUATORS, PhysicalParams

TIMELINE = "sim_time"
COLORS = {"true": (40, 120, 220), "measured": (150, 150, 150), "estimate": (230, 120, 30), "prediction": (40, 180, 80)}


def _join(*parts: str) -> str:
    return "/" + "/".join(p.strip("/") for p in parts if p and p.strip("/"))


class Recording:
    """A rerun recording streamed to a file; use as a context manager.

    Args:
        path: the `.rrd` to write (created on successful close).
        blueprint: the default layout the viewer opens with.
        app_id: rerun application id.
    """

    def __init__(self, path: str | Path, blueprint: rrb.Blueprint | None = None, app_id: str = "tnctl") -> None:
        self.path = check_writable(path, "recording")
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp.rrd")
        self.rec = rr.RecordingStream(app_id)
        self.rec.save(str(self._tmp), default_blueprint=blueprint)
        self._closed = False

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)

    def close(self, ok: bool = True) -> None:
        if self._closed:
            return
        self._closed = True
        self.rec.flush()
        self.rec.disconnect()
        if ok:
            os.replace(self._tmp, self.path)
        elif self._tmp.exists():
            self._tmp.unlink()

    # -- primitives ----------------------------------------------------------------------------
    def series_style(self, entity: str, name: str, color: tuple[int, int, int], width: float = 1.5) -> None:
        self.rec.log(entity, rr.SeriesLines(names=name, colors=color, widths=width), static=True)

    def scalars(self, entity: str, t: np.ndarray, values: np.ndarray) -> None:
        """One scalar per time, `t` `(T,)` s, `values` `(T,)`."""
        self.rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))],
            columns=rr.Scalars.columns(scalars=np.asarray(values, float)),
        )

    def strips(self, entity: str, t: np.ndarray, strips: np.ndarray, color: tuple[int, int, int], radius: float = 0.01) -> None:
        """One 3D line strip per time: `strips` `(T, P, 3)`, or `(T, S, P, 3)` for S strips per time."""
        strips = np.asarray(strips, dtype=np.float32)
        per_time = 1 if strips.ndim == 3 else strips.shape[1]
        flat = strips.reshape(-1, strips.shape[-2], 3)
        self.rec.log(entity, rr.LineStrips3D.from_fields(colors=[color], radii=[radius]), static=True)
        self.rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))],
            columns=rr.LineStrips3D.columns(strips=list(flat)).partition([per_time] * len(t)),
        )

    def events(self, entity: str, events: list[tuple[float, str]]) -> None:
        if not events:
            return
        t = np.array([e[0] for e in events], dtype=float)
        self.rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, duration=t)],
            columns=rr.TextLog.columns(text=[e[1] for e in events], level=["INFO"] * len(events)),
        )


def pendulum_points(theta: np.ndarray, params: PhysicalParams) -> np.ndarray:
    """Base, elbow and tip positions in the x-z plane, shape `(..., 3, 3)` from angles `(..., 2)`."""
    th1, th12 = theta[..., 0], theta[..., 0] + theta[..., 1]
    l1, l2 = params.link1.length, params.link2.length
    zeros = np.zeros_like(th1)
    elbow = np.stack([l1 * np.sin(th1), zeros, l1 * np.cos(th1)], axis=-1)
    tip = elbow + np.stack([l2 * np.sin(th12), zeros, l2 * np.cos(th12)], axis=-1)
    return np.stack([np.zeros_like(elbow), elbow, tip], axis=-2)


def log_episode(rec: Recording, ep: Episode, params: PhysicalParams, prefix: str = "") -> None:
    """The state, measurements, torques, 3D pendulum and events of `ep` under `prefix`."""
    for i, name in enumerate(STATE_FIELDS):
        path = _join(prefix, "state", name)
        rec.series_style(path, f"{name} true", COLORS["true"])
        rec.scalars(path, ep.time, ep.true_state[:, i])
    for i, name in enumerate(STATE_FIELDS[:2]):
        path = _join(prefix, "measurement", name)
        rec.series_style(path, f"{name} measured", COLORS["measured"], width=1.0)
        rec.scalars(path, ep.time, ep.measurement[:, i])
    for i, name in enumerate(ACTUATORS):
        path = _join(prefix, "torque", name)
        rec.series_style(path, f"{name} torque", COLORS["true"])
        rec.scalars(path, ep.time[:-1], ep.torque[:, i])
    rec.strips(_join("world", prefix, "pendulum"), ep.time, pendulum_points(ep.true_state[:, :2], params), COLORS["true"])
    rec.events(_join(prefix, "events"), ep.events)


def episode_blueprint(
    prefix: str = "", extra_angle_paths: tuple[str, ...] = (), extra_velocity_paths: tuple[str, ...] = ()
) -> rrb.Blueprint:
    """3D view beside angle, velocity and torque plots for one episode."""
    p = _join(prefix)
    p = "" if p == "/" else p
    angles = [f"+ {p}/state/theta1", f"+ {p}/state/theta2", f"+ {p}/measurement/**", *[f"+ {e}" for e in extra_angle_paths]]
    velocities = [f"+ {p}/state/omega1", f"+ {p}/state/omega2", *[f"+ {e}" for e in extra_velocity_paths]]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="pendulum", origin="/world"),
                rrb.TextLogView(name="events", origin=f"{p}/events" or "/events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="angles (rad)", origin="/", contents=angles),
                rrb.TimeSeriesView(name="velocities (rad/s)", origin="/", contents=velocities),
                rrb.TimeSeriesView(name="torques (N m)", origin=f"{p}/torque" or "/torque"),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )

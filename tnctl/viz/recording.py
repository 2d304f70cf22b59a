"""Rerun recordings (`.rrd`): whole episodes sent as columns on the timeline `sim_time`.

Entity paths (docs/recordings.md), for an episode logged under prefix `P` ("" by default):

    P/state/{JOINT,JOINT.vel}               true state                    one sample per control step
    P/measurement/JOINT                      noisy measured positions
    P/torque/ACTUATOR                        applied (saturated) torque, N m
    P/limits/ACTUATOR_{min,max}              the actuators' torque limits, N m (constant series)
    P/target/JOINT                           the set point, rad or m (constant series; when there is one)
    world/P/mechanism                        the bodies as 3D line strips (a chain: base -> ... -> tip)
    P/events                                 text log: "switch", "release", "diverged", "settled",
                                             "success" / "failed: <reason>"

JOINT and ACTUATOR are the mechanism's element names (`shoulder`, `elbow` on the double pendulum).
Later components add their own paths under the same prefix (estimates, MPC predictions, ...).

Every recording is named (shown in the viewer's recording list; by default the file's stem, so the
experiments' recordings are `fixed`, `adaptive`, ...) and carries its run's metadata as recording
properties (`run`, `settings`, `model`, ... under `/__properties`). It is built in memory and
written when it closes, to a temp file beside the target that is then renamed: a write failure is
an `OSError` from `close` (rerun's own file sink would only log it from a background thread) and
never leaves a half-written `.rrd` under the requested name. With a live stream (`tnctl.viz.live`), the
same rows go to a viewer as well, most of them while the run goes on (docs/recordings.md, "Live viewing").
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tnctl.sim.episode import Episode
from tnctl.sim.io import atomic_path, check_writable, to_jsonable
from tnctl.sim.kinematics import Skeleton
from tnctl.sim.mechanism import Mechanism

if TYPE_CHECKING:
    import mujoco
from tnctl.viz.events import episode_events

TIMELINE = "sim_time"
COLORS = {
    "true": (40, 120, 220),
    "measured": (150, 150, 150),
    "estimate": (230, 120, 30),
    "prediction": (40, 180, 80),
    "target": (200, 40, 40),
    "plan": (170, 60, 200),
    "limit": (120, 120, 120),
}
#: Recording properties with a fixed meaning (what `run_properties` fills in).
PROPERTY_GROUPS = ("run", "settings", "model", "data", "outcome")


def _join(*parts: str) -> str:
    return "/" + "/".join(p.strip("/") for p in parts if p and p.strip("/"))


def property_values(values: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """A nested dict flattened to `a.b.c` keys with text values, as recording properties hold them.

    Strings stay as they are, everything else becomes its JSON text (`5`, `0.5`, `true`, `null`,
    `[2.0, "changed", []]`). Text throughout: rerun fixes a property column's type at its first use in
    a process, so a key that is a number in one run and None in the next would be dropped.
    """
    out: dict[str, str] = {}
    for key, value in to_jsonable(dict(values)).items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(property_values(value, f"{name}."))
        else:
            out[name] = value if isinstance(value, str) else json.dumps(value)
    return out


def run_properties(
    command: str,
    settings: Mapping[str, Any] | None = None,
    model: Mapping[str, Any] | None = None,
    **groups: Mapping[str, Any] | None,
) -> dict[str, Mapping[str, Any]]:
    """The recording properties of one run: `run` (the command, parameter set), `settings`, `model`, and any others.

    Args:
        command: the `tnctl` command that made the recording.
        settings: the settings dict its JSON carries (its `params` is repeated in `run`).
        model: model path and weights hash, when a learned model is involved.
        groups: further groups (e.g. `data`, `outcome`); None values are left out.
    """
    run: dict[str, Any] = {"command": command}
    if settings is not None and "params" in settings:
        run["params"] = settings["params"]
    out: dict[str, Mapping[str, Any]] = {"run": run}
    for name, group in (("settings", settings), ("model", model), *groups.items()):
        if group is not None:
            out[name] = group
    return out


class LiveSink(Protocol):
    """What a recording needs of a live stream (`tnctl.viz.live.LiveStream`): the second stream, its recording
    id (the in-memory recording takes the same), and how many rows of each entity it has already sent."""

    @property
    def stream(self) -> rr.RecordingStream: ...

    @property
    def recording_id(self) -> str: ...

    @property
    def sent(self) -> dict[str, int]: ...

    @property
    def failed(self) -> str | None: ...

    def fail(self, err: BaseException) -> None:
        """Stop sending, say why in one line (the run and its files go on)."""
        ...


class Recording:
    """A rerun recording kept in memory and written to `path` when it closes; use as a context manager.

    Args:
        path: the `.rrd` to write (created on successful close); None: none (a recording for `live` alone).
        blueprint: the default layout the viewer opens with.
        app_id: rerun application id.
        name: the recording's name in the viewer (default: the file's stem, else "tnctl").
        properties: recording properties, `{group: {key: value}}` (nested dicts are flattened, see
            `property_values`); e.g. from `run_properties`.
        live: a live stream (docs/recordings.md, "Live viewing"): the recording takes its recording id, and
            everything logged goes to it as well, except the rows of each entity it has already sent during
            the run (`LiveSink.sent`), so a viewer ends with the rows the file holds, none twice.
    """

    def __init__(
        self,
        path: str | Path | None,
        blueprint: rrb.Blueprint | None = None,
        app_id: str = "tnctl",
        *,
        name: str | None = None,
        properties: Mapping[str, Mapping[str, Any]] | None = None,
        live: LiveSink | None = None,
    ) -> None:
        self.path = check_writable(path, "recording") if path is not None else None
        self.name = name if name else (self.path.stem if self.path is not None else app_id)
        self.live = live
        # An explicit id: otherwise every stream of this process shares one recording id, and a viewer
        # with several files of one run open would merge them into one recording.
        self.rec = rr.RecordingStream(app_id, recording_id=live.recording_id if live is not None else uuid.uuid4())
        self._memory = self.rec.memory_recording()
        if blueprint is not None:
            # What `save(default_blueprint=...)` writes: the default layout, not forced on a user's edited one.
            self._each(lambda s: s.send_blueprint(blueprint, make_active=False, make_default=True))
        self._each(lambda s: s.send_recording_name(self.name))
        for group, values in (properties or {}).items():
            self.property(group, values)
        self._closed = False

    def _each(self, send: Callable[[rr.RecordingStream], None]) -> None:
        """`send` to the file's stream and to the live one (whose failure is its own: the file is not concerned)."""
        send(self.rec)
        self._live(send)

    def _live(self, send: Callable[[rr.RecordingStream], None]) -> None:
        if self.live is not None and self.live.failed is None:
            try:
                send(self.live.stream)
            except Exception as err:  # a viewer's trouble is never the file's: say it once, stop sending
                self.live.fail(err)

    def _rows(self, entity: str, count: int, send: Callable[[rr.RecordingStream, slice], None]) -> None:
        """`send` rows `[0, count)` of `entity` to the file, and to the live stream those it has not sent yet."""
        send(self.rec, slice(0, count))
        if self.live is not None:
            done = self.live.sent.get(entity, 0)
            if done < count:
                self._live(lambda s: send(s, slice(done, count)))
            self.live.sent[entity] = max(done, count)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self.close(ok=exc_type is None)

    def close(self, ok: bool = True) -> None:
        """Write the file (if `ok` and there is one) and end the in-memory stream (a live one is its owner's to close).

        Raises:
            OSError: the file could not be written; nothing is left under `path` (an older file
                there is kept as it was).
        """
        if self._closed:
            return
        self._closed = True
        try:
            if ok and self.path is not None:
                data = self._memory.drain_as_bytes()
                with atomic_path(self.path) as tmp:
                    tmp.write_bytes(data)
        finally:
            self.rec.disconnect()

    # -- primitives ----------------------------------------------------------------------------
    def property(self, group: str, values: Mapping[str, Any]) -> None:
        """One recording property `group` (shown in the viewer's recording panel), nested dicts flattened."""
        # Any for the call: mypy would match `**flat` against AnyValues' `drop_untyped_nones: bool` as well.
        flat: dict[str, Any] = property_values(values)
        if flat:
            self._each(lambda s: s.send_property(group, rr.AnyValues(**flat)))

    def series_style(self, entity: str, name: str, color: tuple[int, int, int], width: float = 1.5) -> None:
        # Static: sent to a live stream again it replaces the same style, it adds no row.
        self._each(lambda s: send_series_style(s, entity, name, color, width))

    def scalars(self, entity: str, t: np.ndarray, values: np.ndarray) -> None:
        """One scalar per time, `t` `(T,)` s, `values` `(T,)`."""
        t, values = np.asarray(t, float), np.asarray(values, float)
        self._rows(entity, len(t), lambda s, i: send_scalars(s, entity, t[i], values[i]))

    def constant(self, entity: str, t: np.ndarray, value: float, name: str, color: tuple[int, int, int], width: float = 1.0) -> None:
        """A constant series (a set point, a limit) over the times `t`, drawn as a line beside the data."""
        self.series_style(entity, name, color, width)
        self.scalars(entity, t, np.full(len(t), float(value)))

    def strips(self, entity: str, t: np.ndarray, strips: np.ndarray, color: tuple[int, int, int], radius: float = 0.01) -> None:
        """One 3D line strip per time: `strips` `(T, P, 3)`, or `(T, S, P, 3)` for S strips per time."""
        t = np.asarray(t, float)
        self._each(lambda s: send_strip_style(s, entity, color, radius))
        self._rows(entity, len(t), lambda s, i: send_strips(s, entity, t[i], strips[i]))

    def events(self, entity: str, events: Sequence[tuple[float, str]], levels: Sequence[str] | None = None) -> None:
        """Text-log lines at their times (`levels`: one per event, default INFO)."""
        if not events:
            return
        t = np.array([e[0] for e in events], dtype=float)
        texts = [e[1] for e in events]
        lv = list(levels) if levels else ["INFO"] * len(events)
        self._rows(entity, len(t), lambda s, i: send_events(s, entity, t[i], texts[i], lv[i]))


# -- what the recording and a live stream send alike (the same rows, whichever stream) -------------------
def send_series_style(stream: rr.RecordingStream, entity: str, name: str, color: tuple[int, int, int], width: float = 1.5) -> None:
    stream.log(entity, rr.SeriesLines(names=name, colors=color, widths=width), static=True)


def send_scalars(stream: rr.RecordingStream, entity: str, t: np.ndarray, values: np.ndarray) -> None:
    """Scalars `values` `(T,)` at the times `t` `(T,)` s, as one column."""
    stream.send_columns(
        entity,
        indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))],
        columns=rr.Scalars.columns(scalars=np.asarray(values, float)),
    )


def send_strip_style(stream: rr.RecordingStream, entity: str, color: tuple[int, int, int], radius: float) -> None:
    stream.log(entity, rr.LineStrips3D.from_fields(colors=[color], radii=[radius]), static=True)


def send_strips(stream: rr.RecordingStream, entity: str, t: np.ndarray, strips: np.ndarray) -> None:
    """One 3D line strip per time: `strips` `(T, P, 3)`, or `(T, S, P, 3)` for S strips per time."""
    strips = np.asarray(strips, dtype=np.float32)
    if len(t) == 0:
        return
    per_time = 1 if strips.ndim == 3 else strips.shape[1]
    flat = strips.reshape(-1, strips.shape[-2], 3)
    stream.send_columns(
        entity,
        indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))],
        columns=rr.LineStrips3D.columns(strips=list(flat)).partition([per_time] * len(t)),
    )


def send_events(stream: rr.RecordingStream, entity: str, t: np.ndarray, texts: Sequence[str], levels: Sequence[str]) -> None:
    if len(t) == 0:
        return
    stream.send_columns(
        entity,
        indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))],
        columns=rr.TextLog.columns(text=list(texts), level=list(levels)),
    )


def log_events(rec: Recording, entity: str, events: Iterable[tuple[float, str, str]]) -> None:
    """`(time, text, level)` events, in time order, as one text log."""
    ordered = sorted(events, key=lambda e: e[0])
    rec.events(entity, [(t, text) for t, text, _ in ordered], [level for _, _, level in ordered])


class Drawn(Protocol):
    """What a recording needs of the plant: its mechanism (names, limits) and compiled model (to draw it).
    A `tnctl.sim.plant.Plant` and a `tnctl.sim.model.PlantModel` both are."""

    @property
    def mechanism(self) -> Mechanism: ...

    @property
    def model(self) -> mujoco.MjModel: ...


def skeleton(plant: Drawn) -> Skeleton:
    return Skeleton(plant.model, plant.mechanism)


def log_episode(
    rec: Recording,
    ep: Episode,
    plant: Drawn,
    prefix: str = "",
    *,
    target: Sequence[float] | np.ndarray | None = None,
    extra_events: Iterable[tuple[float, str, str]] = (),
) -> None:
    """The state, measurements, torques and their limits, 3D mechanism and events of `ep` under `prefix`.

    Args:
        plant: the plant the episode ran on (names, limits, bodies).
        target: the set point `(n,)`, rad (m on a slide), drawn as constant series beside the positions (a steady
            offset shows as a gap to it); None: no set point (e.g. a free fall).
        extra_events: `(time, text, level)` logged with the episode's own, e.g. `outcome_events`.
    """
    mech = plant.mechanism
    for i, name in enumerate(mech.state_fields):
        path = _join(prefix, "state", name)
        rec.series_style(path, f"{name} true", COLORS["true"])
        rec.scalars(path, ep.time, ep.true_state[:, i])
    for i, name in enumerate(mech.joint_names):
        path = _join(prefix, "measurement", name)
        rec.series_style(path, f"{name} measured", COLORS["measured"], width=1.0)
        rec.scalars(path, ep.time, ep.measurement[:, i])
    if target is not None:
        for name, value in zip(mech.joint_names, target, strict=True):
            rec.constant(_join(prefix, "target", name), ep.time, value, f"{name} target", COLORS["target"])
    for i, act in enumerate(mech.actuators):
        path = _join(prefix, "torque", act.name)
        rec.series_style(path, f"{act.name} torque", COLORS["true"])
        rec.scalars(path, ep.time[:-1], ep.torque[:, i])
        # Over the same intervals as the torques: a saturated torque lies on its limit line.
        for bound, value in (("min", act.torque_min), ("max", act.torque_max)):
            rec.constant(_join(prefix, "limits", f"{act.name}_{bound}"), ep.time[:-1], value, f"{act.name} {bound}", COLORS["limit"], 0.8)
    rec.strips(_join("world", prefix, "mechanism"), ep.time, skeleton(plant).strips(ep.true_state[:, : mech.n]), COLORS["true"])
    log_events(rec, _join(prefix, "events"), [*episode_events(ep.events), *extra_events])


def episode_blueprint(
    mechanism: Mechanism, prefix: str = "", extra_angle_paths: tuple[str, ...] = (), extra_velocity_paths: tuple[str, ...] = ()
) -> rrb.Blueprint:
    """3D view beside position (with the set point), velocity and torque (with the limits) plots for one episode."""
    p = _join(prefix)
    p = "" if p == "/" else p
    n = mechanism.n
    angles = [f"+ {p}/state/{name}" for name in mechanism.state_fields[:n]] + [f"+ {p}/measurement/**", f"+ {p}/target/**"]
    angles += [f"+ {e}" for e in extra_angle_paths]
    velocities = [f"+ {p}/state/{name}" for name in mechanism.state_fields[n:]] + [f"+ {e}" for e in extra_velocity_paths]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name=mechanism.name, origin="/world"),
                rrb.TextLogView(name="events", origin=f"{p}/events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name=f"positions ({unit_label(mechanism.position_units)})", origin="/", contents=angles),
                rrb.TimeSeriesView(name=f"velocities ({unit_label(mechanism.velocity_units)})", origin="/", contents=velocities),
                torque_view(prefix, mechanism),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


def unit_label(units: Sequence[str]) -> str:
    """`rad`, `m`, or `rad, m`: the distinct units of a plot's series, in order (a cart's track beside its poles)."""
    return ", ".join(dict.fromkeys(units))


def torque_view(prefix: str = "", mechanism: Mechanism | None = None) -> rrb.TimeSeriesView:
    """Applied torques beside their limits (`log_episode`'s `torque/**` and `limits/**`); a slide's force in N."""
    p = _join(prefix)
    p = "" if p == "/" else p
    unit = "N m" if mechanism is None or not mechanism.effort_units else unit_label(mechanism.effort_units)
    return rrb.TimeSeriesView(name=f"torques ({unit})", origin=f"{p}/torque", contents=["+ $origin/**", f"+ {p}/limits/**"])

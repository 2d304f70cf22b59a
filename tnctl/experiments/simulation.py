"""One open-loop or simple closed-loop episode on the MuJoCo plant (`tnctl simulate`): no torque, random
torques or the full-state LQR, optionally released (no torque) at a given time."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tnctl.sim.controllers import FullStateLQR, RandomTorque, Released, ZeroController
from tnctl.sim.conventions import CONTROL_PERIOD, PAPER_START, format_state, index_fields
from tnctl.sim.design import design_model
from tnctl.sim.episode import Controller, Episode, Switch, run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRConfig, LQRController
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantSpec
from tnctl.sim.pacing import Pacer
from tnctl.sim.plant import Plant, PlantConfig, check_initial_state
from tnctl.sim.switch import check_switch

if TYPE_CHECKING:
    from tnctl.viz.live import LiveStream

SIMPLE_CONTROLLERS = ("zero", "lqr", "random")


@dataclass(frozen=True)
class SimulationSettings:
    """One simulated episode (the `--json` "settings").

    Attributes:
        controller: "zero", "lqr" (full-state LQR on the design model, `tnctl.sim.design`) or "random"
            (piecewise-constant torques).
        init: initial state `[q..., v...]` `(2n,)`.
        target: the LQR's target positions `(n,)`, held at rest.
        duration: s.
        release_at: switch the controller off at this time, s (None: never): the mechanism then falls freely; from 0 to the
            last control step's time (a later release does nothing), not with controller "zero" (nothing to switch off).
        plant: the plant (`PlantSpec`: mechanism, parameter set, overrides, noises, delay, switches).
        seed: every random draw.
        realtime: pace the episode to the control period on the wall clock (`tnctl.sim.pacing`); the summary gains
            `realtime` (deadline misses, jitter, slack). False: as fast as possible.
    """

    controller: str = "lqr"
    init: tuple[float, ...] = PAPER_START
    target: tuple[float, ...] = (0.0, 0.0)
    duration: float = 5.0
    release_at: float | None = None
    plant: PlantSpec = field(default_factory=PlantSpec)
    seed: int = 0
    realtime: bool = False

    def __post_init__(self) -> None:
        if self.controller not in SIMPLE_CONTROLLERS:
            raise ConfigError(f"SimulationSettings.controller {self.controller!r} is unknown; valid: {', '.join(SIMPLE_CONTROLLERS)}")
        object.__setattr__(self, "init", tuple(float(v) for v in self.init))
        object.__setattr__(self, "target", tuple(float(v) for v in self.target))
        n = len(self.init) // 2
        if len(self.init) != 2 * n or len(self.target) != n:
            raise ConfigError(f"SimulationSettings: init has {len(self.init)} entries and target {len(self.target)}; need 2n and n")
        if self.controller != "lqr" and any(self.target):
            raise ConfigError(f"SimulationSettings.target is the LQR's; SimulationSettings.controller {self.controller} holds no target")
        fields = index_fields(n)
        check_initial_state(np.asarray(self.init), PlantConfig().max_speed, "SimulationSettings.init", fields)
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"SimulationSettings.duration must be > 0 s, got {self.duration}")
        if self.release_at is not None:
            if self.controller == "zero":
                raise ConfigError(
                    "SimulationSettings.release_at switches the controller off, and SimulationSettings.controller zero applies no torque: "
                    "the release changes nothing"
                )
            last = (round(self.duration / CONTROL_PERIOD) - 1) * CONTROL_PERIOD  # the last step's time: a later release does nothing
            if not 0 <= self.release_at <= last + 1e-12:
                raise ConfigError(
                    f"SimulationSettings.release_at {self.release_at} s is outside the episode's control steps [0, {max(last, 0.0):g}] s"
                )
        if self.controller == "zero" and self.plant.delay > 0 and self.plant.torque_noise == 0:
            raise ConfigError(
                "PlantSpec.delay delays the torques, and SimulationSettings.controller zero applies none (PlantSpec.torque_noise 0): "
                "the delay changes nothing"
            )

    def to_dict(self, mechanism: Mechanism | None = None) -> dict:
        fields = mechanism.state_fields if mechanism is not None else index_fields(len(self.target))
        plant = self.plant
        return {
            "mechanism": plant.mechanism, "controller": self.controller, "init": format_state(self.init, fields),
            "target": dict(zip(fields[: len(self.target)], self.target, strict=True)),
            "duration": self.duration, "release_at": self.release_at, "seed": self.seed, "params": plant.params, "sets": list(plant.sets),
            "meas_noise": plant.resolved_meas_noise(), "torque_noise": plant.torque_noise, "delay": plant.delay,
            **({"switches": [[t, p, list(s)] for t, p, s in plant.switches]} if plant.switches else {}),
            **({"realtime": True} if self.realtime else {}),
        }  # fmt: skip


@dataclass
class SimulationResult:
    episode: Episode
    summary: dict
    plant: Plant
    settings: SimulationSettings


def controller_of(settings: SimulationSettings, plant: Plant) -> Controller:
    if settings.controller == "zero":
        ctrl: Controller = ZeroController(plant.mechanism.m)
    elif settings.controller == "random":
        ctrl = RandomTorque(plant.mechanism.torque_min, plant.mechanism.torque_max, np.random.default_rng([settings.seed, 1]))
    else:
        q, r = plant.mechanism.weights()  # the file's weights, as `tnctl control --controller lqr` takes them
        lqr_cfg = LQRConfig(q=q, r=r)
        ctrl = FullStateLQR(
            LQRController(design_model(plant.plant_model), np.asarray(settings.target), lqr_cfg, plant=plant.plant_model.options)
        )
    return ctrl if settings.release_at is None else Released(ctrl, settings.release_at, plant.mechanism.m)


def run_simulation(
    settings: SimulationSettings, progress: Callable[[int], None] | None = None, live: LiveStream | None = None
) -> SimulationResult:
    """Build the plant and the controller, run the episode (streamed into `live` as it goes, if given), summarise it."""
    spec = settings.plant
    plant = Plant.from_spec(spec.model(), PlantConfig.of(spec), np.random.default_rng(settings.seed))
    pacer = Pacer(plant.dt) if settings.realtime else None
    feed = None
    if live is not None:
        from tnctl.viz.live import EpisodeFeed
        from tnctl.viz.recording import episode_blueprint

        feed = EpisodeFeed(live, plant, plant.dt, episode_blueprint(plant.mechanism), pacer)
    ctrl = controller_of(settings, plant)
    switches = [Switch(t, to) for t, to in spec.switch_plants()]
    for sw in switches:  # a switch the running model cannot take is refused now, not mid-episode
        check_switch(plant.model, sw.spec)
    ep = run_episode(
        plant, ctrl, np.asarray(settings.init), settings.duration, switches=switches, progress=progress, pacer=pacer, on_step=feed
    )
    if settings.release_at is not None and settings.release_at < ep.time[-1]:
        ep.events.insert(0, (settings.release_at, f"{settings.controller} controller released: free fall"))
    out = summary(ep, plant, settings.to_dict(plant.mechanism))
    if pacer is not None:
        out["realtime"] = pacer.summary()
    if live is not None:
        from tnctl.viz.live import feed_summary

        out["live"] = feed_summary(live, feed)
    return SimulationResult(ep, out, plant, settings)


def summary(ep: Episode, plant: Plant, settings: dict) -> dict:
    """The `tnctl simulate --json` summary."""
    mech = plant.mechanism
    lo, hi = mech.torque_min, mech.torque_max
    sat = np.any((ep.torque <= lo + 1e-12) | (ep.torque >= hi - 1e-12), axis=1) if len(ep.torque) else np.zeros(0)
    return {
        "status": ep.status,
        "duration_s": float(ep.time[-1]),
        "steps": len(ep.torque),
        "final_state": dict(zip(mech.state_fields, ep.true_state[-1].tolist(), strict=True)),
        "max_abs_torque": dict(zip(mech.actuator_names, np.abs(ep.torque).max(axis=0, initial=0.0).tolist(), strict=True)),
        "torque_saturation_fraction": float(sat.mean()) if len(sat) else 0.0,
        "events": [{"time": t, "event": e} for t, e in ep.events],
        "settings": settings,
    }


def write_outputs(
    result: SimulationResult,
    *,
    rrd: str | Path | None = None,
    npz: str | Path | None = None,
    json: str | Path | None = None,
    live: LiveStream | None = None,
) -> None:
    """The episode's recording, arrays (`time, true_state, measurement, torque`) and summary, whichever are asked for;
    with `live`, the recording's rows the run has not streamed yet go to the viewer as well (even without `rrd`)."""
    from tnctl.sim.io import atomic_save_npz, atomic_write_json

    ep, s = result.episode, result.settings
    if rrd or live is not None:  # rerun imported only here: a run that records nothing does not pay for it
        from tnctl.viz.recording import Recording, episode_blueprint, log_episode, run_properties

        mech = result.plant.mechanism
        props = run_properties("simulate", s.to_dict(mech), outcome={"status": ep.status, "duration_s": result.summary["duration_s"]})
        name = None if rrd or live is None else live.name
        with Recording(rrd or None, episode_blueprint(mech), properties=props, name=name, live=live) as rec:
            # Only the LQR has a set point; zero and random torques hold none.
            log_episode(rec, ep, result.plant, target=np.asarray(s.target) if s.controller == "lqr" else None)
    if npz:
        mech = result.plant.mechanism
        atomic_save_npz(npz, **ep.arrays(), state_fields=np.array(mech.state_fields), actuators=np.array(mech.actuator_names))
    if json:
        atomic_write_json(json, result.summary)

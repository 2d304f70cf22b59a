"""One open-loop or simple closed-loop episode on the MuJoCo plant (`tnctl simulate`): no torque, random
torques or the full-state LQR, optionally released (no torque) at a given time."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.analytic import LagrangianModel
from sim.controllers import FullStateLQR, RandomTorque, Released, ZeroController
from sim.conventions import PAPER_START, STATE_FIELDS, format_state
from sim.episode import Controller, Episode, run_episode
from sim.errors import ConfigError
from sim.lqr import LQRController
from sim.model import ModelSpec
from sim.plant import Plant, PlantConfig, check_initial_state

SIMPLE_CONTROLLERS = ("zero", "lqr", "random")


@dataclass(frozen=True)
class SimulationSettings:
    """One simulated episode (the `--json` "settings").

    Attributes:
        controller: "zero", "lqr" (full-state LQR on the analytic model) or "random" (piecewise-constant torques).
        init: initial state `[theta1, theta2, omega1, omega2]`.
        target: the LQR's target angles, held at rest.
        duration: s.
        release_at: switch the controller off at this time, s (None: never): the pendulum then falls freely.
        params, sets: parameter set and overrides.
        meas_noise, torque_noise, delay: plant noise stds (rad, N m) and actuation delay (s).
        seed: every random draw.
    """

    controller: str = "lqr"
    init: tuple[float, float, float, float] = PAPER_START
    target: tuple[float, float] = (0.0, 0.0)
    duration: float = 5.0
    release_at: float | None = None
    params: str = "nominal"
    sets: tuple[str, ...] = ()
    meas_noise: float = 0.002
    torque_noise: float = 0.0
    delay: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.controller not in SIMPLE_CONTROLLERS:
            raise ConfigError(f"SimulationSettings.controller {self.controller!r} is unknown; valid: {', '.join(SIMPLE_CONTROLLERS)}")
        object.__setattr__(self, "init", tuple(float(v) for v in self.init))
        object.__setattr__(self, "target", tuple(float(v) for v in self.target))
        object.__setattr__(self, "sets", tuple(self.sets))
        check_initial_state(np.asarray(self.init), PlantConfig().max_speed, "SimulationSettings.init")
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"SimulationSettings.duration must be > 0 s, got {self.duration}")
        if self.release_at is not None and not 0 <= self.release_at <= self.duration:
            raise ConfigError(f"SimulationSettings.release_at {self.release_at} s is outside the episode [0, {self.duration}] s")

    def to_dict(self) -> dict:
        return {
            "controller": self.controller, "init": format_state(self.init), "target": dict(zip(STATE_FIELDS[:2], self.target, strict=True)),
            "duration": self.duration, "release_at": self.release_at, "seed": self.seed, "params": self.params, "sets": list(self.sets),
            "meas_noise": self.meas_noise, "torque_noise": self.torque_noise, "delay": self.delay,
        }  # fmt: skip


@dataclass
class SimulationResult:
    episode: Episode
    summary: dict
    plant: Plant
    settings: SimulationSettings


def controller_of(settings: SimulationSettings, plant: Plant) -> Controller:
    if settings.controller == "zero":
        ctrl: Controller = ZeroController()
    elif settings.controller == "random":
        ctrl = RandomTorque(plant.params.torque_min, plant.params.torque_max, np.random.default_rng([settings.seed, 1]))
    else:
        ctrl = FullStateLQR(LQRController(LagrangianModel(plant.params), np.asarray(settings.target)))
    return ctrl if settings.release_at is None else Released(ctrl, settings.release_at)


def run_simulation(settings: SimulationSettings, progress: Callable[[int], None] | None = None) -> SimulationResult:
    """Build the plant and the controller, run the episode, summarise it."""
    cfg = PlantConfig(meas_noise_std=settings.meas_noise, torque_noise_std=settings.torque_noise, delay=settings.delay)
    plant = Plant.from_spec(ModelSpec(params=settings.params, sets=settings.sets), cfg, np.random.default_rng(settings.seed))
    ep = run_episode(plant, controller_of(settings, plant), np.asarray(settings.init), settings.duration, progress=progress)
    if settings.release_at is not None and settings.release_at < ep.time[-1]:
        ep.events.insert(0, (settings.release_at, f"{settings.controller} controller released: free fall"))
    return SimulationResult(ep, summary(ep, plant, settings.to_dict()), plant, settings)


def summary(ep: Episode, plant: Plant, settings: dict) -> dict:
    """The `tnctl simulate --json` summary."""
    lo, hi = plant.params.torque_min, plant.params.torque_max
    sat = np.any((ep.torque <= lo + 1e-12) | (ep.torque >= hi - 1e-12), axis=1) if len(ep.torque) else np.zeros(0)
    return {
        "status": ep.status,
        "duration_s": float(ep.time[-1]),
        "steps": len(ep.torque),
        "final_state": dict(zip(STATE_FIELDS, ep.true_state[-1].tolist(), strict=True)),
        "max_abs_torque": np.abs(ep.torque).max(axis=0).tolist() if len(ep.torque) else [0.0, 0.0],
        "torque_saturation_fraction": float(sat.mean()) if len(sat) else 0.0,
        "events": [{"time": t, "event": e} for t, e in ep.events],
        "settings": settings,
    }


def write_outputs(
    result: SimulationResult, *, rrd: str | Path | None = None, npz: str | Path | None = None, json: str | Path | None = None
) -> None:
    """The episode's recording, arrays (`time, true_state, measurement, torque`) and summary, whichever are asked for."""
    from sim.io import atomic_save_npz, atomic_write_json
    from tnctl.viz.recording import Recording, episode_blueprint, log_episode, run_properties

    ep, s = result.episode, result.settings
    if rrd:
        props = run_properties("simulate", s.to_dict(), outcome={"status": ep.status, "duration_s": result.summary["duration_s"]})
        with Recording(rrd, episode_blueprint(), properties=props) as rec:
            # Only the LQR has a set point; zero and random torques hold none.
            log_episode(rec, ep, result.plant.params, target=np.asarray(s.target) if s.controller == "lqr" else None)
    if npz:
        atomic_save_npz(npz, **ep.arrays())
    if json:
        atomic_write_json(json, result.summary)

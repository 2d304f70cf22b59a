"""Closed-loop episodes as sweep settings: a setting's `ControlSettings`, its episode, its table's columns, and the
checks and stamps (model and estimator-file hashes) that run before any row is written.

The setting's fields are those of `tnctl.experiments.sweep` (`init.FIELD`, `set:`, `plant:`, `scale:` axes); the
metrics are `tnctl control --json`'s, with the final error per joint of each mechanism in the sweep.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tnctl.control.swingup import hanging
from tnctl.experiments.sweep import PLANT_PREFIX, SCALE_PREFIX, SET_PREFIX, STATE_PREFIXES
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import DEFAULT_MECHANISM, PlantSpec, build
from tnctl.threads import on_one_thread

if TYPE_CHECKING:
    from tnctl.experiments.control_settings import ControlSettings

#: Metric columns every row carries (missing ones are left empty), after the settings; the final error per joint
#: (`final_error.JOINT`) follows `settle_time_s`. Wall-clock timings are left out on purpose: rows must be a pure
#: function of the setting.
METRICS = ("success", "status", "settle_time_s", "cost", "torque_saturation_fraction", "fallbacks")


#: The swing-up's own metrics (`--json`'s `swingup`), columns of a table in which any episode swings up.
SWINGUP_METRICS = ("swingup.swingup_time_s", "swingup.handover_s", "swingup.planning_wall_s")


def metric_columns(settings: Sequence[dict[str, Any]]) -> list[str]:
    """The metric columns of a table of these settings: `METRICS` with `final_error.JOINT` for every joint of the
    settings' mechanisms (in their order of first appearance), after `settle_time_s`; then `SWINGUP_METRICS` if any
    setting's task is the swing-up."""
    from tnctl.experiments.control_settings import design_mechanism

    joints: dict[str, None] = {}
    for name in dict.fromkeys(str(s.get("mechanism", DEFAULT_MECHANISM)) for s in settings):
        joints |= dict.fromkeys(design_mechanism(name, "").joint_names)
    at = METRICS.index("settle_time_s") + 1
    swings = any(str(s.get("task", "balance")) == "swingup" for s in settings)
    return [*METRICS[:at], *(f"final_error.{j}" for j in joints), *METRICS[at:], *(SWINGUP_METRICS if swings else ())]


#: Setting fields and their defaults when no axis names them (the regulation scenario of the paper).
DEFAULTS: dict[str, Any] = {"controller": "mpc", "estimator": "ukf", "params": "nominal", "duration": 5.0}


def control_settings(setting: dict[str, Any]) -> ControlSettings:
    """The `ControlSettings` of a sweep setting (validated)."""
    from tnctl.experiments.control_settings import ControlSettings, design_mechanism

    s = {**DEFAULTS, **setting}
    mech = design_mechanism(str(s.get("mechanism", DEFAULT_MECHANISM)), "")  # the file as written, built once per worker
    task = str(s.get("task", "balance"))
    init, target = np.array(hanging(mech.n, mech.angular) if task == "swingup" else mech.start), np.zeros(mech.n)
    for key, value in s.items():
        prefix, _, name = key.partition(".")
        if f"{prefix}." not in STATE_PREFIXES:
            continue
        if name not in mech.aliases or (prefix == "target" and mech.aliases[name] >= mech.n):
            valid = mech.state_fields if prefix == "init" else mech.joint_names
            raise ConfigError(
                f"sweep setting {key}: {mech.name} has no {'field' if prefix == 'init' else 'joint'} {name!r}; valid: {', '.join(valid)}"
            )
        (init if prefix == "init" else target)[mech.aliases[name]] = float(value)

    def overrides(prefix: str) -> tuple[str, ...]:
        return tuple(f"{k[len(prefix) :]}={v!r}" for k, v in sorted(s.items()) if k.startswith(prefix))

    scaled = {k[len(SCALE_PREFIX) :]: float(v) for k, v in sorted(s.items()) if k.startswith(SCALE_PREFIX)}
    if scaled:
        from tnctl.sim.scaling import scaled_set

        design = _design_plant(str(s.get("mechanism", DEFAULT_MECHANISM)), s["params"], overrides(SET_PREFIX))
        plant_sets = overrides(PLANT_PREFIX) + tuple(scaled_set(design, key, f) for key, f in scaled.items())
    else:
        plant_sets = overrides(PLANT_PREFIX)
    noises: dict[str, Any] = {k: s[k] for k in ("meas_noise", "torque_noise", "delay") if k in s}
    mechanism = str(s.get("mechanism", DEFAULT_MECHANISM))
    kw: dict[str, Any] = {}
    if s.get("estimator_config"):
        from tnctl.control.assembly import closed_loop_estimator_config
        from tnctl.experiments.control_settings import with_estimator_file

        path = str(s["estimator_config"])
        kw |= {"estimator_config_file": path, "estimator_config": with_estimator_file(closed_loop_estimator_config(), path)}
    plant = PlantSpec(params=s["params"], sets=overrides(SET_PREFIX), mechanism=mechanism, **noises)
    return ControlSettings(
        controller=s["controller"], estimator=s["estimator"], plant=plant, plant_sets=plant_sets, init=tuple(init),
        target=tuple(target), duration=float(s["duration"]), seed=int(s["seed"]), model=s.get("model"), task=task, **kw,
    )  # fmt: skip


@functools.cache
def _design_plant(mechanism: str, params: str, sets: tuple[str, ...]) -> Any:
    """The plant the controllers of a setting are designed for (built once per worker), which `scale:` axes scale."""
    return build(PlantSpec(params=params, sets=sets, mechanism=mechanism))


def control_episode(setting: dict[str, Any]) -> dict[str, Any]:
    """One `tnctl control` episode from a sweep setting; returns its `--json` metrics (without settings)."""
    from tnctl.experiments.closed_loop import run_control

    metrics = run_control(control_settings(setting)).metrics
    metrics.pop("settings", None)
    return metrics


def control_episodes(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """`control_episode` of each setting, the episodes run as one lockstep batch (`closed_loop.run_controls`): the same
    metrics, to round-off (tests/test_lockstep.py)."""
    from tnctl.experiments.closed_loop import run_controls

    out = []
    for result in run_controls([control_settings(s) for s in settings]):
        metrics = result.metrics
        metrics.pop("settings", None)
        out.append(metrics)
    return out


def longest_episode(settings: list[dict[str, Any]]) -> int:
    """The control steps of the settings' longest episode (what a batch's trace grows to)."""
    from tnctl.sim.conventions import CONTROL_PERIOD

    return max(round(float({**DEFAULTS, **s}["duration"]) / CONTROL_PERIOD) for s in settings) if settings else 0


def batch_group(setting: dict[str, Any]) -> tuple:
    """What settings share to be worth one batch: episodes of one mechanism, controller, estimator, model, task and
    duration step together (`tnctl.control.lockstep`); others would only run side by side."""
    s = {**DEFAULTS, **setting}
    return tuple(str(s.get(k)) for k in ("mechanism", "controller", "estimator", "model", "task", "duration"))


def stamp_models(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The settings with the weights hash of the Tustin-Net each episode loads (`model_sha256`).

    It is part of each episode's id: a table resumed after the model changed runs its episodes again
    instead of reusing rows of the old model (`tnctl robustness` then scores only the new ones).
    """
    from tnctl.models.checkpoint import read_config, shipped_model
    from tnctl.sim.model import shipped_name

    cache: dict[str, str] = {}
    out = []
    for setting in settings:
        name = shipped_name(str(setting.get("mechanism", DEFAULT_MECHANISM)))
        path = str(setting.get("model") or (shipped_model(name) if name is not None else "<none>"))
        if not setting.get("model") and not Path(path, "config.json").is_file():
            out.append(setting)  # a mechanism that ships no Tustin-Net: only its model-free controllers can run
            continue
        if path not in cache:
            cache[path] = read_config(path)["weights_sha256"][:16]
        out.append({**setting, "model_sha256": cache[path]})
    return out


def stamp_estimator_file(settings: list[dict[str, Any]], path: str | None) -> list[dict[str, Any]]:
    """The settings with the estimator-config file `path` (`--estimator-config`) on every episode that runs an estimator
    (`mpc` with `ukf`, `ekf` or `jukf`), and its hash (`estimator_config_sha256`: part of the episode id, as the
    model's); the others (the LQR, the MPC on the true state or the design model) unchanged. None: all unchanged."""
    if path is None:
        return settings
    from tnctl.estimation.config_file import load_estimator_file
    from tnctl.sim.io import sha256_file

    load_estimator_file(path)  # one line now if it is bad, before any row
    sha = sha256_file(path)[:16]
    runs = lambda x: {**DEFAULTS, **x}["controller"] == "mpc" and {**DEFAULTS, **x}["estimator"] != "none"  # noqa: E731
    return [{**x, "estimator_config": path, "estimator_config_sha256": sha} if runs(x) else x for x in settings]


@on_one_thread
def validate_settings(settings: list[dict[str, Any]]) -> None:
    """Fail on a bad setting before any episode runs, so that no row is written.

    Every setting must convert, every plant (with its plant-only overrides) and plant config must
    build, and every controller must build on its design plant: that is where a target the
    controller's model cannot hold within the torque limits is refused.
    """
    from tnctl.experiments.closed_loop import build_controller, load_tn
    from tnctl.sim.model import PlantModel
    from tnctl.sim.plant import PlantConfig

    # Single-threaded like the workers (on_one_thread); it also leaves no OpenMP pool for forked workers to inherit.
    design: dict[tuple[str, str, tuple[str, ...]], PlantModel] = {}
    nets: dict[tuple[str | None, str], Any] = {}
    checked: set[tuple] = set()
    for cs in map(control_settings, settings):
        spec = cs.plant
        plant_key = (spec.mechanism, spec.params, spec.sets)
        if plant_key not in design:
            design[plant_key] = cs.design_plant()
        PlantConfig.of(spec).delay_substeps(design[plant_key].model.opt.timestep)  # a delay whose pipeline cannot fit
        if cs.plant_sets and (*plant_key, cs.plant_sets) not in checked:
            checked.add((*plant_key, cs.plant_sets))
            build(replace(spec.model(), sets=spec.sets + cs.plant_sets))  # the plant itself must build too
        key = (*plant_key, cs.controller, cs.estimator, cs.model, cs.target)
        if key in checked:
            continue
        checked.add(key)
        mech = design[plant_key].mechanism
        if cs.controller == "mpc" and (cs.model, spec.mechanism) not in nets:
            nets[(cs.model, spec.mechanism)] = load_tn(cs.model, mech, spec.mechanism)
        build_controller(cs, design[plant_key], nets.get((cs.model, spec.mechanism)) if cs.controller == "mpc" else None)

"""The robustness score: success fractions of regulation episodes over 1-D grids, averaged.

In the style of the DFKI double-pendulum benchmark: for each controller and each criterion, the
regulation scenario (the mechanism's start, the paper's on the double pendulum; estimator from zero, the target
upright or a set point held at rest) is run at every point of a one-dimensional grid of one plant or
loop property, everything else nominal. Plant properties change the plant alone (`plant:` axes):
every controller is designed for the nominal plant, the analytic ones included, as the benchmark
means model robustness. The criterion's value is the fraction of successful episodes
(`tnctl control --json` "success"); the robustness score is the mean over the criteria.

"Model [%]" is DFKI's parameter-robustness figure: one physical parameter at a time (every moving body's mass,
centre of mass and inertia, every joint's damping, armature and friction loss: `tnctl.sim.scaling`) scaled by a factor
of a grid (-25 %..+25 %, 21 values by default) on the plant alone, and the share of all those episodes that end
balanced, in percent. A parameter whose value is 0 has no percentage to change and is left out (listed).
"""

from __future__ import annotations

import functools
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np

from tnctl.control.swingup import TASKS
from tnctl.experiments.sweep import MAX_EPISODES, SCALE_PREFIX
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import DEFAULT_MECHANISM


@dataclass(frozen=True)
class Criterion:
    """One 1-D grid: the setting axis it sweeps, the nominal value, the range as factors or absolute values.

    Attributes:
        name: short name (table column, PNG file name).
        axis: the sweep setting field (`plant:...`: an override of the plant alone).
        lo, hi: the grid's ends (absolute values of the axis).
        label: axis label of the plot.
        scored: part of the robustness score (the benchmark's grids); the others are extra views, reported beside it.
        points: its own number of grid points (the Model [%] set's), or None for the config's.
        quantum: grid values are rounded to whole multiples of this (None: not rounded): a delay must be whole physics
            timesteps (1 ms in the shipped files), and 5 points from 0 to 30 ms would put one at 7.5 ms.
    """

    name: str
    axis: str
    lo: float
    hi: float
    label: str
    scored: bool = True
    points: int | None = None
    quantum: float | None = None

    @property
    def model(self) -> bool:
        """One of the Model [%] set (a factor on a physical parameter)."""
        return self.axis.startswith(SCALE_PREFIX)

    def values(self, points: int) -> list[float]:
        grid = np.linspace(self.lo, self.hi, self.points or points)
        if self.quantum is not None:
            grid = np.round(grid / self.quantum) * self.quantum
        return [float(f"{v:.12g}") for v in grid]


# Nominal values from assets/double_pendulum.xml (docs/plant.md): m2 = 0.2 kg, c1 = 0.1 N m s/rad, CoM1 = 0.25 m.
CRITERIA: tuple[Criterion, ...] = (
    Criterion("mass2", "plant:body/link2/mass", 0.2 * 0.75, 0.2 * 1.5, "link 2 mass, kg (-25%..+50%)"),
    Criterion("damping1", "plant:joint/shoulder/damping", 0.1 * 0.1, 0.1 * 2.0, "shoulder damping, N m s/rad (x0.1..x2)"),
    Criterion("com1", "plant:body/link1/com", 0.25 * 0.8, 0.25 * 1.2, "link 1 centre of mass, m (+-20%)"),
    Criterion("meas_noise", "meas_noise", 0.0, 0.02, "measurement noise std, rad"),
    Criterion("torque_noise", "torque_noise", 0.0, 0.3, "torque noise std, N m"),
    Criterion("delay", "delay", 0.0, 0.03, "actuation delay, s (0..3 control steps)", quantum=1e-3),
    # Not in the score: upright, every controller holds every point of the benchmark's mass grid, so that
    # grid cannot show what adaptation buys there; this one goes on to three times the nominal mass.
    Criterion("mass2_wide", "plant:body/link2/mass", 0.2 * 0.75, 0.2 * 3.0, "link 2 mass, kg (-25%..+200%)", scored=False),
)
SCORED = tuple(c.name for c in CRITERIA if c.scored)
EXTRA = tuple(c.name for c in CRITERIA if not c.scored)


@functools.cache
def criteria_for(mechanism: str = DEFAULT_MECHANISM) -> tuple[Criterion, ...]:
    """The criteria over a mechanism's own elements, in the benchmark's proportions.

    `massK`: the last moving body's mass (K its joint's number), -25%..+50% (and -25%..+200%, not scored);
    `damping1`: the first joint's damping, x0.1..x2; `com1`: the first body's centre of mass along its link,
    +-20%; the noise and delay grids, the torque noise up to a fifth of the smallest torque limit. On the
    double pendulum these are `CRITERIA` exactly.
    """
    if mechanism == DEFAULT_MECHANISM:
        return CRITERIA
    from tnctl.sim.model import PlantSpec, build

    pm = build(PlantSpec(mechanism=mechanism))
    mech, model = pm.mechanism, pm.model
    import mujoco

    # The bodies the joints move, in joint order (a joint-less base body is no link of the mechanism).
    moved = [int(model.jnt_bodyid[j]) for j in range(model.njnt)]
    first, last = moved[0], moved[-1]
    bodies = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in (first, last)]
    if not all(bodies):
        raise ConfigError("robustness needs the first and last moving bodies named (its criteria set their mass and centre of mass)")
    mass, com = float(model.body_mass[last]), float(model.body_ipos[first][2])
    if com <= 0:
        raise ConfigError(f"body {bodies[0]!r}: its centre of mass is not along its link (+z), which the com1 criterion scales")
    joint = mech.joints[0]
    damping = joint.damping if joint.damping > 0 else 0.1
    torque = 0.2 * float(np.min(np.maximum(np.abs(mech.torque_min), np.abs(mech.torque_max))))
    return (
        Criterion(f"mass{len(moved)}", f"plant:body/{bodies[-1]}/mass", mass * 0.75, mass * 1.5, f"{bodies[-1]} mass, kg (-25%..+50%)"),
        Criterion(
            "damping1", f"plant:joint/{joint.name}/damping", damping * 0.1, damping * 2.0, f"{joint.name} damping, N m s/rad (x0.1..x2)"
        ),
        Criterion("com1", f"plant:body/{bodies[0]}/com", com * 0.8, com * 1.2, f"{bodies[0]} centre of mass, m (+-20%)"),
        Criterion("meas_noise", "meas_noise", 0.0, 0.02, "measurement noise std, rad"),
        Criterion("torque_noise", "torque_noise", 0.0, float(f"{torque:.3g}"), "torque noise std, N m"),
        Criterion("delay", "delay", 0.0, 0.03, "actuation delay, s (0..3 control steps)", quantum=1e-3),
        Criterion(
            f"mass{len(moved)}_wide",
            f"plant:body/{bodies[-1]}/mass",
            mass * 0.75,
            mass * 3.0,
            f"{bodies[-1]} mass, kg (-25%..+200%)",
            scored=False,
        ),
    )


#: The Model [%] grid's defaults: -25 %..+25 % in 21 values, as DFKI's robustness leaderboard.
MODEL_SPREAD, MODEL_POINTS = 0.25, 21


@functools.cache
def model_parameters(mechanism: str = DEFAULT_MECHANISM) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The mechanism's physical parameters of the Model [%] set (`KIND/NAME/ATTR`) and those left out (value 0)."""
    from tnctl.sim.model import PlantSpec, build
    from tnctl.sim.scaling import quantities

    found = quantities(build(PlantSpec(mechanism=mechanism)))
    return tuple(k for k, nonzero in found if nonzero), tuple(k for k, nonzero in found if not nonzero)


def model_criteria(keys: tuple[str, ...], spread: float, points: int) -> tuple[Criterion, ...]:
    """The Model [%] criteria: each parameter `key` scaled by `1 - spread .. 1 + spread` in `points` values."""
    pct = f"{100 * spread:g}"
    return tuple(
        Criterion(f"model:{key}", f"{SCALE_PREFIX}{key}", 1 - spread, 1 + spread, f"{key}, factor (-{pct}%..+{pct}%)", False, points)
        for key in keys
    )


#: `RobustnessConfig.points`' default.
_DEFAULT_POINTS = 11

#: The compared controllers: a name and the sweep settings that select it.
COMPARED_CONTROLLERS: dict[str, dict[str, str]] = {
    "tn-mpc-ukf": {"controller": "mpc", "estimator": "ukf"},
    "tn-mpc-jukf": {"controller": "mpc", "estimator": "jukf"},
    "mpc-analytic": {"controller": "mpc-analytic"},
    "lqr": {"controller": "lqr"},
}


@dataclass(frozen=True)
class RobustnessConfig:
    """What the score runs.

    Attributes:
        controllers: names from `COMPARED_CONTROLLERS`.
        criteria: names from `CRITERIA` (at least one scored).
        points: grid points per criterion (>= 2; the benchmark uses 11).
        seeds: episodes per grid point (different noise draws).
        duration: episode length, s (success looks at the last second).
        seed: base seed.
        target: the set point `(n,)`, rad, held at rest (default upright).
        mechanism: a shipped mechanism's name or an MJCF file; its criteria are `criteria_for(mechanism)`.
        model: the Model [%] set's parameters (`KIND/NAME/ATTR`, `model_parameters`), () for none.
        model_spread: the Model [%] grid's half-width as a fraction of each value (0.25: -25 %..+25 %).
        model_points: the Model [%] grid's points per parameter (DFKI: 21).
        learned_model: the model folder the learned-model controllers (`tn-mpc-*`) predict with (a Tustin-Net, a
            rigid-body or a residual model), None for the mechanism's shipped one.
        task: "balance" (from the mechanism's start) or "swingup" (from hanging at rest: `ControlSettings.task`); a
            swing-up plans on an MPC's model, so its controllers are the MPCs ("lqr" is refused).
    """

    controllers: tuple[str, ...] = tuple(COMPARED_CONTROLLERS)
    criteria: tuple[str, ...] = SCORED
    points: int = _DEFAULT_POINTS
    seeds: int = 1
    duration: float = 5.0
    seed: int = 0
    target: tuple[float, ...] = (0.0, 0.0)
    mechanism: str = DEFAULT_MECHANISM
    model: tuple[str, ...] = ()
    model_spread: float = MODEL_SPREAD
    model_points: int = MODEL_POINTS
    learned_model: str | None = None
    task: str = "balance"

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"unknown RobustnessConfig.task {self.task!r}; valid: {', '.join(TASKS)}")
        if self.task == "swingup" and "lqr" in self.controllers:
            raise ConfigError("RobustnessConfig.task 'swingup' plans on an MPC's model: RobustnessConfig.controllers without lqr")
        for c in self.controllers:
            if c not in COMPARED_CONTROLLERS:
                raise ConfigError(f"unknown controller {c!r}; valid: {', '.join(COMPARED_CONTROLLERS)}")
        crits = criteria_for(self.mechanism)
        names = [c.name for c in crits]
        scored = [c.name for c in crits if c.scored]
        for c in self.criteria:
            if c not in names:
                raise ConfigError(f"unknown criterion {c!r}; valid: {', '.join(names)}")
        if not self.controllers or not (any(c in scored for c in self.criteria) or self.model):
            raise ConfigError(
                f"robustness needs at least one controller and one scored criterion ({', '.join(scored)}) or RobustnessConfig.model"
            )
        if self.points < 2:
            raise ConfigError(f"RobustnessConfig.points must be >= 2, got {self.points}")
        if not self.criteria and self.points != _DEFAULT_POINTS:
            raise ConfigError(
                "RobustnessConfig.points: RobustnessConfig.criteria is empty (the Model [%] set's grids have RobustnessConfig.model_points)"
            )
        if self.model:
            self._check_model()
        elif self.model_spread != MODEL_SPREAD or self.model_points != MODEL_POINTS:
            which = "RobustnessConfig.model_spread" if self.model_spread != MODEL_SPREAD else "RobustnessConfig.model_points"
            raise ConfigError(f"{which} shapes the Model [%] set's grids, and RobustnessConfig.model (its parameters) is empty")
        if self.learned_model is not None and not any(c.startswith("tn-") for c in self.controllers):
            raise ConfigError(
                "RobustnessConfig.learned_model: no controller of RobustnessConfig.controllers predicts with it (tn-mpc-ukf, tn-mpc-jukf)"
            )
        if self.seeds < 1:
            raise ConfigError(f"RobustnessConfig.seeds must be >= 1, got {self.seeds}")
        total = len(self.controllers) * (len(self.criteria) * self.points + len(self.model) * self.model_points) * self.seeds
        if total > MAX_EPISODES:
            raise ConfigError(
                f"RobustnessConfig.points {self.points} x RobustnessConfig.seeds {self.seeds} x {len(self.criteria)} criteria (and "
                f"RobustnessConfig.model's {len(self.model)} x "
                f"{self.model_points}) x {len(self.controllers)} controllers is {total:.3g} episodes; a sweep holds at most {MAX_EPISODES}"
            )
        if not self.target or not all(np.isfinite(self.target)):
            raise ConfigError(f"RobustnessConfig.target needs finite angles, got {self.target}")
        object.__setattr__(self, "target", tuple(float(v) for v in self.target))
        if not self.duration > 1.0:
            raise ConfigError(f"RobustnessConfig.duration must be > 1 s (success looks at the last second), got {self.duration}")

    def _check_model(self) -> None:
        if not (math.isfinite(self.model_spread) and 0 < self.model_spread < 1):
            raise ConfigError(f"RobustnessConfig.model_spread must be a fraction in (0, 1), got {self.model_spread:g}")
        if not isinstance(self.model_points, int) or self.model_points < 2:
            raise ConfigError(f"RobustnessConfig.model_points must be an integer >= 2, got {self.model_points}")
        if self.model_points > MAX_EPISODES:
            raise ConfigError(f"RobustnessConfig.model_points {self.model_points}: a sweep holds at most {MAX_EPISODES} episodes")
        varied, zero = model_parameters(self.mechanism)
        for key in self.model:
            if key in zero:
                raise ConfigError(f"RobustnessConfig.model {key}: its value is 0 in {self.mechanism}, which a percentage cannot change")
            if key not in varied:
                raise ConfigError(
                    f"RobustnessConfig.model {key}: {self.mechanism} has no such parameter; its parameters: {', '.join(varied)}"
                )
        object.__setattr__(self, "model", tuple(dict.fromkeys(self.model)))

    def _target_fields(self) -> dict[str, float | str]:
        # Upright is the sweep's default: left out, so an upright setting reads the same as before --target existed.
        fields: dict[str, float | str] = {} if not any(self.target) else {f"target.theta{i + 1}": v for i, v in enumerate(self.target)}
        fields |= {} if self.task == "balance" else {"task": self.task}  # a balancing table's rows read as before
        return fields | ({} if self.mechanism == DEFAULT_MECHANISM else {"mechanism": self.mechanism})

    def criteria_objs(self) -> list[Criterion]:
        own = [c for c in criteria_for(self.mechanism) if c.name in self.criteria]
        return own + list(model_criteria(self.model, self.model_spread, self.model_points))

    def points_of(self, crit: Criterion) -> int:
        return crit.points or self.points

    def settings(self) -> list[dict[str, Any]]:
        """Every episode: controller x criterion x grid point x seed."""
        out = []
        for ctrl in self.controllers:
            for crit in self.criteria_objs():
                for value in crit.values(self.points):
                    for k in range(self.seeds):
                        learned = {"model": self.learned_model} if self.learned_model and ctrl.startswith("tn-") else {}
                        out.append(
                            {
                                **COMPARED_CONTROLLERS[ctrl],
                                **learned,
                                "label": ctrl,
                                "criterion": crit.name,
                                crit.axis: value,
                                "duration": self.duration,
                                "seed": self.seed + k,
                                **self._target_fields(),
                            }
                        )
        return out


def score(rows: list[dict[str, str]], config: RobustnessConfig) -> dict[str, Any]:
    """Success fractions per controller, criterion and grid point, and the score (mean over the scored criteria).

    Args:
        rows: the sweep table's rows (strings, as read from the CSV).
    """
    axis_of = {c.name: c.axis for c in config.criteria_objs()}
    per_point: dict[tuple[str, str, float], list[bool]] = defaultdict(list)
    for r in rows:
        if r.get("label") not in config.controllers or r.get("criterion") not in axis_of:
            continue
        value = float(r[axis_of[r["criterion"]]])
        per_point[(r["label"], r["criterion"], value)].append(r["success"] == "True")
    scored = [c.name for c in config.criteria_objs() if c.scored]
    out: dict[str, Any] = {
        "controllers": {},
        "scored_criteria": scored,
        "config": config.__dict__ | {"controllers": list(config.controllers), "model": list(config.model)},
    }
    if config.model:
        out["model_left_out"] = list(model_parameters(config.mechanism)[1])  # value 0: no percentage to change
    for ctrl in config.controllers:
        crits = {}
        for crit in config.criteria_objs():
            pts = [
                (v, float(np.mean(per_point[(ctrl, crit.name, v)]))) for v in crit.values(config.points) if per_point[(ctrl, crit.name, v)]
            ]
            if len(pts) != config.points_of(crit):
                raise ConfigError(f"the table lacks episodes of {ctrl} / {crit.name}: rerun to complete it")
            crits[crit.name] = {
                "values": [v for v, _ in pts],
                "success": [s for _, s in pts],
                "fraction": float(np.mean([s for _, s in pts])),
            }
        row: dict[str, Any] = {"criteria": crits, "score": float(np.mean([crits[c]["fraction"] for c in scored])) if scored else None}
        if config.model:
            # Every parameter has the same number of points: the mean of the fractions is the share of episodes.
            row["model_percent"] = 100.0 * float(np.mean([crits[f"model:{k}"]["fraction"] for k in config.model]))
        out["controllers"][ctrl] = row
    return out


def format_table(result: dict[str, Any]) -> str:
    """The score table (with a Model [%] column when the set ran), then the Model [%] set's table per parameter."""
    ctrls = result["controllers"]
    crits = list(next(iter(ctrls.values()))["criteria"])
    scored = result.get("scored_criteria", crits)
    model = [c for c in crits if c.startswith("model:")]
    extra = [c for c in crits if c not in scored and c not in model]
    has_model = any("model_percent" in r for r in ctrls.values())
    head = f"{'controller':16}" + "".join(f"{c:>14}" for c in scored) + (f"{'score':>10}" if scored else "")
    head += (f"{'Model [%]':>11}" if has_model else "") + "".join(f"{c + '*':>14}" for c in extra)
    lines = [head]
    for name, r in ctrls.items():
        frac = {c: f"{r['criteria'][c]['fraction']:>14.3f}" for c in crits}
        line = f"{name:16}" + "".join(frac[c] for c in scored) + (f"{r['score']:>10.3f}" if scored else "")
        line += (f"{r['model_percent']:>11.1f}" if has_model else "") + "".join(frac[c] for c in extra)
        lines.append(line)
    if extra:
        lines.append("* not in the score: a wider grid than the benchmark's")
    if model:
        lines += ["", "Model [%] per parameter: episodes that ended balanced, and the factors that did not"]
        width = max(len(c) for c in model) - len("model:")
        rows = []
        for c in model:
            cells = []
            for r in ctrls.values():
                crit = r["criteria"][c]
                held = sum(s == 1.0 for s in crit["success"])  # grid points where every episode ended balanced
                failed = _failing_runs(crit["values"], crit["success"])
                cells.append(f"{held}/{len(crit['values'])}" + (f" (fails {failed})" if failed else ""))
            rows.append((c[len("model:") :], cells))
        cell = max([len(name) for name in ctrls] + [len(x) for _, cells in rows for x in cells]) + 2
        lines.append(f"{'parameter':{width}}" + "".join(f"{name:>{cell}}" for name in ctrls))
        lines += [f"{name:{width}}" + "".join(f"{x:>{cell}}" for x in cells) for name, cells in rows]
        if result.get("model_left_out"):
            lines.append(f"left out (value 0): {', '.join(result['model_left_out'])}")
    return "\n".join(lines)


def _failing_runs(values: list[float], success: list[float]) -> str:
    """The factors where some episode failed, as runs of neighbouring grid points: `x0.75-0.85, x1.25`."""
    runs: list[list[float]] = []
    for k, (v, ok) in enumerate(zip(values, success, strict=True)):
        if ok < 1.0:
            if runs and success[k - 1] < 1.0:
                runs[-1].append(v)
            else:
                runs.append([v])
    return ", ".join(f"x{r[0]:.4g}" if len(r) == 1 else f"x{r[0]:.4g}-{r[-1]:.4g}" for r in runs)

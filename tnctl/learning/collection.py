"""Identification data (the paper's section 3.2, extended): the batched collection of a dataset.

Three kinds of 12 s episodes at `Ts = 0.01 s`, all simulated in lockstep on MuJoCo
(`tnctl.sim.dynamics.MujocoDynamics`, i.e. `mujoco.rollout` over the whole batch each control period):

- `open_loop`: start at rest at uniformly random angles in [-pi, pi) (or within `open_loop_angle`
  of upright), piecewise-constant random
  torques (uniform levels within the limits, uniform hold times per joint) until a random release
  time, zero torque afterwards. With the default release times (2-6 s) the training split (first
  6 s) holds forced and free motion and the validation split (last 6 s) is a free fall: the
  paper's free-fall test. A slide joint (a cart) is not given random forces, which would run it into
  its end stops: it starts within `slide_fraction` of its range and a PD holds it on random set points
  there (the centre after the release), so the rest of the mechanism swings on a moving base. With
  `open_loop_pump`, the last share of them swings instead: from near hanging at rest, an energy-pumping law on
  the hinge motors drives the energy towards a random level (`_pumping`) until the release.
- `lqr`: the full-state LQR (designed on the analytic model) around upright, with white noise
  added to its torques, from a random start near upright. An episode that falls (an angle leaves
  `fall_angle` of the target, or a joint reaches its end stop) is replaced by a new draw, each round
  of redraws starting twice as close to the target under 3/4 of the noise (so the recipe holds for any
  seed on a mechanism whose LQR holds only small offsets); the number replaced is reported.
- `lqr_target`: the same around random reachable non-equilibrium targets (`|theta1| <= 1`,
  `|theta1 + theta2| <= 1`, holding torque within `target_torque_margin` of the limits). This
  extends the paper's data: upright-only closed-loop data does not show the model the gravity
  torque at poses such as the paper's target `theta1 = 0.7, theta2 = -1.4`, which the MPC must hold.

Observations saved for training are the noisy angle measurements and the applied (saturated)
torques; the true state is saved for evaluation only. The dataset folder holds `episodes.npz`
and `meta.json` (`Dataset.save` / `Dataset.load`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, replace

import mujoco
import numpy as np
import torch

from tnctl.learning.collect_config import CollectConfig
from tnctl.learning.data import EPISODE_KINDS, FORMAT, VERSION, Dataset
from tnctl.sim.conventions import wrap_positions
from tnctl.sim.design import DesignModel, design_model, holdable_targets, names, torque_limits
from tnctl.sim.dynamics import MujocoDynamics
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRConfig, LQRController
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantModel
from tnctl.sim.params import planar_params


# -- collection -------------------------------------------------------------------------------------
def _random_torques(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, n_steps: int, hold_steps: tuple[int, int]) -> np.ndarray:
    """Piecewise-constant torques `(n_steps, n)`: per joint, uniform levels held for uniform whole-step times."""
    n = len(lo)
    u = np.empty((n_steps, n))
    for j in range(n):
        k = 0
        while k < n_steps:
            length = int(rng.integers(hold_steps[0], hold_steps[1] + 1))
            u[k : k + length, j] = rng.uniform(lo[j], hi[j])
            k += length
    return u


def _lockstep(
    dyn: MujocoDynamics,
    x0: np.ndarray,
    n_steps: int,
    policy: Callable[[int, np.ndarray], np.ndarray],
    progress: Callable[[int], None],
) -> tuple[np.ndarray, np.ndarray]:
    """Run a batch `(B, 2n)` for `n_steps`; `policy(k, x (B, 2n)) -> u (B, m)` before saturation. Returns (states, applied torques)."""
    b = x0.shape[0]
    lo, hi = dyn.mechanism.torque_min, dyn.mechanism.torque_max
    xs = np.empty((b, n_steps + 1, 2 * dyn.n_dof))
    us = np.empty((b, n_steps, dyn.n_u))
    xs[:, 0] = x0
    x = torch.as_tensor(x0, dtype=torch.float64)
    for k in range(n_steps):
        u = np.clip(policy(k, xs[:, k]), lo, hi)
        us[:, k] = u
        x = dyn.step(x, torch.as_tensor(u))
        xs[:, k + 1] = x.numpy()
        progress(b)
    return xs, us


def _lqr_batch(controllers: list[LQRController]) -> Callable[[np.ndarray], np.ndarray]:
    """Vectorised saturation-free LQR law of per-episode controllers: `x (B, 2n) -> u (B, m)`."""
    gain = np.stack([c.gain for c in controllers])
    u_ss = np.stack([c.u_ss for c in controllers])
    x_t = np.stack([c.x_target for c in controllers])
    n = x_t.shape[1] // 2

    def law(x: np.ndarray) -> np.ndarray:
        e = x - x_t
        e[:, :n] = wrap_positions(e[:, :n], controllers[0].angular)  # a slide's length does not wrap
        return u_ss - np.einsum("bij,bj->bi", gain, e)

    return law


def slide_span(mechanism: Mechanism, fraction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which joints slide `(n,)` bool, and the centre and half-width `(n,)` of `fraction` of each one's range
    (of +-1 m where it declares none; zeros on the hinges)."""
    slides = ~np.array(mechanism.angular, dtype=bool)
    centre, half = np.zeros(mechanism.n), np.zeros(mechanism.n)
    for i, joint in enumerate(mechanism.joints):
        if slides[i]:
            lo, hi = joint.range if joint.limited else (-1.0, 1.0)
            centre[i], half[i] = 0.5 * (lo + hi), 0.5 * fraction * (hi - lo)
    return slides, centre, half


def random_targets(rng: np.random.Generator, n: int, model: DesignModel, config: CollectConfig, mechanism: Mechanism) -> np.ndarray:
    """`n` reachable targets `(n, joints)`: rejection sampling in the box, holding torque within the margin.

    The box bounds the first hinge's angle by `target_theta1_max` and every later link's absolute angle
    (the sum of the hinge angles up to it) by `target_tip_max`; a slide's position is uniform within
    `slide_fraction` of its range. On an under-actuated mechanism each candidate is first moved onto the
    positions it can hold (`tnctl.sim.design.holdable_targets`: a cart's poles go upright).
    """
    lo, hi = (v * config.target_torque_margin for v in torque_limits(model))
    joints = len(names(model))
    slides, centre, half = slide_span(mechanism, config.slide_fraction)
    hinge = ~slides
    n_hinge, n_slide = int(hinge.sum()), int(slides.sum())
    out = np.empty((0, joints))
    for _ in range(1000):
        cand = np.zeros((4 * n, joints))
        if n_hinge:
            first = rng.uniform(-config.target_theta1_max, config.target_theta1_max, (4 * n, 1))
            links = rng.uniform(-config.target_tip_max, config.target_tip_max, (4 * n, n_hinge - 1))
            absolute = np.concatenate([first, links], axis=1)
            cand[:, hinge] = np.diff(absolute, axis=1, prepend=0.0)  # joint angles from the links' absolute angles
        if n_slide:
            cand[:, slides] = centre[slides] + half[slides] * rng.uniform(-1.0, 1.0, (4 * n, n_slide))
        cand, u = holdable_targets(model, cand)
        absolute = np.cumsum(cand[:, hinge], axis=1)
        inside = np.all(np.abs(cand[:, slides] - centre[slides]) <= half[slides] + 1e-12, axis=1)
        if n_hinge:
            inside &= (np.abs(absolute[:, 0]) <= config.target_theta1_max) & np.all(
                np.abs(absolute[:, 1:]) <= config.target_tip_max, axis=1
            )
        out = np.concatenate([out, cand[inside & np.all((u >= lo) & (u <= hi), axis=1)]])
        if len(out) >= n:
            return out[:n]
    raise ConfigError("no reachable non-equilibrium targets within the target bounds and torque margin")


def _within_ranges(mechanism: Mechanism, xs: np.ndarray) -> np.ndarray:
    """Per episode `(B,)`: every limited joint stayed inside its range over the states `(B, T, 2n)`."""
    lo, hi = np.array(mechanism.ranges, dtype=float).reshape(mechanism.n, 2).T  # (-inf, inf) where none is declared
    pos = xs[..., : mechanism.n]
    return np.all((pos >= lo) & (pos <= hi), axis=(1, 2))


#: The pumped open-loop episodes (`CollectConfig.open_loop_pump`): their start's offset from hanging (rad), the
#: range of their energy targets (0: hanging's, 1: upright's), the pumping gain (per J) and the torque noise (of the limits).
PUMP_START, PUMP_TARGETS, PUMP_GAIN, PUMP_NOISE = 0.3, (0.3, 1.2), (0.5, 5.0), 1.0 / 3.0


def _pumping(
    plant_model: PlantModel, policy: Callable[[int, np.ndarray], np.ndarray], x0: np.ndarray, first: int, u_plan: np.ndarray,
    released: np.ndarray, hold: tuple[int, int], rng: np.random.Generator,
) -> Callable[[int, np.ndarray], np.ndarray]:  # fmt: skip
    """`policy` with episodes `first:` swinging: started (in `x0`, in place) near hanging at rest, then pushed with
    the velocity of each hinge actuator's joint by `gain (E* - E(x))` towards their energy target `E*`, plus noise,
    until their release (`released`; zero torque after); the other episodes, and a slide's actuator, keep `policy`'s."""
    from tnctl.sim.energy import Energy

    mech = plant_model.mechanism
    n, nq = x0.shape[0], mech.n
    k = n - first
    lo, hi = mech.torque_min, mech.torque_max
    hinge = next((i for i, a in enumerate(mech.angular) if a), None)
    if hinge is None or not any(mech.angular[j] for j in mech.actuated):
        raise ConfigError(
            f"CollectConfig.open_loop_pump: mechanism {mech.name!r} has no motor on a hinge to pump with (the pumping law pushes "
            "with a hinge's velocity)"
        )
    hang = np.zeros(2 * nq)  # hanging at rest: the first hinge at pi, every link below it (as the swing-up starts)
    hang[hinge] = math.pi
    x0[first:, :nq] = hang[:nq] + rng.uniform(-PUMP_START, PUMP_START, (k, nq)) * np.array(mech.angular, dtype=float)
    x0[first:, nq:] = 0.0
    energy = Energy(plant_model.model, mech)
    e_hang, e_up = energy.of(hang), energy.of(np.zeros(2 * nq))
    target = e_hang + (e_up - e_hang) * rng.uniform(*PUMP_TARGETS, k)
    gain = rng.uniform(*PUMP_GAIN, k)[:, None] / max(abs(e_up - e_hang), 1e-9)
    noise = PUMP_NOISE * np.stack([_random_torques(rng, lo, hi, u_plan.shape[1], hold) for _ in range(k)])
    noise[released[first:]] = 0.0
    v_index = nq + np.asarray(mech.actuated, dtype=int)
    # A slide's actuator keeps `policy`'s force (the PD that holds a cart inside its track): hinges pump.
    on = ~released[first:, :, None] & np.array([mech.angular[j] for j in mech.actuated])[None, None, :]

    def pumped(step: int, x: np.ndarray) -> np.ndarray:
        u = policy(step, x)
        xs = x[first:]
        push = np.where(xs[:, v_index] >= 0, hi, lo)  # with the velocity; at rest, forward
        e = energy(xs)
        u[first:] = np.where(on[:, step], gain * (target - e)[:, None] * push + noise[:, step], u[first:])
        return u

    return pumped


def _slide_hold_gains(plant_model: PlantModel, omega: float) -> np.ndarray:
    """`(kp, kd)` per joint `(2, n)` of a PD that gives each slide the natural frequency `omega` (damping ratio
    0.7) on the mass it moves (the mass matrix's diagonal at the model's reference pose)."""
    model = plant_model.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    mass = np.array([full[j.dof_adr, j.dof_adr] for j in plant_model.mechanism.joints])
    return np.stack([mass * omega**2, 2.0 * 0.7 * omega * mass])


def _closed_loop(
    dyn: MujocoDynamics,
    model: DesignModel,
    targets_fn: Callable[[int], np.ndarray],
    n: int,
    config: CollectConfig,
    rng: np.random.Generator,
    progress: Callable[[int, dict[str, int]], None],
    plant: str = "",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """`n` closed-loop episodes that stay up; fallen ones are redrawn. Returns (states, torques, targets, n_replaced).

    `progress` as `collect`'s: a fallen episode's steps are taken back (negative), with `{"redrawn": count}`; `plant`
    names the plant's overrides in the LQR's errors (`PlantModel.options`)."""
    keep_x, keep_u, keep_t = [], [], []
    replaced = 0
    need = n
    lqr_cfg = LQRConfig(r=(config.lqr_r,), dt=config.dt)
    for round_ in range(config.max_redraws + 1):
        if need == 0:
            break
        # A redrawn episode starts twice as close to its target, under 3/4 of the torque noise, each round: a start
        # outside the collecting LQR's region of attraction (the acrobot's is a few hundredths of a radian) or a noise
        # it cannot hold comes inside within a few rounds, for any seed. The first round is the configured one.
        shrink, quieter = 0.5**round_, 0.75**round_
        targets = targets_fn(need)
        ctrls = [LQRController(model, t, lqr_cfg, plant) for t in targets]
        law = _lqr_batch(ctrls)
        nq, nu = dyn.n_dof, dyn.n_u
        x0 = np.concatenate(
            [
                targets + shrink * rng.uniform(-config.lqr_init_angle, config.lqr_init_angle, (need, nq)),
                shrink * rng.uniform(-config.lqr_init_speed, config.lqr_init_speed, (need, nq)),
            ],
            axis=1,
        )
        noise = (quieter * config.lqr_torque_noise) * rng.standard_normal((need, config.n_steps, nu))

        def policy(k: int, x: np.ndarray, law: Callable[[np.ndarray], np.ndarray] = law, noise: np.ndarray = noise) -> np.ndarray:
            return law(x) + noise[:, k]

        xs, us = _lockstep(dyn, x0, config.n_steps, policy, lambda b: progress(b, {}))
        err = np.abs(wrap_positions(xs[:, :, :nq] - targets[:, None, :], dyn.mechanism.angular))
        # An episode that reached a joint's end stop has left the smooth dynamics a model learns: redrawn too.
        up = np.all(err <= config.fall_angle, axis=(1, 2)) & np.all(np.isfinite(xs), axis=(1, 2)) & _within_ranges(dyn.mechanism, xs)
        keep_x.append(xs[up])
        keep_u.append(us[up])
        keep_t.append(targets[up])
        replaced += int((~up).sum())
        need = int((~up).sum())
        if need:  # not progress: these episodes are run again
            progress(-need * config.n_steps, {"redrawn": need})
    if need:
        raise ConfigError(
            f"{need} closed-loop episode{'s' if need != 1 else ''} still fell (or blew up in MuJoCo) after {config.max_redraws} "
            "redraws, each closer to its target and quieter: lower CollectConfig.lqr_torque_noise or CollectConfig.lqr_init_angle"
        )
    return np.concatenate(keep_x), np.concatenate(keep_u), np.concatenate(keep_t), replaced


def _open_loop_init(config: CollectConfig) -> str:
    if config.open_loop_angle == math.pi:
        return "angles uniform in [-pi, pi), at rest"
    return f"angles uniform within +-{config.open_loop_angle:g} rad of upright, at rest"


def collect(
    plant_model: PlantModel, config: CollectConfig, seed: int, progress: Callable[[int, dict[str, int]], None] | None = None
) -> Dataset:
    """Simulate the episodes of `config` on `plant_model` (seeded), returning an unsaved `Dataset`.

    Each kind draws from its own generator (`default_rng([seed, kind])`) and the measurement noise
    from another, so changing one count leaves the other kinds' episodes unchanged.

    `progress(steps, info)` counts episode steps of the dataset (of `config.n_steps` per episode): the steps
    simulated since the last call, and, when closed-loop episodes fell, minus theirs with `info` `{"redrawn":
    count}` (they run again), so that the count never passes the dataset's total.
    """
    progress = progress or (lambda _n, _info: None)
    if config.meas_noise is None:  # the file's sensors: resolved here, and recorded so, as the command line does
        config = replace(config, meas_noise=plant_model.spec.resolved_meas_noise())
    mech = plant_model.mechanism
    nq = mech.n
    model = design_model(plant_model)
    dyn = MujocoDynamics(plant_model, config.dt)
    lo, hi = mech.torque_min, mech.torque_max
    n_steps = config.n_steps
    xs, us, kinds, targets, releases = [], [], [], [], []
    replaced = {"lqr": 0, "lqr_target": 0}

    if config.n_open_loop:
        rng = np.random.default_rng([seed, 0])
        n = config.n_open_loop
        hold = (max(1, round(config.hold[0] / config.dt)), max(1, round(config.hold[1] / config.dt)))
        a = config.open_loop_angle
        x0 = np.concatenate([rng.uniform(-a, a, (n, nq)), np.zeros((n, nq))], axis=1)
        release = rng.uniform(config.release[0], config.release[1], n)
        u_plan = np.stack([_random_torques(rng, lo, hi, n_steps, hold) for _ in range(n)])
        released = np.arange(n_steps)[None, :] * config.dt >= release[:, None] - 1e-9
        u_plan[released] = 0.0
        policy: Callable[[int, np.ndarray], np.ndarray] = lambda k, _x: u_plan[:, k]  # noqa: E731
        slides, centre, half = slide_span(mech, config.slide_fraction)
        if slides.any():
            # Slides start inside their span and are held by a PD on random set points (drawn after everything
            # above, so that a mechanism without slides gets the same episodes as before).
            x0[:, :nq][:, slides] = centre[slides] + half[slides] * rng.uniform(-1.0, 1.0, (n, int(slides.sum())))
            held = [i for i, j in enumerate(mech.actuated) if slides[j]]
            joints = mech.actuated[held]
            gains = _slide_hold_gains(plant_model, config.slide_omega)[:, joints]
            unit = np.stack([_random_torques(rng, np.zeros(len(held)), np.ones(len(held)), n_steps, hold) for _ in range(n)])
            setpoint = centre[joints] + half[joints] * (2.0 * unit - 1.0)
            setpoint[released] = centre[joints]

            def policy(k: int, x: np.ndarray) -> np.ndarray:
                u = u_plan[:, k].copy()
                u[:, held] = gains[0] * (setpoint[:, k] - x[:, joints]) - gains[1] * x[:, nq + joints]
                return u

        pumped = config.n_pumped
        if pumped:  # the last `pumped` episodes swing (their own generator: the others are the same episodes as without)
            policy = _pumping(plant_model, policy, x0, n - pumped, u_plan, released, hold, np.random.default_rng([seed, 4]))
        x, u = _lockstep(dyn, x0, n_steps, policy, lambda b: progress(b, {}))
        limit_hits = int((~_within_ranges(mech, x)).sum())
        blown = int((~np.all(np.isfinite(x), axis=(1, 2))).sum())
        if blown:  # random torques within the limits: a plant that cannot take them cannot give data
            raise ConfigError(
                f"{blown} of {n} open-loop episodes blew up in MuJoCo (simulation unstable): the plant "
                f"({plant_model.spec.params or 'base'} {' '.join(plant_model.spec.sets)}) cannot be simulated at timestep "
                f"{plant_model.model.opt.timestep:g} s"
            )
        xs.append(x)
        us.append(u)
        kinds.append(np.full(n, EPISODE_KINDS.index("open_loop")))
        targets.append(np.full((n, nq), np.nan))
        releases.append(release)
    if config.n_lqr:
        rng = np.random.default_rng([seed, 1])
        x, u, t, replaced["lqr"] = _closed_loop(
            dyn, model, lambda m: np.zeros((m, nq)), config.n_lqr, config, rng, progress, plant_model.options
        )
        xs.append(x)
        us.append(u)
        kinds.append(np.full(config.n_lqr, EPISODE_KINDS.index("lqr")))
        targets.append(t)
        releases.append(np.full(config.n_lqr, np.nan))
    if config.n_lqr_target:
        rng = np.random.default_rng([seed, 2])
        targets_fn = lambda m: random_targets(rng, m, model, config, mech)  # noqa: E731
        x, u, t, replaced["lqr_target"] = _closed_loop(
            dyn, model, targets_fn, config.n_lqr_target, config, rng, progress, plant_model.options
        )
        xs.append(x)
        us.append(u)
        kinds.append(np.full(config.n_lqr_target, EPISODE_KINDS.index("lqr_target")))
        targets.append(t)
        releases.append(np.full(config.n_lqr_target, np.nan))

    true_state = np.concatenate(xs)
    meas_rng = np.random.default_rng([seed, 3])
    assert config.meas_noise is not None  # resolved above
    measurement = true_state[:, :, :nq] + config.meas_noise * meas_rng.standard_normal(true_state[:, :, :nq].shape)
    lqr_cfg = LQRConfig(r=(config.lqr_r,), dt=config.dt)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "created_by": "tnctl collect",
        "n_dof": nq,
        "n_u": mech.m,
        "mechanism": mech.record(plant_model.xml_hash(), plant_model.spec.mechanism),
        "dt": config.dt,
        "n_steps": n_steps,
        "duration": config.duration,
        "n_episodes": int(true_state.shape[0]),
        "split": {"train_seconds": config.train_seconds, "train_steps": config.train_steps, "val_steps": n_steps - config.train_steps},
        "seed": seed,
        "meas_noise": config.meas_noise,
        "kinds": list(EPISODE_KINDS),
        "counts": {"open_loop": config.n_open_loop, "lqr": config.n_lqr, "lqr_target": config.n_lqr_target},
        "replaced": replaced,
        # Only for a mechanism with end stops (the config's slide_* fields are there for every mechanism).
        **({"open_loop_limit_hits": limit_hits} if config.n_open_loop and any(j.limited for j in mech.joints) else {}),
        "params": plant_model.spec.params,
        "sets": list(plant_model.spec.sets),
        "xml_hash": plant_model.xml_hash(),
        "torque_limits": {"min": lo.tolist(), "max": hi.tolist()},
        **({"plant": p.as_dict()} if (p := planar_params(plant_model.model)) is not None else {}),
        "open_loop": {"hold": list(config.hold), "release": list(config.release), "init": _open_loop_init(config)},
        "controller": {
            "type": "full-state LQR on the design model, saturated",
            "q": np.diag(lqr_cfg.weights(nq, mech.m)[0]).tolist(),
            "r": np.diag(lqr_cfg.weights(nq, mech.m)[1]).tolist(),
            "torque_noise": config.lqr_torque_noise,
            "init_angle": config.lqr_init_angle,
            "init_speed": config.lqr_init_speed,
            "fall_angle": config.fall_angle,
        },
        "lqr_target": {
            "theta1_max": config.target_theta1_max,
            "tip_max": config.target_tip_max,
            "torque_margin": config.target_torque_margin,
            "note": "extends the paper's data: closed loop around non-equilibrium poses teaches the gravity torque there",
        },
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
    }
    return Dataset(
        measurement=measurement,
        torque=np.concatenate(us),
        true_state=true_state,
        kind=np.concatenate(kinds).astype(np.int64),
        target=np.concatenate(targets),
        release_time=np.concatenate(releases),
        meta=meta,
    )

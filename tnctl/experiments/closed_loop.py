"""One closed-loop episode from its settings: the plant (MuJoCo), the controller of `ControlSettings`
(TN-MPC with an estimator, the MPC on the design model, or the LQR), the run and its metrics.

    plant (MuJoCo) -> noisy positions y_k -> estimator.step(u_{k-1}, y_k) -> x_hat_k (+ psi)
                   -> [hooks: psi into the MPC's model, steady-state torque refresh]
                   -> mpc.solve(x_hat_k, u_{k-1}) -> u_k (within the bounds) -> plant

Mid-episode plant switches are `tnctl.sim.episode.Switch`es; controllers are not told. `run_controls` runs many
episodes in lockstep. One module, a little over 400 lines: one episode alone and in a batch share their set-up and
their metrics (`_prepare`, `_finish`), which is most of it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tnctl.control import swingup
from tnctl.control.assembly import assemble
from tnctl.control.controllers import ControlTrace, EstimatorMPC, FullStateMPC, TracedController, TracedLQR
from tnctl.control.ilqr import Plan
from tnctl.control.mpc import MPC
from tnctl.control.mpc_config import MPCConfig, state_violation
from tnctl.control.targets import Target, check_reachable, make_target
from tnctl.estimation.config_file import load_estimator_file
from tnctl.experiments.metrics import control_metrics, swingup_metrics
from tnctl.models.checkpoint import check_mechanism, load_model, no_shipped_model, read_config, shipped_model
from tnctl.models.rigid import RigidModel
from tnctl.models.tustin import TustinNet
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.design import design_dynamics, design_model
from tnctl.sim.dynamics import Dynamics
from tnctl.sim.energy import Energy
from tnctl.sim.episode import Episode, Switch, run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRConfig, LQRController
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import DEFAULT_MECHANISM, PlantModel, PlantSpec, build, shipped_name
from tnctl.sim.pacing import Pacer
from tnctl.sim.plant import Plant, PlantConfig
from tnctl.sim.plant_client import RemotePlant
from tnctl.sim.switch import check_switch
from tnctl.threads import on_one_thread

if TYPE_CHECKING:
    from tnctl.viz.live import LiveStream

from tnctl.experiments.control_settings import ControlSettings

#: A joint beyond its end stop by more than this (rad or m) has run into it: the episode fails. MuJoCo's limit is
#: soft, and a soft-constrained plan may graze it by micrometres; 0.1 mm is no collision a user would see.
END_STOP_TOL = 1e-4


def constraint_metrics(ep: Episode, trace: ControlTrace, mpc: MPCConfig, mechanism: Mechanism) -> dict[str, Any]:
    """How the plant's true positions `(T + 1, n)` kept the bounds.

    `max_constraint_violation`: how far beyond the tighter of the MPC's state bounds and the joint ranges the file
    declares (the end stops, which count even when the MPC is told to ignore them) they went at most (rad or m, 0
    inside); `end_stop_violation`: the same against the end stops alone, with `end_stop_joint` the joint that went
    furthest (None inside); `constraint_active_fraction`: the share of steps whose plan had a bound active
    (`MPCSolution.active`)."""
    n = mechanism.n
    pos = ep.true_state[:, :n]
    ranges = np.array(mechanism.ranges, dtype=float).reshape(n, 2)
    lo = ranges[:, 0] if mpc.state_lo is None else np.maximum(ranges[:, 0], np.asarray(mpc.state_lo, dtype=float))
    hi = ranges[:, 1] if mpc.state_hi is None else np.minimum(ranges[:, 1], np.asarray(mpc.state_hi, dtype=float))
    both = replace(mpc, state_lo=tuple(lo), state_hi=tuple(hi))
    over = np.maximum(np.maximum(ranges[:, 0] - pos, pos - ranges[:, 1]), 0.0).max(axis=0, initial=0.0)  # (n,)
    arr = trace.arrays()
    active = arr.get("constraint_active")
    return {
        "max_constraint_violation": float(np.max(state_violation(pos, both), initial=0.0)),
        "end_stop_violation": float(over.max(initial=0.0)),
        "end_stop_joint": mechanism.joint_names[int(np.argmax(over))] if over.max(initial=0.0) > 0 else None,
        "constraint_active_fraction": float(active.mean()) if active is not None and len(active) else 0.0,
    }


def _reads_true_state(settings: ControlSettings) -> str | None:
    """The option whose controller reads the true state (None: an estimator's, which reads the measurements only)."""
    if settings.controller != "mpc":
        return f"--controller {settings.controller}"
    return "--estimator none" if settings.estimator == "none" else None


def estimated_states(ep: Episode, trace: ControlTrace, n: int) -> np.ndarray:
    """The controller's estimate of the state at each of the episode's times `(T + 1, 2n)`: its estimate after each step
    it answered, held over the steps after it that it did not (skipped observations, the final one); before its first
    answer, its first estimate."""
    dt = float(ep.time[1] - ep.time[0]) if len(ep.time) > 1 else CONTROL_PERIOD
    estimate = trace.arrays()["estimate"][:, : 2 * n]
    latest = np.searchsorted(trace.steps(dt), np.arange(len(ep.time)), side="right") - 1  # the last answered step <= each
    return estimate[np.maximum(latest, 0)]


@dataclass
class ControlResult:
    """An episode, the controller's trace and the metrics (with the settings that produced them)."""

    episode: Episode
    trace: ControlTrace
    metrics: dict
    plant: Plant | RemotePlant
    target: Target
    settings: ControlSettings
    plan: Plan | None = None  # a swing-up's plan (task "swingup")


def check_estimator_file(settings: ControlSettings, mechanism: Mechanism) -> None:
    """Refuse (one line) an estimator-config file tuned on another mechanism or with another model than the run's."""
    if settings.estimator_config_file is None:
        return
    path = default_model(mechanism, settings.plant.mechanism) if settings.model is None else Path(settings.model)
    load_estimator_file(settings.estimator_config_file).check_for(mechanism.record(), read_config(path)["weights_sha256"])


def load_tn(model_dir: str | Path | None, mechanism: Mechanism | None = None, source: str = DEFAULT_MECHANISM) -> TustinNet | RigidModel:
    """The Tustin-Net to control with (`tnctl.models.checkpoint.load_model`, float64, frozen; None: the mechanism's
    shipped one); with `mechanism`, one trained on another mechanism (other joints or actuators) is refused with one line."""
    path = default_model(mechanism, source) if model_dir is None else Path(model_dir)
    if mechanism is None:
        return load_model(path)
    check_mechanism(read_config(path), mechanism.record(), f"model {path}")
    return load_model(path, n_dof=mechanism.n, n_u=mechanism.m)


def default_model(mechanism: Mechanism | None, source: str = DEFAULT_MECHANISM) -> Path:
    """The shipped Tustin-Net of the mechanism `--mechanism source` names (the double pendulum's if None); one line
    if it ships none (a mechanism from a file never does)."""
    name = shipped_name(source) if mechanism is not None else DEFAULT_MECHANISM
    path = shipped_model(name) if name is not None else None
    if path is None or not (path / "config.json").is_file():
        what = mechanism.name if mechanism is not None else DEFAULT_MECHANISM
        raise no_shipped_model(source, what, "a controller without one: ControlSettings.controller 'mpc-analytic' or 'lqr'")
    return path


def model_identity(model_dir: str | Path | None, mechanism: Mechanism | None = None, source: str = DEFAULT_MECHANISM) -> dict:
    """Which model a result came from: folder and weights sha256 (from its config.json)."""
    path = default_model(mechanism, source) if model_dir is None else Path(model_dir)
    return {"path": str(path), "weights_sha256": read_config(path)["weights_sha256"]}


def build_controller(
    settings: ControlSettings, design: PlantModel, tn: TustinNet | Dynamics | None = None, nets: dict[tuple, TustinNet] | None = None
) -> tuple[TracedController, Target]:
    """The controller of `settings` for the plant `design`; returns `(controller, target on its model)`.

    Args:
        tn: a model to use instead of loading `settings.model` (tests, benchmarks): a Tustin-Net,
            or any batched `Dynamics` (then the estimator and the MPC both use it as is).
        nets: Tustin-Nets already loaded, shared by a batch's controllers (`_shared_net`).
    Raises:
        ConfigError: unreachable target, bad MPC options, a model that does not fit the plant.
    """
    mech = design.mechanism
    lo, hi = mech.torque_min, mech.torque_max
    theta = np.asarray(settings.target)
    # A slide's position is a length: the MPC must not wrap it (the settings say so only when given explicitly).
    mpc_cfg = settings.mpc if settings.mpc.angular is not None or all(mech.angular) else replace(settings.mpc, angular=mech.angular)
    rigid = design_model(design)
    check_reachable(theta, rigid.holding_torque(theta), lo, hi, "--target", mech.joint_names)  # the plant's own need first
    if settings.controller == "lqr":
        lqr = LQRController(rigid, theta, LQRConfig(q=settings.mpc.q, r=settings.mpc.r, dt=CONTROL_PERIOD), plant=design.options)
        return TracedLQR(lqr), Target(theta=theta, x=lqr.x_target, u=lqr.u_ss, residual=0.0)
    if settings.controller == "mpc-analytic":
        analytic = design_dynamics(design, substeps=settings.analytic_substeps)
        target = make_target(analytic, theta, lo, hi, "--target", mech.joint_names, mech.actuator_names)
        ctrl: EstimatorMPC | FullStateMPC = FullStateMPC(MPC(analytic, lo, hi, target, mpc_cfg))
    else:
        net = tn if tn is not None else _shared_net(settings, mech, nets)
        if settings.estimator != "none":
            check_estimator_file(settings, mech)
        built, target = assemble(net, mech, theta, settings.estimator, settings.estimator_config, mpc_cfg, settings.estimator_noise)
        assert isinstance(built, (EstimatorMPC, FullStateMPC))
        ctrl = built
    if settings.task == "swingup":
        key = None if tn is not None else _plan_key(settings, mech)
        energy = Energy(design.model, mech).of  # the MJCF's own energy: the first guess's measure
        actuated = [a.joint_index for a in mech.actuators]
        cached = _PLANS.get(key) if key else None
        plan = swingup.attach(ctrl, np.asarray(settings.init), lo, hi, settings.swingup, energy, actuated, cached)
        if key is not None:
            _PLANS[key] = plan
            while len(_PLANS) > _MAX_PLANS:
                del _PLANS[next(iter(_PLANS))]
    return ctrl, target


def _shared_net(settings: ControlSettings, mech: Mechanism, nets: dict[tuple, TustinNet] | None) -> TustinNet | RigidModel:
    """`settings.model` loaded (`load_tn`); with `nets`, a plain Tustin-Net is loaded once and shared: everything built
    on it only reads it (the fast paths copy its weights, the jUKF reads its head and features). Any other model (a
    rigid-body or residual one, with buffers of its own) is loaded for each controller."""
    if nets is None:
        return load_tn(settings.model, mech, settings.plant.mechanism)
    key = (settings.model, settings.plant.mechanism, repr(mech.record()))
    if key in nets:
        return nets[key]
    net = load_tn(settings.model, mech, settings.plant.mechanism)
    if type(net) is TustinNet:
        nets[key] = net
    return net


#: Swing-up plans made in this process, by what determines them (`_plan_key`): the episodes of a sweep or a robustness
#: table that differ only in the plant, its noise or the seed share one plan (the planner is deterministic).
_PLANS: dict[tuple, Plan] = {}
_MAX_PLANS = 16


def _plan_key(settings: ControlSettings, mech: Mechanism) -> tuple:
    """What a swing-up plan depends on: the model the MPC predicts with (its weights, or the design plant's spec), the
    start, the target, the plan's config and the MPC's wrapping."""
    if settings.controller == "mpc-analytic":
        model: tuple = ("design", repr(settings.plant.model()), settings.analytic_substeps)
    else:
        model = ("learned", settings.estimator, model_identity(settings.model, mech, settings.plant.mechanism)["weights_sha256"])
    return (
        *model,
        settings.init,
        settings.target,
        repr(settings.swingup),
        repr(settings.mpc.angular),
        repr(mech.torque_min),
        repr(mech.torque_max),
    )


@on_one_thread
def run_control(
    settings: ControlSettings,
    tn: TustinNet | Dynamics | None = None,
    controller: tuple[TracedController, Target] | None = None,
    progress: Callable[[int], None] | None = None,
    live: LiveStream | None = None,
) -> ControlResult:
    """Build the plant and the controller of `settings`, run the episode, compute the metrics.

    Args:
        tn: a Tustin-Net to use instead of loading `settings.model`.
        controller: a ready controller `(controller, target)` pair to use instead of building one
            (e.g. a hand-built adaptive one); it must have a `trace`.
        progress: called with 1 after every control step.
        live: a live view to stream the run into as it goes (`tnctl.viz.live.ControlFeed`); the metrics' `live`
            says what it cost (`tnctl.viz.live.feed_summary`; None without). None: nothing is sent during the run.
    """
    run = _prepare(settings, tn, controller)
    plant, ctrl = run.plant, run.ctrl
    pacer = Pacer(plant.dt) if settings.realtime else None
    feed = None
    if live is not None:
        from tnctl.viz.control import control_blueprint
        from tnctl.viz.live import ControlFeed

        blueprint = control_blueprint(plant.mechanism, adaptation=settings.estimator == "jukf", swingup=settings.task == "swingup")
        feed = ControlFeed(live, plant, plant.dt, ctrl, blueprint, pacer)
    try:
        ep = run_episode(
            plant, ctrl, np.asarray(settings.init), settings.duration, switches=run.switches, progress=progress, pacer=pacer,
            on_step=feed,
        )  # fmt: skip
    finally:
        remote = plant.close() if isinstance(plant, RemotePlant) else None
    result = _finish(run, ep, loaded=tn is None and controller is None)
    metrics = result.metrics
    metrics["realtime"] = pacer.summary() if pacer is not None else None
    if isinstance(plant, RemotePlant):  # the server's counts (late, timeouts, ...) and the observations this client skipped
        metrics["remote"] = {"url": settings.plant_url, "server": remote, "skipped": plant.skipped}
    if live is not None:
        from tnctl.viz.live import feed_summary

        metrics["live"] = feed_summary(live, feed)
    return result


@on_one_thread
def run_controls(settings: list[ControlSettings], progress: Callable[[int], None] | None = None) -> list[ControlResult]:
    """`run_control` of each settings, the episodes run in lockstep (`tnctl.sim.episode.run_episodes` with
    `tnctl.control.lockstep.Lockstep`): the estimators and MPCs that compute alike step together. Each result equals
    its `run_control` to the bit (tests/test_lockstep.py); episodes of other durations run as separate batches.

    Raises:
        ConfigError: a served plant or `realtime` (those run alone, `run_control`).
    """
    from tnctl.control.lockstep import Lockstep
    from tnctl.sim.episode import run_episodes

    for s in settings:
        if s.plant_url is not None or s.realtime:
            raise ConfigError("a batch of episodes runs local plants without pacing: ControlSettings.plant_url and realtime run alone")
    out: list[ControlResult | None] = [None] * len(settings)
    by_duration: dict[float, list[int]] = {}
    for i, s in enumerate(settings):
        by_duration.setdefault(s.duration, []).append(i)
    compiled: dict[PlantSpec, PlantModel] = {}
    nets: dict[tuple, TustinNet] = {}
    for duration, idx in by_duration.items():
        runs = [_prepare(settings[i], None, None, compiled, nets) for i in idx]
        eps = run_episodes(
            [r.plant for r in runs], Lockstep([r.ctrl for r in runs]), [np.asarray(settings[i].init) for i in idx], duration,
            [r.switches for r in runs], progress,
        )  # fmt: skip
        for i, r, ep in zip(idx, runs, eps, strict=True):
            out[i] = _finish(r, ep, loaded=True)
    return [r for r in out if r is not None]


def _compiled(compiled: dict[PlantSpec, PlantModel], spec: PlantSpec) -> PlantModel:
    """`spec`'s model from `compiled`, built the first time."""
    if spec not in compiled:
        compiled[spec] = build(spec)
    return compiled[spec]


@dataclass
class _Run:
    """What an episode is run with: its settings, plant, controller, target and switches."""

    settings: ControlSettings
    plant: Plant | RemotePlant
    ctrl: TracedController
    target: Target
    switches: list[Switch]


def _prepare(
    settings: ControlSettings, tn: TustinNet | Dynamics | None, controller: tuple[TracedController, Target] | None,
    compiled: dict[PlantSpec, PlantModel] | None = None, nets: dict[tuple, TustinNet] | None = None,
) -> _Run:  # fmt: skip
    """The plant and controller of `settings` (`run_control`'s arguments), ready to run. With `compiled`, the plant
    and design models are built once per spec in it and shared (a batch's plants: a compiled model is about 0.5 MiB;
    only the stages a plant skips are written to it, the same for all, and a plant's switch copies it first); with
    `nets`, the Tustin-Nets loaded once (`_shared_net`)."""
    rng = np.random.default_rng(settings.seed)
    given = settings.plant
    cfg = PlantConfig.of(given)
    spec = PlantSpec(params=given.params, sets=given.sets + settings.plant_sets, mechanism=given.mechanism)
    switches = [Switch(t, to) for t, to in given.switch_plants()]
    plant: Plant | RemotePlant
    if settings.plant_url is None:
        if compiled is None:
            plant = Plant.from_spec(spec, cfg, rng)
            design = settings.design_plant() if settings.plant_sets else plant.plant_model
        else:
            plant = Plant(_compiled(compiled, spec), cfg, rng)
            design = _compiled(compiled, given.model()) if settings.plant_sets else plant.plant_model
        ctrl, target = controller if controller is not None else build_controller(settings, design, tn, nets)
        for sw in switches:  # a switch the running model cannot take is refused now, not mid-episode
            check_switch(plant.model, sw.spec)
    else:  # ready before connecting: the served plant starts its clock at the handshake
        design = settings.design_plant()
        ctrl, target = controller if controller is not None else build_controller(settings, design, tn)
        plant = RemotePlant(settings.plant_url, design, settings.duration)  # the server checks the mechanism, both ways
        reads_state = _reads_true_state(settings)
        if not plant.reports_true_state and reads_state:
            plant.close()
            raise ConfigError(
                f"the plant at {settings.plant_url} reports no true state, which {reads_state} reads: "
                "run ControlSettings.controller 'mpc' with a ControlSettings.estimator (ukf, ekf, jukf)"
            )
    return _Run(settings, plant, ctrl, target, switches)


def _finish(run: _Run, ep: Episode, loaded: bool) -> ControlResult:
    """The result of the episode `ep` run with `run`: metrics, events (`loaded`: the model was loaded from the
    settings, whose identity the metrics record); `realtime`, `remote` and `live` are None (`run_control` fills them)."""
    settings, plant, ctrl, target = run.settings, run.plant, run.ctrl, run.target
    # The episode cost measures effort against what the (final) plant itself needs to hold the target.
    u_ss = design_model(plant.plant_model).holding_torque(np.asarray(settings.target))
    # A plant that reports no true state (hardware without a state sensor) is judged on what the controller believed.
    on_estimate = not getattr(plant, "reports_true_state", True)
    scored = replace(ep, true_state=estimated_states(ep, ctrl.trace, plant.mechanism.n)) if on_estimate else ep
    metrics = control_metrics(scored, ctrl.trace, target.x, u_ss, plant.mechanism)
    metrics.update(constraint_metrics(scored, ctrl.trace, settings.mpc, plant.mechanism))
    metrics["scored_on"] = "estimate" if on_estimate else "true_state"
    lead = getattr(ctrl, "lead", None)
    if settings.task == "swingup" and isinstance(lead, swingup.SwingLead):
        metrics["swingup"] = swingup_metrics(scored, lead, target.x, plant.mechanism)
        ep.events.append((0.0, f"swing: tracking the swing-up plan ({lead.plan.steps * plant.dt:g} s)"))
        if lead.handover is not None:
            ep.events.append((lead.handover, "balance: the plan ended, the MPC takes over"))
        ep.events.sort(key=lambda event: event[0])
    if on_estimate:
        metrics["estimate_bias"] = None  # no truth to compare the estimate with
    if metrics["end_stop_violation"] > END_STOP_TOL:
        joint = plant.mechanism.joints[plant.mechanism.joint_names.index(metrics["end_stop_joint"])]
        metrics["success"] = False
        metrics["failure_reason"] = (
            f"ran into the end stop of joint {joint.name!r} (by {metrics['end_stop_violation']:.4g} {joint.unit}); "
            + (metrics.get("failure_reason") or "it settled afterwards")
        )
    metrics["realtime"] = None
    metrics["remote"] = None
    metrics["live"] = None
    metrics["model_steady_state_torque"] = target.u.tolist()
    metrics["plant_steady_state_torque"] = u_ss.tolist()
    metrics["settings"] = settings.to_dict(plant.mechanism)
    if settings.controller == "mpc" and loaded:
        metrics["model"] = model_identity(settings.model, plant.mechanism, settings.plant.mechanism)
    plan = lead.plan if isinstance(lead, swingup.SwingLead) else None
    return ControlResult(episode=ep, trace=ctrl.trace, metrics=metrics, plant=plant, target=target, settings=settings, plan=plan)


def write_outputs(
    result: ControlResult,
    *,
    npz: str | Path | None = None,
    rrd: str | Path | None = None,
    json: str | Path | None = None,
    live: LiveStream | None = None,
) -> None:
    """The run's arrays (`time, true_state, measurement, torque, estimate`), recording and metrics, whichever are asked for;
    with `live`, the recording's rows the run has not streamed yet go to the viewer as well (even without `rrd`)."""
    from tnctl.sim.io import atomic_save_npz, atomic_write_json

    if npz:
        mech = result.plant.mechanism
        names = {"state_fields": np.array(mech.state_fields), "actuators": np.array(mech.actuator_names)}
        atomic_save_npz(npz, **result.episode.arrays(), estimate=result.trace.arrays()["estimate"][:, : 2 * mech.n], **names)
    if rrd or live is not None:  # rerun imported only here: a run that records nothing does not pay for it
        from tnctl.viz.control import control_blueprint, control_properties, log_control
        from tnctl.viz.recording import Recording

        blueprint = control_blueprint(
            result.plant.mechanism, adaptation=result.settings.estimator == "jukf", swingup=result.settings.task == "swingup"
        )
        name = None if rrd or live is None else live.name
        with Recording(rrd or None, blueprint, properties=control_properties(result), name=name, live=live) as rec:
            log_control(rec, result)
    if json:
        atomic_write_json(json, result.metrics)

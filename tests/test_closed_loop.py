"""The closed loop: MPC vs LQR on the plant, output feedback, the adaptation hooks, the metrics."""

import copy

import numpy as np
import pytest
import torch

from tnctl.control.controllers import ControlTrace, EstimatorMPC
from tnctl.control.hooks import PsiToModel, RefreshSteadyState
from tnctl.control.mpc import MPC
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.targets import Target, make_target
from tnctl.estimation.factory import make_estimator
from tnctl.experiments.closed_loop import load_tn, run_control, run_controls
from tnctl.experiments.control_settings import ControlSettings
from tnctl.experiments.metrics import MetricsConfig, control_metrics, episode_cost
from tnctl.models.adapted import AdaptedTN
from tnctl.models.tustin import TustinNet
from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.dynamics import AnalyticDynamics
from tnctl.sim.episode import Episode, run_episode
from tnctl.sim.model import PlantSpec
from tnctl.sim.params import PhysicalParams
from tnctl.sim.plant import DIVERGED, OK, Plant, PlantConfig

LO, HI = np.array([-1.5, -1.5]), np.array([1.5, 1.5])


@pytest.fixture(scope="module")
def analytic1(params):
    return AnalyticDynamics(LagrangianModel(params), substeps=1)


@pytest.mark.slow
def test_mpc_on_the_analytic_model_costs_within_10_percent_of_the_lqr():
    """Regulation from the paper's start, full state: the 5-step MPC with the Riccati terminal cost."""
    runs = {c: run_control(ControlSettings(controller=c, duration=3.0)).metrics for c in ("lqr", "mpc-analytic")}
    assert runs["lqr"]["success"] and runs["mpc-analytic"]["success"]
    ratio = runs["mpc-analytic"]["cost"] / runs["lqr"]["cost"]
    assert 0.9 < ratio < 1.1, ratio
    assert runs["mpc-analytic"]["fallbacks"] == 0 and runs["mpc-analytic"]["torques_within_limits"]


@pytest.mark.slow
def test_output_feedback_from_a_zero_estimate_stabilises_the_plant(analytic1):
    """UKF (from zero) + MPC, both on the analytic model, on the MuJoCo plant from the paper's start."""
    res = run_control(ControlSettings(controller="mpc", duration=3.0, seed=1), tn=analytic1)
    m = res.metrics
    assert m["success"] and m["settle_time_s"] <= 2.0 and m["torques_within_limits"], m
    est = res.trace.arrays()["estimate"]
    np.testing.assert_array_equal(est.shape, (300, 4))
    assert np.abs(est[0, :2] - res.episode.measurement[0]).max() < 0.02  # the first update pulls the zero start to y_0
    vel_err = est[-100:, 2:] - res.episode.true_state[-101:-1, 2:]
    assert np.sqrt(np.mean(vel_err**2)) < 0.05  # velocities tracked (rad/s)


# -- the shipped Tustin-Net with the UKF: docs/control.md's claims (tools/bench_control.py measures more) -
@pytest.fixture(scope="module")
def shipped_tn():
    return load_tn(None)


def test_tn_mpc_with_the_ukf_stabilises_the_nominal_plant_from_the_papers_start(shipped_tn):
    m = run_control(ControlSettings(duration=3.0), tn=shipped_tn).metrics  # estimator from zero
    assert m["success"] and m["settle_time_s"] <= 2.0, m
    assert m["torques_within_limits"] and m["fallbacks"] == 0
    assert max(m["max_abs_torque"].values()) <= 1.5


@pytest.mark.slow
def test_tn_mpc_succeeds_from_random_starts_under_twice_the_noise():
    rng = np.random.default_rng(99)
    starts = rng.uniform(-0.15, 0.15, (4, 2))
    settings = [
        ControlSettings(init=(theta[0], theta[1], 0.0, 0.0), duration=3.0, seed=i, plant=PlantSpec(meas_noise=0.004))
        for i, theta in enumerate(starts)
    ]
    for theta, result in zip(starts, run_controls(settings), strict=True):  # one lockstep batch, each as alone
        assert result.metrics["success"], (theta, result.metrics)


@pytest.mark.slow
def test_tn_mpc_reaches_and_holds_the_papers_non_equilibrium_target(shipped_tn):
    m = run_control(ControlSettings(target=(0.7, -1.4), duration=4.0), tn=shipped_tn).metrics
    assert m["success"] and m["settle_time_s"] <= 3.0, m  # within 0.05 rad / 0.1 rad/s for the last second
    assert max(abs(v) for v in m["steady_offset"].values()) < 0.05


@pytest.mark.slow
def test_mpc_tracks_a_non_equilibrium_target_without_offset_on_a_matching_model():
    m = run_control(ControlSettings(controller="mpc-analytic", target=(0.7, -1.4), duration=3.0)).metrics
    assert m["success"], m
    assert max(abs(v) for v in m["steady_offset"].values()) < 1e-3  # the analytic model matches the plant


def test_mid_episode_switch_reaches_the_plant_not_the_controller():
    settings = ControlSettings(controller="mpc-analytic", duration=1.0, plant=PlantSpec(switches=((0.5, "changed", ()),)))
    res = run_control(settings)
    assert res.episode.events[0][0] == pytest.approx(0.5) and "changed" in res.episode.events[0][1]
    assert res.plant.params.link2.mass == pytest.approx(0.3)
    # the controller's model is still the nominal one: its steady state for upright is unchanged
    assert res.metrics["model_steady_state_torque"] == [0.0, 0.0]


# -- the adaptation path (docs/control.md) ----------------------------------------------------------
class StubJointEstimator:
    """A UKF on the TN that also exposes a head-parameter estimate `psi` (fixed here)."""

    def __init__(self, tn, psi):
        self.inner = make_estimator("ukf", tn)
        self.psi = psi

    def reset(self, x0, P0=None):
        self.inner.reset(x0, P0)

    def step(self, u_prev, y):
        return self.inner.step(u_prev, y)

    @property
    def x(self):
        return self.inner.x


def _episode_torques(controller):
    plant = Plant.from_spec(config=PlantConfig(), rng=np.random.default_rng(7))
    return run_episode(plant, controller, np.array([0.05, -0.05, 0.0, 0.0]), 0.3).torque


@pytest.fixture(scope="module")
def small_tn():
    torch.manual_seed(3)
    tn = TustinNet().double()
    with torch.no_grad():
        tn.head.weight.mul_(30)
    for p in tn.parameters():
        p.requires_grad_(False)
    return tn


def test_psi_hook_with_the_nets_own_head_changes_nothing(small_tn):
    target = Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0)
    cfg = MPCConfig(terminal=False)
    plain = EstimatorMPC(make_estimator("ukf", small_tn), MPC(AdaptedTN(small_tn), LO, HI, target, cfg))
    adapted = AdaptedTN(small_tn)
    est = StubJointEstimator(small_tn, small_tn.head_parameters.clone())
    hooked = EstimatorMPC(est, MPC(adapted, LO, HI, target, cfg), hooks=[PsiToModel(est, adapted)])
    np.testing.assert_array_equal(_episode_torques(hooked), _episode_torques(plain))


def test_psi_hook_makes_the_mpc_predict_with_the_estimated_head(small_tn):
    target = Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0)
    cfg = MPCConfig(terminal=False)
    gen = torch.Generator().manual_seed(0)
    psi = small_tn.head_parameters + 0.02 * torch.randn(small_tn.head_parameters.shape, generator=gen, dtype=torch.float64)
    # the reference: a copy of the net whose head parameters really are psi
    other = copy.deepcopy(small_tn)
    w, b = small_tn.head_from_vector(psi)
    with torch.no_grad():
        other.head.weight.copy_(w)
        other.head.bias.copy_(b)
    adapted = AdaptedTN(small_tn)
    est = StubJointEstimator(small_tn, psi)
    hooked = EstimatorMPC(est, MPC(adapted, LO, HI, target, cfg), hooks=[PsiToModel(est, adapted)])
    reference = EstimatorMPC(make_estimator("ukf", small_tn), MPC(AdaptedTN(other), LO, HI, target, cfg))
    unadapted = EstimatorMPC(make_estimator("ukf", small_tn), MPC(AdaptedTN(small_tn), LO, HI, target, cfg))
    u_hooked = _episode_torques(hooked)
    np.testing.assert_array_equal(u_hooked, _episode_torques(reference))
    assert np.abs(u_hooked - _episode_torques(unadapted)).max() > 1e-4


def test_refresh_steady_state_follows_a_changing_model(nominal):
    """The prediction model changes under the MPC (as the jUKF's psi does); the refresh re-solves the
    holding torque on it warm-started, and it becomes the changed plant's textbook holding torque."""
    from tnctl.sim.model import PlantSpec, build

    theta = np.array([0.7, -1.4])
    model = AnalyticDynamics(LagrangianModel(PhysicalParams.from_model(nominal.model)), substeps=1)
    target = make_target(model, theta, LO, HI)
    mpc = MPC(model, LO, HI, target, MPCConfig(terminal=False))
    refresh = RefreshSteadyState(mpc, model, target)
    refresh()
    np.testing.assert_allclose(refresh.u_ss, target.u, atol=1e-12)  # a fixed model: stays put
    changed = LagrangianModel(PhysicalParams.from_model(build(PlantSpec(params="changed")).model))
    model.model = changed  # the model the MPC predicts with changes in place
    for _ in range(3):
        refresh()
    np.testing.assert_allclose(refresh.u_ss, changed.holding_torque(theta), atol=1e-9)
    assert np.abs(refresh.u_ss - target.u).max() > 0.05
    np.testing.assert_allclose(mpc._uss_v, np.tile(refresh.u_ss, mpc.horizon))


# -- metrics ------------------------------------------------------------------------------------------
def _synthetic_episode(n=300, settle_at=120, status=OK):
    t = np.arange(n + 1) * 0.01
    x = np.zeros((n + 1, 4))
    x[:settle_at, 0] = 0.2  # outside the 0.05 rad band until settle_at
    x[settle_at:, 0] = 0.01
    x[:, 3] = 0.05
    u = np.zeros((n, 2))
    u[:10] = 1.5  # saturated for 10 steps
    y = x[:, :2].copy()
    return Episode(time=t, true_state=x, measurement=y, torque=u, commanded=u.copy(), status=status)


def test_metrics_of_a_known_episode(nominal):
    mech = nominal.mechanism
    ep = _synthetic_episode()
    trace = ControlTrace()
    for k in range(300):
        trace.add(k * 0.01, ep.true_state[k], None, (0.0, 0.0, 1e-3, 0.0, 0.0, 1e-3 * (1 + k % 2), 5e-4))
    m = control_metrics(ep, trace, np.zeros(4), np.zeros(2), mech)
    assert m["success"] and m["settle_time_s"] == pytest.approx(1.2)
    assert m["final_error"]["shoulder"] == pytest.approx(0.01)
    assert m["torque_saturation_fraction"] == pytest.approx(10 / 300)
    assert m["step_ms_median"] == pytest.approx(1.5) and m["step_ms_p95"] == pytest.approx(2.0)
    assert m["step_cpu_ms_median"] == pytest.approx(0.5)
    cost = 120 * 10 * 0.2**2 + 180 * 10 * 0.01**2 + 300 * 0.05**2 + 10 * 2 * 1.5**2
    assert m["cost"] == pytest.approx(cost) and episode_cost(ep, np.zeros(4), np.zeros(2)) == pytest.approx(cost)
    diverged = control_metrics(_synthetic_episode(status=DIVERGED), trace, np.zeros(4), np.zeros(2), mech)
    assert not diverged["success"]
    late = control_metrics(_synthetic_episode(settle_at=250), trace, np.zeros(4), np.zeros(2), mech)
    assert not late["success"] and late["settle_time_s"] == pytest.approx(2.5)  # inside at the end, but not for 1 s
    strict = control_metrics(ep, trace, np.zeros(4), np.zeros(2), mech, MetricsConfig(velocity_tol=0.01))
    assert not strict["success"] and strict["settle_time_s"] is None


def test_target_on_the_analytic_model_needs_the_holding_torque(analytic1, params):
    tgt = make_target(analytic1, np.array([0.7, -1.4]), LO, HI)
    np.testing.assert_allclose(tgt.u, LagrangianModel(params).holding_torque(np.array([0.7, -1.4])), atol=1e-9)


def test_joint_ukf_psi_reaches_the_mpc_model_every_step(small_tn):
    """The real adaptive UKF wired as `tnctl control --estimator jukf` wires it: after every control step the MPC's model holds the
    estimator's current psi (copied in place, the tensor never replaced)."""
    est = make_estimator("jukf", small_tn)
    adapted = AdaptedTN(small_tn)
    ptr = adapted.psi.data_ptr()
    seen = []

    class Spy:
        def __call__(self):
            seen.append(float((adapted.psi - est.psi).abs().max()))

    target = Target(np.zeros(2), np.zeros(4), np.zeros(2), 0.0)
    ctrl = EstimatorMPC(est, MPC(adapted, LO, HI, target, MPCConfig(terminal=False)), hooks=[PsiToModel(est, adapted), Spy()])
    _episode_torques(ctrl)
    assert len(seen) == 30 and max(seen) == 0.0 and adapted.psi.data_ptr() == ptr
    assert float((adapted.psi - small_tn.head_parameters).abs().max()) > 0  # psi did move
    assert ctrl.trace.arrays()["estimate"].shape == (30, 4 + small_tn.head_parameters.numel())


def test_plant_sets_reach_the_plant_from_the_first_step_but_not_the_design():
    """`plant_sets` build into the plant itself (any attribute, also ones a mid-episode switch does not
    copy, like joint stiffness); the controller's design parameters stay those of `params` + `sets`."""
    settings = ControlSettings(
        controller="lqr", plant=PlantSpec(sets=("joint/elbow/damping=0.05",)),
        plant_sets=("body/link2/mass=0.3", "joint/shoulder/stiffness=5"),
        duration=0.05,
    )  # fmt: skip
    result = run_control(settings)
    assert result.plant.params.link2.mass == pytest.approx(0.3) and result.plant.model.jnt_stiffness[0] == pytest.approx(5.0)
    assert result.plant.params.link2.damping == pytest.approx(0.05)  # the common --set stays under the plant-only ones
    design = PhysicalParams.from_model(settings.design_plant().model)
    assert design.link2.mass == pytest.approx(0.2) and design.link2.damping == pytest.approx(0.05)


def test_an_episode_from_python_runs_torch_on_one_thread_and_gives_the_callers_count_back():
    """`run_control` scopes the thread policy of `tnctl control` (tnctl.threads): inside one thread, after as before."""
    seen = []
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        settings = ControlSettings(controller="lqr", duration=0.05)
        run_control(settings, progress=lambda _n: seen.append(torch.get_num_threads()))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert seen and set(seen) == {1}


def test_the_trace_gives_back_every_solution_it_was_given():
    """The trace keeps each step in preallocated tables, not as objects: what comes back must be what went in,
    across the tables' growth (200 steps > the first 64 rows), including a fallback's NaN cost."""
    from tnctl.control.mpc_config import COST_PARTS, MPCSolution

    rng = np.random.default_rng(3)
    trace, given = ControlTrace(), []
    for k in range(200):
        cost = dict(zip((*COST_PARTS, "total"), rng.normal(size=5).tolist(), strict=True))
        if k == 7:
            cost = dict.fromkeys(cost, float("nan"))
        sol = MPCSolution(
            u=rng.normal(size=2), plan=rng.normal(size=(5, 2)), predicted=rng.normal(size=(6, 4)), cost=cost,
            iterations=k % 3, qp_iterations=k % 11, qp_converged=k % 5 != 0, fallback=k == 7, rollout_s=rng.random(),
            qp_s=rng.random(), total_s=rng.random(), predicted_violation=float(k % 4 == 0) * 0.01, active=k % 4 == 0,
        )  # fmt: skip
        given.append(sol)
        trace.add(k * 0.01, rng.normal(size=6), sol, tuple(rng.random(7)))
    assert len(trace) == len(trace.solutions) == 200 and trace.estimate.shape == (200, 6) and trace.timing.shape == (200, 7)
    for a, b in [(given[k], trace.solutions[k]) for k in (0, 7, 63, 64, 199)] + list(zip(given[-3:], trace.solutions[-3:], strict=True)):
        for name in ("u", "plan", "predicted"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert str(a.cost) == str(b.cost)  # nan-safe
        assert (a.iterations, a.qp_iterations, a.qp_converged, a.fallback, a.active) == (
            b.iterations, b.qp_iterations, b.qp_converged, b.fallback, b.active)  # fmt: skip
        assert (a.rollout_s, a.qp_s, a.total_s, a.predicted_violation) == (b.rollout_s, b.qp_s, b.total_s, b.predicted_violation)
    arr = trace.arrays()
    np.testing.assert_array_equal(arr["predicted"], np.stack([s.predicted for s in given]))
    np.testing.assert_array_equal(arr["iterations"], [s.iterations for s in given])
    assert arr["iterations"].dtype.kind == "i" and arr["fallback"].dtype == bool and arr["fallback"].sum() == 1
    np.testing.assert_array_equal(trace.steps(0.01), np.arange(200))


def test_plants_sharing_a_compiled_model_switch_on_their_own_copy():
    """A batch's plants share one compiled model; one plant's switch must not change the others'."""
    from tnctl.sim.model import build

    shared = build(PlantSpec())
    a, b = Plant(shared), Plant(shared)
    mass = float(shared.model.body_mass[2])
    a.switch(PlantSpec(params="changed"))
    assert b.model is shared.model and float(shared.model.body_mass[2]) == mass
    assert a.model is not shared.model and a.plant_model.model is a.model and a.params != b.params

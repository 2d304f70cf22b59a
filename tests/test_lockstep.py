"""Lockstep batches of episodes (`run_controls`): each episode equals its run alone (`run_control`), on every shipped
mechanism and for every controller, with the estimators and MPCs that compute alike stepped together."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tnctl.control.lockstep import Lockstep
from tnctl.control.mpc_batch import rollout_batch
from tnctl.estimation.batch import UKFBatch
from tnctl.experiments.closed_loop import _prepare, run_control, run_controls
from tnctl.experiments.sweep_control import control_settings
from tnctl.models.adapted import AdaptedTN
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import shipped_mechanisms

#: Metrics that are wall-clock measurements, not results.
TIMED = ("step_ms", "step_cpu_ms", "timing_ms")


def _results_equal(alone, batch) -> None:
    """Trajectory, estimates, torques and every metric but the timings equal (to the bit: the batch's model calls and
    products give each episode the numbers its own calls give)."""
    ea, eb = alone.episode, batch.episode
    assert ea.status == eb.status and ea.events == eb.events
    for name in ("time", "true_state", "measurement", "torque", "commanded"):
        a, b = getattr(ea, name), getattr(eb, name)
        assert a.shape == b.shape, name
        assert np.max(np.abs(a - b), initial=0.0) <= 1e-9, name
    ta, tb = alone.trace.arrays(), batch.trace.arrays()
    for name in ("estimate", "plan", "predicted", "cost"):
        if name in ta:
            np.testing.assert_allclose(tb[name], ta[name], rtol=0, atol=1e-9, err_msg=name)
    ma = {k: v for k, v in alone.metrics.items() if not k.startswith(TIMED)}
    mb = {k: v for k, v in batch.metrics.items() if not k.startswith(TIMED)}
    assert ma.keys() == mb.keys()
    for k, v in ma.items():
        if isinstance(v, float) and np.isfinite(v):
            assert abs(v - mb[k]) <= 1e-9 * max(1.0, abs(v)), k
        elif isinstance(v, (bool, int, str)) or v is None:
            assert v == mb[k], k


@pytest.mark.slow
@pytest.mark.parametrize("mechanism", shipped_mechanisms())
def test_batch_equals_alone_on_every_mechanism(mechanism: str) -> None:
    """The default TN-MPC + UKF episodes of several seeds, noises and a plant change, the design model's MPC on two
    plants changed alone and two adaptive (jUKF) episodes, in one batch: two or three groups, and each episode equal
    to its run alone."""
    from tnctl.sim.model import PlantSpec, build

    first = build(PlantSpec(mechanism=mechanism)).mechanism.joint_names[0]
    damped = {f"plant:joint/{first}/damping": 0.05}
    extra = [{}, {"meas_noise": 0.004}, {"torque_noise": 0.05}, damped, {"controller": "mpc-analytic"}]
    extra += [{"controller": "mpc-analytic", **damped}, {"estimator": "jukf"}, {"estimator": "jukf", **damped}]
    settings = [control_settings({"mechanism": mechanism, "seed": s, "duration": 1.0, **x}) for s, x in enumerate(extra)]
    runs = [_prepare(s, None, None) for s in settings]
    # the jUKFs step as one: a Tustin-Net's adapt its head, a rigid-body model's (the acrobot's, the pendubot's) its physics
    assert Lockstep([r.ctrl for r in runs]).groups == [[0, 1, 2, 3], [4, 5], [6, 7]]
    batch = run_controls(settings)
    for s, b in zip(settings, batch, strict=True):
        _results_equal(run_control(s), b)


@pytest.mark.slow
def test_batch_of_every_controller_equals_alone() -> None:
    """A mixed batch: the grouped kinds (MPC + UKF, MPC + jUKF, MPC + EKF, the MPC on the true state, the design model's
    MPC on a plant changed alone) beside the one that steps alone (the LQR), and a plant switch mid-episode."""
    kinds = [
        {"controller": "mpc", "estimator": "ukf"},
        {"controller": "mpc", "estimator": "ukf", "seed": 7},
        {"controller": "mpc", "estimator": "none"},
        {"controller": "mpc", "estimator": "none", "init.theta1": 0.05},
        {"controller": "mpc", "estimator": "ekf"},
        {"controller": "mpc", "estimator": "jukf"},
        {"controller": "mpc-analytic"},
        {"controller": "mpc-analytic", "plant:joint/shoulder/damping": 0.05},
        {"controller": "lqr"},
        {"controller": "mpc", "estimator": "jukf", "seed": 3, "meas_noise": 0.004},
        {"controller": "mpc", "estimator": "ekf", "seed": 4},
    ]
    settings = [control_settings({"seed": 1, "duration": 1.0, **k}) for k in kinds]
    from dataclasses import replace

    settings[1] = replace(settings[1], plant=replace(settings[1].plant, switches=((0.5, "heavy", ()),)))
    lock = Lockstep([_prepare(s, None, None).ctrl for s in settings])
    # the jUKFs step as one, the EKFs each alone (their MPCs roll out together); the design model's MPCs: one plant spec
    assert sorted(map(sorted, lock.groups)) == [[0, 1], [2, 3], [4, 10], [5, 9], [6, 7]]
    for s, b in zip(settings, run_controls(settings), strict=True):
        _results_equal(run_control(s), b)


@pytest.mark.slow
def test_a_diverging_episode_leaves_the_batch_alone() -> None:
    """One episode started at the plant's divergence bound (it diverges after one step) ends as it does alone;
    the others of its batch are unaffected."""
    good = [control_settings({"seed": s, "duration": 1.0}) for s in range(2)]
    wild = control_settings({"seed": 5, "duration": 1.0, "init.omega1": 99.0, "init.omega2": 99.0})
    settings = [good[0], wild, good[1]]
    batch = run_controls(settings)
    alone = run_control(wild)
    assert alone.episode.status == "diverged" and len(alone.episode.time) < 101  # it does end early
    for s, b in zip(settings, batch, strict=True):
        _results_equal(alone if s is wild else run_control(s), b)
    assert batch[0].episode.status == batch[2].episode.status == "ok"


def test_batched_filter_and_rollout_equal_their_own_calls() -> None:
    """The pieces: three UKFs stepped as one batch and three MPC rollouts in one call give each one's own numbers,
    to the bit, from different states, covariances, torques and a rejected (NaN) measurement."""
    import copy

    settings = [control_settings({"seed": s, "duration": 1.0}) for s in range(3)]
    ctrls = [_prepare(s, None, None).ctrl for s in settings]
    rng = np.random.default_rng(0)
    filters = [c.estimator for c in ctrls]
    for f in filters:
        f.reset(torch.as_tensor(rng.normal(size=f.n) * 0.1))
        f.P = f.P * float(rng.uniform(0.5, 2.0))
    alone = copy.deepcopy(filters)
    u = torch.as_tensor(rng.normal(size=(3, filters[0].n_u)))
    y = torch.as_tensor(rng.normal(size=(3, filters[0].n_dof)) * 0.1)
    y[1, 0] = float("nan")
    with pytest.warns(RuntimeWarning, match="non-finite measurement"):
        UKFBatch(filters).step([0, 1, 2], u, y)
    with pytest.warns(RuntimeWarning, match="non-finite measurement"):
        _ = [f.step(ui, yi) for f, ui, yi in zip(alone, u, y, strict=True)]
    for a, b in zip(alone, filters, strict=True):
        assert torch.equal(a.x, b.x) and torch.equal(a.P, b.P) and a.skipped == b.skipped
    assert filters[1].skipped == 1
    mpcs = [c.mpc for c in ctrls]
    x = rng.normal(size=(3, mpcs[0].n_state)) * 0.1
    plans = np.stack([m.warm_start() for m in mpcs]) + rng.normal(size=(3, mpcs[0].horizon * mpcs[0].n_input))
    xp, jac = rollout_batch(mpcs, x, plans)
    for i, m in enumerate(mpcs):
        a, b = m._rollout(x[i], plans[i])
        assert np.array_equal(a, xp[i]) and np.array_equal(b, jac[i])


@pytest.mark.parametrize("mechanism", ["double_pendulum", "cart_double_pendulum"])
def test_batched_adaptive_pieces_equal_their_own_calls(mechanism: str) -> None:
    """The jUKF's pieces: three jUKFs stepped as one, their hooks (each head into its MPC's model, the steady states
    refreshed in one call) and their MPCs' rollouts through three different heads give each one's own numbers, to
    the bit. The cart's sizes (9 net inputs, 309 filter states) put every other episode of a batch off MKL's
    alignment, which `tnctl.aligned` exists for."""
    from tnctl.control.lockstep import _run_hooks

    settings = [control_settings({"mechanism": mechanism, "seed": s, "estimator": "jukf", "duration": 1.0}) for s in range(3)]

    def built() -> list:  # the same three controllers, started off their defaults alike (a deep copy would unlink
        rng = np.random.default_rng(1)  # the steady-state solver's numpy view of its torch buffer)
        ctrls = [_prepare(s, None, None).ctrl for s in settings]
        for c in ctrls:
            f = c.estimator
            f.reset(torch.as_tensor(np.r_[rng.normal(size=f.n_state) * 0.1, f.x[f.n_state :].numpy()]))
            a = torch.as_tensor(rng.normal(size=(f.n, f.n))) * 1e-3
            f.P = f.P + a @ a.T
        return ctrls

    ctrls, alone = built(), built()
    rng = np.random.default_rng(2)
    u = torch.as_tensor(rng.normal(size=(3, ctrls[0].mpc.n_input)))
    y = torch.as_tensor(rng.normal(size=(3, ctrls[0].mpc.n_dof)) * 0.1)
    batch = UKFBatch([c.estimator for c in ctrls])
    batch.step([0, 1, 2], u, y)
    _run_hooks(ctrls)
    for c, ui, yi in zip(alone, u, y, strict=True):
        c.estimator.step(ui, yi)
        c.run_hooks()
    for a, b in zip(alone, ctrls, strict=True):
        assert torch.equal(a.estimator.x, b.estimator.x) and torch.equal(a.estimator.P, b.estimator.P)
        assert torch.equal(a.mpc.dynamics.psi, b.mpc.dynamics.psi) and np.array_equal(a.hooks[1].u_ss, b.hooks[1].u_ss)
    assert not torch.equal(ctrls[0].mpc.dynamics.psi, ctrls[1].mpc.dynamics.psi)  # three heads of their own
    assert ctrls[1].estimator.P._base is not None  # a view of the batch's covariances
    batch.step([0, 2], u[[0, 2]], y[[0, 2]])  # episode 1 left the batch: it lets go of them (a jUKF's are 206 x 206)
    assert ctrls[1].estimator.P._base is None and torch.equal(ctrls[1].estimator.P, alone[1].estimator.P)
    mpcs = [c.mpc for c in ctrls]
    x = rng.normal(size=(3, mpcs[0].n_state)) * 0.1
    plans = np.stack([m.warm_start() for m in mpcs]) + rng.normal(size=(3, mpcs[0].horizon * mpcs[0].n_input))
    xp, jac = rollout_batch(mpcs, x, plans)
    for i, c in enumerate(alone):
        a, b = c.mpc._rollout(x[i], plans[i])
        assert np.array_equal(a, xp[i]) and np.array_equal(b, jac[i])


@pytest.mark.parametrize("hidden", [8, 32, 100])
def test_grouped_steps_of_any_net_size_equal_each_groups_own_to_the_bit(hidden: int) -> None:
    """`AdaptedTN.step_groups` (with the net's head and with a head per group) and `TustinNet.features_groups` give each
    group its own call's bits at every row count a batch uses, on nets whose products are small enough for PyTorch's
    own batched kernel (under 400 multiply-adds a group: it rounds otherwise than MKL's)."""
    from tnctl.models.tustin import TustinConfig, TustinNet

    torch.manual_seed(hidden)
    net = TustinNet(TustinConfig(hidden=hidden)).double()
    with torch.no_grad():
        net.head.weight.normal_(std=0.1)
    fast = AdaptedTN(net)
    heads = [AdaptedTN(net, fast.psi + 0.01 * torch.randn_like(fast.psi)) for _ in range(5)]
    for rows in (1, 2, 3, 5, 9, 11):
        x, u = torch.randn(5, rows, 4, dtype=torch.float64), torch.randn(5, rows, 2, dtype=torch.float64)
        assert torch.equal(fast.step_groups(x, u), torch.stack([fast.step(x[g], u[g]) for g in range(5)])), rows
        assert torch.equal(fast.step_groups(x, u, heads), torch.stack([a.step(x[g], u[g]) for g, a in enumerate(heads)])), rows
        assert torch.equal(net.features_groups(x, u), torch.stack([net.features(x[g], u[g]) for g in range(5)])), rows


def test_aligned_groups_keep_values_and_layout() -> None:
    """`aligned_groups` puts each group on a 64-byte boundary and keeps a group's layout (a column-major one too)."""
    from tnctl.aligned import aligned_groups, bmm

    t = torch.randn(5, 13, 9, dtype=torch.float64)
    a = aligned_groups(t)
    assert torch.equal(a, t) and all(a[g].data_ptr() % 64 == 0 for g in range(5)) and a[1].is_contiguous()
    cm = aligned_groups(t.mT.contiguous().mT)  # column-major groups stay column-major
    assert torch.equal(cm, t) and cm.stride()[1:] == (1, 13) and all(cm[g].data_ptr() % 64 == 0 for g in range(5))
    already = aligned_groups(torch.randn(4, 8, 8, dtype=torch.float64))
    assert aligned_groups(already) is already
    w = torch.randn(9, 4, dtype=torch.float64)
    out = bmm(a, w)
    assert all(out[g].data_ptr() % 64 == 0 for g in range(5)) and torch.allclose(out, t @ w, rtol=0, atol=1e-12)


def test_a_batch_refuses_what_runs_alone() -> None:
    """A paced or served episode runs alone: a batch says so in one line."""
    from dataclasses import replace

    s = control_settings({"seed": 0, "duration": 1.0})
    with pytest.raises(ConfigError, match="realtime run alone"):
        run_controls([s, replace(s, realtime=True)])


def test_a_batch_loads_a_tustin_net_once_and_other_models_for_each_episode() -> None:
    """A batch's controllers share one loaded Tustin-Net (everything built on it only reads it); a rigid-body model,
    with buffers of its own, is loaded for each episode."""
    nets: dict = {}
    a, b = (_prepare(control_settings({"seed": s, "duration": 1.0, "estimator": "jukf"}), None, None, {}, nets).ctrl for s in (0, 1))
    assert a.estimator.model is b.estimator.model and len(nets) == 1
    acro = [_prepare(control_settings({"mechanism": "acrobot", "seed": s, "duration": 1.0}), None, None, {}, nets).ctrl for s in (0, 1)]
    assert acro[0].mpc.dynamics is not acro[1].mpc.dynamics and len(nets) == 1

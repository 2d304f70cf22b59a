"""Learning the estimator (`tnctl tune-estimator`) and the estimator-config file (`--estimator-config`)."""

import json

import numpy as np
import pytest
import scipy.linalg
import torch
from conftest import ToyPendulum, one_line_error, run_cli

from tnctl.estimation.config import EstimatorConfig, per_joint
from tnctl.estimation.config_file import load_estimator_file
from tnctl.estimation.ekf import EKF
from tnctl.estimation.ukf import UKF
from tnctl.learning.data import Dataset
from tnctl.learning.tune_estimator import TuneConfig, cut_windows, tune
from tnctl.learning.tune_filter import BatchedFilter, Parameters
from tnctl.sim.errors import ConfigError

T64 = torch.float64


class Oscillator:
    """One joint, x = [theta, omega]: a lightly damped linear oscillator (the Kalman filter is optimal on it)."""

    n_dof, n_u, dt = 1, 1, 0.01

    def __init__(self) -> None:
        self.A = np.array([[1.0, self.dt], [-4.0 * self.dt, 1.0 - 0.05 * self.dt]])
        self.B = np.array([[0.0], [self.dt]])
        self._a, self._b = torch.tensor(self.A), torch.tensor(self.B)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ self._a.T + u @ self._b.T

    def step_jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.step(x, u), self._a.expand(x.shape[0], 2, 2)


def linear_dataset(model: Oscillator, q: np.ndarray, r: float, episodes: int, steps: int, train: int, seed: int) -> Dataset:
    """Episodes of the oscillator with process noise `N(0, diag(q))` per step and angle noise `N(0, r)`."""
    rng = np.random.default_rng(seed)
    x = np.zeros((episodes, steps + 1, 2))
    x[:, 0] = rng.normal(0.0, [0.3, 1.0], (episodes, 2))
    u = rng.normal(0.0, 1.0, (episodes, steps, 1))
    for k in range(steps):
        x[:, k + 1] = x[:, k] @ model.A.T + u[:, k] @ model.B.T + rng.normal(0.0, np.sqrt(q), (episodes, 2))
    y = x[:, :, :1] + rng.normal(0.0, np.sqrt(r), (episodes, steps + 1, 1))
    meta = {"dt": model.dt, "split": {"train_seconds": train * model.dt, "train_steps": train, "val_steps": steps - train},
            "arrays_sha256": f"linear-{seed}", "meas_noise": float(np.sqrt(r))}  # fmt: skip
    nan = np.full(episodes, np.nan)
    return Dataset(y, u, x, np.zeros(episodes, dtype=int), np.full((episodes, 1), np.nan), nan, meta)


@pytest.mark.slow
def test_learned_process_noise_approaches_the_true_one_on_a_linear_model():
    """The Kalman filter with the true Q and R is the best filter of a linear Gaussian model: learning Q (R known)
    from 10x off must come back to the true Q, and the filter's steady gain to the Riccati gain of the true noises.
    (The errors fix only the gain, i.e. Q relative to R: R is held at its truth.)"""
    model = Oscillator()
    q_true, r = np.array([2e-5, 4e-4]), 1e-4
    q_start = 10.0 * q_true
    ds = linear_dataset(model, q_true, r, episodes=128, steps=400, train=260, seed=3)
    base = EstimatorConfig(Q=tuple(q_start), R=(r,), P0=(0.1, 1.0))
    # The EKF on a linear model is the Kalman filter (and the UKF too: tested in test_ukf.py); it is the cheaper of the two.
    cfg = TuneConfig(estimator="ekf", learn=("q",), covariance="diagonal", window=120, skip=40, batch=256, val_windows=128,
                     iterations=30, lr=0.1, eval_every=10, patience=3, threads=1)  # fmt: skip
    result = tune(model, ds, cfg, base)
    q = np.diag(np.array(result.params.values()["Q"]))
    assert result.record["validation"]["loss_tuned"] < result.record["validation"]["loss_base"]
    # From 10x off to within 1.5x: the mean squared error is flat about its minimum (second order), so a finite
    # sample pins the noise down less tightly than the gain it sets (below).
    assert np.abs(np.log(q / q_true)).max() < np.log(1.5), q
    # Independent truth: the steady-state Kalman gain of the true noises (discrete Riccati equation).
    H = np.array([[1.0, 0.0]])

    def gain(qd: np.ndarray) -> np.ndarray:
        P = scipy.linalg.solve_discrete_are(model.A.T, H.T, np.diag(qd), np.array([[r]]))
        return P @ H.T / (H @ P @ H.T + r)

    k_true, k_learned, k_start = gain(q_true), gain(q), gain(q_start)
    assert np.abs(k_learned - k_true).max() < 0.1 * np.abs(k_start - k_true).max(), (k_learned, k_true, k_start)


def toy_windows(model: ToyPendulum, rng: np.random.Generator, B: int, T: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`B` runs of `T` steps of `model` from random starts under random torques: torques `(B, T, 2)`, angles measured
    with noise 0.01 rad `(B, T + 1, 2)`."""
    x0 = torch.tensor(rng.normal(0.0, 0.3, (B, 4)))
    u = torch.tensor(rng.uniform(-1, 1, (B, T, 2)))
    xs = [x0]
    with torch.no_grad():
        for k in range(T):
            xs.append(model.step(xs[-1], u[:, k]))
    return u, torch.stack(xs, 1)[..., :2] + 0.01 * torch.tensor(rng.standard_normal((B, T + 1, 2)))


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_the_batched_filter_is_the_estimation_filter(kind):
    """The tuning runs every window at once: each must equal `UKF`/`EKF` stepping it alone (non-default noises, points)."""
    model = ToyPendulum()
    B, T = 3, 40
    u, y = toy_windows(model, np.random.default_rng(4), B, T)
    Q = ((1e-6, 2e-7, 0, 0), (2e-7, 3e-6, 0, 1e-6), (0, 0, 1e-3, 1e-4), (0, 1e-6, 1e-4, 2e-3))
    cfg = EstimatorConfig(Q=Q, R=(1e-4, 2e-4), P0=(1e-2, 1e-2, 1.0, 0.5), alpha=0.7, beta=1.5, kappa=0.5, q_speed=(1e-3, 3e-3))
    params = Parameters(cfg, 2, ("q", "q_speed", "r", "p0", "sigma"))
    start = torch.cat([y[:, 0], torch.zeros(B, 2, dtype=T64)], 1)
    with torch.no_grad():
        batched = BatchedFilter(kind, model).run(params, u, y, start)
    for b in range(B):
        est = (UKF if kind == "ukf" else EKF)(model, cfg)
        est.reset(start[b])
        alone = torch.stack([est.step(u[b, k], y[b, k + 1]) for k in range(T)])
        torch.testing.assert_close(batched[b], alone, rtol=1e-9, atol=1e-11)


def test_parameters_start_at_the_base_and_stay_positive_definite():
    base = EstimatorConfig(Q=per_joint(1e-8, 1e-3), R=per_joint(4e-6), alpha=0.5, beta=2.0, kappa=1.0)
    p = Parameters(base, 2, ("q", "r", "p0", "sigma"))
    torch.testing.assert_close(p.cov("Q"), base.tensor("Q", 2), rtol=1e-12, atol=0)
    a, b, k = p.sigma()
    assert [float(v.detach()) for v in (a, b, k)] == pytest.approx([0.5, 2.0, 1.0])
    with torch.no_grad():
        for raw in p.raw.values():
            raw.add_(torch.randn(raw.shape, dtype=T64, generator=torch.Generator().manual_seed(0)) * 3.0)
    for name in ("Q", "R", "P0"):
        assert float(torch.linalg.eigvalsh(p.cov(name).detach()).min()) > 0
    assert float(p.sigma()[0].detach()) > 0 and float(p.sigma()[2].detach()) + 4 > 0
    p.config()  # EstimatorConfig's own checks accept whatever the raw parameters are


def test_bad_tune_configs():
    with pytest.raises(ConfigError, match="learn: unknown 'noise'"):
        TuneConfig(learn=("q", "noise"))
    with pytest.raises(ConfigError, match="ekf has no sigma points"):
        TuneConfig(estimator="ekf", learn=("q", "sigma"))
    with pytest.raises(ConfigError, match="skip"):
        TuneConfig(window=50, skip=50)


# -- the command and the file ---------------------------------------------------------------------------
def test_tune_writes_a_file_estimate_reads_back(tuned, tmp_path, capsys):
    f = load_estimator_file(tuned)
    assert f.estimator == "ukf" and f.learned == ("q", "q_speed", "r", "disturbance")
    assert set(f.values) == {"Q", "q_speed", "R", "disturbance_q", "disturbance_rho", "disturbance_q_speed"}
    rec = json.loads(tuned.read_text())
    assert rec["dataset"]["seed"] == 21 and rec["tuning"]["iterations"] == 3 and len(rec["model"]["weights_sha256"]) == 64
    out = tmp_path / "est.json"
    code, stdout, _ = run_cli(["estimate", "--duration", "1", "--estimator-config", tuned, "--json", out], capsys)
    assert code == 0, stdout
    s = json.loads(out.read_text())["settings"]
    assert s["estimator_config_file"] == str(tuned)
    cfg = s["estimator_config"]
    np.testing.assert_array_equal(np.array(cfg["Q"]), np.array(f.values["Q"]))  # the learned values, bit for bit
    np.testing.assert_array_equal(np.array(cfg["R"]), np.array(f.values["R"]))
    assert cfg["q_speed"] == f.values["q_speed"] and len(cfg["q_speed"]) == 2
    assert cfg["alpha"] == 1.0 and cfg["P0"] == [[1e-4, 0, 0, 0], [0, 1e-4, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    # The file's values are what the filter ran: the same run with them given to the library gives the same estimate.
    from tnctl.cli.argv import estimate_argv
    from tnctl.experiments.estimation import EstimationSettings, run_estimation

    a = run_estimation(EstimationSettings(duration=1.0, estimators=("ukf",), estimator_config_file=str(tuned)))
    b = run_estimation(EstimationSettings(duration=1.0, estimators=("ukf",), alpha=0.3))
    assert a.metrics["ukf"]["rmse_omega"] != b.metrics["ukf"]["rmse_omega"]
    assert estimate_argv(EstimationSettings(estimator_config_file=str(tuned))) == ["--estimator-config", str(tuned)]


def test_control_reads_the_file(tuned, tmp_path, capsys):
    from tnctl.cli.argv import control_argv
    from tnctl.cli.control import register  # noqa: F401  (the command exists)
    from tnctl.control.assembly import closed_loop_estimator_config
    from tnctl.experiments.control_settings import ControlSettings, with_estimator_file

    cfg = with_estimator_file(closed_loop_estimator_config(), str(tuned))
    assert cfg.P0 == closed_loop_estimator_config().P0  # P0 was not learned: the closed loop's own stays
    s = ControlSettings(estimator_config=cfg, estimator_config_file=str(tuned), duration=0.5)
    assert control_argv(s) == ["--duration", "0.5", "--estimator-config", str(tuned)]
    out = tmp_path / "control.json"
    code, stdout, err = run_cli(["control", "--duration", "0.5", "--estimator-config", tuned, "--json", out], capsys)
    assert code in (0, 1) and "cost" in stdout, err  # ran (0.5 s is too short to count as settled)
    assert "psi" not in json.loads(out.read_text())  # the UKF's disturbance state is no adapted head
    ran = json.loads(out.read_text())["settings"]
    assert ran["estimator_config_file"] == str(tuned)
    np.testing.assert_array_equal(np.array(ran["estimator_config"]["Q"]), np.array(load_estimator_file(tuned).values["Q"]))


def _edited(src, tmp_path, edit) -> str:
    rec = json.loads(src.read_text())
    edit(rec)
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(rec))
    return str(path)


def _set_q(rec, value):
    rec["values"]["Q"] = value


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda r: r["mechanism"].update(name="acrobot2", joints=["hip", "knee"]), "tuned on mechanism 'acrobot2'"),
        (lambda r: r["model"].update(weights_sha256="0" * 64), "tuned with the model"),
        (lambda r: _set_q(r, [[1e-8, 0, 0, 0], [0, 1e-8, 0, 0], [0, 0, 1e-3, 2e-3], [0, 0, 2e-3, 1e-3]]), "positive definite"),
        (lambda r: r.update(colour="blue"), "unknown key(s) colour"),
        (lambda r: r["values"].update(gamma=1.0), "unknown value(s) gamma"),
        (lambda r: r.update(learned=["q", "noise"]), "learned"),
        (lambda r: r["values"].update(q_speed=[1e-4, -1.0]), "q_speed must be 2 numbers >= 0"),
    ],
)
def test_bad_files_are_one_line_and_write_nothing(tuned, tmp_path, capsys, edit, needle):
    bad = _edited(tuned, tmp_path, edit)
    out = tmp_path / "est.json"
    code, _, err = run_cli(["estimate", "--duration", "1", "--estimator-config", bad, "--json", out], capsys)
    one_line_error(code, err, needle)
    assert not out.exists()


def test_bad_tune_input_is_one_line_and_overwrites_nothing(tiny_dataset, tuned, tmp_path, capsys):
    _, data = tiny_dataset
    out = tmp_path / "keep.json"
    out.write_text("before")
    for argv, needle in (
        (["--learn", "q,noise"], "--learn: unknown 'noise'"),
        (["--estimator", "ekf", "--learn", "q,sigma"], "ekf has no sigma points"),
        (["--estimator", "pf"], "--estimator"),
        (["--window", "1000"], "--window 1000 steps does not fit"),
        (["--kind-weights", "open_loop=0"], "--kind-weights: open_loop=0"),
        (["--kind-weights", "open_loop=x"], "--kind-weights: 'open_loop=x' is not KIND=N"),
        (["--resume", "--checkpoint", tmp_path / "none.json", "--window", "40", "--skip", "10"], "--resume: no checkpoint"),
    ):
        code, _, err = run_cli(["tune-estimator", "--data", data, "--out", out, "--iterations", "1", *argv], capsys)
        one_line_error(code, err, needle)
        assert out.read_text() == "before"


@pytest.mark.slow
def test_resume_continues_from_the_checkpoint(tiny_dataset, tmp_path):
    """Three iterations in one go equal one, then two more resumed from its checkpoint (same windows, same Adam state)."""
    ds, _ = tiny_dataset
    from tnctl.models.checkpoint import load_model

    net = load_model()
    base = EstimatorConfig(R=per_joint(4e-6))
    kw = dict(window=40, skip=10, batch=4, val_windows=4, eval_every=1, patience=10, threads=1)
    whole = tune(net, ds, TuneConfig(iterations=3, **kw), base)
    ckpt = tmp_path / "ckpt.json"
    tune(net, ds, TuneConfig(iterations=1, **kw), base, checkpoint=ckpt)
    with pytest.raises(ConfigError, match="another run"):
        tune(net, ds, TuneConfig(iterations=3, **{**kw, "batch": 5}), base, checkpoint=ckpt, resume=True)
    resumed = tune(net, ds, TuneConfig(iterations=3, **kw), base, checkpoint=ckpt, resume=True)
    for k, v in whole.params.raw.items():
        torch.testing.assert_close(resumed.params.raw[k], v, rtol=1e-9, atol=1e-12)


def test_windows_come_from_their_split(tiny_dataset):
    ds, _ = tiny_dataset
    w = cut_windows(ds, "validation", 5, 20, np.random.default_rng(0))
    s, _ = ds.split("validation")
    starts = {tuple(np.round(x, 12)) for x in ds.true_state[:, s][:, :-20].reshape(-1, 4)}
    assert all(tuple(np.round(x, 12)) in starts for x in w.x[:, 0].numpy())


@pytest.mark.parametrize("kind", ["ukf", "ekf", "jukf"])
def test_speed_scaled_noise_is_q_plus_c_v_squared(kind):
    """`q_speed`: a prediction equals the same filter's with the constant Q + diag(0, c v^2) at the posterior's velocities."""
    from conftest import random_tn

    from tnctl.estimation.factory import make_estimator

    model = random_tn(1) if kind == "jukf" else ToyPendulum()
    x0 = torch.tensor([0.3, -0.2, 2.0, -3.0], dtype=T64)
    c = (1e-3, 4e-3)
    extra = torch.diag(torch.tensor([0, 0, c[0] * 4.0, c[1] * 9.0], dtype=T64))
    with_speed = make_estimator(kind, model, EstimatorConfig(q_speed=c))
    plain = make_estimator(kind, model, EstimatorConfig(Q=tuple(map(tuple, (EstimatorConfig().tensor("Q", 2) + extra).tolist()))))
    for est in (with_speed, plain):
        est.reset(x0)
    u = torch.tensor([0.1, -0.2], dtype=T64)
    with torch.no_grad():
        xa, Pa = with_speed.predict(with_speed.x, with_speed.P, u)
        xb, Pb = plain.predict(plain.x, plain.P, u)
        P_default = make_estimator(kind, model, EstimatorConfig()).predict(with_speed.x, with_speed.P, u)[1]
    torch.testing.assert_close(xa, xb, rtol=0, atol=0)
    torch.testing.assert_close(Pa, Pb, rtol=1e-12, atol=1e-15)
    assert float(Pa[3, 3] - P_default[3, 3]) == pytest.approx(c[1] * 9.0, rel=1e-9)
    with pytest.raises(ConfigError, match="q_speed"):
        EstimatorConfig(q_speed=-1e-3)
    with pytest.raises(ConfigError, match="q_speed has 3 entries"):
        make_estimator(kind, model, EstimatorConfig(q_speed=(1e-3, 1e-3, 1e-3)))


def test_windows_of_the_kinds_asked_for(tiny_dataset):
    ds, _ = tiny_dataset
    w = cut_windows(ds, "train", 6, 20, np.random.default_rng(1), ("lqr",))
    lqr = ds.true_state[ds.episodes("lqr")]
    assert all(np.isclose(lqr[:, :, 0], x0[0], rtol=0, atol=1e-15).any() for x0 in w.x[:, 0].numpy())  # from LQR episodes
    with pytest.raises(ConfigError, match="kinds: unknown 'falls'"):
        TuneConfig(kinds=("falls",))


def test_sweep_and_robustness_settings_carry_the_file(tuned, tmp_path, capsys):
    from tnctl.experiments.sweep import episode_id
    from tnctl.experiments.sweep_control import control_settings, stamp_estimator_file

    settings = [{"controller": "mpc", "estimator": "ukf", "seed": 0}, {"controller": "lqr", "seed": 0}]
    stamped = stamp_estimator_file(settings, str(tuned))
    assert stamped[0]["estimator_config"] == str(tuned) and len(stamped[0]["estimator_config_sha256"]) == 16
    assert stamped[1] == settings[1]  # the LQR has no estimator
    assert episode_id(stamped[0]) != episode_id(settings[0])  # a table resumed with a file runs its episodes again
    cs = control_settings(stamped[0])
    assert cs.estimator_config_file == str(tuned) and cs.estimator_config.Q == load_estimator_file(tuned).apply(EstimatorConfig()).Q
    bad = _edited(tuned, tmp_path, lambda r: r.update(colour="blue"))
    for argv in (["sweep", "--out", tmp_path / "rows.csv", "--grid", "seed=0"], ["robustness", "--out", tmp_path / "rob", "--points", "2"]):
        code, _, err = run_cli([*argv, "--estimator-config", bad], capsys)
        one_line_error(code, err, "unknown key(s) colour")
    assert not (tmp_path / "rows.csv").exists() and not (tmp_path / "rob" / "rows.csv").exists()


def test_kind_weights_draw_a_kind_that_many_times_as_often(tiny_dataset):
    """`kind_weights`: a kind of weight w is drawn w times as often as its share of the episodes would give."""
    ds, _ = tiny_dataset
    n_ol, n_lqr = len(ds.episodes("open_loop")), len(ds.episodes("lqr"))
    assert n_ol > 0 and n_lqr > 0
    w = cut_windows(ds, "train", 4000, 20, np.random.default_rng(2), ("open_loop", "lqr"), (("lqr", 3),))
    lqr_starts = {tuple(np.round(x, 12)) for x in ds.true_state[ds.episodes("lqr")][:, :-20].reshape(-1, 4)}
    share = np.mean([tuple(np.round(x, 12)) in lqr_starts for x in w.x[:, 0].numpy()])
    assert share == pytest.approx(3 * n_lqr / (n_ol + 3 * n_lqr), abs=0.03)
    for bad in ((("open_loop", 0),), (("falls", 2),), (("lqr", 2), ("lqr", 3)), (("lqr", 1.5),)):
        with pytest.raises(ConfigError, match="kind_weights"):
            TuneConfig(kind_weights=bad)

"""`tnctl collect`: episodes within the torque limits, LQR ones up, arrays consistent with the plant, dataset folder checks."""

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import run_cli

from tnctl.learning.collect_config import CollectConfig
from tnctl.learning.collection import collect
from tnctl.learning.data import ARRAYS_FILE, EPISODE_KINDS, META_FILE, Dataset
from tnctl.sim.conventions import wrap_angle
from tnctl.sim.energy import Energy
from tnctl.sim.episode import run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.plant import Plant, PlantConfig

SMALL = {"n_open_loop": 3, "n_lqr": 3, "n_lqr_target": 3, "duration": 1.5, "train_seconds": 0.8, "release": (0.3, 0.6)}


@pytest.fixture(scope="module")
def small(nominal):
    return collect(nominal, CollectConfig(**SMALL), seed=11)


class Replay:
    """Plays back recorded torques (the plant saturates them again, which must change nothing)."""

    def __init__(self, u):
        self.u, self.k = u, 0

    def reset(self):
        self.k = 0

    def __call__(self, t, y, x):
        self.k += 1
        return self.u[self.k - 1]


def test_episodes_respect_the_torque_limits_and_match_the_plant(small, nominal):
    ds = small
    assert ds.measurement.shape == (9, 151, 2) and ds.torque.shape == (9, 150, 2) and ds.true_state.shape == (9, 151, 4)
    assert np.all(np.abs(ds.torque) <= 1.5 + 1e-12)
    assert np.abs(ds.torque).max() > 1.0  # the limits are actually reached for, not trivially satisfied
    # every episode replayed through the scalar Plant gives the stored true state
    for e in range(ds.n_episodes):
        plant = Plant(nominal, PlantConfig(meas_noise_std=0.0))
        ep = run_episode(plant, Replay(ds.torque[e]), ds.true_state[e, 0], 1.5)
        np.testing.assert_allclose(ep.true_state, ds.true_state[e], atol=1e-9)
        np.testing.assert_array_equal(ep.torque, ds.torque[e])


def test_open_loop_episodes_start_at_rest_anywhere_and_fall_freely_after_release(small):
    ds = small
    ol = ds.episodes("open_loop")
    x0 = ds.true_state[ol, 0]
    assert np.all((x0[:, :2] >= -np.pi) & (x0[:, :2] < np.pi)) and np.all(x0[:, 2:] == 0)
    for e in ol:
        k_rel = int(np.ceil(ds.release_time[e] / ds.dt - 1e-9))
        assert 0.3 <= ds.release_time[e] <= 0.6
        assert np.all(ds.torque[e, k_rel:] == 0) and np.any(ds.torque[e, :k_rel] != 0)
        levels = ds.torque[e, :k_rel]
        changes = np.count_nonzero(np.diff(levels, axis=0), axis=0)
        assert np.all(changes <= k_rel // 10 + 1)  # piecewise constant, holds of at least 0.1 s


def test_pumped_episodes_swing_from_hanging_to_their_energy_and_leave_the_others_alone(small, nominal):
    cfg = CollectConfig(**{**SMALL, "n_open_loop": 6, "duration": 6.0, "train_seconds": 3.0, "release": (3.0, 4.0)})
    plain, pumped = collect(nominal, cfg, seed=11), collect(nominal, replace(cfg, open_loop_pump=0.5), seed=11)
    ol = pumped.episodes("open_loop")
    for name in ("true_state", "torque", "release_time"):  # the first half and the closed-loop episodes: unchanged
        keep = np.setdiff1d(np.arange(pumped.n_episodes), ol[3:])
        np.testing.assert_array_equal(getattr(pumped, name)[keep], getattr(plain, name)[keep])
    energy = Energy(nominal.model, nominal.mechanism)
    e_hang, e_up = energy.of(np.array([np.pi, 0, 0, 0])), energy.of(np.zeros(4))
    for e in ol[3:]:
        x0, k_rel = pumped.true_state[e, 0], int(np.ceil(pumped.release_time[e] / pumped.dt - 1e-9))
        assert np.all(np.abs(wrap_angle(x0[:2] - np.array([np.pi, 0.0]))) <= 0.3) and np.all(x0[2:] == 0)
        assert np.all(np.abs(pumped.torque[e]) <= 1.5 + 1e-12) and np.all(pumped.torque[e, k_rel:] == 0)
        # the swing gains energy: from about hanging's to well above it (the plain episodes start anywhere)
        rise = (energy(pumped.true_state[e, : k_rel + 1]).max() - e_hang) / (e_up - e_hang)
        assert rise > 0.25, (e, rise)
    with pytest.raises(ConfigError, match=r"CollectConfig\.open_loop_pump must be a fraction in \[0, 1\], got 1\.5"):
        CollectConfig(open_loop_pump=1.5)


def test_lqr_episodes_stay_up_around_their_targets(small, nominal):
    ds = small
    up = ds.episodes("lqr")
    assert np.all(ds.target[up] == 0)
    assert np.abs(wrap_angle(ds.true_state[up, :, :2])).max() <= CollectConfig().fall_angle
    tg = ds.episodes("lqr_target")
    t = ds.target[tg]
    assert np.all(np.abs(t[:, 0]) <= 1.0) and np.all(np.abs(t[:, 0] + t[:, 1]) <= 1.0) and np.any(np.abs(t) > 0.2)
    err = wrap_angle(ds.true_state[tg, :, :2] - t[:, None, :])
    assert np.abs(err).max() <= CollectConfig().fall_angle
    # near the end the LQR holds the pose: the mean angle error is small against the noise-driven spread
    assert np.abs(err[:, -50:].mean(axis=1)).max() < 0.05
    assert np.isnan(ds.target[ds.episodes("open_loop")]).all() and np.isnan(ds.release_time[up]).all()


def test_fallen_episodes_are_replaced_and_counted(nominal):
    cfg = CollectConfig(n_open_loop=0, n_lqr=6, n_lqr_target=0, duration=1.0, train_seconds=0.5, lqr_torque_noise=1.0, fall_angle=0.2)
    ds = collect(nominal, cfg, seed=3)
    assert ds.meta["replaced"]["lqr"] > 0
    assert ds.n_episodes == 6 and np.abs(wrap_angle(ds.true_state[..., :2])).max() <= 0.2


def test_measurements_are_the_true_angles_plus_the_configured_noise(nominal):
    ds = collect(nominal, CollectConfig(n_open_loop=4, n_lqr=0, n_lqr_target=0, duration=2.0, train_seconds=1.0, meas_noise=0.01), seed=5)
    noise = (ds.measurement - ds.true_state[..., :2]).ravel()
    assert abs(noise.std() - 0.01) < 0.0006 and abs(noise.mean()) < 0.0005  # 4 sigma for 1608 samples


@pytest.mark.slow
def test_same_seed_same_dataset_and_kinds_are_independent(nominal):
    a = collect(nominal, CollectConfig(**SMALL), seed=11)
    b = collect(nominal, CollectConfig(**{**SMALL, "n_lqr": 2}), seed=11)
    c = collect(nominal, CollectConfig(**SMALL), seed=12)
    assert np.array_equal(a.true_state[a.episodes("open_loop")], b.true_state[b.episodes("open_loop")])
    assert not np.array_equal(a.true_state, c.true_state)


def test_an_unsaved_dataset_says_it_has_no_hash_yet(nominal, tmp_path):
    ds = collect(nominal, CollectConfig(**{**SMALL, "n_open_loop": 1, "n_lqr": 1, "n_lqr_target": 0}), seed=12)
    with pytest.raises(ConfigError, match="before it is saved"):
        ds.hash()
    ds.save(tmp_path / "d")
    assert ds.hash() == Dataset.load(tmp_path / "d").hash()


def test_save_load_round_trip_and_meta(small, tmp_path):
    small.save(tmp_path / "d")
    ds = Dataset.load(tmp_path / "d")
    for name, arr in small.arrays().items():
        np.testing.assert_array_equal(getattr(ds, name), arr)
    meta = json.loads((tmp_path / "d" / META_FILE).read_text())
    for key in ("seed", "meas_noise", "split", "counts", "replaced", "params", "xml_hash", "controller", "kinds", "arrays_sha256"):
        assert key in meta, key
    assert meta["split"] == {"train_seconds": 0.8, "train_steps": 80, "val_steps": 70}
    assert meta["kinds"] == list(EPISODE_KINDS) and meta["seed"] == 11


def test_broken_datasets_are_refused(small, tmp_path):
    small.save(tmp_path / "d")
    with pytest.raises(ConfigError, match="has 2 DOF, expected 3"):
        Dataset.load(tmp_path / "d", n_dof=3)
    with pytest.raises(ConfigError, match=r"split 1\.5 s is not shorter"):
        Dataset.load(tmp_path / "d").with_split(1.5)
    arrays = tmp_path / "d" / ARRAYS_FILE
    arrays.write_bytes(arrays.read_bytes()[:-100])
    with pytest.raises(ConfigError, match="sha256 differs"):
        Dataset.load(tmp_path / "d")
    small.save(tmp_path / "e")
    meta = json.loads((tmp_path / "e" / META_FILE).read_text())
    meta["version"] = 7
    (tmp_path / "e" / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="version 7"):
        Dataset.load(tmp_path / "e")
    with pytest.raises(ConfigError, match="does not exist"):
        Dataset.load(tmp_path / "missing")


def test_collect_cli_writes_a_dataset_and_reports_counts(tmp_path, capsys):
    out = tmp_path / "data"
    argv = ["collect", "--out", out, "--open-loop", 2, "--lqr", 2, "--lqr-target", 1, "--duration", 1, "--split", 0.5, "--seed", 4]
    code, stdout, err = run_cli(argv, capsys)
    assert code == 0, err
    assert "2 open-loop, 2 LQR upright, 1 LQR target" in stdout and "replaced after falling" in stdout
    ds = Dataset.load(out)
    assert ds.n_episodes == 5 and ds.meta["seed"] == 4 and ds.train_steps == 50


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--split", "1"], "split 1.0 s is not shorter than the 1 s episodes"),
        (["--open-loop", "-1"], "--open-loop must be an integer >= 0"),
        (["--hold", "0.5"], "--hold '0.5': expected 2 comma-separated numbers"),
        (["--set", "body/link2/mass=-1"], "mass must be > 0"),
        (["--open-loop-pump", "2"], "--open-loop-pump must be a fraction in [0, 1], got 2.0"),
        (["--open-loop", "0", "--open-loop-pump", "0.5"], "--open-loop-pump shapes the open-loop episodes"),
        (["--open-loop", "1", "--open-loop-pump", "0.4"], "--open-loop-pump 0.4 of --open-loop 1 open-loop episodes pumps none"),
        (["--mechanism", "cart_double_pendulum", "--open-loop-pump", "0.5", "--force"], "has no motor on a hinge to pump with"),
    ],
)
@pytest.mark.slow
def test_collect_bad_input_is_one_line_and_leaves_the_old_dataset(tmp_path, capsys, argv, needle):
    out = tmp_path / "data"
    assert (
        run_cli(["collect", "--out", out, "--open-loop", 1, "--lqr", 0, "--lqr-target", 0, "--duration", 1, "--split", 0.5], capsys)[0] == 0
    )
    before = (out / ARRAYS_FILE).read_bytes()
    code, _, err = run_cli(["collect", "--out", out, "--duration", "1", "--split", "0.5", *argv], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert (out / ARRAYS_FILE).read_bytes() == before


def test_collect_refuses_to_replace_an_unrelated_folder(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    code, _, err = run_cli(
        ["collect", "--out", out, "--open-loop", 1, "--lqr", 0, "--lqr-target", 0, "--duration", 1, "--split", 0.5], capsys
    )
    assert code == 2 and "refusing to replace" in err and (out / "notes.txt").read_text() == "keep"


@pytest.mark.slow
@pytest.mark.parametrize("mechanism", ["double_pendulum", "acrobot", "pendubot", "cart_double_pendulum"])
def test_the_default_recipe_collects_on_every_seed(mechanism):
    """The default recipe's start and noise distributions (fewer, shorter episodes) on five seeds: every fallen episode
    is redrawn closer to its target and quieter, so none is left fallen, whatever the mechanism's region of attraction
    (the acrobot's LQR holds a few hundredths of a radian; the default starts within 0.15 rad)."""
    from tnctl.sim.model import PlantSpec, build

    plant = build(PlantSpec(mechanism=mechanism))
    cfg = CollectConfig(n_open_loop=1, n_lqr=6, n_lqr_target=3, duration=3.0, train_seconds=1.5)
    for seed in (424242, 1, 2, 3, 4):
        ds = collect(plant, cfg, seed=seed)
        lqr = ds.kind != EPISODE_KINDS.index("open_loop")
        err = np.abs(wrap_angle(ds.true_state[lqr][..., : plant.mechanism.n] - ds.target[lqr][:, None, :]))
        hinge = np.array(plant.mechanism.angular)
        assert np.all(err[..., hinge] <= cfg.fall_angle), (mechanism, seed)

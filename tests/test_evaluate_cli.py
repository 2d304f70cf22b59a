"""`tnctl evaluate`: the metrics against independent truth (an exact model, a do-nothing model), outputs, bad input."""

import json

import numpy as np
import pytest
import torch
from conftest import run_cli
from rerun.chunk import RrdReader
from rrd_helpers import documented_entity_paths, recording_name, recording_properties, unshown

from tnctl.learning.collect_config import CollectConfig
from tnctl.learning.collection import collect
from tnctl.learning.data import ARRAY_NAMES, EPISODE_KINDS, Dataset
from tnctl.learning.evaluation import EvalConfig, evaluate, traces
from tnctl.models.checkpoint import load_model, save_model
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.sim.dynamics import MujocoDynamics

CFG = EvalConfig(long_seconds=4.0)


class PlantTN(TustinNet):
    """A 'Tustin-Net' whose step is the plant itself: MuJoCo's step without noise, on the applied torques the dataset
    records (the analytic model agrees with it to 1e-12, tests/test_analytic.py, at 6x this test's time in torch)."""

    def __init__(self, dyn: MujocoDynamics) -> None:
        super().__init__(TustinConfig(hidden=1, hidden_layers=1))
        self.dyn = dyn

    def step(self, x, u):
        return self.dyn.step(x, u)


class StillTN(TustinNet):
    """Predicts that nothing moves: every predicted angle is the start angle."""

    def step(self, x, u):
        return torch.cat([x[:, :2], torch.zeros_like(x[:, 2:])], dim=1)


@pytest.fixture(scope="module")
def data(nominal, tmp_path_factory):
    cfg = CollectConfig(n_open_loop=2, n_lqr=2, n_lqr_target=1, duration=3.0, train_seconds=1.5, release=(0.5, 1.0))
    ds = collect(nominal, cfg, seed=31)
    path = tmp_path_factory.mktemp("eval") / "data"
    ds.save(path)
    return ds, path


@pytest.mark.slow
def test_an_exact_model_scores_zero_and_settles_like_the_plant(data, nominal):
    ds, _ = data
    r = evaluate(PlantTN(MujocoDynamics(nominal)), ds, CFG)
    for key in ("closed_loop_rmse_5", "closed_loop_rmse_50", "target_rmse_5", "target_rmse_50", "free_fall_rmse_100"):
        assert r[key] < 1e-12, (key, r[key])  # every window aligned with the plant's own steps: no step off
    assert abs(r["free_fall_final_error"] - r["plant_free_fall_final_error"]) < 1e-9
    # with the paper's rule on noisy measurements, the same exact model is far from exact
    assert r["measured"]["closed_loop_rmse_5"] > 1e-3 and r["measured"]["closed_loop_rmse_50"] > r["measured"]["closed_loop_rmse_5"]
    # fitted to the 10 samples before each window instead, the exact model's start is close to the noise floor
    assert r["measured_fit"]["closed_loop_rmse_5"] < 0.25 * r["measured"]["closed_loop_rmse_5"]
    assert r["measured_fit"]["closed_loop_rmse_5"] < 0.002
    starts = len(range(ds.train_steps + CFG.margin, ds.n_steps - CFG.closed_loop + 1, CFG.stride))
    assert r["n_windows"]["closed_loop"] == 2 * starts and r["n_windows"]["target"] == starts


def test_rmse_of_a_do_nothing_model_matches_a_direct_computation(data):
    ds, _ = data
    r = evaluate(StillTN(TustinConfig(hidden=1, hidden_layers=1)), ds, CFG, truth_reference=False)
    th = ds.true_state[..., :2]
    for key, kind, horizon in (
        ("closed_loop_rmse_50", "lqr", 50),
        ("closed_loop_rmse_5", "lqr", 5),
        ("free_fall_rmse_100", "open_loop", 100),
    ):
        long = 50 if horizon == 5 else horizon  # the 5-step figure is the prefix of the 50-step windows
        errs = []
        for e in ds.episodes(kind):
            for s in range(ds.train_steps + CFG.margin, ds.n_steps - long + 1, CFG.stride):
                d = th[e, s + 1 : s + horizon + 1] - th[e, s]
                errs.append((d + np.pi) % (2 * np.pi) - np.pi)
        assert abs(r[key] - np.sqrt(np.mean(np.square(errs)))) < 1e-12, key
    # the final error compares the last second with hanging (pi, 0): the frozen start angles
    start = ds.true_state[ds.episodes("open_loop"), ds.train_steps + CFG.margin, :2]
    d = (start - np.array([np.pi, 0.0]) + np.pi) % (2 * np.pi) - np.pi
    assert abs(r["free_fall_final_error"] - np.sqrt(np.mean(d**2))) < 1e-12


def test_a_dataset_without_free_falls_scores_its_closed_loop_windows_and_no_free_fall(data):
    ds, _ = data
    keep = ds.kind != EPISODE_KINDS.index("open_loop")
    closed = Dataset(*(getattr(ds, name)[keep] for name in ARRAY_NAMES), meta=ds.meta)
    still = StillTN(TustinConfig(hidden=1, hidden_layers=1))
    r, full = evaluate(still, closed, CFG), evaluate(still, ds, CFG, truth_reference=False)
    assert r["kinds"]["open_loop"] == 0 and r["n_windows"]["free_fall_long"] == r["n_windows"]["free_fall"] == 0
    assert r["free_fall_final_error"] is None and r["free_fall_rmse_100"] is None and "plant_free_fall_final_error" not in r
    assert r["closed_loop_rmse_50"] == full["closed_loop_rmse_50"] and r["target_rmse_50"] == full["target_rmse_50"]
    assert [t.name for t in traces(still, closed, CFG)] == ["closed_loop"]


@pytest.mark.slow
def test_evaluate_cli_writes_json_plots_and_recording(data, tmp_path, capsys):
    _, path = data
    model = tmp_path / "m"
    torch.manual_seed(0)
    save_model(TustinNet(TustinConfig(hidden=8)), model, {"data": {"arrays_sha256": "other"}})
    js, rrd, plots = tmp_path / "r.json", tmp_path / "r.rrd", tmp_path / "plots"
    argv = ["evaluate", "--model", model, "--data", path, "--json", js, "--rrd", rrd, "--plots", plots, "--long-seconds", 3]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    r = json.loads(js.read_text())
    for key in (
        "closed_loop_rmse_5",
        "closed_loop_rmse_50",
        "free_fall_rmse_100",
        "free_fall_final_error",
        "n_windows",
        "config",
        "measured",
    ):
        assert key in r, key
    assert r["config"]["hidden"] == 8 and r["trained_on_this_data"] is False
    assert r["measured"]["closed_loop_rmse_5"] is not None and "closed_loop_rmse_50" in out
    for name in ("free_fall.png", "closed_loop.png", "rmse_by_step.png"):
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    entities = {c.entity_path for c in RrdReader(str(rrd)).store().stream().to_chunks() if not c.is_static}
    expected = documented_entity_paths("evaluate")
    assert len(expected) >= 12 and set(expected) <= entities, set(expected) - entities
    assert recording_name(rrd) == "r" and unshown(rrd) == []
    props = recording_properties(rrd)
    assert props["run"] == {"command": "evaluate"} and props["model"]["path"] == str(model)
    assert props["model"]["weights_sha256"] == json.loads((model / "config.json").read_text())["weights_sha256"]
    assert props["data"]["arrays_sha256"] == r["data"]["arrays_sha256"] and props["settings"]["long_seconds"] == "3.0"
    assert props["outcome"]["closed_loop_rmse_5"] == str(r["closed_loop_rmse_5"])


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--model", "MISSING"], "does not exist"),
        (["--model", "THREE"], "has 2 DOF, expected 3"),
        (["--split", "3"], "split 3.0 s is not shorter than the 3 s episodes"),
        (["--data", "MISSING"], "does not exist"),
    ],
)
def test_evaluate_bad_input_is_one_line_and_keeps_the_old_json(data, tmp_path, capsys, extra, needle):
    _, path = data
    model = tmp_path / "m"
    save_model(TustinNet(TustinConfig(hidden=4)), model, {})
    save_model(TustinNet(TustinConfig(n_dof=3, hidden=4, torque_scale=(1.0, 1.0, 1.0))), tmp_path / "THREE", {})
    js = tmp_path / "r.json"
    js.write_text("old")
    extra = [str(tmp_path / e) if e in ("MISSING", "THREE") else e for e in extra]
    code, _, err = run_cli(["evaluate", "--model", model, "--data", path, "--json", js, *extra], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert js.read_text() == "old"


@pytest.mark.slow
def test_the_shipped_model_meets_the_prediction_bounds_on_unseen_data(data):
    """The bounds the shipped model must meet (docs/learning.md), on a small dataset of a seed the shipped model was not trained on
    (a guard against shipping a worse model; the full figures come from `tnctl evaluate` on 450 episodes)."""
    ds, _ = data
    r = evaluate(load_model(), ds, EvalConfig())  # the default 30 s long free fall: 4 s is too short to settle
    assert r["closed_loop_rmse_5"] <= 0.001 and r["closed_loop_rmse_50"] <= 0.01, r
    assert r["free_fall_rmse_100"] <= 0.06 and r["free_fall_final_error"] <= 0.05, r


def test_evaluate_without_a_model_takes_the_shipped_one_of_the_datasets_mechanism(tmp_path, capsys):
    from tnctl.models.checkpoint import shipped_model
    from tnctl.sim.model import PlantSpec, build

    cart = build(PlantSpec(mechanism="cart_double_pendulum"))
    cfg = CollectConfig(n_open_loop=1, n_lqr=1, n_lqr_target=0, duration=3.0, train_seconds=1.5, release=(0.5, 1.0), lqr_r=1e-4)
    collect(cart, cfg, seed=31).save(tmp_path / "cart")
    out = tmp_path / "e.json"
    code, _, err = run_cli(["evaluate", "--data", tmp_path / "cart", "--json", out, "--long-seconds", "1.4"], capsys)
    assert code == 0, err
    assert json.loads(out.read_text())["model"]["path"] == str(shipped_model("cart_double_pendulum"))

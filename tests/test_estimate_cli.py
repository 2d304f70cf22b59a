"""`tnctl estimate` end to end: metrics against the truth, the recording, the plots, bad input."""

import json

import numpy as np
import pytest
from conftest import LinearModel, ToyPendulum, random_tn, run_cli
from rrd_helpers import documented_entity_paths, recording_name, recording_properties, rrd_entities, rrd_rows, unshown

from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.replay import EstimationTrace as Trace
from tnctl.experiments.estimation import convergence_time, linearization_gap
from tnctl.models.checkpoint import save_model
from tnctl.sim.episode import Episode

KEYS = ("rmse_theta", "rmse_omega", "convergence_time_s", "update_ms_median")


@pytest.mark.slow
def test_estimate_on_the_analytic_model_beats_the_measurement_noise(tmp_path, capsys):
    js, rrd, plots = tmp_path / "e.json", tmp_path / "e.rrd", tmp_path / "plots"
    argv = ["estimate", "--dynamics", "analytic", "--duration", "1.5", "--seed", "2", "--json", js, "--rrd", rrd, "--plots", plots]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    res = json.loads(js.read_text())
    for kind in ("ukf", "ekf"):
        r = res[kind]
        assert all(k in r for k in KEYS), r
        # A perfect model filters the 0.002 rad measurement noise, and recovers velocities it never measures.
        assert 0 < r["rmse_theta"] < 0.0015
        assert 0 < r["rmse_omega"] < 0.06
        assert r["convergence_time_s"] is not None and r["convergence_time_s"] < 0.5
        assert r["update_ms_median"] > 0 and r["skipped_measurements"] == 0
        assert 0.85 < np.mean(list(r["coverage_2sigma"].values())) <= 1.0  # the +-2 sigma band is honest
    assert res["settings"]["dynamics"] == "analytic" and res["episode"]["steps"] == 150
    assert "rmse_omega UKF / EKF" in out and f"rerun {rrd}" in out

    rows = rrd_rows(rrd)
    expected = documented_entity_paths("estimate")
    assert len(expected) >= 13
    for kind in ("ukf", "ekf"):
        for path in expected:
            path = path.replace("<kind>", kind)
            if "psi" in path:
                continue  # jUKF only
            assert rows.get(path) == 151, path
    assert recording_name(rrd) == "e" and unshown(rrd) == []  # the error norms and the torques were in no view
    props = recording_properties(rrd)
    assert props["run"] == {"command": "estimate", "params": "nominal"} and props["settings"]["dynamics"] == "analytic"
    assert props["outcome"]["ukf.rmse_theta"] == str(res["ukf"]["rmse_theta"]) and "model" not in props
    assert rows["/target/shoulder"] == 151 and rows["/limits/elbow_max"] == 150
    for name in ("estimation_error.png", "estimation_error_norm.png"):
        data = (plots / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_estimate_from_zero_on_a_saved_tustin_net_with_the_jukf(tmp_path, capsys):
    """Any TN folder works; the jUKF reports its psi; a zero initial estimate takes time to converge."""
    model_dir = tmp_path / "tn"
    save_model(random_tn(0, head_std=1e-3).float(), model_dir, {"note": "random test net"})
    js, rrd = tmp_path / "e.json", tmp_path / "e.rrd"
    argv = ["estimate", "--model", model_dir, "--estimators", "ukf,ekf,jukf", "--adapt", "biases", "--duration", "1",
            "--init-estimate", "zero", "--scenario", "free-fall", "--json", js, "--rrd", rrd]  # fmt: skip
    code, _out, err = run_cli(argv, capsys)
    assert code == 0, err
    res = json.loads(js.read_text())
    assert set(("ukf", "ekf", "jukf")) <= set(res) and res["jukf"]["psi_finite"] is True
    assert res["settings"]["x0_estimate"].startswith("shoulder=0,elbow=0")
    for kind in ("ukf", "ekf", "jukf"):
        assert np.isfinite(res[kind]["rmse_omega"])
    rows = rrd_rows(rrd)
    assert rows["/estimate/jukf/psi_change_norm"] == 101 and rows["/estimate/jukf/elbow.vel_upper"] == 101
    assert unshown(rrd) == [] and "/target/shoulder" not in rrd_entities(rrd)  # a free fall has no set point
    sha = json.loads((model_dir / "config.json").read_text())["weights_sha256"]
    assert recording_properties(rrd)["model"] == {"path": str(model_dir), "weights_sha256": sha}


def test_convergence_time_ignores_single_noise_spikes():
    t = np.arange(100) * 0.01
    norm = np.where(np.arange(100) < 30, 1.0, 0.01)
    norm[60] = 0.25  # one spike after convergence: the 0.1 s moving RMS stays below 0.1
    assert convergence_time(t, norm, 0.1) == pytest.approx(0.39)  # the last sample with a 1.0 leaves the window
    norm[-1] = 1.0
    assert convergence_time(t, norm, 0.1) is None
    assert convergence_time(t, np.full(100, 0.01), 0.1) == 0.0


def test_linearization_gap_is_zero_on_a_linear_model_and_grows_with_the_spread(rng):
    n = 20
    ep = Episode(np.arange(n + 1) * 0.01, np.zeros((n + 1, 4)), np.zeros((n + 1, 2)), rng.uniform(-1, 1, (n, 2)), np.zeros((n, 2)))
    est = rng.uniform(-1, 1, (n + 1, 4))

    def gap(model, var: float) -> dict:
        cov = np.broadcast_to(np.eye(4) * var, (n + 1, 4, 4)).copy()
        tr = Trace("ukf", est, np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), cov, np.zeros(n))
        return linearization_gap(model, EstimatorConfig(wrap_angles=False), tr, ep)

    assert gap(LinearModel(rng), 0.1)["cov_rel_max"] < 1e-12
    small, wide = gap(ToyPendulum(), 1e-6), gap(ToyPendulum(), 1.0)
    assert small["cov_rel_median"] < 1e-4 < wide["cov_rel_median"]


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--alpha", "0"], "alpha"),
        (["--alpha", "-1"], "alpha"),
        (["--kappa", "-5"], "kappa"),
        (["--q-omega", "-1"], "--q-omega"),
        (["--sigma-points", "cubature"], "sigma_points"),
        (["--estimators", "ukf,pf"], "'pf'"),
        (["--estimators", "jukf"], "needs --dynamics tn"),
        (["--adapt", "bias;elbow"], "adapt"),
        (["--scenario", "swing"], "--scenario"),
        (["--dynamics", "gp"], "--dynamics"),
        (["--init-estimate", "truth"], "--init-estimate"),
        (["--skip", "9"], "--skip"),
        (["--init", "theta3=1"], "theta3"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(extra, match, capsys):
    code, _out, err = run_cli(["estimate", "--dynamics", "analytic", "--duration", "1", *extra], capsys)
    assert code == 2
    assert err.startswith("tnctl: error:") and match in err and err.count("\n") == 1, err


def test_missing_model_folder_and_unwritable_outputs(tmp_path, capsys):
    code, _, err = run_cli(["estimate", "--model", tmp_path / "nope"], capsys)
    assert code == 2 and "nope" in err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, _, err = run_cli(["estimate", "--dynamics", "analytic", "--plots", blocker], capsys)
    assert code == 2 and "--plots" in err


def test_unknown_jukf_subset_name_is_a_config_error(tmp_path, capsys):
    model_dir = tmp_path / "tn"
    save_model(random_tn(0).float(), model_dir, {})
    code, _, err = run_cli(["estimate", "--model", model_dir, "--estimators", "jukf", "--adapt", "weight:knee"], capsys)
    assert code == 2 and "knee" in err
